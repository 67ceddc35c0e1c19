"""Discovered fingering, for a score that carries none: RP1M's optimal-transport
assignment of fingertips to keys, and a fingering planned for what this hand model can
play (`split_hands`, `plan_hand`, described below with their cost).

Optimal transport (the reward term, and the kinematic pianist's discovered fingering up
to its plan 3): at every control step the keys that must be down are
assigned to fingertips by solving a small assignment problem on fingertip-to-key
distances (scipy's `linear_sum_assignment`, the Hungarian method, over all ten
fingertips at once). A fingertip farther than `REACH` from a key pays `OUT_OF_REACH`
on top of the distance, so a key outside one hand's reach goes to the other hand, and
the nearest free fingertip wins otherwise. The reward is RoboPianist's fingering
shaping term applied to the assigned pairs:

    r_ot = mean_{(f, k) assigned} tolerance(||p_f - p_k||, bounds=(0, 0.01), margin=0.1)
"""

from dataclasses import dataclass
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple
import itertools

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


# --- Planned fingering: what this hand model can play ----------------------------------
#
# A score's fingering is written for a human hand. The simulated hand spans less (over the
# three bundled songs' labelled strokes, a fingertip sounds 83% of those within 1.5 cm
# across the keys of its place on the hand, 37% of those beyond: scripts/diagnose_kinematic.py)
# and its thumb cannot press a black key at all (scripts/thumb_reach.py).
# For a score without fingering, `split_hands` gives each note to a hand and `plan_hand`
# chooses each hand's fingers, and the notes it leaves out, to lose the fewest frames of
# sounding keys: a beam search over the hand's chords with the cost, in frames (steps),
#
#   cost = sum_{n left out} frames(n) + sum_n lost(finger(n), |dev(n)|) frames(n)
#          + MOVE * sum_i |place_i - place_{i-1}|  [+ COLLIDE * sum_i overlap_i]
#
# where a chord's place (the hand's shift across the keys) is the mean of key y less finger
# offset over the keys it sounds, its own and those still held (how the kinematic pianist
# places its hand), dev(n) is a key's distance from where its finger then sits, and lost(f, d)
# the share of a stroke's frames finger f loses d from its place: MISS_FRACTION beyond
# `reach` (plans 4-10), or the finger's own curve (`HandModel.misses`, plan 11: a thumb
# sounds next to nothing beyond 1 cm, the other fingers most strokes to 2 cm). Given a
# `let_go` (plan 9 on), a plan may also let held keys go at a chord, `let_go` steps before
# it, and pays the frames each loses: a held key otherwise binds its finger, and the order
# of the fingers beside it, to the end of its note, and the planner left out a chord's
# note instead (Clair de Lune: key 54, held 199-211 by the index, left no finger below it
# for keys 49 and 52 at step 210, black keys the thumb cannot take, so both went). When
# the other hand's path is given (`plan_hand(..., keep_clear=...)`), overlap_i is how far
# chord i's place comes nearer to it, while the hand holds that place, than the forearms
# allow (they are 15 cm wide and stop each other: a hand stopped short misses its keys).

MISS_FRACTION = 0.65  # of a stroke's frames lost when it is beyond the reach: about a third sound (37%)
MOVE = 20.0  # frames per metre a hand slides between chords: of two plans otherwise equal, the stiller one
HAND_SPAN = 0.165  # m: an octave (7 white keys x 23.5 mm); wider chords are split between the hands
BEAM = 48  # partial plans kept per chord
OVERLOAD = 1000.0  # frames per key beyond five, or per metre beyond HAND_SPAN, that one hand is given
COLLIDE = 20000.0  # frames per metre a hand's place overlaps the other's: 1 cm costs more than any note


@dataclass(frozen=True)
class HandNote:
    """One written note: key, and control steps [onset, release)."""

    key: int
    onset: int
    release: int


Curve = Tuple[Tuple[float, float], ...]  # (distance across the keys in m, share of the frames lost), distance rising


@dataclass(frozen=True)
class HandModel:
    """What one hand can play: each finger's place across the keys on the hand (y, m,
    thumb..little), how far across the keys a fingertip reaches from it, and the fingers
    that cannot press a black key.

    `misses` (None: MISS_FRACTION beyond `reach` for every finger): per finger, the share
    of a stroke's frames lost at its distance from the finger's place, interpolated
    linearly between the curve's points (none lost before the first, the last's beyond)."""

    offsets: Tuple[float, ...]
    reach: float
    no_black: Tuple[int, ...] = ()
    misses: Optional[Tuple[Curve, ...]] = None
    # Other ways the hand may take a chord (`pose`): per way, the fingers' places with the
    # wrist turned toward the little finger, which spreads them from the thumb (plan 13).
    turned: Tuple[Tuple[float, ...], ...] = ()

    def lost(self, finger: int, distance: float) -> float:
        """The share of a stroke's frames its finger loses `distance` (m, either way) across
        the keys from its place."""
        if self.misses is None:
            return MISS_FRACTION if abs(distance) > self.reach else 0.0
        points, d = self.misses[finger], abs(distance)
        if d < points[0][0]:
            return 0.0
        for (d0, s0), (d1, s1) in zip(points, points[1:]):  # a few points: plain Python beats np.interp's call
            if d < d1:
                return s0 + (s1 - s0) * (d - d0) / (d1 - d0)
        return points[-1][1]


    def pose(self, sounding: Sequence[Tuple[float, int, int]]) -> Tuple[float, int]:
        """Where the hand takes a chord whose sounding keys are `sounding` ((key y, finger,
        frames) each): the place (its shift across the keys: the mean of key y less finger
        place, as every plan places a chord) and the way (-1: the wrist straight; i: turned,
        `turned[i]`, the way that loses fewest frames by `lost`, for a chord the thumb plays
        in that the straight hand loses frames of, where it loses fewer). On nocturne's
        left-hand sixths (12.9 cm, little finger and thumb), the straight hand leaves each key
        1.6 cm from its finger and the thumb sounds nothing; turned 0.3 rad, 0.7 cm, and both
        sound. A turn moves the other fingers much alike (the index 0.8 cm more than the
        little finger at 0.4 rad), so a chord without the thumb stays straight: turned as well,
        Clair de Lune with its labels hidden lost 0.04 Note F1."""
        def placed(offsets):
            return sum(y - offsets[f] for y, f, _ in sounding) / len(sounding)

        def loss(offsets, place):
            return sum(n * self.lost(f, y - offsets[f] - place) for y, f, n in sounding)

        place, way = placed(self.offsets), -1
        if not (self.turned and self.misses is not None and any(f == 0 for _, f, _ in sounding)):
            return place, way  # the planner's inner loop: no loss to weigh
        lost = loss(self.offsets, place)
        for i, offsets in enumerate(self.turned if lost else ()):
            here = placed(offsets)
            turned_loss = loss(offsets, here)
            if turned_loss < lost - 1e-9:
                way, place, lost = i, here, turned_loss
        return place, way

    def places(self, way: int) -> Tuple[float, ...]:
        """The fingers' places taken the way `pose` says (-1: the wrist straight)."""
        return self.offsets if way < 0 else self.turned[way]


def _chords(notes: Sequence[HandNote], key_y: np.ndarray) -> List[Tuple[int, List[int]]]:
    """(onset, note indices in order across the keys) per onset, in time order."""
    chords: Dict[int, List[int]] = {}
    for i, n in enumerate(notes):
        chords.setdefault(n.onset, []).append(i)
    return [(onset, sorted(chords[onset], key=lambda i: key_y[notes[i].key])) for onset in sorted(chords)]


def _unroll(chain) -> List[tuple]:
    """The pairs of a (pairs, earlier chain) list, chord by chord: a plan keeps its past
    as a link to the plan it grew from, not a copy."""
    out = []
    while chain:
        pairs, chain = chain
        out.extend(pairs)
    return out


class HandPlan(NamedTuple):
    """One hand's fingering (`plan_hand`), note by note."""

    fingers: List[Optional[int]]  # 0-4, thumb..little; None: the note is left out
    releases: List[int]  # the step each note's key is let go: its written release, or earlier (`let_go`)


def plan_hand(notes: Sequence[HandNote], key_y: np.ndarray, key_black: np.ndarray, hand: HandModel,
              beam: int = BEAM, keep_clear: Optional[Tuple[np.ndarray, int]] = None,
              let_go: Optional[int] = None) -> HandPlan:
    """The finger (0-4) that plays each of one hand's notes, or None for a note the hand
    leaves out, losing the fewest frames (the cost above). Fingers keep their order
    across the keys, the keys still held included (no finger crosses another), a finger
    holding a key takes no other, and no finger in `hand.no_black` gets a black key.

    `keep_clear` = (limit, side): per control step, the nearest place this hand may take
    beside the other hand (from the other's planned path), with side +1 when this hand's
    place must stay at or above it (the right hand), -1 at or below (the left).

    `let_go` (steps, or None: never): at each chord the hand may let any of its held keys
    go this many steps before it (never before the step after the key's onset); the note
    then ends there, and the frames it loses count as a left-out note's do."""
    offsets = [float(x) for x in hand.offsets]
    across = sorted(range(5), key=lambda f: offsets[f])  # fingers in the order key y grows
    y = [float(key_y[n.key]) for n in notes]
    frames = [n.release - n.onset for n in notes]
    black = [bool(key_black[n.key]) for n in notes]
    # A partial plan: (cost, place, held (note, finger) pairs, its (note, finger) pairs as a
    # chain, its (note, step let go) pairs as a chain); the hand starts where its offsets
    # were measured, place 0.
    plans = [(0.0, 0.0, (), None, None)]
    chords = _chords(notes, key_y)
    for c_index, (onset, new) in enumerate(chords):
        if keep_clear is not None:  # the nearest the other hand comes while this chord's place is held
            limit, side = keep_clear
            until = chords[c_index + 1][0] if c_index + 1 < len(chords) else onset + 1
            during = limit[min(onset, len(limit) - 1) : max(until, onset + 1)]
            nearest = side * float((side * during).max())
        expanded = {}

        def grow(cost, place, held, played, cut):
            """Grows one partial plan by this chord, holding `held`, every way its free fingers
            can take the chord's notes, into `expanded` (the cheapest plan per place and keys sounding)."""
            busy = {f for _, f in held}
            free = [f for f in across if f not in busy]
            for size in range(min(len(new), len(free)), -1, -1):
                for chosen in itertools.combinations(new, size):
                    left_out = sum(frames[i] for i in new if i not in chosen)
                    for fingers in itertools.combinations(free, size):  # in order: no crossing within the chord
                        pairs = tuple(zip(chosen, fingers))
                        if any(black[i] and f in hand.no_black for i, f in pairs):
                            continue
                        sounding = held + pairs
                        if not sounding:  # the hand sounds nothing: it stays where it is
                            key, here, c = ("none", place), place, cost + left_out
                        else:
                            ordered = sorted(sounding, key=lambda p: offsets[p[1]])
                            if any(y[a] >= y[b] for (a, _), (b, _) in zip(ordered, ordered[1:])):
                                continue  # a new finger would cross one still holding its key
                            if hand.misses is None:  # as plans 4-10 planned, to the last bit
                                here = sum(y[i] - offsets[f] for i, f in sounding) / len(sounding)
                                far = sum(frames[i] for i, f in pairs if abs(y[i] - offsets[f] - here) > hand.reach)
                                c = cost + left_out + MISS_FRACTION * far + MOVE * abs(here - place)
                            else:  # as the pianist will take the chord (`HandModel.pose`)
                                here, way = hand.pose([(y[i], f, frames[i]) for i, f in sounding])
                                taken = hand.places(way)
                                far = sum(frames[i] * hand.lost(f, y[i] - taken[f] - here) for i, f in pairs)
                                c = cost + left_out + far + MOVE * abs(here - place)
                            if keep_clear is not None:
                                c += COLLIDE * max(0.0, side * (nearest - here))
                            key = (round(here, 3), tuple(sorted(sounding)))
                        if key not in expanded or expanded[key][0] > c:
                            expanded[key] = (c, here, sounding, (pairs, played), cut)

        for cost, place, still_held, played, cut in plans:
            still_held = tuple((i, f) for i, f in still_held if notes[i].release > onset)
            goes = [()] if let_go is None else [  # which held keys to let go: none, or any of them
                tuple(p for p, g in zip(still_held, mask) if g)
                for mask in itertools.product((False, True), repeat=len(still_held))]
            for gone in goes:
                ends = tuple((i, max(notes[i].onset + 1, onset - let_go)) for i, _ in gone)
                lost = sum(notes[i].release - end for i, end in ends)
                grow(cost + lost, place, tuple(p for p in still_held if p not in gone), played,
                     (ends, cut) if ends else cut)
        plans = sorted(expanded.values(), key=lambda p: p[0])[:beam]
    best = plans[0]
    finger_of, end_of = dict(_unroll(best[3])), dict(_unroll(best[4]))
    return HandPlan([finger_of.get(i) for i in range(len(notes))],
                    [end_of.get(i, n.release) for i, n in enumerate(notes)])


def split_hands(notes: Sequence[HandNote], key_y: np.ndarray, rest: Tuple[float, float],
                span: float = HAND_SPAN, beam: int = BEAM) -> List[int]:
    """Which hand (0 right, 1 left) plays each note of a score without fingering: at each
    onset the lowest new keys go to the left hand and the rest to the right, split where
    the hands slide least (MOVE per metre of each hand's mean key) and do not
    cross. A hand may let go of the keys it holds (the frames it cuts count). A hand that
    would hold more than five keys, or span more than `span`, pays OVERLOAD per key or
    metre too many (`plan_hand` then leaves notes out). `rest`: each hand's place (its
    mean key y) before it plays."""
    y = [float(key_y[n.key]) for n in notes]
    # A partial split: (cost, mean key y per hand, held notes per hand, its (note, hand) pairs as a chain).
    splits = [(0.0, tuple(rest), ((), ()), None)]
    for onset, new in _chords(notes, key_y):
        expanded = {}
        for cost, centre, held, given in splits:
            held = tuple(tuple(i for i in h if notes[i].release > onset) for h in held)
            for k, let_go in itertools.product(range(len(new) + 1), itertools.product((False, True), repeat=2)):
                if any(g and not held[h] for h, g in enumerate(let_go)):
                    continue
                mine = (tuple(new[k:]), tuple(new[:k]))  # the k lowest go to the left hand
                sounding = tuple((() if let_go[h] else held[h]) + mine[h] for h in (0, 1))
                if sounding[0] and sounding[1] and max(y[i] for i in sounding[1]) >= min(y[i] for i in sounding[0]):
                    continue  # the hands would cross (some k never does: the held keys are not crossed)
                cut = sum(notes[i].release - onset for h in (0, 1) if let_go[h] for i in held[h])
                over = sum(max(0, len(s) - 5) + max(0.0, max(y[i] for i in s) - min(y[i] for i in s) - span)
                           for s in sounding if s)
                here = tuple(sum(y[i] for i in sounding[h]) / len(sounding[h]) if sounding[h] else centre[h] for h in (0, 1))
                c = cost + MOVE * sum(abs(here[h] - centre[h]) for h in (0, 1) if mine[h]) + OVERLOAD * over + cut
                key = (tuple(round(x, 3) for x in here), tuple(tuple(sorted(s)) for s in sounding))
                if key not in expanded or expanded[key][0] > c:
                    expanded[key] = (c, here, sounding, (tuple((i, h) for h in (0, 1) for i in mine[h]), given))
        splits = sorted(expanded.values(), key=lambda s: s[0])[:beam]
    hand_of = dict(_unroll(splits[0][3]))
    return [hand_of[i] for i in range(len(notes))]
