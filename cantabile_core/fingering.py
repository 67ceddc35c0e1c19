"""Discovered fingering: optimal-transport assignment of fingertips to keys (after RP1M).

When a score carries no fingering, at every control step the keys that must be down are
assigned to fingertips by solving a small assignment problem on fingertip-to-key
distances (scipy's `linear_sum_assignment`, the Hungarian method, over all ten
fingertips at once). A fingertip farther than `REACH` from a key pays `OUT_OF_REACH`
on top of the distance, so a key outside one hand's reach goes to the other hand, and
the nearest free fingertip wins otherwise. The reward is RoboPianist's fingering
shaping term applied to the assigned pairs:

    r_ot = mean_{(f, k) assigned} tolerance(||p_f - p_k||, bounds=(0, 0.01), margin=0.1)
"""

from typing import List, Optional, Sequence, Tuple

import numpy as np
from dm_control.utils.rewards import tolerance
from scipy.optimize import linear_sum_assignment

# A key counts as within a hand's reach when it is at most 0.2 m from the centroid of that
# hand's fingertips: a little more than an octave (7 white keys x 23.5 mm = 0.165 m), the
# span a pianist's hand covers without moving the arm. A design choice, not a measurement
# of the Shadow Hand's workspace; `assign(..., reach=...)` takes another value.
REACH = 0.2  # m
OUT_OF_REACH = 10.0  # m-equivalent cost: any in-reach assignment is cheaper
BUSY = 100.0  # m-equivalent cost of a fingertip that is holding another key: above any reach penalty
FINGER_CLOSE = 0.01  # m, RoboPianist's _FINGER_CLOSE_ENOUGH_TO_KEY
FINGER_MARGIN = 0.1  # m, RoboPianist's margin (10 x the bound)


def assign(fingertips: np.ndarray, keys: np.ndarray, reach: float = REACH,
           unavailable: Optional[np.ndarray] = None) -> List[Tuple[int, int]]:
    """Assigns each key (rows of `keys`, (n, 3)) to one of the 10 fingertips ((10, 3);
    0-4 right thumb..little, 5-9 left). Returns [(key_index, finger)], one per key.
    `unavailable` (10,) bool marks fingertips already busy (holding a key): they are
    used only when no free one is left.

    At most 10 keys; raises ValueError for more (a hand has five fingers).
    """
    keys = np.asarray(keys, dtype=np.float64).reshape(-1, 3)
    fingertips = np.asarray(fingertips, dtype=np.float64).reshape(-1, 3)
    if len(keys) == 0:
        return []
    if len(keys) > len(fingertips):
        raise ValueError(f"{len(keys)} keys to press but only {len(fingertips)} fingertips")
    distance = np.linalg.norm(keys[:, None, :] - fingertips[None, :, :], axis=-1)
    hand_centres = np.stack([fingertips[:5].mean(0), fingertips[5:].mean(0)]) if len(fingertips) == 10 else None
    cost = distance.copy()
    if hand_centres is not None:
        reach_of_hand = np.linalg.norm(keys[:, None, :] - hand_centres[None, :, :], axis=-1) > reach  # (n, 2)
        cost += OUT_OF_REACH * np.repeat(reach_of_hand, 5, axis=1)
    if unavailable is not None:
        cost += BUSY * np.asarray(unavailable, dtype=np.float64)[None, :]
    rows, cols = linear_sum_assignment(cost)
    return sorted(zip(rows.tolist(), cols.tolist()))


def ot_reward(distances: Sequence[float]) -> float:
    """RoboPianist's fingering shaping on the assigned distances (0 when nothing to press)."""
    if len(distances) == 0:
        return 0.0
    return float(np.mean(tolerance(np.asarray(distances), bounds=(0, FINGER_CLOSE), margin=FINGER_MARGIN, sigmoid="gaussian")))
