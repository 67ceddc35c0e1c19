"""A song and the score it carries: what every source of songs builds.

A song is a RoboPianist `MidiFile` (a NoteSequence whose `part` field carries the
fingering: right hand 0-4 thumb to little finger, left hand 5-9) plus where it came
from. Notated dynamics become velocities through one map (`DYNAMIC_LEVELS`) and one
curve (`dynamics_curve`) for the bundled data and MusicXML alike. `score_targets` puts a
song on the task's 20 Hz control grid (`targets.ScoreTargets`).
"""

import math
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
from note_seq import sequences_lib
from robopianist.music import midi_file

from cantabile_core import constants as C
from cantabile_core.targets import ScoreTargets


class SongError(ValueError):
    """A song that cannot be loaded; the message names the problem and what is valid."""


@dataclass(frozen=True)
class Song:
    name: str
    midi: midi_file.MidiFile
    source: str

    @property
    def has_fingering(self) -> bool:
        return self.midi.has_fingering()

    def without_fingering(self) -> "Song":
        """The same notes with their fingering labels removed, to play or train as if the
        score had none."""
        seq = type(self.midi.seq)()
        seq.CopyFrom(self.midi.seq)
        for note in seq.notes:
            note.part = 0
        return Song(self.name, midi_file.MidiFile(seq=seq), self.source + " (fingering hidden)")

    def info(self) -> "SongInfo":
        velocities = np.array([n.velocity for n in self.midi.seq.notes], dtype=np.float64)
        return SongInfo(
            name=self.name,
            duration_s=round(float(self.midi.duration), 3),
            notes=len(velocities),
            velocity_mean=round(float(velocities.mean()), 2),
            velocity_std=round(float(velocities.std()), 2),
            has_fingering=self.has_fingering,
            source=self.source,
        )


@dataclass(frozen=True)
class SongInfo:
    name: str
    duration_s: float
    notes: int
    velocity_mean: float
    velocity_std: float
    has_fingering: bool
    source: str

    def to_dict(self) -> dict:
        return asdict(self)


# Dynamic marking -> MIDI velocity (the map the MusicXML import uses too).
DYNAMIC_LEVELS = {
    "ppp": 16, "pp": 33, "p": 49, "mp": 64, "mf": 80, "f": 96, "ff": 112, "fff": 127,
}


def pitch_number(name: str) -> int:
    letters = {"C": 0, "D": 2, "E": 4, "F": 5, "G": 7, "A": 9, "B": 11}
    if len(name) < 2 or name[0] not in letters:
        raise SongError(f"bad pitch name {name!r}: expected e.g. 'Db5', 'F#3', 'C4'")
    step, rest = letters[name[0]], name[1:]
    while rest and rest[0] in "#b":
        step += 1 if rest[0] == "#" else -1
        rest = rest[1:]
    return 12 * (int(rest) + 1) + step


def dynamics_curve(dynamics: Sequence[dict], hairpins: Sequence[dict]):
    """Returns f(t) -> velocity level for notated marks and hairpins (time in any unit).

    Marks hold until the next mark. A hairpin interpolates linearly from the level in
    force at its start to the level of the first mark at or after its end; with no such
    mark, or one that goes against the hairpin, one dynamic step up (cresc) or down (dim).
    """
    marks = sorted((float(d["at"]), DYNAMIC_LEVELS[d["mark"]]) for d in dynamics)
    if not marks:
        raise SongError("a score needs at least one dynamic marking")
    levels = sorted(DYNAMIC_LEVELS.values())

    def level_at(t: float) -> float:
        value = marks[0][1]
        for at, lvl in marks:
            if at <= t + 1e-9:
                value = lvl
        return value

    ramps = []
    for h in hairpins:
        start, end = float(h["start"]), float(h["end"])
        begin_level = level_at(start)
        after = [lvl for at, lvl in marks if at >= end - 1e-9]
        step = 1 if h["type"] == "cresc" else -1
        end_level = after[0] if after else None
        if end_level is None or (end_level - begin_level) * step <= 0:
            # no marking after it, or one that goes the other way (e.g. a repeat back to p)
            i = levels.index(begin_level) if begin_level in levels else 0
            end_level = levels[min(max(i + step, 0), len(levels) - 1)]
        ramps.append((start, end, begin_level, end_level))

    def curve(t: float) -> float:
        for start, end, a, b in ramps:
            if start <= t <= end:
                return a + (b - a) * (t - start) / max(end - start, 1e-9)
        return level_at(t)

    return curve


MAX_KEYS_AT_ONCE = 10  # two hands, five fingertips each


def check_playable(midi: midi_file.MidiFile, name: str) -> None:
    """Refuses a song that needs more keys down at one control step than there are
    fingertips, on the task's own 20 Hz grid (two notes that touch in seconds can share a
    step there), instead of failing mid-episode when the keys are assigned to fingers."""
    trajectory = midi_file.NoteTrajectory.from_midi(midi, C.CONTROL_TIMESTEP)
    for step, notes in enumerate(trajectory.notes):
        keys = {note.key for note in notes}
        if len(keys) > MAX_KEYS_AT_ONCE:
            raise SongError(
                f"{name} needs {len(keys)} keys down at once at {step * C.CONTROL_TIMESTEP:.2f} s; "
                f"two hands play at most {MAX_KEYS_AT_ONCE}"
            )


def score_targets(midi: midi_file.MidiFile, dt: float = C.CONTROL_TIMESTEP) -> ScoreTargets:
    trajectory = midi_file.NoteTrajectory.from_midi(midi, dt)
    return ScoreTargets.from_trajectory(trajectory.notes, trajectory.sustains)


def prepare(song: Song) -> midi_file.MidiFile:
    """The MIDI the task plays: leading and trailing silence trimmed (as robopianist-rl does)."""
    notes = song.midi.seq.notes
    seq = sequences_lib.extract_subsequence(
        song.midi.seq,
        start_time=min(n.start_time for n in notes),
        end_time=max(n.end_time for n in notes),
    )
    midi = midi_file.MidiFile(seq=seq)
    if not math.isfinite(midi.duration) or midi.duration <= 0:
        raise SongError(f"song {song.name!r} has zero duration")
    return midi
