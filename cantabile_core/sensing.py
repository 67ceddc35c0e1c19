"""Onset and velocity sensing: the key's angular speed when it is struck, as MIDI velocity.

An *executed onset* is a key that newly becomes active (crosses RoboPianist's pressed
threshold, 0.5 deg from the bottom) during a control step. Its angular speed omega is
read at the physics substep where it crosses, not at the control rate (sampling at
20 Hz misses about a quarter of onsets and reads a third of the rest while the key is
already bouncing back), and mapped to a realised MIDI velocity (the method's Eq. 2)

    v = clip((|omega| - omega_min) / (omega_max - omega_min) * 126, 0, 126) + 1,

rounded to an integer in 1..127, with omega_min = 0.39 rad/s and omega_max = 8.0 rad/s.

The sensor is RoboPianist's own MIDI module with the velocity its TODO asks for: the
piano calls it after every substep with the fresh key activations, so it sits next to
the piano and sees every crossing.
"""

from dataclasses import dataclass
from typing import List, Union

import numpy as np
from robopianist.models.piano import midi_module
from robopianist.music import midi_file, midi_message

from cantabile_core import constants as C

ArrayLike = Union[float, np.ndarray]


def omega_to_velocity(omega: ArrayLike) -> Union[int, np.ndarray]:
    """Maps key angular speed (rad/s, any sign) to MIDI velocity in 1..127.

    Accepts a float (returns an int) or a numpy array (returns an int array).
    """
    speed = np.abs(np.asarray(omega, dtype=np.float64))
    if not np.all(np.isfinite(speed)):
        raise ValueError(f"omega must be finite, got {omega!r}")
    scaled = (speed - C.OMEGA_MIN) / (C.OMEGA_MAX - C.OMEGA_MIN) * (C.MAX_VELOCITY - 1)
    velocity = np.rint(np.clip(scaled, 0.0, C.MAX_VELOCITY - 1) + 1).astype(np.int64)
    if velocity.ndim == 0:
        return int(velocity)
    return velocity


@dataclass(frozen=True)
class KeyEvent:
    """One sensed key event. `time` is the start of the substep interval it happened in,
    so floor(time / control_timestep) is its control step."""

    key: int
    time: float
    omega: float = 0.0
    velocity: int = 0


class VelocitySensingMidiModule(midi_module.MidiModule):
    """RoboPianist's MIDI module, with note-on velocities read from the key's speed.

    `drain()` hands the task the onsets and releases since the last call (one control
    step), in substep order.
    """

    def __init__(self) -> None:
        super().__init__()
        self._key_dofs: np.ndarray = np.zeros(0, dtype=np.int64)
        self._onsets: List[KeyEvent] = []
        self._releases: List[KeyEvent] = []

    def bind(self, physics, joints) -> None:
        """Caches the key joints' velocity addresses (physics changes on reset)."""
        self._key_dofs = np.asarray(physics.bind(joints).dofadr, dtype=np.int64)

    def initialize_episode(self, physics) -> None:
        super().initialize_episode(physics)
        self._onsets = []
        self._releases = []

    def after_substep(self, physics, activation, sustain_activation) -> None:
        pressed = activation & ~self._prev_activation
        released = self._prev_activation & ~activation
        sustain_on = bool(sustain_activation[0] and not self._prev_sustain_activation[0])
        sustain_off = bool(self._prev_sustain_activation[0] and not sustain_activation[0])
        if not (pressed.any() or released.any() or sustain_on or sustain_off):
            self._midi_messages.append([])
            return
        time = float(physics.data.time) - float(physics.model.opt.timestep)
        events: List[midi_message.MidiMessage] = []
        for key in np.flatnonzero(pressed):
            omega = float(physics.data.qvel[self._key_dofs[key]])
            velocity = omega_to_velocity(omega)
            self._onsets.append(KeyEvent(int(key), time, omega, velocity))
            message = midi_message.NoteOn(
                note=midi_file.key_number_to_midi_number(int(key)),
                velocity=velocity,
                time=time,
            )
            events.append(message)
            if self._note_on_callback is not None:
                self._note_on_callback(message.note, message.velocity)
        for key in np.flatnonzero(released):
            self._releases.append(KeyEvent(int(key), time))
            message = midi_message.NoteOff(
                note=midi_file.key_number_to_midi_number(int(key)), time=time
            )
            events.append(message)
            if self._note_off_callback is not None:
                self._note_off_callback(message.note)
        if sustain_on:
            events.append(midi_message.SustainOn(time=time))
            if self._sustain_on_callback is not None:
                self._sustain_on_callback()
        if sustain_off:
            events.append(midi_message.SustainOff(time=time))
            if self._sustain_off_callback is not None:
                self._sustain_off_callback()
        self._midi_messages.append(events)
        self._prev_activation = activation.copy()
        self._prev_sustain_activation = sustain_activation.copy()

    def drain(self):
        """Returns (onsets, releases) sensed since the last drain and forgets them."""
        onsets, releases = self._onsets, self._releases
        self._onsets, self._releases = [], []
        return onsets, releases
