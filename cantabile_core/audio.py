"""Offline audio: MIDI through FluidSynth and a soundfont, at one fixed gain.

Every clip is rendered with the same synthesiser settings and **no per-clip
normalisation** (robopianist's synthesizer normalises each clip to its own peak, which
erases absolute loudness and makes loudness or mel comparisons meaningless). Reverb and
chorus are off so that the render is a function of the notes alone. The soundfont is
TimGM6mb, which ships inside the robopianist wheel.
"""

import io
import wave
from pathlib import Path
from typing import Optional

import numpy as np
import pretty_midi

from cantabile_core.files import atomic_write_bytes

SAMPLE_RATE = 22050  # Hz; the metrics' spectrograms are defined at this rate.
GAIN = 0.5  # FluidSynth master gain, fixed for every render (higher clips inside FluidSynth's 16 bits).
# A fixed level applied after FluidSynth, the same for every clip: the loudest bundled
# reference (nocturne, written up to velocity 78) then peaks near -3 dBFS, so an export is
# heard at a normal listening level. It cannot depend on the clip: the metrics compare
# absolute loudness (a pp excerpt such as clair_de_lune stays ~10 dB quieter, as written).
OUTPUT_GAIN = 12.0  # +21.6 dB
TAIL_SECONDS = 1.0  # release tail kept after the last event.
PIANO_PRESET = 0  # bank 0, preset 0: the soundfont's acoustic grand piano.


def soundfont_path() -> Path:
    import robopianist

    return Path(robopianist.SF2_PATH)


def render(pm: pretty_midi.PrettyMIDI, sample_rate: int = SAMPLE_RATE, sf2: Optional[Path] = None) -> np.ndarray:
    """Renders a PrettyMIDI to mono float32 in [-1, 1] at a fixed gain."""
    import fluidsynth

    events = []  # (time, order, kind, a, b): note-offs before note-ons at equal times
    for instrument in pm.instruments:
        for note in instrument.notes:
            events.append((note.start, 1, "on", note.pitch, note.velocity))
            events.append((note.end, 0, "off", note.pitch, 0))
        for cc in instrument.control_changes:
            events.append((cc.time, 0, "cc", cc.number, cc.value))
    events.sort(key=lambda e: (e[0], e[1]))
    synth = fluidsynth.Synth(gain=GAIN, samplerate=float(sample_rate))
    try:
        synth.setting("synth.reverb.active", 0)
        synth.setting("synth.chorus.active", 0)
        sfid = synth.sfload(str(sf2 or soundfont_path()))
        if sfid < 0:
            raise RuntimeError(f"FluidSynth could not load the soundfont {sf2 or soundfont_path()}")
        synth.program_select(0, sfid, 0, PIANO_PRESET)
        chunks = []
        rendered = 0
        for time, _, kind, a, b in events:
            target = int(round(time * sample_rate))
            if target > rendered:
                chunks.append(synth.get_samples(target - rendered))
                rendered = target
            if kind == "on":
                synth.noteon(0, a, b)
            elif kind == "off":
                synth.noteoff(0, a)
            else:
                synth.cc(0, a, b)
        tail = int(TAIL_SECONDS * sample_rate)
        chunks.append(synth.get_samples(tail))
    finally:
        synth.delete()
    stereo = np.concatenate(chunks).astype(np.float32) * (OUTPUT_GAIN / 32768.0)
    return stereo.reshape(-1, 2).mean(axis=1)



def wav_bytes(samples: np.ndarray, sample_rate: int = SAMPLE_RATE) -> bytes:
    pcm = (np.clip(samples, -1.0, 1.0) * 32767.0).astype("<i2")
    buffer = io.BytesIO()
    with wave.open(buffer, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sample_rate)
        w.writeframes(pcm.tobytes())
    return buffer.getvalue()


def write_wav(samples: np.ndarray, path: Path, sample_rate: int = SAMPLE_RATE) -> None:
    atomic_write_bytes(path, wav_bytes(samples, sample_rate))
