"""A run's directory: one trainer at a time, its metrics log, its resumable state swapped in
whole, and the settings that identify the run (resuming with one changed is refused).
"""

import fcntl
import json
import os
import shutil
from pathlib import Path
from typing import Optional

from cantabile_core import checkpoints
from cantabile_core.checkpoints import KINEMATIC_BASE
from cantabile_core.files import atomic_write_bytes
from cantabile_core.rl.config import TrainConfig, TrainError


def swap_in(tmp: Path, final: Path) -> None:
    """Replaces directory `final` by `tmp` so that a kill leaves one of them whole."""
    old = final.with_name(final.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


def exclusive_lock(out: Path):
    """One trainer per run directory: a second one (an orphan, a double click) fails fast."""
    handle = open(out / ".train.lock", "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise TrainError(f"{out} is being trained by another process; wait for it or use another --out") from None
    return handle


def train_state_dir(out: Path) -> Optional[Path]:
    for candidate in (out / "train_state", out / "train_state.old"):
        if (candidate / "state.json").is_file():
            return candidate
    return None


def append_log(out: Path, row: dict) -> None:
    with open(out / checkpoints.METRICS, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()


def truncate_log(out: Path, step: int) -> None:
    rows = [r for r in checkpoints.read_metrics(out) if r.get("step", 0) <= step]
    atomic_write_bytes(out / checkpoints.METRICS, "".join(json.dumps(r) + "\n" for r in rows).encode())


_IDENTITY = ("song", "method", "seed", "intensity_randomization", "hide_fingering", "fingering")
_RESIDUAL_IDENTITY = ("base", "residual_alpha", "residual_mask")


def run_identity(saved: dict, config: TrainConfig):
    """(setting, saved value, requested value) for what defines a run: resuming with any
    of them changed would go on training a different run in the same directory. Settings
    a state saved before they existed take their defaults."""
    defaults = TrainConfig(song="", method="e2e", out=Path("."))
    keys = _IDENTITY + (_RESIDUAL_IDENTITY if config.method == "residual" else ())
    for key in keys:
        before, now = saved.get(key, getattr(defaults, key)), getattr(config, key)
        if key == "base":
            before, now = (str(p) if str(p) == KINEMATIC_BASE else str(Path(p).resolve()) if p else None
                           for p in (before, now))
        yield key, before, now
