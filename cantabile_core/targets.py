"""What the score asks for, on the control grid, and the intensity command c: the one home of g_cmd.

`ScoreTargets` is the score as the task sees it at 20 Hz: which keys must be down at each
step, and where a fresh press is due with its written velocity g. The intensity command c
scales every written velocity into the target the policy sees, the rewards score and the
metrics count:

    g_cmd = clip(round(c * g), 1, 127)    for every written g > 0 (0 stays 0)

c is any positive number for the formula; the policies were trained and are swept over
[INTENSITY_MIN, INTENSITY_MAX] (constants.py), the range the studio's slider offers.
"""

from dataclasses import dataclass
from functools import cached_property
from typing import Dict, Iterator, NamedTuple

import numpy as np

from cantabile_core import constants as C


def check_intensity(c, trained_range: bool = False) -> float:
    """c as a float, or a ValueError naming what is valid: any positive number, or with
    `trained_range` one within [INTENSITY_MIN, INTENSITY_MAX] (what a person steers)."""
    try:
        value = float(c)
    except (TypeError, ValueError):
        raise ValueError(f"intensity must be a number, got {c!r}") from None
    if trained_range:
        if not (C.INTENSITY_MIN <= value <= C.INTENSITY_MAX):
            raise ValueError(f"intensity must be within [{C.INTENSITY_MIN}, {C.INTENSITY_MAX}], got {c}")
    elif not np.isfinite(value) or value <= 0:
        raise ValueError(f"intensity must be a positive number "
                         f"({C.INTENSITY_MIN}..{C.INTENSITY_MAX} is the trained range), got {c}")
    return value


def command_velocity(target, intensity) -> np.ndarray:
    """Intensity command: g_cmd = clip(round(c * g), 1, 127) for every non-zero g; 0 stays 0.

    `intensity` is one c, or one per target (an array broadcast against `target`)."""
    c = np.asarray(intensity, dtype=np.float64)
    if not np.all(np.isfinite(c)) or np.any(c <= 0):
        bad = intensity if c.ndim == 0 else float(c[~(np.isfinite(c) & (c > 0))][0])
        raise ValueError(f"intensity must be a positive number, got {bad!r}")
    g = np.asarray(target, dtype=np.float64)
    commanded = np.clip(np.rint(c * g), C.MIN_VELOCITY, C.MAX_VELOCITY)
    return np.where(g > 0, commanded, 0).astype(np.int64)


class ScoreNote(NamedTuple):
    """One written note on the control grid: struck at `step`, held until `end` (exclusive)."""

    step: int
    end: int
    key: int
    written: int


@dataclass
class ScoreTargets:
    """The score as the task sees it, on the control grid (T steps).

    active[t, k]: key k must be down at step t (RoboPianist's goal).
    onset_velocity[t, k]: written velocity of a score onset of key k at step t, else 0.
    An onset is a rising edge of `active`, which is where RoboPianist's goal demands a
    fresh press (a repeated note gets a one-step gap before it).
    """

    active: np.ndarray  # (T, 88) bool
    onset_velocity: np.ndarray  # (T, 88) int
    sustain: np.ndarray  # (T,) int
    fingering: np.ndarray  # (T, 88) int, -1 where not given

    @classmethod
    def from_trajectory(cls, notes, sustains) -> "ScoreTargets":
        steps = len(notes)
        active = np.zeros((steps, C.NUM_KEYS), dtype=bool)
        velocity = np.zeros((steps, C.NUM_KEYS), dtype=np.int64)
        fingering = np.full((steps, C.NUM_KEYS), -1, dtype=np.int64)
        for t, step_notes in enumerate(notes):
            for note in step_notes:
                active[t, note.key] = True
                velocity[t, note.key] = note.velocity
                fingering[t, note.key] = note.fingering
        onset = active.copy()
        onset[1:] &= ~active[:-1]
        return cls(
            active=active,
            onset_velocity=np.where(onset, velocity, 0),
            sustain=np.asarray(sustains, dtype=np.int64),
            fingering=fingering,
        )

    @property
    def steps(self) -> int:
        return len(self.active)

    def onsets_at(self, t: int, intensity: float = 1.0) -> Dict[int, int]:
        """key -> commanded target velocity for the score onsets at step t."""
        row = self.onset_velocity[t]
        keys = np.flatnonzero(row)
        return dict(zip(keys.tolist(), command_velocity(row[keys], intensity).tolist()))

    def notes(self) -> Iterator[ScoreNote]:
        """Every written note, in step order then key order: where it starts, where it ends
        (the key released, or struck afresh), its written velocity."""
        for row in self.note_table.tolist():
            yield ScoreNote(*row)

    @cached_property
    def note_table(self) -> np.ndarray:
        """`notes()` as an (N, 4) array of step, end, key, written (scanned once)."""
        rows = []
        for t, k in zip(*np.nonzero(self.onset_velocity)):
            end = t + 1
            while end < self.steps and self.active[end, k] and not self.onset_velocity[end, k]:
                end += 1
            rows.append((t, end, k, self.onset_velocity[t, k]))
        return np.array(rows, dtype=np.int64).reshape(-1, 4)

    def commanded(self, intensity) -> np.ndarray:
        """g_cmd of every written note (in `notes()` order) under c at its step: `intensity`
        is one c, or the c of the steps so far (`intensity_per_step`)."""
        table = self.note_table
        return command_velocity(table[:, 3], self.intensity_per_step(intensity)[table[:, 0]])

    def intensity_per_step(self, given) -> np.ndarray:
        """c at every step from the c of the steps played so far (or one float): steps not
        yet played keep the last commanded c."""
        given = np.atleast_1d(np.asarray(given, dtype=np.float64))
        return np.concatenate([given, np.full(max(self.steps - len(given), 0), given[-1])])[: self.steps]
