"""`cantabile sweep` and `cantabile report`."""

import json
from pathlib import Path

from cantabile_core.cli.args import UsageError, load_song, positive_int
from cantabile_core.protocols import SWEEP_METHODS


def add_commands(sub) -> None:
    p = sub.add_parser("sweep", help="train songs x methods x seeds (compute-matched), locally or on Ray")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--songs", nargs="+")
    group.add_argument("--expressive", action="store_true", help="every song of the Expressive subset of PIG")
    p.add_argument("--methods", nargs="+", default=list(SWEEP_METHODS), choices=SWEEP_METHODS)
    p.add_argument("--seeds", type=positive_int, default=1)
    p.add_argument("--protocol", choices=("cpu", "paper"), default="cpu")
    p.add_argument("--steps", type=int, default=None, help="override the baseline budget (residuals get 3/11 of it)")
    p.add_argument("--warmup", type=int, default=None, help="passed to every run")
    p.add_argument("--run-workers", type=positive_int, default=None, help="simulation workers inside each run (train --workers)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray instance)")
    p.add_argument("--workers", type=positive_int, default=1, help="local backend: runs at once")
    p.add_argument("--cpus-per-run", type=positive_int, default=2, help="ray backend: CPUs each run declares")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="ray backend: GPUs each run declares")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("report", help="tables and a figure from a sweep directory")
    p.add_argument("dir", type=Path)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_report)


def cmd_sweep(args) -> int:
    from cantabile_core import songs, sweep  # torch, MuJoCo and Ray's client: 4 s

    names = args.songs or [s.name for s in songs.expressive_songs()]
    if not names:
        raise UsageError("no songs: the Expressive subset needs PIG data ($CANTABILE_PIG_DIR)")
    for name in names:
        load_song(name)
    try:
        runs = sweep.plan(names, args.methods, args.seeds, args.protocol, args.steps)
    except sweep.SweepError as error:
        raise UsageError(str(error)) from None
    extra = ["--warmup", str(args.warmup)] if args.warmup is not None else []
    if args.run_workers is not None:
        extra += ["--workers", str(args.run_workers)]
    print(f"[sweep] {len(runs)} runs: " + ", ".join(r.id + (f" <- {r.depends_on}" if r.depends_on else "") for r in runs))
    if args.backend == "ray":
        status = sweep.run_ray(runs, args.out, args.address, args.cpus_per_run, args.gpus_per_run, extra)
    else:
        status = sweep.run_local(runs, args.out, args.workers, extra)
    for rid, log in status.failed.items():
        print(f"[sweep] FAILED {rid}:\n{log}")
    for rid in status.skipped:
        print(f"[sweep] skipped {rid} (its base failed)")
    return 1 if status.failed else 0


def cmd_report(args) -> int:
    from cantabile_core import sweep  # torch and MuJoCo: 4 s

    try:
        rows = sweep.collect(args.dir)
    except sweep.SweepError as error:
        raise UsageError(str(error)) from None
    if not rows:
        raise UsageError(f"{args.dir} has no finished runs yet")
    t = sweep.tables(rows)
    png = sweep.figure(t, Path(args.dir) / "velocity_f1_per_song.png")
    if args.json:
        print(json.dumps(t, indent=2))
    else:
        print(sweep.format_report(t))
        print(f"\nfigure: {png}")
    return 0
