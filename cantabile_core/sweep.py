"""Sweeps: songs x methods x seeds under a compute-matched protocol, locally or on Ray.

The plan is an explicit dependency graph. Each baseline run (robopianist, e2e) trains the
full baseline budget and saves its base at 8/11 of it; residual_rp and residual_e2e
start from those bases and train the remaining 3/11, so every method spends the same
environment steps. Runs live in DIR/runs/<song>/<method>/seed<k>/ (a `cantabile train`
checkpoint directory, resumable), with DIR/runs/.../train.log beside them; a run is done
when its checkpoint has reached its budget. Re-running a sweep skips done runs and
resumes unfinished ones.

Backends: `local` runs the plan with a bounded number of worker processes (each a
`cantabile train` subprocess); `ray` submits each run as a Ray task with declared CPU and
GPU resources, to a cluster (`address`) or a local Ray instance. Ray is imported only by
the ray backend (`pip install .[ray]`).
"""

import json
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from cantabile_core import checkpoints, constants as C, evaluation, launch, songs
from cantabile_core.files import atomic_write_bytes
from cantabile_core.metrics import METRIC_KEYS
from cantabile_core.protocols import BASE_FRACTION, PROTOCOLS, SWEEP_BASE_OF as BASE_OF, SWEEP_METHODS as METHODS
from cantabile_core.rl import hardware


class SweepError(ValueError):
    pass


@dataclass
class Run:
    id: str
    song: str
    method: str
    seed: int
    steps: int
    depends_on: Optional[str] = None  # the baseline run whose base this residual starts from
    requested: bool = True  # False for a baseline added only because a residual needs its base

    @property
    def song_label(self) -> str:
        """The song's directory name: its name, or a file's stem."""
        return Path(self.song).stem if Path(self.song).suffix else self.song

    def out(self, root: Path) -> Path:
        return Path(root) / "runs" / self.song_label / self.method / f"seed{self.seed}"

    def base_checkpoint(self, root: Path, runs: Dict[str, "Run"]) -> Optional[Path]:
        if self.depends_on is None:
            return None
        return runs[self.depends_on].out(root) / "base"

    def command(self, root: Path, runs: Dict[str, "Run"], extra: Sequence[str] = (),
                threads: Optional[int] = None) -> List[str]:
        """Its `cantabile train` command; `threads`: its learner's (None: the trainer's default)."""
        method = "residual" if self.method in BASE_OF else self.method
        return launch.train_command(self.song, method, self.out(root), steps=self.steps, seed=self.seed,
                                    base=self.base_checkpoint(root, runs), threads=threads, extra=extra)


def plan(songs: Sequence[str], methods: Sequence[str], seeds: int, protocol: str = "cpu",
         steps: Optional[int] = None) -> List[Run]:
    """Expands the compute-matched plan; `steps` overrides the baseline budget (tests, quick looks)."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise SweepError(f"unknown methods {unknown}; valid: {', '.join(METHODS)}")
    if protocol not in PROTOCOLS:
        raise SweepError(f"unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}")
    if not songs:
        raise SweepError("no songs to sweep")
    if seeds < 1:
        raise SweepError(f"--seeds must be at least 1, got {seeds}")
    baseline = steps or PROTOCOLS[protocol]["baseline"]
    residual = baseline - int(round(baseline * BASE_FRACTION))
    runs: Dict[str, Run] = {}
    for song in songs:
        for seed in range(seeds):
            for method in methods:
                rid = f"{song}/{method}/seed{seed}"
                if method in BASE_OF:
                    base_id = f"{song}/{BASE_OF[method]}/seed{seed}"
                    if base_id not in runs:
                        runs[base_id] = Run(base_id, song, BASE_OF[method], seed, baseline, requested=BASE_OF[method] in methods)
                    runs[rid] = Run(rid, song, method, seed, residual, depends_on=base_id)
                elif rid in runs:
                    runs[rid].requested = True
                else:
                    runs[rid] = Run(rid, song, method, seed, baseline)
    return list(runs.values())


def is_done(run: Run, root: Path) -> bool:
    return launch.finished(run.out(root), run.steps)


def progress_steps(run: Run, root: Path) -> int:
    rows = checkpoints.read_metrics(run.out(root))
    return max((r.get("step", 0) for r in rows), default=0)


@dataclass
class Status:
    done: List[str] = field(default_factory=list)
    failed: Dict[str, str] = field(default_factory=dict)  # id -> log tail
    skipped: List[str] = field(default_factory=list)


def _write_plan(root: Path, runs: List[Run]) -> None:
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(root / "plan.json", json.dumps([asdict(r) for r in runs], indent=2).encode())


def _report_progress(runs: List[Run], root: Path, state: Dict[str, str], start: float, start_steps: int) -> None:
    counts = {s: sum(1 for v in state.values() if v == s) for s in ("done", "running", "failed", "waiting")}
    steps = sum(progress_steps(r, root) for r in runs)
    rate = (steps - start_steps) / max(time.time() - start, 1e-9)
    print(f"[sweep] {counts['done']}/{len(runs)} done, {counts['running']} running, {counts['failed']} failed, "
          f"{counts['waiting']} waiting; {rate:.1f} env steps/s overall", flush=True)


def run_local(runs: List[Run], root: Path, workers: int = 1, extra: Sequence[str] = (), poll_s: float = 1.0,
              report_every_s: float = 30.0) -> Status:
    """Runs the plan with at most `workers` training processes at once, each learner on
    its share of the cores (`hardware.core_share`)."""
    root = Path(root)
    threads = hardware.core_share(workers) if workers > 1 else None
    _write_plan(root, runs)
    by_id = {r.id: r for r in runs}
    state = {r.id: "done" if is_done(r, root) else "waiting" for r in runs}
    attempts: Dict[str, int] = {}
    procs: Dict[str, subprocess.Popen] = {}
    status = Status()
    start, start_steps, last_report = time.time(), sum(progress_steps(r, root) for r in runs), 0.0
    try:
        while any(v in ("waiting", "running") for v in state.values()):
            for rid, proc in list(procs.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                del procs[rid]
                if rc == 0 and is_done(by_id[rid], root):
                    state[rid] = "done"
                elif attempts[rid] < launch.MAX_ATTEMPTS:
                    state[rid] = "waiting"  # retried; the trainer resumes from its checkpoint
                else:
                    state[rid] = "failed"
                    status.failed[rid] = launch.tail(by_id[rid].out(root).parent / f"seed{by_id[rid].seed}.log")
            for rid, s in state.items():
                dep = by_id[rid].depends_on
                if s == "waiting" and dep and state[dep] in ("failed", "skipped"):
                    state[rid] = "skipped"
            ready = [r for r in runs if state[r.id] == "waiting" and (r.depends_on is None or state[r.depends_on] == "done"
                                                                   or _base_ready(r, root, by_id))]
            for run in ready[: max(workers - len(procs), 0)]:
                # Same process group as the sweep: killing the sweep's group stops its runs too.
                procs[run.id] = launch.start(run.command(root, by_id, extra, threads), run.out(root).parent / f"seed{run.seed}.log")
                attempts[run.id] = attempts.get(run.id, 0) + 1
                state[run.id] = "running"
            if time.time() - last_report > report_every_s:
                _report_progress(runs, root, state, start, start_steps)
                last_report = time.time()
            time.sleep(poll_s)
    finally:
        for proc in procs.values():  # interrupted: stop children; a re-run resumes them
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
    _report_progress(runs, root, state, start, start_steps)
    status.done = [rid for rid, s in state.items() if s == "done"]
    status.skipped = [rid for rid, s in state.items() if s == "skipped"]
    return status


def _base_ready(run: Run, root: Path, by_id: Dict[str, Run]) -> bool:
    """A residual may start as soon as its baseline has written the base at 8/11."""
    base = run.base_checkpoint(root, by_id)
    return base is not None and checkpoints.is_checkpoint(base)


def run_ray(runs: List[Run], root: Path, address: Optional[str] = None, cpus_per_run: int = 2, gpus_per_run: float = 0.0,
            extra: Sequence[str] = (), max_retries: int = launch.MAX_ATTEMPTS - 1) -> Status:
    """Submits every run as a Ray task; a residual's task takes its baseline's result as an
    argument, so Ray schedules it after the baseline finishes. Each learner runs on as many
    threads as its task declares CPUs."""
    import ray

    root = Path(root).resolve()
    _write_plan(root, runs)
    by_id = {r.id: r for r in runs}
    ray.init(address=address, ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)

    @ray.remote(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=max_retries, retry_exceptions=True)
    def train_run(run_dict: dict, _base_done=None) -> str:
        run = Run(**run_dict)
        if is_done(run, root):
            return run.id
        out = run.out(root)
        rc = launch.start(run.command(root, by_id, extra, cpus_per_run), out.parent / f"seed{run.seed}.log").wait()
        if rc != 0 or not is_done(run, root):
            raise RuntimeError(f"{run.id} exited with code {rc}:\n{launch.tail(out.parent / f'seed{run.seed}.log')}")
        return run.id

    refs = {}
    for run in runs:  # baselines come before the residuals that depend on them in the plan
        dep = refs.get(run.depends_on) if run.depends_on else None
        refs[run.id] = train_run.remote(asdict(run), dep)
    status = Status()
    pending = dict((ref, rid) for rid, ref in refs.items())
    start = time.time()
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=30)
        for ref in ready:
            rid = pending.pop(ref)
            try:
                ray.get(ref)
                status.done.append(rid)
            except Exception as error:
                status.failed[rid] = str(error)[-2000:]
        steps = sum(progress_steps(r, root) for r in runs)
        print(f"[sweep/ray] {len(status.done)}/{len(runs)} done, {len(status.failed)} failed, "
              f"{len(pending)} pending; {steps / max(time.time() - start, 1e-9):.1f} env steps/s overall", flush=True)
    return status


# --- Report --------------------------------------------------------------------------


def collect(root: Path) -> List[Dict]:
    """One evaluated row per finished run in the sweep directory (checkpoint at its budget)."""
    root = Path(root)
    plan_file = root / "plan.json"
    if not plan_file.exists():
        raise SweepError(f"{root} is not a sweep directory (no plan.json)")
    runs = [Run(**r) for r in json.loads(plan_file.read_text())]
    rows = []
    for run in runs:
        if not run.requested or not is_done(run, root):
            continue
        row = evaluation.evaluate_one(songs.load(run.song), run.out(root), taus=C.TAU_TABLE)
        row.update(song=run.song_label, method=run.method, seed=run.seed)
        rows.append(row)
    return rows


def tables(rows: List[Dict]) -> Dict:
    """Main table (mean over songs and seeds per method, relative change vs robopianist,
    songs improved on Velocity F1), the tau table, and per-song rows."""
    import numpy as np
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    songs_ = sorted({r["song"] for r in rows})

    def mean(method, key, song=None):
        values = [r[key] for r in rows if r["method"] == method and (song is None or r["song"] == song) and r[key] is not None]
        return float(np.mean(values)) if values else None

    main = []
    for m in methods:
        entry = {"method": m, **{k: mean(m, k) for k in METRIC_KEYS}}
        base = {k: mean("robopianist", k) for k in METRIC_KEYS}
        entry["relative"] = {k: (None if entry[k] is None or not base[k] else (entry[k] - base[k]) / abs(base[k])) for k in METRIC_KEYS}
        entry["songs_improved"] = sum(
            1 for s in songs_ if mean(m, "velocity_f1", s) is not None and mean("robopianist", "velocity_f1", s) is not None
            and mean(m, "velocity_f1", s) > mean("robopianist", "velocity_f1", s))
        main.append(entry)
    tau = [{"method": m, **{f"tau_{t}": mean(m, f"velocity_f1@{t:g}") for t in C.TAU_TABLE}} for m in methods]
    per_song = [{"song": s, "method": m, **{k: mean(m, k, s) for k in METRIC_KEYS}} for s in songs_ for m in methods]
    return {"main": main, "tau": tau, "per_song": per_song, "songs": songs_}


def format_report(t: Dict) -> str:
    f = lambda v, d=3: "n/a" if v is None else f"{v:.{d}f}"
    out = [f"Main table: mean over {len(t['songs'])} song(s)", ""]
    out.append(f"{'method':<14}" + "".join(f"{k:>15}" for k in METRIC_KEYS) + f"{'songs improved':>16}")
    for e in t["main"]:
        out.append(f"{e['method']:<14}" + "".join(f"{f(e[k]):>15}" for k in METRIC_KEYS) + f"{e['songs_improved']:>16}")
    out += ["", "Relative change against robopianist:"]
    for e in t["main"]:
        out.append(f"{e['method']:<14}" + "".join(
            f"{'n/a' if e['relative'][k] is None else format(100 * e['relative'][k], '+.1f') + '%':>15}" for k in METRIC_KEYS))
    taus = [k for k in t["tau"][0] if k.startswith("tau_")] if t["tau"] else []
    out += ["", "Velocity F1 by tolerance:", f"{'method':<14}" + "".join(f"{k:>10}" for k in taus)]
    for e in t["tau"]:
        out.append(f"{e['method']:<14}" + "".join(f"{f(e[k]):>10}" for k in taus))
    out += ["", "Per-song rows (CSV):", "song,method," + ",".join(METRIC_KEYS)]
    for r in t["per_song"]:
        out.append(f"{r['song']},{r['method']}," + ",".join("" if r[k] is None else f"{r[k]:.6g}" for k in METRIC_KEYS))
    return "\n".join(out)


def figure(t: Dict, path: Path) -> Path:
    """Per-song Velocity F1 for each method, as a grouped bar chart (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = [e["method"] for e in t["main"]]
    songs_ = t["songs"]
    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(songs_) * max(len(methods), 1) / 2), 3.2))
    width = 0.8 / max(len(methods), 1)
    for i, m in enumerate(methods):
        values = [next((r["velocity_f1"] or 0.0 for r in t["per_song"] if r["song"] == s and r["method"] == m), 0.0) for s in songs_]
        ax.bar(np.arange(len(songs_)) + i * width, values, width, label=m)
    ax.set_xticks(np.arange(len(songs_)) + 0.4 - width / 2, songs_, rotation=30, ha="right")
    ax.set_ylabel("Velocity F1 (tau 8)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
