"""Why the kinematic pianist's thumb strikes softly: how loud a strike sounds, and where
the striking finger's joints are when it is driven.

Each finger named strikes the white key under its place on the calibration's probe song
(`calibrate_strike.Probe`: the finger has waited 1.5 s over its key) from each height,
with each drive, and the sensed MIDI velocity is printed (a step off its written one in
brackets). For the thumb the strikes are also made with its press point moved along the
key (`Plan.thumb_press_x`, m: nearer the key's hinge is smaller). Then, for one strike of
each finger, the hand's wrist and that finger's coordinates in the strike step: where the
joint is, what the pianist commands (the IK solution, led by the drive) and the servo's
range; a command at the end of its range cannot be driven further.

    python scripts/thumb_strike.py [--fingers 0 1] [--heights 0 0.007 0.015 0.02 0.03] [--drives 1 4]
                                   [--press-x 0.045 0.06 0.075] [--plan 11]
"""

import argparse
import dataclasses
import sys

import numpy as np

import calibrate_strike  # the probe song and its pianist (this directory)
from cantabile_core import kinematic
from cantabile_core.env import CantabileEnv, TaskConfig

PREFIXES = ("TH", "FF", "MF", "RF", "LF")


def velocities(probe: calibrate_strike.Probe, heights, drives) -> str:
    cells = []
    for h in heights:
        for d in drives:
            velocity, offset = probe.measure(h, d)
            late = "" if offset == 0 else f"({offset:+d})" if offset is not None else "(silent)"
            cells.append(f"{h * 1000:.0f} mm / drive {d:g}: {velocity}{late}")
    return ", ".join(cells)


def strike_step(probe: calibrate_strike.Probe, finger: int, height: float, drive: float) -> str:
    """The wrist's and the finger's coordinates in the step its strike is driven."""
    pianist, env = probe.pianist, probe.env
    pianist.calibration = calibrate_strike.one_strike(height, drive)
    pianist.forget_strikes()
    ik = pianist.ik[finger // 5]
    names = [a.name.split("_A_")[-1] for a in ik.hand.actuators]
    shown = [i for i, n in enumerate(names) if n == "WRJ1" or n.startswith(PREFIXES[finger % 5])]
    observation = env.reset()
    line = ""
    while True:
        action = pianist(observation)
        if env.task.step_index == probe.stroke.onset:
            q = ik.coordinates(env.physics.data.qpos)
            command = action[ik.action_slice]
            line = ", ".join(f"{names[i]} {q[i]:.3f} -> {command[i]:.3f} of [{ik.low[i]:.3f}, {ik.high[i]:.3f}]"
                             for i in shown)
        result = env.step(action)
        observation = result.observation
        if result.terminated or result.truncated:
            return line


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fingers", type=int, nargs="+", default=[0, 1], choices=range(10))
    parser.add_argument("--heights", type=float, nargs="+", default=[0.0, 0.007, 0.015, 0.02, 0.03])
    parser.add_argument("--drives", type=float, nargs="+", default=[1.0, 4.0])
    parser.add_argument("--press-x", type=float, nargs="*", default=[0.045, 0.06, 0.075],
                        help="thumb press points along the key (m, world x) to strike from as well")
    parser.add_argument("--plan", type=int, default=kinematic.PLAN.version, choices=sorted(kinematic.PLANS))
    args = parser.parse_args(argv)
    plan = kinematic.PLANS[args.plan]
    env = CantabileEnv(calibrate_strike.probe_song(0, 60), TaskConfig(fingering="labels"))
    env.reset()
    for finger in args.fingers:
        pitch = calibrate_strike.rest_pitch(env, finger)
        probe = calibrate_strike.Probe(finger, pitch, plan)
        print(f"finger {finger} on pitch {pitch}: {velocities(probe, args.heights, args.drives)}", flush=True)
        if finger % 5 == 0:
            for x in args.press_x:
                moved = calibrate_strike.Probe(finger, pitch, dataclasses.replace(plan, thumb_press_x=x))
                print(f"  pressed at x {x:g} (plan: {plan.thumb_press_x:g}): "
                      f"{velocities(moved, args.heights, args.drives[:1])}", flush=True)
        height = float(np.median(args.heights))
        print(f"  strike step from {height * 1000:.0f} mm, drive {args.drives[0]:g}: "
              f"{strike_step(probe, finger, height, args.drives[0])}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
