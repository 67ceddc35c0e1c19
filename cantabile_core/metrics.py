"""Metrics that count loudness and timing together, usable on any pair of MIDI files.

Onsets are discretised to the 20 Hz control grid: frame = floor(t * 20).

* Note F1 - RoboPianist's key-press F1: per-frame binary precision/recall/F1 of which
  keys are down (zero_division = 1, as its evaluation wrapper calls scikit-learn),
  averaged over the reference's frames.
* Onset F1 - an executed onset is a true positive when a score onset of the same key
  falls in the same control step; matching is one-to-one.
* Velocity MAE - mean |realised - target| over matched onsets (None if none matched).
* Velocity F1 at tau - a true positive is a matched onset with |realised - target| <= tau;
  precision over all executed onsets, recall over all score onsets.
* Mel-L2 - both files rendered by `audio.render` (same synthesiser, soundfont and fixed
  gain, no normalisation); log-mel spectrograms at 22,050 Hz, n_fft 2048 (93 ms
  window), hop 512 (23 ms), 128 mel bands (Slaney, 0 - 11,025 Hz), power in dB
  10 log10(max(S, 1e-10)) against a fixed reference of 1.0 and floored at -100 dB; the
  shorter is padded with silence; Mel-L2 = mean over frames of the Euclidean distance
  between the two frames' dB vectors.
* Loudness correlation - Pearson correlation of frame-wise RMS loudness in dB
  (frame 2048, hop 512, floor -100 dB) of the two renders (None if either is constant).

For empty sets: precision is 1 when nothing was executed and nothing was expected,
else 0 with nothing executed; recall likewise; F1 = 0 when precision + recall = 0.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import pretty_midi

from cantabile_core import audio, constants as C

N_FFT = 2048
HOP = 512
N_MELS = 128
DB_FLOOR = -100.0


class MidiError(ValueError):
    """An input file that is not a usable MIDI file."""


@dataclass(frozen=True)
class NoteEvent:
    key: int  # 0..87
    start: float
    end: float
    velocity: int


def frame_of(time: float, fps: float = C.FRAMES_PER_SECOND) -> int:
    return int(np.floor(time * fps + C.ONSET_FRAME_EPSILON))


def notes_of(pm: pretty_midi.PrettyMIDI) -> List[NoteEvent]:
    notes = []
    for instrument in pm.instruments:
        if instrument.is_drum:
            continue
        for n in instrument.notes:
            if C.MIN_MIDI_PITCH <= n.pitch <= C.MAX_MIDI_PITCH:
                notes.append(NoteEvent(n.pitch - C.MIN_MIDI_PITCH, n.start, n.end, n.velocity))
    notes.sort(key=lambda n: (n.start, n.key))
    return notes


def load_midi(path: Path, require_notes: bool = True) -> pretty_midi.PrettyMIDI:
    """Loads a MIDI file for the metrics, with clear errors. A reference must hold notes;
    a performance may be silent (a policy that presses nothing)."""
    path = Path(path)
    if not path.is_file():
        raise MidiError(f"cannot read {path}: no such file")
    with open(path, "rb") as f:
        if f.read(4) != b"MThd":
            raise MidiError(f"{path} is not a MIDI file (no 'MThd' header)")
    try:
        pm = pretty_midi.PrettyMIDI(str(path))
    except Exception as error:  # mido raises several types on corrupt files
        raise MidiError(f"{path} is not a readable MIDI file: {error}") from None
    if require_notes and not notes_of(pm):
        raise MidiError(f"{path} contains no notes on the 88 piano keys")
    return pm


# --- Onset matching ------------------------------------------------------------------


def _precision_recall_f1(tp: int, n_pred: int, n_true: int) -> Tuple[float, float, float]:
    precision = tp / n_pred if n_pred else (1.0 if n_true == 0 else 0.0)
    recall = tp / n_true if n_true else (1.0 if n_pred == 0 else 0.0)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f1


def match_onsets(
    reference: Sequence[Tuple[int, int, int]], performance: Sequence[Tuple[int, int, int]]
) -> List[Tuple[int, int]]:
    """One-to-one matching of (frame, key, velocity) onsets on the same key and frame.

    Returns (target velocity, realised velocity) for each matched pair; within one
    (frame, key) cell, onsets pair in order.
    """
    cells: Dict[Tuple[int, int], List[int]] = {}
    for frame, key, velocity in reference:
        cells.setdefault((frame, key), []).append(velocity)
    pairs = []
    for frame, key, velocity in performance:
        waiting = cells.get((frame, key))
        if waiting:
            pairs.append((waiting.pop(0), velocity))
    return pairs


def onset_metrics(reference, performance, tau: float = C.VELOCITY_F1_TOLERANCE) -> Dict[str, Optional[float]]:
    """Onset F1, Velocity MAE and Velocity F1 from (frame, key, velocity) lists."""
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    pairs = match_onsets(reference, performance)
    errors = np.array([abs(v - g) for g, v in pairs], dtype=np.float64)
    _, _, onset_f1 = _precision_recall_f1(len(pairs), len(performance), len(reference))
    within = int(np.sum(errors <= tau)) if len(errors) else 0
    _, _, velocity_f1 = _precision_recall_f1(within, len(performance), len(reference))
    return {
        "onset_f1": onset_f1,
        "velocity_mae": float(errors.mean()) if len(errors) else None,
        "velocity_f1": velocity_f1,
        "matched_onsets": len(pairs),
        "executed_onsets": len(performance),
        "score_onsets": len(reference),
    }


def onsets_of(notes: Sequence[NoteEvent]) -> List[Tuple[int, int, int]]:
    return [(frame_of(n.start), n.key, n.velocity) for n in notes]


# --- Note F1 -------------------------------------------------------------------------


def frame_f1_of(truth: np.ndarray, pred: np.ndarray) -> float:
    """One frame's binary F1 over the 88 keys (1 when no key is due and none is down)."""
    truth, pred = np.asarray(truth, bool), np.asarray(pred, bool)
    tp = int(np.sum(truth & pred))
    errors = int(np.sum(truth ^ pred))
    return 2 * tp / (2 * tp + errors) if 2 * tp + errors > 0 else 1.0


def frame_f1(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """RoboPianist's key-press F1: mean over frames of binary F1 (zero_division = 1)."""
    f1s = [frame_f1_of(truth, pred) for truth, pred in zip(np.asarray(y_true, bool), np.asarray(y_pred, bool))]
    return float(np.mean(f1s)) if f1s else 0.0


def key_roll(notes: Sequence[NoteEvent], frames: int) -> np.ndarray:
    """(frames, 88) bool: frames [floor(start*fps), ceil(end*fps)) of each note, at least one."""
    roll = np.zeros((frames, C.NUM_KEYS), dtype=bool)
    for n in notes:
        start = frame_of(n.start)
        end = max(start + 1, int(np.ceil(n.end * C.FRAMES_PER_SECOND - C.ONSET_FRAME_EPSILON)))
        roll[start:end, n.key] = True
    return roll


def note_f1(reference: Sequence[NoteEvent], performance: Sequence[NoteEvent]) -> float:
    frames = max((int(np.ceil(n.end * C.FRAMES_PER_SECOND - C.ONSET_FRAME_EPSILON)) for n in reference), default=0)
    return frame_f1(key_roll(reference, frames), key_roll(performance, frames))


# --- Audio metrics -------------------------------------------------------------------


def _mel_db(samples: np.ndarray, sample_rate: int) -> np.ndarray:
    import librosa

    power = librosa.feature.melspectrogram(
        y=samples.astype(np.float32), sr=sample_rate, n_fft=N_FFT, hop_length=HOP, n_mels=N_MELS, power=2.0
    )
    return np.maximum(10.0 * np.log10(np.maximum(power, 1e-10)), DB_FLOOR).T


def _rms_db(samples: np.ndarray) -> np.ndarray:
    import librosa

    rms = librosa.feature.rms(y=samples.astype(np.float32), frame_length=N_FFT, hop_length=HOP)[0]
    return np.maximum(20.0 * np.log10(np.maximum(rms, 1e-10)), DB_FLOOR)


def _pad(a: np.ndarray, b: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    n = max(len(a), len(b))
    return np.pad(a, (0, n - len(a))), np.pad(b, (0, n - len(b)))


def audio_metrics(reference_audio: np.ndarray, performance_audio: np.ndarray, sample_rate: int) -> Dict[str, Optional[float]]:
    """Mel-L2 and loudness correlation. Computed on one BLAS thread: the mel projection is a
    matrix product whose rounding depends on how many threads share it (twinkle's Mel-L2
    moved in its seventh digit under OMP_NUM_THREADS=1), and RESULTS.md is checked exactly."""
    from threadpoolctl import threadpool_limits

    ref, perf = _pad(reference_audio, performance_audio)
    with threadpool_limits(limits=1, user_api="blas"):
        mel_ref, mel_perf = _mel_db(ref, sample_rate), _mel_db(perf, sample_rate)
        mel_l2 = float(np.mean(np.linalg.norm(mel_ref - mel_perf, axis=1)))
        loud_ref, loud_perf = _rms_db(ref), _rms_db(perf)
    if np.std(loud_ref) == 0 or np.std(loud_perf) == 0:
        corr = None
    else:
        corr = float(np.corrcoef(loud_ref, loud_perf)[0, 1])
    return {"mel_l2": mel_l2, "loudness_corr": corr}


# --- All six -------------------------------------------------------------------------


METRIC_KEYS = ("note_f1", "onset_f1", "velocity_mae", "velocity_f1", "mel_l2", "loudness_corr")


def score_midi(
    reference: pretty_midi.PrettyMIDI,
    performance: pretty_midi.PrettyMIDI,
    tau: float = C.VELOCITY_F1_TOLERANCE,
    reference_audio: Optional[np.ndarray] = None,
    performance_audio: Optional[np.ndarray] = None,
) -> Dict[str, Optional[float]]:
    """All six metrics (plus onset counts) for a reference and a performance MIDI."""
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    ref_notes, perf_notes = notes_of(reference), notes_of(performance)
    result = {"note_f1": note_f1(ref_notes, perf_notes)}
    result.update(onset_metrics(onsets_of(ref_notes), onsets_of(perf_notes), tau))
    if reference_audio is None:
        reference_audio = audio.render(reference)
    if performance_audio is None:
        performance_audio = audio.render(performance)
    result.update(audio_metrics(reference_audio, performance_audio, audio.SAMPLE_RATE))
    return result
