"""Sweeps for real at toy scale: the compute-matched plan, both backends, kill and re-run, the report."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pretty_midi
import pytest

from cantabile_core import checkpoints, sweep

pytestmark = pytest.mark.slow  # see pyproject.toml: `make test` leaves these out

STEPS, WARMUP = 88, 20
BASE_STEPS = round(STEPS * 8 / 11)  # 64: the baseline snapshots its base at 8/11
RESIDUAL_STEPS = STEPS - BASE_STEPS  # 24: a residual trains the rest


@pytest.fixture(scope="module")
def two_songs(tmp_path_factory):
    path = tmp_path_factory.mktemp("songs") / "etude.mid"
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for i, (pitch, velocity) in enumerate([(60, 40), (64, 80), (67, 60), (72, 100), (67, 50), (64, 90)]):
        inst.notes.append(pretty_midi.Note(velocity=velocity, pitch=pitch, start=0.4 * i, end=0.4 * i + 0.3))
    pm.instruments.append(inst)
    pm.write(str(path))
    return ["twinkle", str(path)]


def test_plan_is_compute_matched_with_explicit_dependencies():
    runs = {r.id: r for r in sweep.plan(["nocturne"], ["residual_e2e", "robopianist"], 1, "cpu")}
    assert runs["nocturne/residual_e2e/seed0"].depends_on == "nocturne/e2e/seed0"
    assert runs["nocturne/e2e/seed0"].requested is False  # added only for its base
    assert runs["nocturne/robopianist/seed0"].steps == 275_000
    assert runs["nocturne/residual_e2e/seed0"].steps == 75_000  # 200k base + 75k = 275k
    paper = {r.id: r for r in sweep.plan(["nocturne"], list(sweep.METHODS), 2, "paper")}
    assert len(paper) == 8 and paper["nocturne/residual_rp/seed1"].steps == 3_000_000
    with pytest.raises(sweep.SweepError, match="valid"):
        sweep.plan(["nocturne"], ["ppo"], 1)


def sweep_cmd(songs, out, backend="local"):
    return [sys.executable, "-m", "cantabile_core.cli", "sweep", "--songs", *songs, "--seeds", "1", "--steps", str(STEPS),
            "--warmup", str(WARMUP), "--backend", backend, "--out", str(out)] + (["--cpus-per-run", "1"] if backend == "ray" else [])


def finished(out):
    return sorted(str(p.relative_to(out)) for p in Path(out).glob("runs/*/*/seed0") if checkpoints.is_checkpoint(p)
                  and checkpoints.load_checkpoint(p).config["steps"] >= RESIDUAL_STEPS)


@pytest.fixture(scope="module")
def local_sweep(two_songs, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep-local")
    r = subprocess.run(sweep_cmd(two_songs, out), capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, r.stdout


def test_local_sweep_runs_the_plan_and_reports(local_sweep):
    out, stdout = local_sweep
    assert "[sweep] 8/8 done" in stdout
    assert len(finished(out)) == 8
    base = checkpoints.load_checkpoint(out / "runs/twinkle/e2e/seed0/base").config
    assert base["steps"] == BASE_STEPS
    res = checkpoints.load_checkpoint(out / "runs/etude/residual_e2e/seed0").config
    assert res["residual"]["base"]["path"].endswith("runs/etude/e2e/seed0/base")
    r = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "report", str(out), "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    tables = json.loads(r.stdout)
    assert [e["method"] for e in tables["main"]] == list(sweep.METHODS)
    assert tables["songs"] == ["etude", "twinkle"] and len(tables["per_song"]) == 8
    assert all(set(e) >= {"tau_4", "tau_8", "tau_12", "tau_15"} for e in tables["tau"])
    assert (out / "velocity_f1_per_song.png").read_bytes()[:4] == b"\x89PNG"
    text = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "report", str(out)], capture_output=True, text=True, timeout=600).stdout
    csv = text.split("Per-song rows (CSV):\n", 1)[1].split("\n\n", 1)[0].splitlines()
    assert csv[0].startswith("song,method,note_f1") and len(csv) == 9


def test_ray_backend_produces_the_same_checkpoints(local_sweep, two_songs, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "sweep-ray"
    # no --address: the sweep starts a real local Ray instance; one song (the short uploaded
    # one), its four methods and the residuals' dependencies on their bases, to keep the suite's time
    r = subprocess.run(sweep_cmd(two_songs[1:], out, "ray"), capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert finished(out) == [run for run in finished(local_sweep[0]) if run.startswith("runs/etude/")]
    assert len(finished(out)) == 4


def test_killed_sweep_resumes_without_redoing_finished_runs(two_songs, tmp_path):
    out = tmp_path / "sweep-kill"
    proc = subprocess.Popen(sweep_cmd(two_songs[1:], out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 900
    while time.time() < deadline and len(finished(out)) < 1:
        time.sleep(1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = finished(out)
    assert done_before, "the first run should finish before the kill"
    stamps = {d: (out / d / "policy.safetensors").stat().st_mtime_ns for d in done_before}
    r = subprocess.run(sweep_cmd(two_songs[1:], out), capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stdout[-3000:]
    assert len(finished(out)) == 4
    assert all((out / d / "policy.safetensors").stat().st_mtime_ns == stamps[d] for d in done_before)
