"""Environment step rate: the Cantabile task against RoboPianist's own task, same song.

Both tasks are built with the same options (RoboPianist's PianoWithShadowHands with
robopianist-rl's settings, and CantabileTask on top of it with the velocity look-ahead,
substep sensing, performance record and event rewards), stepped with the same random
actions, interleaved in rounds so machine noise hits both alike. Prints steps/s of each
and the ratio; the extras should cost under 10% of step time.

    python benchmarks/env_step.py [--song nocturne] [--steps 500] [--rounds 5]
"""

import argparse
import time

import numpy as np
from mujoco_utils import composer_utils
from robopianist.suite.tasks.piano_with_shadow_hands import PianoWithShadowHands

from cantabile_core import songs
from cantabile_core.env import CantabileEnv, TaskConfig


def robopianist_env(song, config: TaskConfig):
    task = PianoWithShadowHands(
        midi=songs.prepare(song), n_steps_lookahead=config.n_note_lookahead,
        gravity_compensation=config.gravity_compensation, reduced_action_space=config.reduced_action_space,
        primitive_fingertip_collisions=config.primitive_fingertip_collisions,
        change_color_on_activation=config.change_color_on_activation,
    )
    return composer_utils.Environment(task=task, random_state=0, strip_singleton_obs_buffer_dim=True, legacy_step=True)


def time_steps(step, reset, actions) -> float:
    reset()
    start = time.perf_counter()
    for a in actions:
        if step(a):
            reset()
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="nocturne")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    song = songs.load(args.song)
    ours = CantabileEnv(song, TaskConfig())
    theirs = robopianist_env(song, ours.config)
    rng = np.random.default_rng(0)
    actions = rng.uniform(ours.action_low, ours.action_high, size=(args.steps, ours.action_dim))
    rates = {"robopianist": [], "cantabile": []}
    for _ in range(args.rounds):
        rates["robopianist"].append(time_steps(lambda a: theirs.step(a).last(), theirs.reset, actions))
        rates["cantabile"].append(time_steps(lambda a: (r := ours.step(a)).truncated or r.terminated, lambda: ours.reset(seed=0), actions))
    rp, ca = np.median(rates["robopianist"]), np.median(rates["cantabile"])
    print(f"song {args.song}, {args.steps} random-action steps x {args.rounds} rounds (medians)")
    print(f"robopianist task: {rp:7.1f} steps/s")
    print(f"cantabile task:   {ca:7.1f} steps/s (flat numpy observation included)")
    print(f"ratio cantabile/robopianist: {ca / rp:.3f}  -> extras cost {100 * (rp / ca - 1):.1f}% of step time")


if __name__ == "__main__":
    main()
