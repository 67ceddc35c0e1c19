"""PIG (the piano fingering data set) import and the method's Expressive subset of it.

PIG is not shipped: it needs a sign-up download. Point $CANTABILE_PIG_DIR (or
`--pig-dir`) at a preprocessed (`.proto`, robopianist preprocess output) or raw
(`*_fingering.txt`) directory.
"""

import os
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
from note_seq.protobuf import music_pb2
from robopianist import music
from robopianist.music import midi_file

from cantabile_core import constants as C
from cantabile_core.songs.score import Song, pitch_number

PIG_DIR_ENV = "CANTABILE_PIG_DIR"


def _pig_dirs() -> List[Path]:
    dirs = []
    if os.environ.get(PIG_DIR_ENV):
        dirs.append(Path(os.environ[PIG_DIR_ENV]))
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
        pitch = pitch_number(fields[3].replace("#", "#"))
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


def load_pig(name: str, path: Path) -> Song:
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
    songs = [load_pig(name, path) for name, path in pig_songs(directory).items()]
    return [s for s in songs if is_expressive([n.velocity for n in s.midi.seq.notes])]
