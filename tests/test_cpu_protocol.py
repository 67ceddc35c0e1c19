"""The protocol runner's plan: which runs, in which order, with which arguments."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from cantabile_core import checkpoints, cli, protocols
from cantabile_core.rl import train

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("cpu_protocol", ROOT / "scripts" / "cpu_protocol.py")
cpu_protocol = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cpu_protocol)


def test_protocol_covers_every_shipped_method_and_commands_parse(tmp_path):
    runs = cpu_protocol.protocol()
    assert {r.key for r in runs} == {
        *(f"{song}/{m}" for song in ("nocturne", "clair_de_lune") for m in ("robopianist", "e2e", "residual_e2e", "residual_rp")),
        "nocturne/e2e_ot", "clair_de_lune/e2e_ir",
    }
    parser = cli.build_parser()
    for run in runs:
        cmd = cpu_protocol.command(run, tmp_path)
        args = parser.parse_args(cmd[cmd.index("train"):])
        assert args.protocol == "cpu" and args.seed == 0 and args.out == tmp_path / run.song / run.name
        if run.name.startswith("residual"):
            assert args.method == "residual" and Path(args.base) == tmp_path / run.song / run.base / "base"
        # the trainer accepts it (the budget comes from the protocol)
        config = train.TrainConfig(song=args.song, method=args.method, out=args.out, base=args.base,
                                   hide_fingering=args.hide_fingering,
                                   intensity_randomization=args.intensity_randomization)
        assert config.steps == protocols.PROTOCOLS["cpu"]["residual" if run.base else "baseline"]
    keys = [r.key for r in runs]
    for run in runs:  # a residual comes after the run that makes its base
        if run.base:
            assert keys.index(f"{run.song}/{run.base}") < keys.index(run.key)


def test_ready_and_finished(tmp_path):
    residual = next(r for r in cpu_protocol.protocol() if r.key == "nocturne/residual_e2e")
    assert not cpu_protocol.ready(residual, tmp_path)
    base = tmp_path / "nocturne" / "e2e" / "base"
    base.mkdir(parents=True)
    (base / "config.json").write_text("{}")
    assert cpu_protocol.ready(residual, tmp_path)
    out = tmp_path / "nocturne" / "e2e"
    assert not cpu_protocol.finished(out)
    (out / "config.json").write_text(json.dumps({"steps": 275_000, "budget_steps": 275_000}))
    assert not cpu_protocol.finished(out)  # a config without its weights is no checkpoint
    weights = {"actor.w": torch.zeros(1)}
    checkpoints.save_checkpoint(out, {"steps": 150_000, "budget_steps": 275_000}, weights)
    assert not cpu_protocol.finished(out)
    checkpoints.save_checkpoint(out, {"steps": 275_000, "budget_steps": 275_000}, weights)
    assert cpu_protocol.finished(out)


def test_a_chosen_subset_runs_in_the_order_given():
    keys = ["nocturne/robopianist", "nocturne/residual_e2e", "nocturne/e2e"]
    assert [r.key for r in cpu_protocol.plan(keys=keys)] == keys
    assert [r.key for r in cpu_protocol.plan("nocturne")] == [r.key for r in cpu_protocol.protocol() if r.song == "nocturne"]
    with pytest.raises(ValueError, match=r"unknown run\(s\) nocturne/bogus; valid: nocturne/robopianist"):
        cpu_protocol.plan(keys=["nocturne/e2e", "nocturne/bogus"])
    with pytest.raises(ValueError, match="listed twice"):
        cpu_protocol.plan(keys=["nocturne/e2e", "nocturne/e2e"])
    with pytest.raises(ValueError, match=r"unknown run\(s\) nocturne/e2e"):  # not a run of --song
        cpu_protocol.plan("clair_de_lune", ["nocturne/e2e"])


def test_status_reads_each_runs_progress_from_its_files(tmp_path):
    import os
    import time

    def write_run(key, saved, budget, logged, sps, age_s):
        out = tmp_path / key
        out.mkdir(parents=True)
        (out / "config.json").write_text(json.dumps({"steps": saved, "budget_steps": budget}))
        rows = [{"step": s, "episode_return": 1.0, "sps": sps} for s in range(5_000, logged + 1, 5_000)]
        (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        stamp = time.time() - age_s
        os.utime(out / "metrics.jsonl", (stamp, stamp))

    write_run("nocturne/robopianist", 275_000, 275_000, 275_000, 20.0, 3600)
    (tmp_path / "nocturne/robopianist/base").mkdir()
    (tmp_path / "nocturne/robopianist/base/config.json").write_text("{}")
    write_run("nocturne/e2e", 100_000, 275_000, 110_000, 18.0, 5)  # live: counted from its log
    write_run("nocturne/e2e_ot", 50_000, 275_000, 60_000, 17.0, 3600)  # stopped: resumes from 50k
    runs = cpu_protocol.plan(keys=["nocturne/robopianist", "nocturne/e2e", "nocturne/e2e_ot",
                                   "nocturne/residual_e2e", "nocturne/residual_rp"])
    states = {r.key: cpu_protocol.progress(r, tmp_path)["state"] for r in runs}
    assert states == {
        "nocturne/robopianist": "finished",
        "nocturne/e2e": "training",
        "nocturne/e2e_ot": "stopped (resumes from its saved step)",
        "nocturne/residual_e2e": "waits for e2e's base",
        "nocturne/residual_rp": "not started",
    }
    text = cpu_protocol.status(runs, tmp_path, slots=2)
    left = (275_000 - 110_000) + (275_000 - 50_000) + 75_000 + 75_000
    assert f"{left:,} steps left" in text
    assert f"about {left / (18.0 * 2) / 3600:.1f} h at 18.0 steps/s per run, 2 at a time" in text
