"""The `cantabile` command line: rollout outputs, and clear errors (exit 2) for bad input."""

import json
import subprocess
import sys
import wave

import pytest

from cantabile_core import metrics


def cantabile(*args, check=False):
    return subprocess.run([sys.executable, "-m", "cantabile_core.cli", *map(str, args)], capture_output=True, text=True, check=check)


@pytest.fixture(scope="module")
def rollout_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("rollout")
    cantabile("rollout", "--song", "twinkle", "--policy", "random", "--seed", "1", "--out", out, check=True)
    return out


def test_rollout_writes_every_file(rollout_dir):
    for name in ("performance.mid", "reference.mid", "performance.wav", "reference.wav", "metrics.json"):
        assert (rollout_dir / name).stat().st_size > 0, name
    with wave.open(str(rollout_dir / "performance.wav")) as w:
        assert w.getnframes() > w.getframerate() * 5  # twinkle plays ~8 s
    data = json.loads((rollout_dir / "metrics.json").read_text())
    assert data["steps"] == 158 and data["score_onsets"] == 34 and data["executed_onsets"] > 0


def test_rollout_metrics_equal_score_metrics_on_its_own_files(rollout_dir):
    data = json.loads((rollout_dir / "metrics.json").read_text())
    out = cantabile("score-metrics", "--reference", rollout_dir / "reference.mid",
                    "--performance", rollout_dir / "performance.mid", "--json", check=True)
    scored = json.loads(out.stdout)
    for key in ("onset_f1", "velocity_mae", "velocity_f1", "mel_l2", "loudness_corr"):
        assert scored[key] == pytest.approx(data[key], rel=1e-9, abs=1e-12), key


def test_performance_velocities_are_realised_not_127(rollout_dir):
    pm = metrics.load_midi(rollout_dir / "performance.mid")
    velocities = {n.velocity for n in metrics.notes_of(pm)}
    assert len(velocities) > 3 and velocities != {127}
    ref = metrics.load_midi(rollout_dir / "reference.mid")
    assert max(n.velocity for n in metrics.notes_of(ref)) <= 127


def test_rollout_is_deterministic(tmp_path, rollout_dir):
    cantabile("rollout", "--song", "twinkle", "--policy", "random", "--seed", "1", "--out", tmp_path, check=True)
    assert (tmp_path / "performance.mid").read_bytes() == (rollout_dir / "performance.mid").read_bytes()


def test_unknown_song_lists_the_known_ones(tmp_path):
    r = cantabile("rollout", "--song", "moonlight", "--out", tmp_path)
    assert r.returncode == 2
    assert "unknown song 'moonlight'" in r.stderr and "clair_de_lune" in r.stderr and "nocturne" in r.stderr


def test_non_midi_file(tmp_path):
    bad = tmp_path / "notes.mid"
    bad.write_text("this is not midi")
    r = cantabile("rollout", "--song", bad, "--out", tmp_path / "o")
    assert r.returncode == 2 and "not a MIDI file" in r.stderr
    r = cantabile("score-metrics", "--reference", bad, "--performance", bad)
    assert r.returncode == 2 and "not a MIDI file" in r.stderr


def test_unreadable_and_missing_files(tmp_path):
    r = cantabile("score-metrics", "--reference", tmp_path / "missing.mid", "--performance", tmp_path / "missing.mid")
    assert r.returncode == 2 and "no such file" in r.stderr
    r = cantabile("rollout", "--song", tmp_path / "missing.mid", "--out", tmp_path / "o")
    assert r.returncode == 2 and "no such file" in r.stderr


def test_midi_without_notes(tmp_path):
    import pretty_midi

    empty = tmp_path / "empty.mid"
    pm = pretty_midi.PrettyMIDI()
    pm.instruments.append(pretty_midi.Instrument(0))
    pm.write(str(empty))
    r = cantabile("rollout", "--song", empty, "--out", tmp_path / "o")
    assert r.returncode == 2 and "no notes" in r.stderr
    r = cantabile("score-metrics", "--reference", empty, "--performance", empty)
    assert r.returncode == 2 and "no notes" in r.stderr


def test_tau_must_be_positive(rollout_dir):
    for tau in ("0", "-3", "abc"):
        r = cantabile("score-metrics", "--reference", rollout_dir / "reference.mid",
                      "--performance", rollout_dir / "performance.mid", "--tau", tau)
        assert r.returncode == 2 and "tau" in r.stderr


def test_midi_without_fingering_says_so(tmp_path):
    import pretty_midi

    path = tmp_path / "melody.mid"
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    inst.notes += [pretty_midi.Note(velocity=70, pitch=60 + i, start=0.25 * i, end=0.25 * i + 0.2) for i in range(4)]
    pm.instruments.append(inst)
    pm.write(str(path))
    r = cantabile("rollout", "--song", path, "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    assert "fingering reward is disabled" in r.stderr and "optimal transport" in r.stderr


def _midi(path, notes):
    import pretty_midi

    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    inst.notes += [pretty_midi.Note(velocity=70, pitch=p, start=s, end=e) for p, s, e in notes]
    pm.instruments.append(inst)
    pm.write(str(path))
    return path


def test_midi_with_more_keys_at_once_than_fingers(tmp_path):
    """Refused on loading, with where and how many, instead of failing mid-episode."""
    chord = _midi(tmp_path / "chord11.mid", [(60, 0.0, 0.4)] + [(48 + 2 * i, 0.5, 1.0) for i in range(11)])
    r = cantabile("rollout", "--song", chord, "--out", tmp_path / "o")
    assert r.returncode == 2, r.stderr
    assert "needs 11 keys down at once at 0.50 s; two hands play at most 10" in r.stderr and "Traceback" not in r.stderr
    ten = _midi(tmp_path / "chord10.mid", [(48 + 2 * i, 0.0, 0.3) for i in range(10)])
    assert cantabile("rollout", "--song", ten, "--out", tmp_path / "o10").returncode == 0


def test_an_imported_file_prints_its_song_info(tmp_path):
    path = _midi(tmp_path / "melody.mid", [(60 + i, 0.25 * i, 0.25 * i + 0.2) for i in range(4)])
    r = cantabile("rollout", "--song", path, "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("name "))
    header, row = lines[at : at + 2]
    assert header.split()[:4] == ["name", "duration_s", "notes", "vel_mean"]
    assert row.split()[:6] == ["melody", "0.95", "4", "70.0", "0.0", "no"]
    bundled = cantabile("rollout", "--song", "twinkle", "--out", tmp_path / "t")
    assert "duration_s" not in bundled.stderr  # only imported files, not a bundled name


def test_eval_of_a_labelled_policy_on_a_song_without_labels(tmp_path):
    melody = _midi(tmp_path / "melody.mid", [(60 + i, 0.25 * i, 0.25 * i + 0.2) for i in range(4)])
    r = cantabile("eval", "--song", melody, "--checkpoints", "checkpoints/nocturne/e2e")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "checkpoints/nocturne/e2e cannot play melody" in r.stderr and "carries no fingering" in r.stderr


def test_intensity_sweep_of_the_kinematic_pianist_is_the_one_results_reports():
    from conftest import embedded

    expected = next(s for s in embedded()["songs"]["twinkle"]["sweeps"] if s["checkpoint"] == "kinematic")
    out = cantabile("intensity-sweep", "--song", "twinkle", "--policy", "kinematic", "--json", check=True)
    sweep = json.loads(out.stdout)
    assert sweep["rows"] == expected["rows"] and sweep["slope"] == expected["slope"]


def test_intensity_sweep_takes_a_checkpoint_or_a_policy_not_both(tmp_path):
    both = cantabile("intensity-sweep", "--song", "twinkle", "--policy", "kinematic", "--checkpoint", tmp_path)
    assert both.returncode == 2 and "not allowed with argument" in both.stderr
    neither = cantabile("intensity-sweep", "--song", "twinkle")
    assert neither.returncode == 2 and "one of the arguments --checkpoint --policy is required" in neither.stderr
