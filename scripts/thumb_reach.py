"""Why the kinematic pianist's thumb never sounds a black key: where the thumb can reach, and how hard it can push.

Reach: the right hand's wrist (WRJ1, WRJ2) and thumb (THJ4, THJ3, THJ2) are sampled on a
grid (7 values per joint across its range, the fingers at rest) for each forearm_ty, and
for each band of the black keys' length (world x; a black key runs from -0.075 to its
front at +0.015) the lowest the thumb's tip site gets relative to the black keys' top,
with the joints that get it there. Force: each thumb servo's stiffness and range, and the
torque the key spring needs at the bottom of a black key's travel.

    python scripts/thumb_reach.py [--ty 0.035 0.045 0.06] [--points 7]
"""

import argparse
import itertools
import sys

import mujoco
import numpy as np

from cantabile_core import kinematic, rollout, songs

JOINTS = ("WRJ1", "WRJ2", "THJ4", "THJ3", "THJ2")
BANDS = ((-0.045, -0.015), (-0.015, 0.0), (0.0, 0.015))  # m, world x along a black key


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ty", type=float, nargs="+", default=[0.035, 0.045, 0.06])
    parser.add_argument("--points", type=int, default=7)
    args = parser.parse_args(argv)
    env, _ = rollout.build_policy("zero", songs.load("twinkle"))
    env.reset()
    pianist = kinematic.KinematicPianist(env)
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
