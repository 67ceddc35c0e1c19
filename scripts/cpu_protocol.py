"""Trains the whole cpu protocol behind RESULTS.md, a few runs at a time, and keeps going.

Every run is a plain `cantabile train ... --protocol cpu --seed 0 --out RUNS/<song>/<name>`,
so each one resumes from its own saved state and a finished one is skipped. A residual
starts as soon as its base snapshot (`<base run>/base`, written at 8/11 of the baseline)
exists. Runs are taken in the order below; a run that fails is retried twice, then left.
SIGTERM or Ctrl-C stops the runs cleanly (each saves its state) and then this script.

    python scripts/cpu_protocol.py --runs-dir ~/cantabile-runs [--slots 2] [--song nocturne]
        [--runs nocturne/robopianist nocturne/residual_e2e ...]   # only these, in this order
    python scripts/cpu_protocol.py --runs-dir ~/cantabile-runs --status   # where each run stands

Ship a finished run with `python scripts/ship_checkpoint.py RUNS/<song>/<name> <name>`.
"""

import argparse
import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

from cantabile_core import checkpoints, launch
from cantabile_core.protocols import PROTOCOLS
from cantabile_core.rl.hardware import core_share

RETRIES = launch.MAX_ATTEMPTS - 1
LIVE_S = 180  # a training run appends an episode row every 30-45 s at cpu-protocol speed


@dataclass(frozen=True)
class Run:
    song: str
    name: str
    method: str
    extra: tuple = ()  # further `cantabile train` arguments
    base: Optional[str] = None  # name of the baseline run whose base snapshot this residual needs

    @property
    def key(self) -> str:
        return f"{self.song}/{self.name}"


def protocol() -> List[Run]:
    def methods(song: str) -> List[Run]:
        return [
            Run(song, "robopianist", "robopianist"),
            Run(song, "e2e", "e2e"),
            Run(song, "residual_e2e", "residual", base="e2e"),
            Run(song, "residual_rp", "residual", base="robopianist"),
        ]

    return [
        *methods("nocturne"),
        Run("nocturne", "e2e_ot", "e2e", ("--hide-fingering",)),
        Run("clair_de_lune", "e2e_ir", "e2e", ("--intensity-randomization",)),  # a policy trained with c drawn per episode
        *methods("clair_de_lune"),
    ]


def plan(song: Optional[str] = None, keys: Optional[List[str]] = None) -> List[Run]:
    """The runs to take, in order: the protocol's (one song's, with `song`), or just `keys`
    in the order given (to bring forward the runs a comparison needs first)."""
    runs = [r for r in protocol() if song in (None, r.song)]
    if not keys:
        return runs
    by_key = {r.key: r for r in runs}
    unknown = [k for k in keys if k not in by_key]
    if unknown:
        raise ValueError(f"unknown run(s) {', '.join(unknown)}; valid: {', '.join(by_key)}")
    if len(set(keys)) != len(keys):
        raise ValueError(f"a run is listed twice in {' '.join(keys)}")
    return [by_key[k] for k in keys]


def finished(out: Path) -> bool:
    return launch.finished(out)


def command(run: Run, runs_dir: Path, threads: int = 1) -> List[str]:
    """The run's `cantabile train` command; `threads` is its learner's share of the cores."""
    return launch.train_command(run.song, run.method, runs_dir / run.key, protocol="cpu", seed=0, threads=threads,
                                base=runs_dir / run.song / run.base / "base" if run.base else None, extra=run.extra)


def ready(run: Run, runs_dir: Path) -> bool:
    return run.base is None or (runs_dir / run.song / run.base / "base" / "config.json").exists()


def progress(run: Run, runs_dir: Path) -> Dict:
    """Where one run stands, from its own files: steps saved (what a resume starts from),
    steps logged (the live count; the log is cut back to the saved step on resume), budget,
    recent steps/s, and a state word ("training" while its log was written in the last
    LIVE_S seconds)."""
    out = runs_dir / run.key
    budget = PROTOCOLS["cpu"]["residual" if run.base else "baseline"]
    saved = 0
    if (out / "config.json").exists():
        config = json.loads((out / "config.json").read_text())
        saved, budget = config["steps"], config["budget_steps"]
    rows = checkpoints.read_metrics(out)
    logged = max((r.get("step", 0) for r in rows), default=0)
    rates = [r["sps"] for r in rows if r.get("sps")][-5:]
    sps = sum(rates) / len(rates) if rates else None
    if saved >= budget:
        state = "finished"
    elif not ready(run, runs_dir):
        state = f"waits for {run.base}'s base"
    elif rows and time.time() - (out / checkpoints.METRICS).stat().st_mtime < LIVE_S:
        state = "training"
    elif rows:
        state = "stopped (resumes from its saved step)"
    else:
        state = "not started"
    done = max(logged, saved) if state == "training" else saved
    return {"run": run.key, "state": state, "saved": saved, "logged": logged, "done": done, "budget": budget, "sps": sps}


def status(runs: List[Run], runs_dir: Path, slots: int) -> str:
    """A table of every run's progress and the machine time the rest needs at the recent rate."""
    lines = [f"{'run':<28} {'state':<40} {'saved':>9} {'logged':>9} {'budget':>9} {'steps/s':>8}"]
    left, rates = 0, []
    for run in runs:
        p = progress(run, runs_dir)
        rate = f"{p['sps']:.1f}" if p["sps"] else "-"
        lines.append(f"{p['run']:<28} {p['state']:<40} {p['saved']:>9,} {p['logged']:>9,} {p['budget']:>9,} {rate:>8}")
        if p["state"] != "finished":
            left += p["budget"] - p["done"]
        if p["sps"] and p["state"] == "training":
            rates.append(p["sps"])
    if left:
        per_run = sum(rates) / len(rates) if rates else None
        eta = f", about {left / (per_run * slots) / 3600:.1f} h at {per_run:.1f} steps/s per run, {slots} at a time" if per_run else ""
        lines.append(f"{left:,} steps left{eta}")
    else:
        lines.append("every run is finished")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs-dir", type=Path, required=True)
    parser.add_argument("--slots", type=int, default=2, help="runs at once (one per core pair of learner and simulation)")
    parser.add_argument("--song", choices=("nocturne", "clair_de_lune"), default=None, help="only this song's runs")
    parser.add_argument("--runs", nargs="+", metavar="SONG/NAME", default=None,
                        help="only these runs, taken in the order given (e.g. nocturne/residual_e2e)")
    parser.add_argument("--status", action="store_true", help="print where each run stands and exit (trains nothing)")
    args = parser.parse_args()
    if args.slots < 1:
        parser.error(f"--slots must be at least 1, got {args.slots}")
    try:
        runs = plan(args.song, args.runs)
    except ValueError as e:
        parser.error(str(e))
    if args.status:
        print(status(runs, args.runs_dir, args.slots))
        return 0
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    threads = core_share(min(args.slots, len(runs)))  # each run's learner an equal share of the cores
    running: Dict[str, subprocess.Popen] = {}
    failures: Dict[str, int] = {}
    stopping = []

    def stop(signum, _frame):
        stopping.append(signum)
        for proc in running.values():
            proc.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)

    def log(message: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {message}", flush=True)

    while True:
        for key, proc in list(running.items()):
            if proc.poll() is not None:
                del running[key]
                if proc.returncode != 0 and not stopping:
                    failures[key] = failures.get(key, 0) + 1
                    log(f"{key} exited with {proc.returncode} (failure {failures[key]} of {RETRIES + 1}); "
                        f"see {args.runs_dir / key}.log")
                else:
                    log(f"{key} stopped ({proc.returncode})")
        if stopping:
            if not running:
                return 0
            time.sleep(0.5)
            continue
        pending = [r for r in runs if r.key not in running and failures.get(r.key, 0) <= RETRIES
                   and not finished(args.runs_dir / r.key)]
        if not pending and not running:
            log("every run of the protocol is finished")
            return 0
        for run in pending:
            if len(running) >= args.slots:
                break
            if ready(run, args.runs_dir):
                running[run.key] = launch.start(command(run, args.runs_dir, threads), args.runs_dir / f"{run.key}.log")
                log(f"started {run.key} (pid {running[run.key].pid})")
        time.sleep(10)


if __name__ == "__main__":
    sys.exit(main())
