"""Songs: the bundled repertoire, user MIDI files, PIG import and the Expressive subset.

A song is a RoboPianist `MidiFile` (a NoteSequence whose `part` field carries the
fingering: right hand 0-4 thumb to little finger, left hand 5-9) plus where it came
from. `score_targets` turns a song into what the task sees on the 20 Hz control grid:
which keys must be down at each step, and the score onsets with their velocities.
"""

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
from note_seq.protobuf import music_pb2
from robopianist.music import library, midi_file

from cantabile_core import constants as C
from cantabile_core.targets import ScoreTargets

DATA_DIR = Path(__file__).parent / "data"
PIG_DIR_ENV = "CANTABILE_PIG_DIR"

BUNDLED = ("clair_de_lune", "nocturne", "twinkle")
MIDI_SUFFIXES = (".mid", ".midi")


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


# --- Bundled songs -------------------------------------------------------------------

_NOCTURNE_SOURCE = (
    "robopianist package: Rousseau's Nocturne transcription "
    "(music/data/rousseau/nocturne-trimmed.mid), fingering from robopianist.music.library"
)
_TWINKLE_SOURCE = (
    "robopianist package: Rousseau's Twinkle Twinkle transcription "
    "(music/data/rousseau/twinkle-twinkle-trimmed.mid), fingering from robopianist.music.library"
)

# Voicing: how many MIDI velocity steps each voice sits above or below the notated
# dynamic level. Debussy asks for the melody "en dehors" over a veiled accompaniment;
# these offsets are this repo's interpretation, documented in the data file's
# "voicing" note and used only for Clair de Lune.
VOICING_OFFSETS = {"melody": 14, "inner": -8, "bass": 0}
# Dynamic marking -> MIDI velocity (the map the MusicXML import uses too).
DYNAMIC_LEVELS = {
    "ppp": 16, "pp": 33, "p": 49, "mp": 64, "mf": 80, "f": 96, "ff": 112, "fff": 127,
}


def _pitch_number(name: str) -> int:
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


def load_score_json(path: Path) -> midi_file.MidiFile:
    """Builds a NoteSequence from this repo's score-as-data format (see data/*.json)."""
    score = json.loads(Path(path).read_text())
    seconds_per_eighth = 60.0 / float(score["tempo_eighths_per_minute"])
    curve = dynamics_curve(score.get("dynamics", []), score.get("hairpins", []))
    seq = music_pb2.NoteSequence()
    seq.sequence_metadata.title = score["title"]
    seq.sequence_metadata.artist = score["composer"]
    seq.tempos.add(qpm=float(score["tempo_eighths_per_minute"]) / 2.0)
    for note in score["notes"]:
        hand_offset = 0 if note["hand"] == "R" else 5
        level = curve(float(note["start"])) + VOICING_OFFSETS[note["voice"]]
        seq.notes.add(
            pitch=_pitch_number(note["pitch"]),
            start_time=float(note["start"]) * seconds_per_eighth,
            end_time=(float(note["start"]) + float(note["duration"])) * seconds_per_eighth,
            velocity=int(np.clip(round(level), C.MIN_VELOCITY, C.MAX_VELOCITY)),
            part=int(note["finger"]) - 1 + hand_offset,
        )
    for start, end in score.get("pedal", []):
        seq.control_changes.add(
            time=float(start) * seconds_per_eighth, control_number=64, control_value=127
        )
        seq.control_changes.add(
            time=float(end) * seconds_per_eighth, control_number=64, control_value=0
        )
    seq.total_time = max(n.end_time for n in seq.notes)
    return midi_file.MidiFile(seq=seq)


def _bundled(name: str) -> Song:
    if name == "nocturne":
        return Song(name, library.nocturne_rousseau(), _NOCTURNE_SOURCE)
    if name == "twinkle":
        return Song(name, library.twinkle_twinkle_rousseau(), _TWINKLE_SOURCE)
    path = DATA_DIR / "clair_de_lune.json"
    source = "this repo: cantabile_core/data/clair_de_lune.json (Mutopia no. 1778 edition, public domain; details in the file)"
    return Song(name, load_score_json(path), source)


# --- User MIDI files -----------------------------------------------------------------


def load_midi_path(path: Path) -> Song:
    """Loads a user MIDI file, with clear errors for the ways it can be unusable."""
    path = Path(path)
    if not path.exists():
        raise SongError(f"no such file: {path}")
    if not path.is_file() or not os.access(path, os.R_OK):
        raise SongError(f"cannot read {path}: not a readable file")
    if path.suffix.lower() not in MIDI_SUFFIXES:
        raise SongError(
            f"{path.name}: unsupported file type {path.suffix!r}; expected one of {MIDI_SUFFIXES}"
        )
    with open(path, "rb") as f:
        header = f.read(4)
    if header != b"MThd":
        raise SongError(f"{path.name} is not a MIDI file (no 'MThd' header)")
    from note_seq import midi_io

    try:
        seq = midi_io.midi_file_to_note_sequence(str(path))
    except Exception as error:  # note_seq raises several types for corrupt files
        raise SongError(f"{path.name} is not a readable MIDI file: {error}") from None
    notes = [n for n in seq.notes if not n.is_drum]
    if not notes:
        raise SongError(f"{path.name} contains no notes")
    out_of_range = sorted({n.pitch for n in notes if not C.MIN_MIDI_PITCH <= n.pitch <= C.MAX_MIDI_PITCH})
    if out_of_range:
        raise SongError(
            f"{path.name} has pitches {out_of_range} outside the 88 keys "
            f"(MIDI {C.MIN_MIDI_PITCH}..{C.MAX_MIDI_PITCH}); transpose it"
        )
    midi = midi_file.MidiFile(seq=seq)
    check_playable(midi, path.name)
    return Song(path.stem, midi, f"MIDI file {path}")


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


# --- PIG -----------------------------------------------------------------------------


def _pig_dirs() -> List[Path]:
    dirs = []
    if os.environ.get(PIG_DIR_ENV):
        dirs.append(Path(os.environ[PIG_DIR_ENV]))
    from robopianist import music

    dirs.append(Path(music._PIG_DIR))
    return [d for d in dirs if d.is_dir()]


def _camel_case(stem: str) -> str:
    name = stem.replace("'", "").replace("_", " ").title().replace(" ", "")
    return name[: name.index("-")] if "-" in name else name


def read_pig_fingering_txt(path: Path) -> music_pb2.NoteSequence:
    """Reads one raw PIG `*_fingering.txt` file (id onset offset pitch onvel offvel channel finger).

    Channel 0 is the right hand, 1 the left; PIG fingers are +-1..5 (negative for the
    left hand, '1_2' style substitutions keep the first finger); we map them to
    RoboPianist's 0-9.
    """
    seq = music_pb2.NoteSequence()
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("//"):
            continue
        fields = line.split()
        onset, offset = float(fields[1]), float(fields[2])
        pitch = _pitch_number(fields[3].replace("#", "#"))
        finger = abs(int(fields[7].split("_")[0]))
        hand = int(fields[6])
        seq.notes.add(
            pitch=pitch,
            start_time=onset,
            end_time=offset,
            velocity=int(fields[4]),
            part=finger - 1 + (5 if hand == 1 else 0),
        )
    seq.total_time = max((n.end_time for n in seq.notes), default=0.0)
    return seq


def pig_songs(directory: Optional[Path] = None) -> Dict[str, Path]:
    """Name -> file for a preprocessed (`.proto`) or raw (`*_fingering.txt`) PIG directory."""
    dirs = [Path(directory)] if directory is not None else _pig_dirs()
    found: Dict[str, Path] = {}
    for d in dirs:
        for f in sorted(d.rglob("*.proto")) + sorted(d.rglob("*_fingering.txt")):
            found.setdefault(_camel_case(f.stem.replace("_fingering", "")), f)
    return found


def _load_pig(name: str, path: Path) -> Song:
    if path.suffix == ".proto":
        midi = midi_file.MidiFile.from_file(path)
    else:
        midi = midi_file.MidiFile(seq=read_pig_fingering_txt(path))
    return Song(name, midi, f"PIG data set: {path}")


def is_expressive(velocities: Sequence[float]) -> bool:
    """The method's Expressive subset: velocity std >= 10 and no note with velocity <= 4."""
    v = np.asarray(velocities, dtype=np.float64)
    if v.size == 0:
        return False
    return bool(v.std() >= C.EXPRESSIVE_MIN_VELOCITY_STD and v.min() > C.EXPRESSIVE_MAX_GHOST_VELOCITY)


def expressive_songs(directory: Optional[Path] = None) -> List[Song]:
    songs = [_load_pig(name, path) for name, path in pig_songs(directory).items()]
    return [s for s in songs if is_expressive([n.velocity for n in s.midi.seq.notes])]


# --- Lookup --------------------------------------------------------------------------


def available() -> List[str]:
    return list(BUNDLED) + sorted(pig_songs())


def load(name_or_path: str) -> Song:
    """A bundled song by name, a PIG song by name, or a MIDI file by path."""
    text = str(name_or_path)
    if text in BUNDLED:
        return _bundled(text)
    pig = pig_songs()
    if text in pig:
        return _load_pig(text, pig[text])
    suffix = Path(text).suffix.lower()
    if suffix in (".musicxml", ".xml", ".mxl"):
        from cantabile_core.musicxml import load_musicxml

        return load_musicxml(Path(text))
    if suffix in MIDI_SUFFIXES or os.sep in text:
        return load_midi_path(Path(text))
    raise SongError(
        f"unknown song {text!r}; known songs: {', '.join(available())} "
        f"(or a path to a .mid or .musicxml/.mxl file)"
    )


# --- Score on the control grid --------------------------------------------------------


def score_targets(midi: midi_file.MidiFile, dt: float = C.CONTROL_TIMESTEP) -> ScoreTargets:
    trajectory = midi_file.NoteTrajectory.from_midi(midi, dt)
    return ScoreTargets.from_trajectory(trajectory.notes, trajectory.sustains)


def prepare(song: Song) -> midi_file.MidiFile:
    """The MIDI the task plays: leading and trailing silence trimmed (as robopianist-rl does)."""
    from note_seq import sequences_lib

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
