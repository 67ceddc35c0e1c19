"""How wide a chord one Shadow Hand can hold, by its joints alone: the widest span across
the keys between two fingertips that both reach below their keys' tops, against the span
between the same fingers' places on the hand that the kinematic pianist plans with.

For each pair of fingers and each colour of their two keys, the hand's 18 coordinates
other than its lateral slide (the wrist, the fingers, the thumb, forearm_ty) are searched
by SLSQP from the pianist's posture and from `--starts - 1` random ones near it, for the
pose that puts the two fingertip sites furthest apart across the keys (world y) while

* each of the two is `--depth` below its key's top (a key pressed at the pianist's press
  point is past the piano's threshold 6-7 mm down: 10 mm of travel at the key's front,
  less at the press point, and activation within 0.5 deg of the bottom), and within its
  key's reach along the keys: a white key in front of the black keys (x 0.025-0.045, the
  thumb 0.04-0.07: it presses the front), a black key on its front half (x -0.03-0.005);
* the hand's other three fingertips stay 3 mm above the white keys' tops (pressing none).

It is kinematics only: no servo force, no contact, no key spring. The kinematic pianist
plays a chord as far apart as its fingers' places on the hand (`KinematicPianist.press_offsets`,
what `rest span` reports), and its fingering leaves out what its hand model says it would
lose (`fingering.HandModel`); a pair whose reachable span is well beyond its rest span is
one the controller, not the hand, keeps from a wider chord.

With `--keys K K ...` it also prints how far apart across the keys each two of those keys'
press points are (key 0 is A0), the span a chord of them asks of the hand.

    python scripts/hand_span.py [--hand left] [--depth 0.008] [--starts 4] [--keys 34 42]
"""

import argparse
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import mujoco
import numpy as np
import scipy.optimize

from cantabile_core import constants as C, kinematic, rollout, songs

FINGER_NAMES = ("thumb", "index", "middle", "ring", "little")
PAIRS = ((1, 4), (1, 3), (2, 4), (0, 4), (0, 1))  # (finger, finger) of one hand, 0 the thumb
# m, world x: where along a key a fingertip may press it (a white key's front, in front of
# the black keys' front at +0.015; the thumb presses the very front; a black key's front half).
WHITE_BAND = (0.025, 0.045)
THUMB_WHITE_BAND = (0.04, 0.07)
BLACK_BAND = (-0.03, 0.005)
CLEARANCE = 0.003  # m: the other fingertips above the white keys' tops


class HandSpan:
    """The pianist's left or right hand, its posture and the keys' tops, with the fingertips'
    positions as a function of the hand's coordinates (forward kinematics on a scratch MjData)."""

    def __init__(self, hand: int):
        env, _ = rollout.build_policy("zero", songs.load("twinkle"), 1.0)
        env.reset(seed=0)
        self.pianist = kinematic.KinematicPianist(env)
        self.ik = self.pianist.ik[hand]
        self.hand = hand
        self.data = mujoco.MjData(self.pianist.model)
        self.data.qpos[:] = env.physics.data.qpos
        self.posture = self.pianist._nominal[hand].copy()
        self.posture[self.ik.forearm_tx] = self.ik.coordinates(self.data.qpos)[self.ik.forearm_tx]
        self.free = np.array([i for i in range(self.ik.n) if i != self.ik.forearm_tx])
        self.white_top = float(self.pianist.key_tops[~self.pianist.key_is_black].max())
        self.black_top = float(self.pianist.keys_top)
        self._last: Tuple[bytes, np.ndarray] = (b"", np.zeros((5, 3)))  # (free coordinates, their sites)

    def tips(self, free: np.ndarray) -> np.ndarray:
        """(5, 3) fingertip sites with the free coordinates at `free`, the slide at rest;
        SLSQP asks the objective and each constraint at the same point, so the last
        point's sites are kept rather than computed a dozen times."""
        key = np.asarray(free, dtype=np.float64).tobytes()
        if key == self._last[0]:
            return self._last[1]
        q = self.posture.copy()
        q[self.free] = free
        self.ik.set(self.data.qpos, q)
        mujoco.mj_kinematics(self.pianist.model, self.data)
        self._last = (key, self.data.site_xpos[self.ik.site_ids].copy())
        return self._last[1]

    def rest_span(self, a: int, b: int) -> float:
        """m across the keys between the two fingers' places on the hand (their press offsets)."""
        offsets = self.pianist.press_offsets[5 * self.hand: 5 * self.hand + 5, 1]
        return float(abs(offsets[b] - offsets[a]))

    def widest(self, a: int, b: int, blacks: Tuple[bool, bool], depth: float, starts: int,
               seed: int = 0) -> Optional[Tuple[float, np.ndarray]]:
        """The widest span (m) with fingers a and b on keys of those colours, and its tips;
        None where no start found a pose that meets the constraints."""
        rest = self.tips(self.posture[self.free])
        direction = np.sign(rest[b, 1] - rest[a, 1])
        constraints = []
        for finger, black in zip((a, b), blacks):
            top = self.black_top if black else self.white_top
            low, high = BLACK_BAND if black else (THUMB_WHITE_BAND if finger == 0 else WHITE_BAND)
            constraints += [
                {"type": "ineq", "fun": lambda x, f=finger, z=top - depth: z - self.tips(x)[f, 2]},
                {"type": "ineq", "fun": lambda x, f=finger, h=high: h - self.tips(x)[f, 0]},
                {"type": "ineq", "fun": lambda x, f=finger, lo=low: self.tips(x)[f, 0] - lo},
            ]
        for other in sorted(set(range(5)) - {a, b}):
            constraints.append({"type": "ineq", "fun": lambda x, f=other: self.tips(x)[f, 2] - (self.white_top + CLEARANCE)})
        bounds = list(zip(self.ik.low[self.free], self.ik.high[self.free]))
        rng = np.random.default_rng(seed)
        best = None
        for start in range(starts):
            x0 = self.posture[self.free] + (0.0 if start == 0 else rng.normal(0.0, 0.2, len(self.free)))
            x0 = np.clip(x0, self.ik.low[self.free], self.ik.high[self.free])
            result = scipy.optimize.minimize(lambda x: -direction * np.subtract(*self.tips(x)[[b, a], 1]), x0,
                                             method="SLSQP", bounds=bounds, constraints=constraints,
                                             options={"maxiter": 300})
            feasible = min(c["fun"](result.x) for c in constraints) > -1e-4
            if feasible and (best is None or -result.fun > best[0]):
                best = (float(-result.fun), self.tips(result.x))
        return best


def table(span: HandSpan, depth: float, starts: int, pairs: Sequence[Tuple[int, int]] = PAIRS) -> List[Dict[str, object]]:
    rows = []
    for a, b in pairs:
        colours = [(False, False), (False, True)] if a == 0 else [(False, False), (True, False), (False, True), (True, True)]
        for blacks in colours:
            found = span.widest(a, b, blacks, depth, starts)
            rows.append({"fingers": f"{FINGER_NAMES[a]}-{FINGER_NAMES[b]}",
                         "keys": "-".join("black" if k else "white" for k in blacks),
                         "rest": span.rest_span(a, b), "widest": None if found is None else found[0]})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hand", choices=("left", "right"), default="left")
    parser.add_argument("--depth", type=float, default=0.008, help="m below the key's top each of the two tips reaches")
    parser.add_argument("--starts", type=int, default=4, help="SLSQP starts per case (the posture, then random ones)")
    parser.add_argument("--keys", type=int, nargs="*", default=[], help="keys (0 = A0 .. 87 = C8) whose spans to print")
    args = parser.parse_args(argv)
    bad = [k for k in args.keys if not 0 <= k < C.NUM_KEYS]
    if bad:
        parser.error(f"--keys must be in 0..{C.NUM_KEYS - 1}; got {bad}")
    if not 0.0 < args.depth <= 0.03:
        parser.error(f"--depth must be in (0, 0.03] m (a key travels 8-10 mm); got {args.depth}")
    if args.starts < 1:
        parser.error(f"--starts must be at least 1; got {args.starts}")
    span = HandSpan(1 if args.hand == "left" else 0)
    rows = table(span, args.depth, args.starts)
    print(f"{args.hand} hand, both tips {1000 * args.depth:.0f} mm below their keys' tops, the other three above the keys:")
    print(f"{'fingers':15s} {'keys':12s} {'rest span cm':>12s} {'widest cm':>10s}")
    for row in rows:
        widest = "none" if row["widest"] is None else f"{100 * row['widest']:.1f}"
        print(f"{row['fingers']:15s} {row['keys']:12s} {100 * row['rest']:12.1f} {widest:>10s}")
    if args.keys:
        pianist = span.pianist
        for i, a in enumerate(args.keys):
            for b in args.keys[i + 1:]:
                colours = "-".join("black" if pianist.key_is_black[k] else "white" for k in (a, b))
                print(f"keys {a} and {b} ({colours}): {100 * abs(pianist.key_points[a, 1] - pianist.key_points[b, 1]):.1f} cm apart")
    return 0


if __name__ == "__main__":
    sys.exit(main())
