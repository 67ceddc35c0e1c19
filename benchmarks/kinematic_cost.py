"""What the score-driven pianist costs per control step, against the zero policy, and the
two IK solvers the issue names, on the same problem in the same process.

* env + zero policy: the baseline (the simulation and the task alone);
* env + kinematic pianist: the shipped controller (damped least squares on mj_jacSite,
  over each hand's 19 actuated coordinates);
* the controller alone (`act()` without the step), which is what the 3 ms budget counts;
* mink with daqp: one QP per IK iteration over the whole model's velocities, with one
  3-D FrameTask per fingertip site and a PostureTask, as many iterations as the
  controller runs, from the same states;
* planning the fingering of a score without labels before it plays (`strokes_planned`,
  as the current plan does it: from plan 9 a held key may be let go for a chord, from plan 11
  each finger is weighed by its own reach) against
  the nearest-fingertip assignment it replaced (`strokes_discovered`), per note of the song.

Rounds interleave the variants so machine noise hits them alike. Prints milliseconds
per step, ratios against the baseline, and the CPU model.

    python benchmarks/kinematic_cost.py [--song nocturne] [--steps 300] [--rounds 3]
"""

import argparse
import importlib.util
import platform
import time

import numpy as np

from cantabile_core import kinematic, rollout, songs


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def time_env(env, policy, steps: int) -> float:
    """Seconds per control step of env.step(policy(obs)), episodes restarted as needed."""
    observation = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        result = env.step(policy(observation))
        observation = result.observation
        if result.truncated or result.terminated:
            observation = env.reset()
    return (time.perf_counter() - start) / steps


def record_states(env, pianist, steps: int):
    """Physics states along the pianist's own performance (for the solver-only timings)."""
    states = []
    observation = env.reset()
    for _ in range(steps):
        states.append((env.physics.data.qpos.copy(), env.task.step_index))
        result = env.step(pianist(observation))
        observation = result.observation
        if result.truncated or result.terminated:
            observation = env.reset()
    return states


def time_controller(env, pianist, states) -> float:
    physics = env.physics
    start = time.perf_counter()
    for qpos, _ in states:
        physics.data.qpos[:] = qpos
        pianist.act()
    return (time.perf_counter() - start) / len(states)


class MinkSolver:
    """The same IK problem through mink: fingertip FrameTasks (position only) and a posture task."""

    def __init__(self, env, pianist):
        import mink

        self.mink = mink
        model = env.physics.model.ptr
        self.configuration = mink.Configuration(model)
        hands = (env.task.right_hand, env.task.left_hand)
        names = [site.full_identifier for hand in hands for site in hand.fingertip_sites]
        self.tasks = [mink.FrameTask(name, "site", position_cost=1.0, orientation_cost=0.0) for name in names]
        self.posture = mink.PostureTask(model, cost=pianist.plan.posture_weight)
        self.limits = [mink.ConfigurationLimit(model)]
        self.pianist = pianist

    def solve(self, qpos: np.ndarray, t: int) -> None:
        mink = self.mink
        self.configuration.update(qpos)
        self.posture.set_target(qpos)
        targets, _, _ = self.pianist.fingertip_targets(t, 1.0)
        for task, target in zip(self.tasks, targets):
            task.set_target(mink.SE3.from_translation(target))
        dt = 1.0
        for _ in range(self.pianist.plan.ik_iterations):
            velocity = mink.solve_ik(self.configuration, self.tasks + [self.posture], dt, solver="daqp",
                                     damping=self.pianist.plan.ik_damping, limits=self.limits)
            self.configuration.integrate_inplace(velocity, dt)


def time_mink(solver: MinkSolver, states) -> float:
    start = time.perf_counter()
    for qpos, t in states:
        solver.solve(qpos, t)
    return (time.perf_counter() - start) / len(states)


def time_fingering(pianist) -> dict:
    """Seconds per written note of planning the song's fingering, and of assigning it by
    nearest fingertip."""
    targets = pianist.task.targets
    start = time.perf_counter()
    kinematic.strokes_planned(targets, pianist.key_points, pianist.key_is_black, pianist.press_offsets, pianist.plan,
                              pianist.turned_offsets)
    middle = time.perf_counter()
    kinematic.strokes_discovered(targets, pianist.key_points, pianist.press_offsets)
    end = time.perf_counter()
    notes = len(kinematic.note_runs(targets.active))
    return {"planned": (middle - start) / notes, "discovered": (end - middle) / notes, "notes": notes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="nocturne")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--no-mink", action="store_true", help="skip the mink comparison")
    args = parser.parse_args()
    if not args.no_mink and importlib.util.find_spec("mink") is None:
        parser.error("mink is not installed: `pip install -e '.[bench]'` (in this checkout) adds it, or pass --no-mink")
    song = songs.load(args.song)
    env, pianist = rollout.build_policy("kinematic", song)
    zero = rollout.zero_policy(env)
    states = record_states(env, pianist, min(args.steps, env.steps_per_episode - 1))
    solver = None if args.no_mink else MinkSolver(env, pianist)
    results = {"zero": [], "kinematic": [], "controller": [], "mink": []}
    for _ in range(args.rounds):
        results["zero"].append(time_env(env, zero, args.steps))
        results["kinematic"].append(time_env(env, pianist, args.steps))
        env.reset()
        results["controller"].append(time_controller(env, pianist, states))
        if solver is not None:
            results["mink"].append(time_mink(solver, states))
    ms = {k: 1000 * float(np.median(v)) for k, v in results.items() if v}
    fingering = [time_fingering(pianist) for _ in range(args.rounds)]
    planned_ms = 1000 * float(np.median([f["planned"] for f in fingering]))
    discovered_ms = 1000 * float(np.median([f["discovered"] for f in fingering]))
    print(f"{cpu_model()}, {args.song}, {args.steps} steps x {args.rounds} rounds (medians)")
    print(f"  env step, zero policy        {ms['zero']:7.2f} ms   ({1000 / ms['zero']:.0f} steps/s)")
    print(f"  env step, kinematic pianist  {ms['kinematic']:7.2f} ms   ({1000 / ms['kinematic']:.0f} steps/s, "
          f"ratio {ms['zero'] / ms['kinematic']:.2f} of the zero policy's rate)")
    print(f"  controller alone (DLS)       {ms['controller']:7.2f} ms per control step")
    if "mink" in ms:
        print(f"  mink + daqp, same problem    {ms['mink']:7.2f} ms per control step "
              f"({ms['mink'] / ms['controller']:.1f}x the DLS controller)")
    print(f"  fingering planned for the hand {planned_ms:5.2f} ms per note, once before playing "
          f"({planned_ms / discovered_ms:.0f}x the nearest-fingertip assignment's {discovered_ms:.2f}; "
          f"{fingering[0]['notes']} notes)")


if __name__ == "__main__":
    main()
