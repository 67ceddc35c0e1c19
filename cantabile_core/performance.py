"""Performances and references as MIDI: the data path's hand-off to audio and metrics.

`performance_midi` writes the realised performance: each executed onset at its sensed
time with its realised velocity (not 127), held until its release, with the sustain
pedal as played. `reference_midi` writes the score as the task sees it: onsets on the
control grid, velocities at the commanded intensity of their step.
"""

import io
from pathlib import Path
from typing import Sequence

import pretty_midi

from cantabile_core import constants as C
from cantabile_core.files import atomic_write_bytes

PIANO_PROGRAM = 0  # General MIDI acoustic grand piano.


def _new_midi() -> tuple:
    pm = pretty_midi.PrettyMIDI(initial_tempo=120.0)
    piano = pretty_midi.Instrument(program=PIANO_PROGRAM, name="piano")
    pm.instruments.append(piano)
    return pm, piano


def _add_sustain(piano, sustain: Sequence[int], dt: float) -> None:
    previous = 0
    for t, state in enumerate(sustain):
        if state != previous:
            piano.control_changes.append(
                pretty_midi.ControlChange(number=64, value=127 if state else 0, time=t * dt)
            )
            previous = state
    if previous:
        piano.control_changes.append(pretty_midi.ControlChange(number=64, value=0, time=len(sustain) * dt))


def performance_midi(performance, steps: int, dt: float = C.CONTROL_TIMESTEP) -> pretty_midi.PrettyMIDI:
    pm, piano = _new_midi()
    end_of_episode = steps * dt
    releases = {}
    for _, key, time in performance.releases:
        releases.setdefault(key, []).append(time)
    for _, key, velocity, time in performance.onsets:
        later = [r for r in releases.get(key, []) if r > time]
        end = min(later) if later else end_of_episode
        if later:
            releases[key].remove(end)
        piano.notes.append(
            pretty_midi.Note(
                velocity=int(velocity),
                pitch=key + C.MIN_MIDI_PITCH,
                start=float(time),
                end=float(max(end, time + 1e-3)),
            )
        )
    _add_sustain(piano, performance.sustain, dt)
    return pm


def reference_midi(targets, intensity_per_step, dt: float = C.CONTROL_TIMESTEP) -> pretty_midi.PrettyMIDI:
    """The score on the control grid; `intensity_per_step` is c at each step (or one float)."""
    pm, piano = _new_midi()
    for note, velocity in zip(targets.notes(), targets.commanded(intensity_per_step).tolist()):
        piano.notes.append(pretty_midi.Note(velocity=velocity, pitch=note.key + C.MIN_MIDI_PITCH,
                                            start=note.step * dt, end=note.end * dt))
    piano.notes.sort(key=lambda n: (n.start, n.pitch))
    _add_sustain(piano, targets.sustain.tolist(), dt)
    return pm


def midi_bytes(pm: pretty_midi.PrettyMIDI) -> bytes:
    buffer = io.BytesIO()
    pm.write(buffer)
    return buffer.getvalue()


def write_midi(pm: pretty_midi.PrettyMIDI, path: Path) -> None:
    atomic_write_bytes(path, midi_bytes(pm))
