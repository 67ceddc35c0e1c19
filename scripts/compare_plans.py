"""Compares kept plans of the kinematic pianist over several intensities: the figures a new plan is judged on.

A single rollout at c = 1 moves by 0.02-0.05 Note F1 under any change of a setting (a
strike a step late, or a finger a few millimetres off, sets off the rest of the song
differently), so a plan is judged on the mean over several intensities, each its own
deterministic rollout (seed 0, no training). One line per plan, song and fingering:
Note F1, Onset F1 and Velocity F1, each the mean over the intensities.

    python scripts/compare_plans.py [--plans 6 7] [--songs twinkle nocturne clair_de_lune]
                                    [--intensities 0.8 0.9 1 1.1 1.2] [--fingerings labels ot]
"""

import argparse
import sys

import numpy as np

from cantabile_core import kinematic, rollout, songs

METRICS = ("note_f1", "onset_f1", "velocity_f1")


def mean_scores(plan: int, song, intensities, fingering: str) -> np.ndarray:
    """(Note F1, Onset F1, Velocity F1), each averaged over the intensities."""
    rows = []
    for c in intensities:
        name = "kinematic" if plan == kinematic.PLAN.version else f"kinematic_plan{plan}"
        env, pianist = rollout.build_policy(name, song, c, fingering=fingering)
        scores = rollout.rollout(env, pianist, seed=0).metrics(with_audio=False)
        rows.append([scores[m] or 0.0 for m in METRICS])
    return np.mean(rows, axis=0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plans", type=int, nargs="+", default=sorted(kinematic.PLANS)[-2:], choices=sorted(kinematic.PLANS))
    parser.add_argument("--songs", nargs="+", default=["twinkle", "nocturne", "clair_de_lune"])
    parser.add_argument("--intensities", type=float, nargs="+", default=[0.8, 0.9, 1.0, 1.1, 1.2])
    parser.add_argument("--fingerings", nargs="+", default=["labels"], choices=["labels", "ot"])
    args = parser.parse_args(argv)
    loaded = {name: songs.load(name) for name in args.songs}
    print(f"mean over c = {', '.join(f'{c:g}' for c in args.intensities)}: Note F1 / Onset F1 / Velocity F1")
    for fingering in args.fingerings:
        for name, song in loaded.items():
            if fingering == "labels" and not song.has_fingering:
                continue
            cells = [f"plan {p}: " + " / ".join(f"{x:.3f}" for x in mean_scores(p, song, args.intensities, fingering))
                     for p in args.plans]
            print(f"{name:14s} {fingering:6s} " + "   ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
