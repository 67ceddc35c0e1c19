"""MusicXML import (.musicxml, .xml, .mxl) through music21.

Why music21: it is maintained, reads compressed and plain MusicXML, expands repeats
(`expandRepeats`), exposes dynamics, hairpin spanners, fingering articulations and
metronome marks as objects, and converts offsets to seconds under tempo changes
(`secondsMap`). partitura reads MusicXML as well, but its dynamics come through a
separate performance-rendering layer, and music21's explicit objects map one-to-one
onto the steps below.

* Notes: every note and chord member; ties are merged (music21's `stripTies`).
* Hands: the first staff (PartStaff) is the right hand, the second the left; a score with
  one part and one staff is split at middle C.
* Velocity: the notated dynamic in force (ppp 16, pp 33, p 49, mp 64, mf 80, f 96, ff 112,
  fff 127, `songs.DYNAMIC_LEVELS`); a hairpin interpolates linearly from the level at its
  start to the next marking after it (one level up or down if there is none); no marking
  at all means mf.
* Timing: metronome marks (music21's default 120 quarter notes per minute before the first).
* Fingering: `<fingering>` digits 1-5, mapped to RoboPianist's 0-4 (right) or 5-9 (left) by
  staff, when every note has one; otherwise fingering is discovered (`fingering.py`).
"""

import re
from pathlib import Path
from typing import Optional

import numpy as np
from note_seq.protobuf import music_pb2
from robopianist.music import midi_file

from cantabile_core import constants as C
from cantabile_core.songs.score import DYNAMIC_LEVELS, MAX_KEYS_AT_ONCE, Song, SongError, check_playable, dynamics_curve

SUFFIXES = (".musicxml", ".xml", ".mxl")
MAX_PER_HAND = 5


def _finger_number(marking) -> Optional[int]:
    """A `<fingering>` marking as the finger that strikes the key: its first digit 1-5
    ("4-3", a substitution, is struck with 4); None for anything else."""
    match = re.search(r"[1-5]", str(marking))
    return int(match.group()) if match else None


def _transposition(low: int, high: int) -> int:
    """The shift nearest 0, in whole octaves where one fits, that brings low..high onto the keys."""
    shifts = range(C.MIN_MIDI_PITCH - low, C.MAX_MIDI_PITCH - high + 1)
    octaves = [d for d in shifts if d % 12 == 0]
    return min(octaves or shifts, key=abs)


def _parse(path: Path):
    from music21 import converter

    try:
        return converter.parse(str(path), format="musicxml")
    except Exception as error:  # music21 raises many types for corrupt files
        raise SongError(f"{path.name} is not a readable MusicXML file: {error}") from None


def _expand(score):
    try:
        return score.expandRepeats()
    except Exception:  # no repeats, or repeats music21 cannot expand: keep the written order
        return score


def _tempo_map(score):
    """Quarter-note offset -> seconds under the score's metronome marks."""
    boundaries = score.flatten().metronomeMarkBoundaries()
    segments = [(float(start), float(end), mark.secondsPerQuarter()) for start, end, mark in boundaries]

    def to_seconds(offset: float) -> float:
        seconds = 0.0
        for start, end, per_quarter in segments:
            if offset <= start:
                break
            seconds += (min(offset, end) - start) * per_quarter
        if segments and offset > segments[-1][1]:
            seconds += (offset - segments[-1][1]) * segments[-1][2]
        return seconds

    return to_seconds


def _flat_offset(flat, element):
    try:
        return float(element.getOffsetInHierarchy(flat))
    except Exception:  # spanner endpoints outside this staff
        return None


def _staves(score):
    from music21 import stream

    parts = list(score.getElementsByClass(stream.Part))
    if not parts:
        parts = [score]
    return parts


def _velocities_in_written_order(score) -> None:
    """Sets each note's MIDI velocity from the dynamics, before repeats are expanded, so a
    repeated passage replays its written dynamics (spanners do not survive expansion)."""
    from music21 import dynamics

    flat = score.flatten()
    marks = [{"at": float(d.getOffsetInHierarchy(score)), "mark": d.value}
             for d in flat.getElementsByClass(dynamics.Dynamic) if d.value in DYNAMIC_LEVELS]
    hairpins = []
    for sp in score.spannerBundle:
        kind = type(sp).__name__
        first, last = sp.getFirst(), sp.getLast()
        if kind not in ("Crescendo", "Diminuendo") or first is None or last is None:
            continue
        try:
            start, end = float(first.getOffsetInHierarchy(score)), float(last.getOffsetInHierarchy(score))
        except Exception:  # an endpoint outside the score's notes
            continue
        hairpins.append({"start": start, "end": end + float(last.quarterLength), "type": "cresc" if kind == "Crescendo" else "dim"})
    curve = dynamics_curve(marks or [{"at": 0.0, "mark": "mf"}], hairpins)
    for element in flat.notes:
        element.volume.velocity = int(np.clip(round(curve(float(element.getOffsetInHierarchy(score)))), C.MIN_VELOCITY, C.MAX_VELOCITY))


def load_musicxml(path: Path) -> Song:
    from music21 import articulations, note as m21note

    path = Path(path)
    if not path.is_file():
        raise SongError(f"no such file: {path}")
    score = _parse(path)
    _velocities_in_written_order(score)
    score = _expand(score)
    to_seconds = _tempo_map(score)
    staves = _staves(score)
    events = []  # (start_s, end_s, pitch, finger, hand, velocity)
    for index, staff in enumerate(staves):
        hand = 0 if index == 0 else 1
        for element in staff.flatten().stripTies().notes:
            offset, length = float(element.offset), float(element.quarterLength)
            fingers = [_finger_number(a.fingerNumber) for a in element.articulations if isinstance(a, articulations.Fingering)]
            pitches = [element.pitch] if isinstance(element, m21note.Note) else list(element.pitches)
            velocity = element.volume.velocity or DYNAMIC_LEVELS["mf"]
            for i, pitch in enumerate(pitches):
                finger = fingers[i] if i < len(fingers) else None
                events.append((to_seconds(offset), to_seconds(offset + max(length, 1e-3)), pitch.midi, finger, hand, velocity))
    if not events:
        raise SongError(f"{path.name} contains no notes")
    if len(staves) == 1:  # one staff: split the hands at middle C
        events = [(s, e, p, f, 0 if p >= 60 else 1, v) for s, e, p, f, _, v in events]
    _check(events, path)
    fingered = sum(1 for e in events if e[3] is not None)
    labelled = fingered == len(events)  # partial labels cannot drive the label-based reward
    seq = music_pb2.NoteSequence()
    seq.sequence_metadata.title = path.stem
    for start, end, pitch, finger, hand, velocity in sorted(events, key=lambda e: e[:3]):
        part = finger - 1 + 5 * hand if labelled else 0
        seq.notes.add(pitch=pitch, start_time=start, end_time=end, velocity=int(velocity), part=part)
    seq.total_time = max(n.end_time for n in seq.notes)
    midi = midi_file.MidiFile(seq=seq)
    check_playable(midi, path.name)
    source = f"MusicXML file {path}" + ("" if labelled else
                                         f" (fingering on {fingered} of {len(events)} notes: discovered by optimal transport)")
    return Song(path.stem, midi, source)


def _check(events, path: Path) -> None:
    pitches = [e[2] for e in events]
    low, high = min(pitches), max(pitches)
    if low < C.MIN_MIDI_PITCH or high > C.MAX_MIDI_PITCH:
        span = high - low
        if span > C.MAX_MIDI_PITCH - C.MIN_MIDI_PITCH:
            raise SongError(f"{path.name} spans MIDI {low}..{high}, wider than the 88 keys ({C.MIN_MIDI_PITCH}..{C.MAX_MIDI_PITCH})")
        shift = _transposition(low, high)
        raise SongError(
            f"{path.name} has notes outside the 88 keys (MIDI {low}..{high}; the piano has "
            f"{C.MIN_MIDI_PITCH}..{C.MAX_MIDI_PITCH}); transpose it by {shift:+d} semitones"
        )
    boundaries = sorted({e[0] for e in events})
    for t in boundaries:
        sounding = [e for e in events if e[0] <= t + 1e-9 and e[1] > t + 1e-9]
        if len(sounding) > MAX_KEYS_AT_ONCE:
            raise SongError(f"{path.name} has {len(sounding)} simultaneous notes at {t:.2f} s; two hands play at most {MAX_KEYS_AT_ONCE}")
        for hand in (0, 1):
            if sum(1 for e in sounding if e[4] == hand) > MAX_PER_HAND:
                raise SongError(f"{path.name} has more than {MAX_PER_HAND} simultaneous notes in the "
                                f"{'right' if hand == 0 else 'left'} hand at {t:.2f} s")
