"""Rehearsal: the kinematic pianist plays a song again and again in the simulator and,
note by note, finds fingers that sound it and corrects the velocity it aims each strike at
by the error it heard.

This is iterative learning control on a repeated task. The strike calibration
(`scripts/calibrate_strike.py`) is measured on one finger striking from rest; in a song
the hand is moving, the finger may not have reached its height and its neighbours hold
keys, so at c = 1 only 22 of nocturne's 53 on-time strikes sound within 8 of the velocity
they were aimed at (the first performance of its rehearsal). That error belongs to the
note's context, and the simulation is deterministic, so it repeats
from one performance to the next. Rehearsal at intensity c:

    aim_k(n) = g_cmd(n) + o_k(n),    o_0 = 0
    o_{k+1}(n) = clip(o_k(n) - gain_n (v_k(n) - g_cmd(n)), -limit, limit)

for every stroke n that sounded in its written step at velocity v_k(n) more than the
tolerance (6) away from g_cmd(n). A strike already that near is left alone: it scores
within tau = 8, and correcting it would only change the context of the strikes after it,
so the performance keeps wandering (at tolerance 2, nocturne's strikes within 8 went 22,
31, 32, 32, 35, 38, 29, ...; at 6, from the seventh performance on, they stay at 38-41).
A stroke that was sounding on time and is lost after its own correction goes back to the
last aim at which it sounded, and its gain halves (a different strike can land late).

A correction changes its neighbours' context too: a louder strike catches the keys beside
its own, a strike from another height lets the hand arrive otherwise for the next. With
`Settings.protect_window` a correction is judged by the performance after it: one followed,
within its hand and a few steps, by a stroke lost from its step that was not itself
corrected, or by a key sounding beside its own that no note asks for and that did not sound
before (`harmful`), goes back too; with `Settings.revert_gain` 0, a stroke sent back is
corrected no more. On nocturne's plan-13 fingers at c = 1, the first correction lost 10 of
the 82 strikes in their step, 7 to their own correction and 3 to a neighbour's, and the
later ones sounded more onsets that match no note in their step (22 against 11 uncorrected
in one trial's kept performance, most a key beside a louder strike or one a step late); with a
window of 3 steps and gain 0 the performances from the fifth to the nineteenth kept 78-81
strikes in their step and Onset F1 0.74-0.76, against 0.66-0.74 (README).

After `Settings.retime_after` performances it starts again from the best so far and also
corrects when each strike starts. A stroke whose key sounded d steps from its written step
(|d| <= 2, `stroke_timing`) starts its strike d steps sooner in the next
(`kinematic.Rehearsal.leads`, within `Settings.max_lead`; the hand's plan does not move): the
sensed onset is the step the key crosses its threshold, and a soft strike, or one whose
finger is still arriving, takes more than one 50 ms step to get there. A stroke silent at
its new lead goes back to the last lead at which it sounded near its step and keeps it;
one that sounds in its step more than `Settings.retime_softest` below g_cmd has only just
reached the key's threshold, so it goes back too, and no performance with one is kept. On
nocturne at c = 1 (the session-25 rehearsal's fingers, `cantabile rehearse --song nocturne
--intensities 1 --fingers-from ...`), the performance kept of 25 scores Note F1 / Onset F1 /
Velocity F1 0.735 / 0.564 / 0.464, 0.735 / 0.555 / 0.473 with `--max-lead 0`, and 0.740 /
0.631 / 0.459 with `--retime-softest 127`, its onsets bought with loudness. The corrections of
the performance that scored best (Note F1 + Onset F1 + Velocity F1, less
`Settings.loudness_weight` times |ln| of how much louder or softer than asked its on-time
strikes sounded on the whole, `loudness`; the uncorrected one included, so rehearsal never
keeps a performance worse on that than the one it started from) are kept. Velocity F1
counts each strike within 8 of g_cmd alike, so the score alone cannot see a bias of a few
velocity steps over the whole song, which at c = 0.5 (g_cmd 20 on average for nocturne) is
a tenth of the loudness.

Before it corrects anything, a rehearsal of a score with fingering labels chooses how to
finger it by playing it: with the labels, and with the labels' hands but fingers planned
for this hand (`kinematic.KinematicPianist._strokes_refingered`), once each, uncorrected,
at every intensity it rehearses; the fingering with the better mean score (the same
score) is the one it rehearses and replays. On nocturne the refingered one sounds 97 of
117 notes against the labels' 117 and scores higher (Note F1 0.693 against 0.637 at
c = 1); on twinkle and Clair de Lune the labels do.

Then it searches, by playing, for fingers that sound what that fingering misses
(`search_fingers`): each note that did not sound in its written step is tried on each
other finger of its hand and on the fingers of either hand within reach of it (never on a
finger that plays another key meanwhile), and with its hand's place for its chord moved
1 or 2 cm either way (`kinematic.Rehearsal.places`), and a change is kept only where it
raises Note F1 + Onset F1.
A fingering written for a human hand asks this one for what it cannot do (a thumb on a
black key, a stretch past its reach), and whether another finger sounds the note depends
on the passage around it, so only playing it tells. The velocities are then rehearsed
on the fingers it kept (or on those an earlier rehearsal of the song on the same plan
found: `fingers_from`, `cantabile rehearse --fingers-from DIR`, no choice and no search).
With a pass of the search as well (`--finger-passes 1`), the search starts from those
fingers and places, which may then be a rehearsal on another plan: a plan's change moves
a few notes, and searching from fingers that play the song already costs a fraction of
searching from the fingering.

Rehearsing at a few intensities and interpolating between them (`kinematic.Rehearsal`)
lets the intensity command move freely at run time. No network and no reward are
involved: a rehearsal is N rollouts of the score-driven pianist, minutes of simulation.

A rehearsal ships as a checkpoint directory (`checkpoints.py`): its config names the
method `kinematic_rehearsed`, the kinematic plan's fingerprint and how it was rehearsed;
its tensors hold each note's finger and the corrections (aims, leads where it moved
strikes in time, and the hand places it moved). It replays on that plan and calibration only.
"""

import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Collection, Dict, List, Optional, Sequence, Tuple

import numpy as np

from cantabile_core import checkpoints, kinematic, rollout, songs
from cantabile_core.env import CantabileEnv, TaskConfig
from cantabile_core.files import atomic_write_bytes
from cantabile_core.rl import hardware
from cantabile_core.targets import check_intensity, command_velocity

METHOD = checkpoints.REHEARSED_BASE  # a rehearsal checkpoint's method, and a residual's base on it
DEFAULT_INTENSITIES = (0.5, 0.75, 1.0, 1.25, 1.5)
# steps: a stroke whose key sounded this near its written step, but not in it, is early or
# late (`stroke_timing`), and rehearsal moves its strike by that much.
TIMING_WINDOW = 2
# m: the most one move of a chord's place may take it across the keys (two white keys);
# further, the hand's other fingers lose their keys.
MAX_PLACE_MOVE = 0.05


# keys: a key sounding that no note asks for, this near a stroke's own key, may be one its
# strike caught (`Settings.protect_window`).
NEIGHBOUR_KEYS = 2


@dataclass(frozen=True)
class Settings:
    """How a song is rehearsed (the velocity settings were chosen on nocturne and Clair de
    Lune, when a rehearsal was 15 performances of velocity correction alone: at c = 1 the
    performance kept had 82-88% of its on-time strikes within 8 of g_cmd on the three songs)."""

    iterations: int = 25  # performances per intensity, the uncorrected first one included
    gain: float = 0.5  # of the error heard, per performance
    limit: float = 40.0  # largest correction, MIDI velocity
    tolerance: float = 6.0  # errors this small are left alone (within tau = 8, so they stop moving)
    intensities: Sequence[float] = DEFAULT_INTENSITIES
    finger_passes: int = 1  # passes of the search for fingers (`search_fingers`) before the velocities; 0: none
    # Performances per intensity that correct the velocities alone; the rest start again from
    # the best so far and also move each strike heard a step or two early or late, by up to
    # `max_lead` steps (`kinematic.Rehearsal.leads`; 0: the velocities alone go on being corrected).
    retime_after: int = 15
    max_lead: int = 2
    # MIDI velocity: a strike moved in time that sounds in its step more than this below
    # g_cmd goes back (on nocturne at c = 1.5, the strikes a lead brought into their step
    # sounded 60 below g_cmd on average, and the kept performance's loudness followed the
    # command with slope 0.74 rather than 0.98). Clair de Lune's shipped rehearsal sends none
    # back (127) and leaves too soft a whole to the loudness weight: Onset F1 0.697 -> 0.744 at
    # c = 1 with 40 performances (session 34); on nocturne that kept a worse one (README).
    retime_softest: float = 16.0
    # m across the keys: the search for fingers also tries each missed note's chord with its
    # hand's place moved by each of these (`search_fingers`; empty: the places stay the plan's).
    place_moves: Sequence[float] = (-0.02, -0.01, 0.01, 0.02)
    # The performance kept at each intensity is the one whose `score` less this times
    # |ln(loudness)| is highest, loudness being its on-time strikes' mean velocity over
    # their mean g_cmd (`loudness`; 0: the score alone). The score cannot see a bias that
    # each strike's tolerance hides: on nocturne's plan-11 fingers (session 33), with the
    # score alone the kept performances sounded 1.10 times g_cmd at c = 0.5 and 0.86 at
    # 1.5, and the loudness followed the command with slope 0.763 over c = 0.5-1.5; with
    # weight 1, 0.797; 2, 0.844; 3, 0.877, its Velocity F1 at the ends falling (0.400, 0.396, 0.373)
    # (`cantabile intensity-sweep`, `scripts/compare_plans.py`). The strike times are rehearsed from
    # the best performance on the score alone: from the best with the weight, the kept
    # performances sounded fewer onsets on time at the same slope (a session-33 trial).
    loudness_weight: float = 2.0
    # steps: a correction is also judged by what it did around it. When, in the performance
    # after it, a stroke of the same hand due up to this many steps after it (or at once) is
    # lost from its step while its own aim and lead stayed, or a key within `NEIGHBOUR_KEYS`
    # of its own sounds from a step before it to this many after that no note asks for and
    # that did not sound so before, the correction goes back (0: only a stroke's own loss
    # sends it back). On nocturne's plan-13 fingers the first correction of the velocities
    # cost 10 of the 82 strikes in their step, and the corrections after it sounded more
    # onsets that match no note in their step (22 against 11 uncorrected in one trial's kept
    # performance), most a louder strike catching a key beside its own (session 37).
    protect_window: int = 0
    # What a stroke's gain is multiplied by each time its correction goes back (its own
    # stroke lost from its step, or `protect_window`); 0: it is corrected no more.
    revert_gain: float = 0.5
    # Rehearsing again from an earlier rehearsal on the same plan (`rehearse(fingers_from=...)`):
    # the search for fingers plays each candidate with the strikes it corrected, and the
    # velocities start from its corrections (`_carried`), rather than both from none. The
    # search scores a fingering as it will be played: uncorrected, a fingering that sounds
    # more may sound less once its strikes are corrected. On nocturne's plan-11 fingers at
    # c = 1, two uncorrected passes from session 33's rehearsal found 3 changes (1.508 -> 1.518);
    # two more from that rehearsal's corrections went 1.469 -> 1.521 Note F1 + Onset F1 (README).
    carry_corrections: bool = False

    def __post_init__(self):
        if self.iterations < 1:
            raise ValueError(f"iterations must be at least 1, got {self.iterations}")
        if not 0 < self.gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {self.gain}")
        if self.finger_passes < 0:
            raise ValueError(f"finger_passes must be at least 0, got {self.finger_passes}")
        if self.retime_after < 1:
            raise ValueError(f"retime_after must be at least 1, got {self.retime_after}")
        if self.loudness_weight < 0:
            raise ValueError(f"loudness_weight must be at least 0, got {self.loudness_weight:g}")
        if self.protect_window < 0:
            raise ValueError(f"protect_window must be at least 0 steps, got {self.protect_window}")
        if not 0 <= self.revert_gain <= 1:
            raise ValueError(f"revert_gain must be in [0, 1], got {self.revert_gain:g}")
        if self.retime_softest <= 0:
            raise ValueError(f"retime_softest must be above 0, got {self.retime_softest:g}")
        if not 0 <= self.max_lead <= TIMING_WINDOW:
            raise ValueError(f"max_lead must be from 0 to {TIMING_WINDOW} steps, got {self.max_lead}")
        if not 0 <= self.tolerance < self.limit:
            raise ValueError(f"tolerance must be at least 0 and below the limit {self.limit:g}, got {self.tolerance:g}")
        if any(not 0 < abs(d) <= MAX_PLACE_MOVE for d in self.place_moves):
            raise ValueError(f"place_moves must each be non-zero and at most {MAX_PLACE_MOVE:g} m either way, "
                             f"got {list(self.place_moves)}")
        if not self.intensities or list(self.intensities) != sorted(set(self.intensities)):
            raise ValueError(f"intensities must be distinct and increasing, got {list(self.intensities)}")
        for c in self.intensities:
            check_intensity(c, trained_range=True)  # the range the studio's slider steers


@dataclass
class Result:
    rehearsal: kinematic.Rehearsal
    history: List[dict] = field(default_factory=list)  # one row per performance
    chosen: Dict[float, int] = field(default_factory=dict)  # intensity -> the performance kept
    env_steps: int = 0
    fingering: str = ""  # the pianist's (`kinematic.FINGERINGS`): the one it rehearsed with
    fingerings: Dict[str, Optional[float]] = field(default_factory=dict)  # each fingering tried -> its mean score uncorrected (None: no choice)
    fingers: Optional[dict] = None  # what the search for fingers did (`search_fingers`); None: no search
    against_fingering: Optional[Dict[str, int]] = None  # its fingers against the fingering's (`against_fingering`)
    plan: Optional[kinematic.Plan] = None  # the plan it rehearsed on, and replays on
    settings: Optional[Settings] = None  # how
    env_spec: Optional[dict] = None  # the env it played in (`checkpoints.env_spec`)


def commanded(pianist: kinematic.KinematicPianist, intensity: float) -> Dict[tuple, int]:
    """Per stroke (finger, onset, key): its g_cmd at `intensity`."""
    g = command_velocity([s.velocity for s in pianist.strokes], intensity)
    return {(s.finger, s.onset, s.key): int(v) for s, v in zip(pianist.strokes, g)}


def stroke_errors(pianist: kinematic.KinematicPianist, env: CantabileEnv, intensity: float) -> Dict[tuple, Optional[float]]:
    """Per stroke (finger, onset, key): realised - commanded velocity if it sounded in its
    written step, else None."""
    sounded = {(step, key): velocity for step, key, velocity, _ in env.task.performance.onsets}
    return {k: float(sounded[k[1:]] - g) if k[1:] in sounded else None for k, g in commanded(pianist, intensity).items()}


def stroke_timing(pianist: kinematic.KinematicPianist, env: CantabileEnv) -> Dict[tuple, Optional[int]]:
    """Per stroke (finger, onset, key): the step its key sounded minus its written onset,
    for the sounding nearest that onset within `TIMING_WINDOW` steps (0: on time), else
    None. A sounding in the written step of another note of the key is that note's."""
    by_key: Dict[int, List[int]] = {}
    for step, key, _, _ in env.task.performance.onsets:
        by_key.setdefault(key, []).append(step)
    written = {(s.onset, s.key) for s in pianist.strokes}
    timing = {}
    for s in pianist.strokes:
        near = [step - s.onset for step in by_key.get(s.key, ()) if abs(step - s.onset) <= TIMING_WINDOW
                and (step == s.onset or (step, s.key) not in written)]
        timing[(s.finger, s.onset, s.key)] = min(near, key=lambda d: (abs(d), d)) if near else None
    return timing


def loudness(pianist: kinematic.KinematicPianist, errors: Dict[tuple, Optional[float]], intensity: float) -> Optional[float]:
    """Mean realised over mean commanded velocity of the strokes that sounded in their
    written step (`stroke_errors`); None when none did."""
    asked = commanded(pianist, intensity)
    heard = [(asked[k], asked[k] + e) for k, e in errors.items() if e is not None]
    return sum(v for _, v in heard) / sum(g for g, _ in heard) if heard else None


def harmful(corrected: Collection[tuple], lost: Collection[tuple], unwritten: Collection[Tuple[int, int]],
            window: int) -> set:
    """The corrections (strokes (finger, onset, key) corrected for the last performance)
    that it judges harmful (`Settings.protect_window`): those of the hand of a stroke `lost`
    from its step (one that sounded in it the performance before and was not corrected),
    due 0 to `window` steps before it, and those with an `unwritten` sounding (step, key),
    new in the last performance, within `NEIGHBOUR_KEYS` of their key from a step before
    them to `window` after (their own key a step late aside: that is the stroke itself, late)."""
    return {k for k in corrected
            if any(j[0] // 5 == k[0] // 5 and 0 <= j[1] - k[1] <= window for j in lost)
            or any(abs(key - k[2]) <= NEIGHBOUR_KEYS and -1 <= step - k[1] <= window and (step, key) != (k[1] + 1, k[2])
                   for step, key in unwritten)}


def score(metrics: dict) -> float:
    """How well a performance played: Note F1 + Onset F1 + Velocity F1 (a rehearsal keeps the
    best on it less the loudness term, `Settings.loudness_weight`)."""
    return metrics["note_f1"] + metrics["onset_f1"] + (metrics["velocity_f1"] or 0.0)


def _envs(song, intensities, fingering: str) -> Dict[float, CantabileEnv]:
    envs = {}
    for c in intensities:
        envs[c] = CantabileEnv(song, TaskConfig(intensity=c, fingering=rollout.task_fingering(fingering)), seed=0)
        envs[c].reset(seed=0)
    return envs


def choose_fingering(song, settings: Settings, plan: kinematic.Plan,
                     fingering: str = "auto") -> Tuple[Dict[str, Optional[float]], int]:
    """Each fingering a rehearsal may use, with its mean score (`score`) over one
    uncorrected performance at each of the settings' intensities, and the env steps that
    took: for a score with labels and `fingering` auto, the labels and refingered; else
    `fingering` alone, unscored (None)."""
    if fingering not in kinematic.FINGERINGS:
        raise ValueError(f"unknown fingering {fingering!r}; valid: {', '.join(kinematic.FINGERINGS)}")
    if fingering != "auto":
        return {fingering: None}, 0
    if not song.has_fingering:
        return {"ot": None}, 0
    envs = _envs(song, settings.intensities, "labels")
    scores, steps = {}, 0
    for candidate in ("labels", "refingered"):
        played = [rollout.rollout(env, kinematic.KinematicPianist(env, plan=plan, fingering=candidate), seed=0)
                  for env in envs.values()]
        steps += sum(p.steps for p in played)
        scores[candidate] = float(np.mean([score(p.metrics(with_audio=False)) for p in played]))
    return scores, steps


def _uncorrected(intensity: float, strokes: np.ndarray, places: Optional[np.ndarray] = None) -> kinematic.Rehearsal:
    """A rehearsal that only fingers `strokes` (finger, onset, key), and moves the hand
    places in `places` (`kinematic.Rehearsal.places`), and corrects nothing."""
    return kinematic.Rehearsal(np.array([intensity]), strokes, np.zeros((1, len(strokes))), places=places)


def _carried(corrections: Optional[kinematic.Rehearsal], intensity: float, strokes: np.ndarray,
             places: Optional[np.ndarray] = None) -> kinematic.Rehearsal:
    """A rehearsal that fingers `strokes` (finger, onset, key), moves the hand places in
    `places`, and corrects each note as `corrections` (an earlier rehearsal on the same
    plan) corrected it at `intensity`: its aim interpolated, its lead the nearest rehearsed
    intensity's. Corrections go by note (onset, key), so a note moved to another finger
    keeps its own, and a note the earlier rehearsal did not play starts uncorrected.
    `corrections` None: none (`_uncorrected`)."""
    if corrections is None:
        return _uncorrected(intensity, strokes, places)
    by_note = {(int(o), int(k)): j for j, (_, o, k) in enumerate(corrections.strokes)}
    nearest = int(np.argmin(np.abs(corrections.intensities - intensity)))
    found = [by_note.get((int(o), int(k))) for _, o, k in strokes]
    offsets = [0.0 if j is None else float(np.interp(intensity, corrections.intensities, corrections.offsets[:, j]))
               for j in found]
    leads = None if corrections.leads is None else np.array(
        [[0 if j is None else int(corrections.leads[nearest, j]) for j in found]], dtype=np.int64)
    return kinematic.Rehearsal(np.array([intensity]), strokes, np.array([offsets]), leads=leads, places=places)


def _places(moved: Dict[Tuple[int, int], float]) -> Optional[np.ndarray]:
    """{(hand, onset): metres} as `kinematic.Rehearsal.places` rows (None: none moved)."""
    rows = [(h, o, d) for (h, o), d in sorted(moved.items()) if d != 0]
    return np.array(rows, dtype=np.float64).reshape(-1, 3) if rows else None


# m across the keys: the search for fingers also tries a note on the other hand's fingers
# (and a note the fingering left out on any finger) whose place on the hand, where the hand
# is planned to be at the note's onset, lies within this of the key (three and a half white keys).
SEARCH_REACH = 0.08


def candidate_fingers(pianist: kinematic.KinematicPianist, onset: int, key: int, finger: Optional[int],
                      reach: float = SEARCH_REACH) -> List[int]:
    """The fingers the search for fingers tries for the note (onset, key) now on `finger`
    (None: a note the fingering left out): every other finger of its hand, and each finger
    of either hand whose place (on the hand, where `pianist` plans the hand at the onset)
    lies within `reach` across the keys of the key; never a thumb on a black key, and never
    a finger that plays another key while the note sounds (a finger holds one key at a
    time). Two notes of one finger may overlap by the plan's `release_lead`, the step a
    finger lets go of a key early to strike the next; a thumb's black key does not count,
    the thumb never sounds one."""
    release = next((r for k, o, r in kinematic.note_runs(pianist.task.targets.active) if (k, o) == (key, onset)), onset + 1)
    lead = pianist.plan.release_lead
    busy = {s.finger for s in pianist.strokes if (s.onset, s.key) != (onset, key) and s.onset < release - lead
            and onset < s.release - lead and not (s.finger % 5 == 0 and pianist.key_is_black[s.key])}
    near = {f for f in range(10) if abs(pianist.key_points[key, 1] - pianist.finger_place(f, onset)) <= reach}
    own = set() if finger is None else set(range(5 * (finger // 5), 5 * (finger // 5) + 5))
    return [f for f in sorted(own | near) if f != finger and f not in busy
            and not (f % 5 == 0 and pianist.key_is_black[key])]


def search_fingers(env: CantabileEnv, strokes: np.ndarray, plan: kinematic.Plan, fingering: str,
                   passes: int = 1, on_change: Optional[Callable[[dict], None]] = None,
                   reach: float = SEARCH_REACH, place_moves: Sequence[float] = (),
                   places: Optional[np.ndarray] = None, corrections: Optional[kinematic.Rehearsal] = None
                   ) -> Tuple[np.ndarray, Optional[np.ndarray], dict, int]:
    """Searches, by playing the song in `env`, for fingers and hand places that sound more
    of it than the fingering gives: `strokes` (n, 3: finger, onset, key) played at the env's
    intensity, uncorrected (or with the strikes an earlier rehearsal on this plan corrected,
    `corrections`, note by note: `_carried`), the hands where the plan puts them (or `places`
    moves them). Each pass takes the written notes that did not sound in their written step,
    longest first: those the fingering plays, and those it left out. It plays the song once with each
    finger that might sound the note instead: every other finger of its hand, and each
    finger of either hand whose place lies within `reach` across the keys of the note's key
    at its onset, never a thumb on a black key (this hand's thumb cannot press one) and
    never a finger that plays another key meanwhile (`candidate_fingers`). And once with
    the hand's place for the note's chord moved by each of `place_moves` (m across the
    keys, `kinematic.Rehearsal.places`): a chord's place is the mean of where its keys want
    the hand, which may leave a key out of its finger's reach or the forearm against the
    other one. The best of those is kept if it scores higher than the fingering so far on
    Note F1 + Onset F1 (whether and when notes sound, which is what a fingering decides;
    how loud is the velocity rehearsal's), and the next note is tried on the fingering
    kept. Greedy coordinate ascent on a deterministic simulation, so the score kept never
    falls.

    A score's fingering is written for a human hand, and which finger sounds a note in
    this one depends on its context in the passage (the hand's place, the keys its
    neighbours hold, the other forearm), which only playing it shows: on Clair de Lune,
    20 of the 79 labelled notes ask a thumb for a black key, and moving all of them to a
    free finger of the hand lowered Note F1 (README); where the hands play side by side,
    the other hand may be nearer. Returns the strokes kept (a note added where a finger
    was found for it), the places moved (None: none), what the search did (its scores,
    performances and each change: `from` None for a note added, `place` for a chord's
    place moved) and the env steps it played."""
    intensity = env.task.intensity
    steps = 0

    def play(table, moved):
        nonlocal steps
        pianist = kinematic.KinematicPianist(env, plan=plan, fingering=fingering,
                                             rehearsal=_carried(corrections, intensity, table, _places(moved)))
        played = rollout.rollout(env, pianist, seed=0)
        steps += played.steps
        scores = played.metrics(with_audio=False)
        sounded = {(step, key) for step, key, _, _ in env.task.performance.onsets}
        missed = {(onset, key) for key, onset, _ in written if (onset, key) not in sounded}
        return scores["note_f1"] + scores["onset_f1"], missed, pianist

    written = kinematic.note_runs(env.task.targets.active)
    frames = {(onset, key): release - onset for key, onset, release in written}
    table = np.array(strokes, dtype=np.int64).reshape(-1, 3)
    moved = {} if places is None else {(int(h), int(o)): float(d) for h, o, d in places}
    best, missed, pianist = play(table, moved)
    record = {"intensity": intensity, "passes": 0, "performances": 1, "reach": reach,
              "place_moves": [float(d) for d in place_moves], "score_before": round(best, 4), "changed": []}
    for _ in range(passes):
        record["passes"] += 1
        kept_any = False
        for note in sorted(missed, key=lambda n: (-frames[n], n)):
            if note not in missed:  # sounded since, on a change kept for an earlier note
                continue
            rows = {(int(o), int(k)): i for i, (_, o, k) in enumerate(table)}
            i = rows.get(note)
            finger = None if i is None else int(table[i, 0])
            trials = []
            for other in candidate_fingers(pianist, *note, finger, reach):
                if i is None:
                    candidate = np.vstack([table, [[other, *note]]])
                else:
                    candidate = table.copy()
                    candidate[i, 0] = other
                change = {"onset": note[0], "key": note[1], "from": finger, "to": other}
                trials.append((*play(candidate, moved), candidate, moved, change))
                record["performances"] += 1
            if finger is not None:
                chord = (finger // 5, note[0])
                for d in place_moves:
                    elsewhere = {**moved, chord: round(moved.get(chord, 0.0) + d, 6)}
                    change = {"onset": note[0], "key": note[1], "hand": chord[0], "place": elsewhere[chord]}
                    trials.append((*play(table, elsewhere), table, elsewhere, change))
                    record["performances"] += 1
            if not trials:
                continue
            total, now_missed, now_pianist, candidate, now_moved, change = max(trials, key=lambda t: t[0])
            if total > best:
                best, missed, table, moved, pianist, kept_any = total, now_missed, candidate, now_moved, now_pianist, True
                change = {**change, "score": round(total, 4), "performances": record["performances"]}
                record["changed"].append(change)
                if on_change is not None:
                    on_change(change)
        if not kept_any:
            break
    record["score_after"] = round(best, 4)
    table = table[np.lexsort((table[:, 2], table[:, 1]))]  # by onset, then key, as a fingering lists them
    return table, _places(moved), record, steps


def stroke_table(strokes: Sequence[kinematic.Stroke]) -> np.ndarray:
    """(n, 3: finger, onset, key): `strokes` as a rehearsal's tensors list them."""
    return np.array([(s.finger, s.onset, s.key) for s in strokes], dtype=np.int64).reshape(-1, 3)


def fingering_strokes(env: CantabileEnv, plan: kinematic.Plan, fingering: str) -> np.ndarray:
    """(n, 3: finger, onset, key): the strokes of `fingering` as the pianist on `plan` plans
    them for the env's song, before any rehearsal."""
    return stroke_table(kinematic.KinematicPianist(env, plan=plan, fingering=fingering).strokes)


def against_fingering(planned: np.ndarray, strokes: np.ndarray) -> Dict[str, int]:
    """How a rehearsal's strokes differ from its fingering's (`planned`, each (n, 3): finger,
    onset, key): `moved`, the notes it plays with another finger, and `added`, the notes the
    fingering left out that it plays. Counted note by note, so a note one search moved and
    a later one moved back is not moved, and the searches of the rehearsals it started from
    (`fingers_of`) count whether or not their changes were recorded."""
    fingering = {(int(o), int(k)): int(f) for f, o, k in planned}
    played = {(int(o), int(k)): int(f) for f, o, k in strokes}
    return {"moved": sum(note in fingering and fingering[note] != f for note, f in played.items()),
            "added": sum(note not in fingering for note in played)}


def record_against_fingering(directory: Path) -> Dict[str, int]:
    """Counts the rehearsal checkpoint in `directory` against its fingering, planned again
    on its plan (`against_fingering`), and records the counts in its config (replaced
    atomically): for a rehearsal saved before they were recorded."""
    directory = Path(directory)
    config = checkpoints.read_config(directory)
    if not checkpoints.is_rehearsal(config):
        raise ValueError(f"{directory} is a {config.get('method')} checkpoint, not a rehearsal")
    env, pianist = rollout.build_policy(directory, songs.load(config["song"]))
    counts = against_fingering(fingering_strokes(env, pianist.plan, pianist.fingering_mode), stroke_table(pianist.strokes))
    config["rehearsal"]["against_fingering"] = counts
    checkpoints.write_config(directory, config)
    return counts


def fingers_of(directory: Path, song, plan: Optional[kinematic.Plan] = None, any_plan: bool = False
               ) -> Tuple[str, np.ndarray, Optional[np.ndarray], Optional[dict]]:
    """The fingering, strokes (n, 3: finger, onset, key), hand places moved
    (`kinematic.Rehearsal.places`, None: none) and search record of the rehearsal
    checkpoint in `directory`, for rehearsing `song` again on `plan` (the current one when
    None) with the fingers it found (the record says where from, and the env steps finding
    them took): a ValueError unless it is a rehearsal of this song on this plan (a search's
    fingers are what sounded on its plan), or, with `any_plan`, on any plan: fingers that
    are searched again on this one (`rehearse`)."""
    plan = plan or kinematic.PLAN
    try:
        ckpt = checkpoints.load_checkpoint(Path(directory))
    except (OSError, checkpoints.CheckpointError) as error:
        raise ValueError(f"cannot take fingers from {directory}: {error}") from None
    config = ckpt.config
    if not checkpoints.is_rehearsal(config):
        raise ValueError(f"cannot take fingers from {directory}: it is a {config.get('method')} checkpoint, not a rehearsal")
    if config["song"] != song.name:
        raise ValueError(f"cannot take fingers from {directory}: it rehearsed {config['song']!r}, not {song.name!r}")
    base = config["rehearsal"]["base"]
    if not any_plan and base.get("kinematic") != kinematic.fingerprint(plan):
        raise ValueError(f"cannot take fingers from {directory}: it rehearsed on plan {base.get('plan')} "
                         f"(or another calibration), not plan {plan.version}")
    strokes = ckpt.tensors["rehearsal.strokes"].numpy().astype(np.int64).reshape(-1, 3)
    places = ckpt.tensors[checkpoints.REHEARSAL_PLACES].numpy() if checkpoints.REHEARSAL_PLACES in ckpt.tensors else None
    fingers = config["rehearsal"].get("fingers")
    # The env steps its choice of fingering and its search took: those before its first
    # performance of the velocities, which its log records cumulatively.
    rows = [r["step"] for r in checkpoints.read_metrics(Path(directory))]
    found = max(rows[0] - (rows[1] - rows[0]), 0) if len(rows) > 1 else 0
    source = {"path": str(directory), "created": config.get("created"), "plan": base.get("plan"), "env_steps": found}
    return checkpoints.rehearsed_fingering(config), strokes, places, {**(fingers or {}), "from": source}


def corrections_of(directory: Path, plan: kinematic.Plan) -> kinematic.Rehearsal:
    """The corrections (aims and leads) of the rehearsal checkpoint in `directory`, to
    carry into a rehearsal on `plan` (`Settings.carry_corrections`): a ValueError unless it
    was rehearsed on that plan and calibration, since a correction is what a strike needed
    on the plan it was heard on."""
    ckpt = checkpoints.load_checkpoint(Path(directory))
    base = ckpt.config["rehearsal"]["base"]
    if base.get("kinematic") != kinematic.fingerprint(plan):
        raise ValueError(f"cannot carry the corrections of {directory}: it rehearsed on plan {base.get('plan')} "
                         f"(or another calibration), not plan {plan.version}, and a correction is what a strike "
                         "needed on its own plan")
    return checkpoints.rehearsal_from_tensors(ckpt.tensors)


def rehearse(song, settings: Settings = Settings(), fingering: str = "auto", plan: Optional[kinematic.Plan] = None,
             on_performance: Optional[Callable[[dict], None]] = None,
             on_fingers: Optional[Callable[[dict], None]] = None, fingers_from: Optional[Path] = None) -> Result:
    """Rehearses `song` at each of the settings' intensities, with the fingering that
    plays it best uncorrected (`choose_fingering`) when `fingering` is auto, its fingers
    first searched for at the rehearsed intensity nearest 1 (`search_fingers`, unless the
    settings ask for no pass), or with the fingers of the earlier rehearsal in
    `fingers_from` (`fingers_of`: no choice of fingering; with no pass, no search and a
    rehearsal on the same plan; else the search starts from its fingers and places, which
    may have been found on another plan; with `Settings.carry_corrections`, the search and
    the velocities also start from its corrections, which must be this plan's);
    `on_performance(row)` sees each performance's scores as it is played, `on_fingers(change)`
    each change of finger the search keeps."""
    plan = plan or kinematic.PLAN
    result = Result(rehearsal=None, plan=plan, settings=settings)
    places = None  # the hand places the search moved (`kinematic.Rehearsal.places`)
    corrections = None  # the earlier rehearsal's, on this plan: where the search and the velocities start
    if fingers_from is not None:  # its steps count what finding those fingers took
        result.fingering, strokes, places, result.fingers = fingers_of(fingers_from, song, plan,
                                                                       any_plan=settings.finger_passes > 0)
        if settings.carry_corrections:
            corrections = corrections_of(fingers_from, plan)
        result.fingerings = {result.fingering: None}
        result.env_steps = result.fingers["from"]["env_steps"]
    elif settings.carry_corrections:
        raise ValueError("carry_corrections carries an earlier rehearsal's corrections: give fingers_from")
    else:
        result.fingerings, result.env_steps = choose_fingering(song, settings, plan, fingering)
        result.fingering = max(result.fingerings, key=lambda f: result.fingerings[f] or 0.0)
    envs = _envs(song, settings.intensities, result.fingering)
    first = envs[settings.intensities[0]]
    result.env_spec = checkpoints.env_spec(first)
    planned = fingering_strokes(first, plan, result.fingering)
    if fingers_from is None:
        strokes = planned
    elif settings.finger_passes:
        # Searched from an earlier rehearsal's fingers: the notes this plan's fingering plays
        # that it left out (another plan's fingering leaves out other notes) start on this one's.
        have = {(int(o), int(k)) for _, o, k in strokes}
        added = planned[[(int(o), int(k)) not in have for _, o, k in planned]]
        strokes = np.vstack([strokes, added])
        strokes = strokes[np.lexsort((strokes[:, 2], strokes[:, 1]))]
        result.fingers["from"]["added"] = len(added)
    if settings.finger_passes:  # searched for better fingers
        nearest = min(settings.intensities, key=lambda c: abs(c - 1.0))
        strokes, places, search, steps = search_fingers(envs[nearest], strokes, plan, result.fingering,
                                                        settings.finger_passes, on_fingers,
                                                        place_moves=settings.place_moves, places=places,
                                                        corrections=corrections)
        # searched from an earlier rehearsal's fingers: where they came from, what finding them
        # took, and the changes its searches kept (before this search's own)
        result.fingers = search if fingers_from is None else {
            **search, "from": result.fingers["from"],
            "earlier": list(result.fingers.get("earlier", ())) + list(result.fingers.get("changed", ()))}
        result.env_steps += steps
    offsets, leads = [], []
    retimes = (settings.max_lead > 0 and settings.iterations > settings.retime_after) or (
        corrections is not None and corrections.leads is not None)
    for c in settings.intensities:
        env = envs[c]
        first_row = _carried(corrections, c, strokes, places)  # uncorrected, or as the earlier rehearsal left them
        pianist = kinematic.KinematicPianist(env, plan=plan, fingering=result.fingering, rehearsal=first_row)
        keys = [tuple(int(x) for x in row) for row in strokes]
        aim = {k: float(a) for k, a in zip(keys, first_row.offsets[0])}
        lead = {k: 0 for k in keys} if first_row.leads is None else {k: int(d) for k, d in zip(keys, first_row.leads[0])}
        gain = {k: settings.gain for k in keys}
        last_on_time: Dict[tuple, Tuple[float, int]] = {}  # the (aim, lead) it last sounded in its step at
        last_near: Dict[tuple, int] = {}  # the lead it last sounded at within the timing window
        settled = set()  # strokes lost when their lead moved: it moves no more
        best = None  # the performance kept: (its score less the loudness weight's term, aims, leads, index)
        start = None  # the one the strike times are rehearsed from: the same on its score alone
        corrected: Dict[tuple, Tuple[float, int]] = {}  # strokes corrected for this performance -> their (aim, lead) before
        on_time_before: set = set()  # the strokes that sounded in their step in the last performance
        unwritten_before: set = set()  # the soundings (step, key) no note asks for in the last performance
        written = {(onset, key) for key, onset, _ in kinematic.note_runs(env.task.targets.active)}
        for iteration in range(settings.iterations):
            retiming = iteration >= settings.retime_after and settings.max_lead > 0
            if iteration == settings.retime_after:  # the strike times, from the best velocities so far
                aim, lead = dict(start[1]), dict(start[2])
                corrected, on_time_before, unwritten_before = {}, set(), set()
            pianist.rehearsal = kinematic.Rehearsal(np.array([c]), strokes, np.array([[aim[k] for k in keys]]),
                                                    leads=np.array([[lead[k] for k in keys]]), places=places)
            pianist.forget_strikes()
            played = rollout.rollout(env, pianist, seed=0)
            result.env_steps += played.steps
            scores = played.metrics(with_audio=False)
            errors = stroke_errors(pianist, env, c)
            timing = stroke_timing(pianist, env)
            heard = [e for e in errors.values() if e is not None]
            # A strike moved in time that sounds in its step far softer than asked only just
            # reached the key's threshold: its timing was bought with its loudness. Such a
            # performance is not kept, and the strike goes back to its last lead, for good.
            muffled = {k for k in keys if lead[k] and errors[k] is not None and errors[k] < -settings.retime_softest}
            ratio = loudness(pianist, errors, c)
            unwritten = {(step, key) for step, key, _, _ in env.task.performance.onsets} - written
            reverted = set()
            if settings.protect_window:
                lost = [j for j in on_time_before if errors[j] is None and j not in corrected]
                reverted = harmful(corrected, lost, unwritten - unwritten_before, settings.protect_window)
            row = {"intensity": c, "performance": iteration, "note_f1": scores["note_f1"],
                   "onset_f1": scores["onset_f1"], "velocity_f1": scores["velocity_f1"],
                   "on_time": len(heard), "within_8": int(np.sum(np.abs(heard) <= 8)) if heard else 0,
                   "off_time": sum(d is not None and d != 0 for d in timing.values()),
                   "retimed": sum(v != 0 for v in lead.values()),  # strikes this performance started off their step
                   "muffled": len(muffled),  # of them, sounded in their step far softer than asked
                   "sent_back": len(reverted),  # corrections for it that cost their neighbours (`protect_window`)
                   "loudness": ratio, "env_steps": result.env_steps}
            result.history.append(row)
            if on_performance is not None:
                on_performance(row)
            plain = score(scores)
            total = plain - settings.loudness_weight * (abs(np.log(ratio)) if ratio else 0.0)
            if not muffled and (best is None or total > best[0]):
                best = (total, dict(aim), dict(lead), iteration)
            if not muffled and (start is None or plain > start[0]):
                start = (plain, dict(aim), dict(lead), iteration)
            for k in reverted:  # corrections that cost their neighbours go back (`protect_window`)
                (aim[k], lead[k]), gain[k] = corrected[k], gain[k] * settings.revert_gain
            on_time_before = {k for k in keys if errors[k] is not None}
            unwritten_before = unwritten
            before = {k: (aim[k], lead[k]) for k in keys}
            for k in keys:
                error, off = errors[k], timing[k]
                if k in reverted:
                    continue
                if k in muffled:
                    lead[k] = last_near.get(k, 0)
                    settled.add(k)
                elif error is not None:
                    last_on_time[k] = (aim[k], lead[k])
                    if abs(error) > settings.tolerance:
                        aim[k] = float(np.clip(aim[k] - gain[k] * error, -settings.limit, settings.limit))
                elif k in last_on_time and (aim[k], lead[k]) != last_on_time[k]:  # lost by its own correction
                    (aim[k], lead[k]), gain[k] = last_on_time[k], gain[k] * settings.revert_gain
                elif off is not None:  # a step or two early or late: strike it that much sooner (or later)
                    last_near[k] = lead[k]
                    if retiming and k not in settled:
                        lead[k] = int(np.clip(lead[k] + off, -settings.max_lead, settings.max_lead))
                elif k in last_near and lead[k] != last_near[k]:  # silent at its new lead: back, for good
                    lead[k] = last_near[k]
                    settled.add(k)
            corrected = {k: before[k] for k in keys if (aim[k], lead[k]) != before[k]}
        offsets.append([best[1][k] for k in keys])
        leads.append([best[2][k] for k in keys])
        result.chosen[c] = best[3]
    result.against_fingering = against_fingering(planned, strokes)
    result.rehearsal = kinematic.Rehearsal(np.array(settings.intensities, dtype=np.float64), strokes,
                                           np.array(offsets, dtype=np.float64),
                                           leads=np.array(leads, dtype=np.int64) if retimes else None,
                                           places=places)
    return result


# --- As a checkpoint -------------------------------------------------------------------


def save(directory: Path, song, result: Result) -> Path:
    """Writes the rehearsal as a checkpoint directory (config, tensors, one metrics row per
    performance); every file is replaced atomically, the tensors before the config."""
    plan, settings = result.plan, result.settings
    directory = Path(directory)
    config = {
        "song": song.name, "song_source": song.source, "method": METHOD, "steps": result.env_steps, "seed": 0,
        "protocol": None, "budget_steps": result.env_steps, "intensity_randomization": False,
        "fingering": result.fingering,
        **result.env_spec,
        "task": asdict(TaskConfig(fingering=rollout.task_fingering(result.fingering))),
        "residual": None,
        "rehearsal": {"base": {"method": checkpoints.KINEMATIC_BASE, "plan": plan.version,
                               "kinematic": kinematic.fingerprint(plan)},
                      "settings": {**asdict(settings), "intensities": list(settings.intensities)},
                      "chosen": {str(c): i for c, i in result.chosen.items()},
                      "fingers": result.fingers,
                      "against_fingering": result.against_fingering,
                      # per intensity rehearsed, how many strikes start off their written step
                      "retimed": None if result.rehearsal.leads is None else {
                          str(c): int(np.count_nonzero(row)) for c, row in zip(settings.intensities, result.rehearsal.leads)},
                      "fingerings": {k: (None if v is None else round(v, 4)) for k, v in result.fingerings.items()}},
        "device": "cpu",
        "host": {"cpus": os.cpu_count(), "machine": platform.machine(), "cpu_model": hardware.cpu_info()["model"]},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    checkpoints.save_checkpoint(directory, config, checkpoints.rehearsal_tensors(result.rehearsal))
    # Scores under the names a training log gives its evaluations (the studio's job curve reads them).
    lines = "".join(json.dumps({"step": r["env_steps"], **{f"eval/{k}" if k.endswith("_f1") else k: v
                                                          for k, v in r.items()}}) + "\n" for r in result.history)
    atomic_write_bytes(directory / checkpoints.METRICS, lines.encode())
    return directory
