"""One `cantabile train` run as a child process: its command, its log, whether it finished.

Every launcher of training runs builds on this: the sweep (`sweep.py`, locally or on
Ray), the studio's jobs (`studio/jobs.py`) and the protocol runner
(`scripts/cpu_protocol.py`). A run that stops short (killed, a crash, a lost machine)
is started again with the same command, and the trainer resumes it from its saved state,
up to MAX_ATTEMPTS times.
"""

import os
import subprocess
import sys
from pathlib import Path
from typing import List, Optional, Sequence, Union

from cantabile_core import checkpoints

MAX_ATTEMPTS = 3  # starts of one run, the first included, before it counts as failed


def train_command(song: str, method: str, out: Path, *, steps: Optional[int] = None, seed: int = 0,
                  base: Optional[Union[Path, str]] = None, protocol: Optional[str] = None,
                  threads: Optional[int] = None, extra: Sequence[str] = ()) -> List[str]:
    """The `cantabile train` command line for one run, quiet (`--no-progress`), as the
    current interpreter runs it (`python -m cantabile_core.cli`)."""
    cmd = [sys.executable, "-m", "cantabile_core.cli", "train", "--song", str(song), "--method", method]
    if steps is not None:
        cmd += ["--steps", str(steps)]
    if protocol is not None:
        cmd += ["--protocol", protocol]
    cmd += ["--seed", str(seed), "--no-progress"]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    cmd += list(extra) + ["--out", str(out)]
    if base is not None:
        cmd += ["--base", str(base)]
    return cmd


def rehearse_command(song: str, out: Path, *, iterations: Optional[int] = None) -> List[str]:
    """The `cantabile rehearse` command line for one rehearsal, as the current interpreter
    runs it: a line per performance in its log."""
    cmd = [sys.executable, "-m", "cantabile_core.cli", "rehearse", "--song", str(song)]
    if iterations is not None:
        cmd += ["--iterations", str(iterations)]
    return cmd + ["--out", str(out)]


def finished(out: Path, steps: Optional[int] = None) -> bool:
    """Whether the run in `out` saved a checkpoint at its budget (or at `steps`, when given).
    Read from the checkpoint's config, never its weights."""
    try:
        config = checkpoints.read_config(out)
    except checkpoints.CheckpointError:
        return False
    return int(config["steps"]) >= int(steps if steps is not None else config.get("budget_steps", config["steps"]))


def start(cmd: Sequence[str], log: Path, own_session: bool = False) -> subprocess.Popen:
    """Starts `cmd` with its output appended to `log`. `own_session`: in a process group of
    its own (a studio job outlives the studio and is stopped by its group); else in the
    caller's group (stopping a sweep's group stops its runs)."""
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as handle:
        return subprocess.Popen(list(cmd), stdout=handle, stderr=subprocess.STDOUT, start_new_session=own_session)


def tail(path: Path, lines: int = 20) -> str:
    """The last lines of a run's log ("" before it has one), read from its last 20 kB
    however long the log has grown."""
    path = Path(path)
    if not path.exists():
        return ""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(f.tell() - 20_000, 0))
        text = f.read().decode(errors="replace")
    return "\n".join(text.splitlines()[-lines:])
