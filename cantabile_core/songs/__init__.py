"""Songs: the bundled repertoire, user MIDI and MusicXML files, PIG import and the Expressive subset.

  score.py     Song, SongError, the dynamics map and curve, the score on the control grid
  bundled.py   nocturne, twinkle (robopianist) and Clair de Lune (this repo's data file)
  midi.py      a user's MIDI file
  musicxml.py  a user's MusicXML file (music21)
  pig.py       PIG and its Expressive subset

`load` takes any of them by name or path.
"""

import os
from pathlib import Path
from typing import List

from cantabile_core.songs import bundled, midi, musicxml, pig
from cantabile_core.songs.bundled import BUNDLED
from cantabile_core.songs.pig import expressive_songs, is_expressive
from cantabile_core.songs.score import (DYNAMIC_LEVELS, MAX_KEYS_AT_ONCE, Song, SongError, SongInfo, dynamics_curve,
                                        prepare, score_targets)

__all__ = ["BUNDLED", "DYNAMIC_LEVELS", "MAX_KEYS_AT_ONCE", "Song", "SongError", "SongInfo", "available",
           "dynamics_curve", "expressive_songs", "is_expressive", "load", "prepare", "score_targets"]


def available() -> List[str]:
    return list(BUNDLED) + sorted(pig.pig_songs())


def load(name_or_path: str) -> Song:
    """A bundled song by name, a PIG song by name, or a MIDI or MusicXML file by path."""
    text = str(name_or_path)
    if text in BUNDLED:
        return bundled.bundled(text)
    found = pig.pig_songs()
    if text in found:
        return pig.load_pig(text, found[text])
    suffix = Path(text).suffix.lower()
    if suffix in (".musicxml", ".xml", ".mxl"):
        return musicxml.load_musicxml(Path(text))
    if suffix in midi.MIDI_SUFFIXES or os.sep in text:
        return midi.load_midi_path(Path(text))
    raise SongError(
        f"unknown song {text!r}; known songs: {', '.join(available())} "
        f"(or a path to a .mid or .musicxml/.mxl file)"
    )
