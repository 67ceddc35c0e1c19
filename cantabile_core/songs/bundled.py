"""The bundled repertoire: nocturne and twinkle from the robopianist package, Clair de Lune
from this repo's score-as-data file (`cantabile_core/data/clair_de_lune.json`)."""

import json
from pathlib import Path

import numpy as np
from note_seq.protobuf import music_pb2
from robopianist.music import library, midi_file

from cantabile_core import constants as C
from cantabile_core.songs.score import Song, dynamics_curve, pitch_number

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
BUNDLED = ("clair_de_lune", "nocturne", "twinkle")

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
            pitch=pitch_number(note["pitch"]),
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


def bundled(name: str) -> Song:
    if name == "nocturne":
        return Song(name, library.nocturne_rousseau(), _NOCTURNE_SOURCE)
    if name == "twinkle":
        return Song(name, library.twinkle_twinkle_rousseau(), _TWINKLE_SOURCE)
    path = DATA_DIR / "clair_de_lune.json"
    source = "this repo: cantabile_core/data/clair_de_lune.json (Mutopia no. 1778 edition, public domain; details in the file)"
    return Song(name, load_score_json(path), source)
