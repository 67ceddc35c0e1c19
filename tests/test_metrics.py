"""Every metric on small crafted MIDI pairs."""

import json
import subprocess
import sys

import numpy as np
import pretty_midi
import pytest
from sklearn.metrics import precision_recall_fscore_support

from cantabile_core import metrics


def midi(notes, cc=()):
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for pitch, start, end, velocity in notes:
        inst.notes.append(pretty_midi.Note(velocity=velocity, pitch=pitch, start=start, end=end))
    for number, value, time in cc:
        inst.control_changes.append(pretty_midi.ControlChange(number, value, time))
    pm.instruments.append(inst)
    return pm


REF = midi([(60, 0.0, 0.5, 60), (64, 0.5, 1.0, 80), (67, 1.0, 1.5, 100)])


def scores(ref, perf, tau=8):
    return metrics.score_midi(ref, perf, tau)


def test_identical_performance_is_perfect():
    s = scores(REF, REF)
    assert s["note_f1"] == 1.0 and s["onset_f1"] == 1.0 and s["velocity_f1"] == 1.0
    assert s["velocity_mae"] == 0.0
    assert s["mel_l2"] == pytest.approx(0.0, abs=1e-6)
    assert s["loudness_corr"] == pytest.approx(1.0)


def test_onset_and_velocity_metrics_hand_computed():
    # C4 exact, E4 10 too loud, G4 in the wrong control step (1.06 s is frame 21, score frame 20), one extra key.
    perf = midi([(60, 0.01, 0.5, 60), (64, 0.52, 1.0, 90), (67, 1.06, 1.5, 100), (72, 0.2, 0.4, 50)])
    s = scores(REF, perf, tau=8)
    # matched: C4 (err 0), E4 (err 10) -> onset P = 2/4, R = 2/3
    p, r = 2 / 4, 2 / 3
    assert s["onset_f1"] == pytest.approx(2 * p * r / (p + r))
    assert s["velocity_mae"] == pytest.approx(5.0)
    # within tau=8: only C4 -> P = 1/4, R = 1/3
    p, r = 1 / 4, 1 / 3
    assert s["velocity_f1"] == pytest.approx(2 * p * r / (p + r))
    # with tau=12 both matched onsets count
    s12 = scores(REF, perf, tau=12)
    p, r = 2 / 4, 2 / 3
    assert s12["velocity_f1"] == pytest.approx(2 * p * r / (p + r))


def test_onset_matching_is_one_to_one():
    ref = [(0, 39, 60)]
    perf = [(0, 39, 60), (0, 39, 61)]  # a bounce: two onsets of one key in one step
    out = metrics.onset_metrics(ref, perf)
    assert out["matched_onsets"] == 1
    assert out["onset_f1"] == pytest.approx(2 * 0.5 * 1 / 1.5)


def test_nothing_matched_gives_null_mae():
    perf = midi([(61, 0.0, 0.5, 60)])
    s = scores(REF, perf)
    assert s["velocity_mae"] is None and s["onset_f1"] == 0.0 and s["velocity_f1"] == 0.0


def test_note_f1_matches_robopianist_sklearn_formula():
    rng = np.random.default_rng(0)
    truth = rng.random((40, 88)) < 0.05
    pred = rng.random((40, 88)) < 0.05
    truth[3] = False
    pred[3] = False  # both empty frame -> 1
    truth[5] = False  # only predictions -> 0
    expected = np.mean([
        precision_recall_fscore_support(t.astype(float), p.astype(float), average="binary", zero_division=1)[2]
        for t, p in zip(truth, pred)
    ])
    assert metrics.frame_f1(truth, pred) == pytest.approx(expected)


def test_note_f1_from_midi_frames():
    # performance holds C4 only for its first half: frames 0-4 of 10; the other notes are right
    perf = midi([(60, 0.0, 0.25, 60), (64, 0.5, 1.0, 80), (67, 1.0, 1.5, 100)])
    # frames 0..4 right, 5..9 empty prediction vs one true key -> F1 0
    assert metrics.note_f1(metrics.notes_of(REF), metrics.notes_of(perf)) == pytest.approx(25 / 30)


def test_louder_performance_moves_audio_metrics():
    louder = midi([(60, 0.0, 0.5, 120), (64, 0.5, 1.0, 120), (67, 1.0, 1.5, 120)])
    softer = midi([(60, 0.0, 0.5, 62), (64, 0.5, 1.0, 78), (67, 1.0, 1.5, 98)])
    far, near = scores(REF, louder), scores(REF, softer)
    assert far["mel_l2"] > near["mel_l2"] > 0.0
    assert near["loudness_corr"] > 0.9


def test_tau_must_be_positive():
    with pytest.raises(ValueError, match="tau must be positive"):
        metrics.onset_metrics([], [], tau=0)


def test_score_metrics_cli_json(tmp_path):
    REF.write(str(tmp_path / "ref.mid"))
    midi([(60, 0.0, 0.5, 70)]).write(str(tmp_path / "perf.mid"))
    out = subprocess.run(
        [sys.executable, "-m", "cantabile_core.cli", "score-metrics", "--reference", str(tmp_path / "ref.mid"),
         "--performance", str(tmp_path / "perf.mid"), "--tau", "8", "--json"],
        capture_output=True, text=True, check=True,
    )
    data = json.loads(out.stdout)
    assert set(data) == {"note_f1", "onset_f1", "velocity_mae", "velocity_f1", "mel_l2", "loudness_corr"}
    assert data["velocity_mae"] == 10.0


def test_renders_are_audible_at_one_fixed_gain():
    """The loudest bundled reference (nocturne) peaks near -3 dBFS; every clip gets the
    same gain, so a quieter score renders quieter (absolute loudness is what the metrics
    compare) and a louder velocity renders louder."""
    from cantabile_core import audio, performance, songs
    from cantabile_core.env import CantabileEnv

    def peak_db(samples):
        return 20 * np.log10(np.abs(samples).max())

    peaks = {}
    for name in ("nocturne", "clair_de_lune"):
        env = CantabileEnv(songs.load(name))
        env.reset(seed=0)
        peaks[name] = peak_db(audio.render(performance.reference_midi(env.task.targets, [1.0])))
    assert -6.0 <= peaks["nocturne"] <= -1.0, peaks
    assert peaks["clair_de_lune"] < peaks["nocturne"] - 6, peaks  # written pp-p against f
    soft, loud = (peak_db(audio.render(midi([(60, 0.0, 0.5, v)]))) for v in (40, 100))
    assert loud > soft + 6
