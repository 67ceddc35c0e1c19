"""The shipped checkpoints load, and `cantabile eval` reproduces RESULTS.md exactly."""

import functools
import json
import math
from pathlib import Path

import pytest

from cantabile_core import checkpoints, evaluation, rehearsal, songs
from cantabile_core import constants as C
from conftest import embedded

pytestmark = pytest.mark.slow  # see pyproject.toml: `make test` leaves these out

ROOT = Path(__file__).resolve().parents[1]


def same(a, b):
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def test_every_shipped_checkpoint_is_in_results_and_loads():
    data = embedded()
    listed = {row["checkpoint"] for block in data["songs"].values() for row in block["rows"] if row["checkpoint"]}
    on_disk = {str(d.relative_to(ROOT)) for d in (ROOT / "checkpoints").glob("*/*") if checkpoints.is_checkpoint(d)}
    assert listed == on_disk
    for path in on_disk:
        checkpoints.load_checkpoint(ROOT / path)  # loads: a valid config and weights
        assert (ROOT / path / "policy.safetensors").stat().st_size < 10 * 2**20


@functools.lru_cache(maxsize=None)
def arithmetic_here() -> dict:
    return results_script().arithmetic()  # the probe rolls every trained policy out: once per module


def same_arithmetic(data) -> bool:
    """Whether this machine rolls a trained policy out as the one that wrote RESULTS.md did."""
    here = arithmetic_here()
    return all(data.get(key) == here[key] for key in here)


@pytest.mark.parametrize("song_name", sorted(embedded()["songs"]))
def test_eval_reproduces_results_exactly(song_name):
    """Every number, on a CPU like the one that wrote RESULTS.md; on another, the kinematic
    pianist's rows exactly (no torch in them) and a trained policy's Note F1 within 0.05
    (its matmuls round otherwise, and the rollout diverges from there)."""
    data = embedded()
    same_cpu = same_arithmetic(data)
    block = data["songs"][song_name]
    song = songs.load(song_name)
    # A rehearsal is the kinematic pianist too: no torch in its rollout either.
    rehearsals = {r["checkpoint"] for r in block["rows"] if r["method"] == rehearsal.METHOD}
    for expected in block["rows"]:
        if expected["checkpoint"] is None:  # the kinematic pianist: no checkpoint
            row = evaluation.evaluate_untrained(song, expected["policy"], expected["fingering"], taus=C.TAU_TABLE)
        else:
            row = evaluation.evaluate_one(song, ROOT / expected["checkpoint"], taus=C.TAU_TABLE)
            if not same_cpu and expected["checkpoint"] not in rehearsals:
                assert row["steps"] == expected["steps"] and row["train_steps"] == expected["train_steps"]
                assert abs(row["note_f1"] - expected["note_f1"]) <= 0.05, (expected["checkpoint"], row["note_f1"])
                continue
        for key in ("note_f1", "onset_f1", "velocity_mae", "velocity_f1", "mel_l2", "loudness_corr",
                    "executed_onsets", "matched_onsets", "steps", "train_steps"):
            assert same(row[key], expected[key]), (expected["checkpoint"], key, row[key], expected[key])
        for tau in C.TAU_TABLE:
            assert same(row[f"velocity_f1@{tau:g}"], expected[f"velocity_f1@{tau:g}"])
    for sweep in block["sweeps"]:  # three of the eleven levels (ends and middle), to keep the suite's time
        if sweep["checkpoint"] != "kinematic" and sweep["checkpoint"] not in rehearsals and not same_cpu:
            continue  # a trained policy's sweep: reproducible on the CPU that wrote it
        levels = [r["commanded"] for r in sweep["rows"]][::5]
        source = "kinematic" if sweep["checkpoint"] == "kinematic" else ROOT / sweep["checkpoint"]
        again = evaluation.intensity_sweep(song, source, levels)
        assert again["rows"] == [r for r in sweep["rows"] if r["commanded"] in levels]


def results_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("results_script", ROOT / "scripts" / "results.py")
    results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(results)
    return results


def test_results_md_is_exactly_what_the_script_renders_from_its_numbers():
    """No hand edits: every table and sentence is rendered from the embedded (and re-checked) numbers."""
    assert results_script().render(embedded()) == (ROOT / "RESULTS.md").read_text()


def test_fingering_curve_reproduces_from_the_shipped_metrics_log():
    results = results_script()
    for song_name, block in embedded()["songs"].items():
        if block.get("fingering"):
            ot_dir = ROOT / "checkpoints" / song_name / "e2e_ot"
            curve = results.fingering_curve(ot_dir)
            assert curve == block["fingering"]["curve"]
            # issue 5: the discovered-fingering reward rises over training (its own logged term)
            first, last = curve[0]["mean_per_step"], curve[-1]["mean_per_step"]
            assert last > first + 0.1, f"OT fingering reward per step {first:.3f} -> {last:.3f}"


def test_the_studio_defaults_come_from_the_embedded_numbers():
    """checkpoints/<song>/note_f1.json, which the studio picks its default policy by, is
    what the script derives from RESULTS.md's numbers."""
    for song, scores in results_script().note_f1_scores(embedded()).items():
        assert json.loads((ROOT / "checkpoints" / song / checkpoints.NOTE_F1_FILE).read_text()) == scores, song
