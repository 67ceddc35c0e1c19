"""How often a finger sounds its key by how far the key lies across the keys from the
finger's place on the hand: the measurement plan 11's `miss_curves` are read from.

One rollout per song and fingering at c = 1 (`diagnose_kinematic.diagnose`), every stroke
pooled (a thumb on a black key aside: it never sounds), thumbs apart from the other
fingers, in bins of distance: how many strokes, the share sounded within 2 steps of the
written onset, and the mean share of their frames the key was down.

    python scripts/reach_curve.py [--plan 10] [--songs twinkle nocturne clair_de_lune] [--fingerings labels refingered ot]
"""

import argparse
import sys

import numpy as np

from cantabile_core import kinematic, songs
from diagnose_kinematic import diagnose

EDGES = (0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03, 0.04, 0.1)  # m


def table(distances) -> str:
    """The pooled strokes, (finger, distance, sounded, share down), binned: thumbs, then the others."""
    rows = np.array([(finger % 5 == 0, distance, sounded, down) for finger, distance, sounded, down in distances]).reshape(-1, 4)
    lines = []
    for name, mine in (("thumbs", rows[:, 0] == 1), ("other fingers", rows[:, 0] == 0)):
        lines.append(f"{name}: distance across the keys from the finger's place, strokes, sounded, frames down")
        for lo, hi in zip(EDGES, EDGES[1:]):
            chosen = rows[mine & (rows[:, 1] >= lo) & (rows[:, 1] < hi)]
            if len(chosen):
                lines.append(f"  {lo * 100:3.1f}-{hi * 100:3.1f} cm  {len(chosen):4d}  {chosen[:, 2].mean():.2f}  {chosen[:, 3].mean():.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plan", type=int, default=10, choices=sorted(kinematic.PLANS),
                        help="the plan played (default 10, the one plan 11's curves were measured on)")
    parser.add_argument("--songs", nargs="+", default=list(songs.BUNDLED))
    parser.add_argument("--fingerings", nargs="+", default=["labels", "refingered", "ot"],
                        choices=["labels", "refingered", "ot"])
    args = parser.parse_args(argv)
    distances = []
    for name in args.songs:
        for fingering in args.fingerings:
            if fingering != "ot" and not songs.load(name).has_fingering:
                continue
            distances += diagnose(name, fingering, kinematic.PLANS[args.plan])["distances"]
    print(f"plan {args.plan}, {', '.join(args.songs)}, fingerings {', '.join(args.fingerings)}, c = 1")
    print(table(distances))
    return 0


if __name__ == "__main__":
    sys.exit(main())
