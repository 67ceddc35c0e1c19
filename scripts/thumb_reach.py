"""Why the kinematic pianist's thumb never sounds a black key: where the thumb can reach, and how hard it can push.

Reach: the right hand's wrist (WRJ1, WRJ2) and thumb (THJ4, THJ3, THJ2) are sampled on a
grid (7 values per joint across its range, the fingers at rest) for each forearm_ty, and
for each band of the black keys' length (world x; a black key runs from -0.075 to its
front at +0.015) the lowest the thumb's tip site gets relative to the black keys' top,
with the joints that get it there. Force: each thumb servo's stiffness and range, and the
torque the key spring needs at the bottom of a black key's travel.

Press: the simulator itself, not the kinematics alone. The right hand is put with its
thumb's place over a black key and driven for 2 s by the pianist's own IK (`HandIK.step`)
toward a thumb target `--depth` below the key's top, the other fingers resting 2 cm
above the keys, or pressing the keys named beside it; each case reports the
fraction of the key's travel reached at 0.5, 1 and 2 s, and the share of the last second
the key was pressed (the piano's own activation, within 0.5 deg of the bottom). The cases:
the plan's weights (thumb as any finger, posture 0.03, forearm_ty 0.035); the hand at its
slide's far end with the thumb weighed `--thumb-weight` and the posture `--posture`; that,
beside the index on the white key nearest its place; beside the middle finger on the
black key nearest its place; beside the index and the ring finger on white keys; and
each of those with the fingers coming down one step after the thumb and `--iterations`
IK steps per control step (4 otherwise).

    python scripts/thumb_reach.py [--ty 0.035 0.045 0.06] [--points 7] [--press-keys 49 54 61]
"""

import argparse
import itertools
import sys

import mujoco
import numpy as np

from cantabile_core import constants as C, kinematic, rollout, songs

JOINTS = ("WRJ1", "WRJ2", "THJ4", "THJ3", "THJ2")
BANDS = ((-0.045, -0.015), (-0.015, 0.0), (0.0, 0.015))  # m, world x along a black key


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ty", type=float, nargs="+", default=[0.035, 0.045, 0.06])
    parser.add_argument("--points", type=int, default=7)
    parser.add_argument("--press-keys", type=int, nargs="*", default=[49, 54, 61],
                        help="black keys the right thumb is pressed on in the simulator (none: skip it)")
    parser.add_argument("--depth", type=float, default=0.03, help="m below the key top the thumb is aimed")
    parser.add_argument("--thumb-weight", type=float, default=3.0)
    parser.add_argument("--posture", type=float, default=0.01)
    parser.add_argument("--iterations", type=int, default=10, help="IK steps per control step when the fingers lag the thumb")
    args = parser.parse_args(argv)
    if args.iterations < 1:
        parser.error(f"--iterations {args.iterations}: at least 1")
    bad = [k for k in args.press_keys if not 0 <= k < 88]
    if bad:
        parser.error(f"--press-keys {bad}: keys are 0-87")
    song = songs.load("twinkle")
    env, _ = rollout.build_policy("zero", song)
    env.reset()
    pianist = kinematic.KinematicPianist(env)
    white = [k for k in args.press_keys if not pianist.key_is_black[k]]
    if white:
        raise SystemExit(f"--press-keys {white}: not black keys")
    ik, model = pianist.ik[0], pianist.model
    data = mujoco.MjData(model)
    data.qpos[:] = env.physics.data.qpos
    names = [a.name.split("_A_")[-1] for a in ik.hand.actuators]
    index = {n: i for i, n in enumerate(names)}
    rest = ik.coordinates(data.qpos)
    black_top = float(pianist.key_tops[pianist.key_is_black].max())
    sampled = [index[j] for j in JOINTS]
    grid = [np.linspace(ik.low[i], ik.high[i], args.points) for i in sampled]
    thumb = ik.site_ids[0]
    print(f"thumb tip's lowest height above the black keys' top (m), the right hand, {args.points} points per joint:")
    for ty in args.ty:
        best = {band: (np.inf, None) for band in BANDS}
        for values in itertools.product(*grid):
            q = rest.copy()
            q[index["forearm_ty"]] = ty
            q[sampled] = values
            ik.set(data.qpos, q)
            mujoco.mj_kinematics(model, data)
            x, _, z = data.site_xpos[thumb]
            for band in BANDS:
                if band[0] <= x < band[1] and z - black_top < best[band][0]:
                    best[band] = (z - black_top, values)
        for band, (height, values) in best.items():
            where = "unreached" if values is None else f"{height:+.4f} with " + ", ".join(
                f"{j} {v:+.2f}" for j, v in zip(JOINTS, values))
            print(f"  forearm_ty {ty:.3f}, x in [{band[0]:+.3f}, {band[1]:+.3f}): {where}")
    physics = env.physics
    print("wrist and thumb servos (position actuators: torque = kp (command - angle), the command within the joint's range):")
    for name, actuator in zip(names, ik.hand.actuators):
        if name.startswith("TH") or name.startswith("WR"):
            b = physics.bind(actuator)
            print(f"  {name}: kp {b.gainprm[0]:.1f} N m/rad, command range [{b.ctrlrange[0]:+.2f}, {b.ctrlrange[1]:+.2f}] rad, "
                  f"force limit {b.forcerange[1]:.1f} N m")
    key = int(np.flatnonzero(pianist.key_is_black)[0])
    joint = physics.bind(env.task.piano.joints[key]).element_id
    m = physics.model
    stiffness, travel = float(m.jnt_stiffness[joint]), float(m.jnt_range[joint][1])
    spring_ref = float(m.qpos_spring[m.jnt_qposadr[joint]])
    print(f"a black key's spring: {stiffness:.1f} N m/rad over {np.degrees(travel):.2f} deg of travel "
          f"(rest at {np.degrees(spring_ref):+.1f} deg): {stiffness * (travel - spring_ref):.3f} N m to hold it at the bottom")
    if args.press_keys:
        plan = pianist.plan
        print(f"the right thumb pressed on a black key in the simulator, aimed {args.depth * 100:.1f} cm below its top "
              f"(fraction of travel at 0.5 / 1 / 2 s, share of the last second pressed):")
        w, pw, n = args.thumb_weight, args.posture, args.iterations
        index, middle_black, index_ring = ((1, False),), ((2, True),), ((1, False), (3, False))
        cases = [("plan's weights, forearm_ty 0.035", plan.forearm_ty_thumb, plan.role_weights["press"], plan.posture_weight, (), 0, 4),
                 (f"forearm_ty 0.06, thumb weight {w:g}, posture {pw:g}", 0.06, w, pw, (), 0, 4),
                 ("  and the index on a white key", 0.06, w, pw, index, 0, 4),
                 (f"  and the index on a white key one step after the thumb, {n} IK iterations", 0.06, w, pw, index, 1, n),
                 ("  and the middle finger on a black key", 0.06, w, pw, middle_black, 0, 4),
                 (f"  and the middle finger on a black key one step after, {n} IK iterations", 0.06, w, pw, middle_black, 1, n),
                 ("  and the index and the ring finger on white keys", 0.06, w, pw, index_ring, 0, 4),
                 (f"  and the index and the ring finger one step after, {n} IK iterations", 0.06, w, pw, index_ring, 1, n)]
        cases += [(f"  and the {name} finger on a white key one step after, {n} IK iterations", 0.06, w, pw, ((f, False),), 1, n)
                  for f, name in ((2, "middle"), (3, "ring"), (4, "little"))]
        for key in args.press_keys:
            for label, ty, weight, posture, fingers, lag, iterations in cases:
                fractions, pressed, others = press(song, key, ty, weight, posture, args.depth, fingers,
                                                   lag=lag, iterations=iterations)
                beside = ", ".join(f"{k} {f:.2f}" for k, f in others)
                print(f"  key {key}, {label}: " + " / ".join(f"{f:.2f}" for f in fractions)
                      + f", pressed {pressed:.0%}" + (f" (beside: {beside})" if beside else ""))
    return 0


def press(song, key: int, ty: float, thumb_weight, posture_weight: float, depth: float,
          fingers=(), seconds: float = 2.0, lag: int = 0, iterations: int = 4):
    """Drives the right thumb onto black `key` (module docstring, Press): returns the
    fractions of travel at 0.5, 1 and 2 s, the share of the last second it was pressed,
    and for each (finger, black) in `fingers` (on the white or black key nearest its
    place) its key and the fraction of that key's travel at the end. The fingers come down
    `lag` steps after the thumb; `iterations` IK steps are taken per control step, and
    every joint is commanded with the plan's `tracking_boost`. `thumb_weight`: the IK
    weight on the thumb's target, one for all three axes or (x, y, z)."""
    env, _ = rollout.build_policy("zero", song)
    env.reset()
    pianist = kinematic.KinematicPianist(env)
    physics, model = env.physics, pianist.model
    data = mujoco.MjData(model)
    ik, left = pianist.ik
    shift = pianist.key_points[key, 1] - pianist.press_offsets[0, 1]
    tx = pianist.rest_tx[0] + pianist.tx_sign[0] * shift
    beside = []
    for finger, black in fingers:  # the nearest key of that colour to the finger's place
        place = pianist.press_offsets[finger, 1] + shift
        keys = np.flatnonzero(pianist.key_is_black == black)
        keys = keys[keys != key]
        beside.append((finger, int(keys[np.argmin(np.abs(pianist.key_points[keys, 1] - place))])))
    joints = env.task.piano.joints
    travel = lambda k: float(physics.model.jnt_range[physics.bind(joints[k]).element_id][1])
    # The fingers at rest 2 cm above the keys; the thumb and the fingers beside it on their keys.
    targets = np.array([[pianist.plan.rest_x, pianist.rest_tips[f, 1] + shift, pianist.keys_top + 0.02] for f in range(5)])
    weights = np.tile(np.asarray(pianist.plan.role_weights["rest"], dtype=np.float64), (5, 1))
    targets[0], weights[0] = pianist.press_point(0, key), thumb_weight
    for f, k in beside:
        targets[f], weights[f] = pianist.press_point(f, k), pianist.plan.role_weights["press"]
    posture = pianist._nominal[0].copy()
    posture[[ik.forearm_tx, ik.forearm_ty]] = tx, ty
    posture_weights = np.full(ik.n, posture_weight)
    posture_weights[[ik.forearm_tx, ik.forearm_ty]] = pianist.plan.fixed_weight
    solution = pianist._nominal[0].copy()
    steps, approach = int(round(seconds / C.CONTROL_TIMESTEP)), 10
    fractions, pressed = [], []
    for t in range(approach + steps):
        down = t >= approach
        data.qpos[:] = physics.data.qpos
        q = solution.copy()
        q[ik.forearm_tx], q[ik.forearm_ty] = tx, ty
        ik.set(data.qpos, q)
        targets[0, 2] = pianist.key_tops[key] + (-depth if down else 0.01)
        for f, k in beside:
            targets[f, 2] = pianist.key_tops[k] + (-pianist.plan.strike_depth if t >= approach + lag else 0.01)
        for _ in range(iterations):
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            ik.apply(data.qpos, ik.step(model, data, targets, weights, posture, posture_weights))
        solution = ik.coordinates(data.qpos)
        actual = ik.coordinates(physics.data.qpos)
        command = solution + pianist.plan.tracking_boost * (solution - actual)
        command[[ik.forearm_tx, ik.forearm_ty]] = tx, ty
        action = np.zeros(env.action_dim)
        action[ik.action_slice] = command
        action[left.action_slice] = pianist._nominal[1]
        env.step(np.clip(action, env.action_low, env.action_high).astype(np.float32))
        if down:
            fractions.append(float(physics.bind(joints[key]).qpos[0]) / travel(key))
            pressed.append(bool(env.task.piano.activation[key]))
    at = [fractions[int(round(s / C.CONTROL_TIMESTEP)) - 1] for s in (0.5, 1.0, seconds)]
    last = int(round(1.0 / C.CONTROL_TIMESTEP))
    return at, float(np.mean(pressed[-last:])), [(k, float(physics.bind(joints[k]).qpos[0]) / travel(k)) for _, k in beside]


if __name__ == "__main__":
    sys.exit(main())
