"""A user's MIDI file, with clear errors for the ways it can be unusable."""

import os
from pathlib import Path

from note_seq import midi_io
from robopianist.music import midi_file

from cantabile_core import constants as C
from cantabile_core.songs.score import Song, SongError, check_playable

MIDI_SUFFIXES = (".mid", ".midi")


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
