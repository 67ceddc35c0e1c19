"""Copies a training run's checkpoint into checkpoints/<song>/<name>/ for shipping.

Only what playing and evaluating need travels (config.json, policy.safetensors, and the
metrics log up to the checkpoint's step); the replay buffer and optimiser state stay
with the run.

    python scripts/ship_checkpoint.py RUN_DIR NAME
"""

import json
import sys
from pathlib import Path

from cantabile_core import checkpoints
from cantabile_core.files import atomic_write_bytes

ROOT = Path(__file__).resolve().parents[1]


def ship(run: Path, name: str) -> Path:
    ckpt = checkpoints.load_checkpoint(run)  # validates weights against config
    dest = ROOT / "checkpoints" / ckpt.config["song"] / name
    dest.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(dest / checkpoints.WEIGHTS, (run / checkpoints.WEIGHTS).read_bytes())
    rows = [r for r in checkpoints.read_metrics(run) if r.get("step", 0) <= ckpt.config["steps"]]
    atomic_write_bytes(dest / checkpoints.METRICS, "".join(json.dumps(r) + "\n" for r in rows).encode())
    atomic_write_bytes(dest / checkpoints.CONFIG, (run / checkpoints.CONFIG).read_bytes())
    checkpoints.load_checkpoint(dest)
    return dest


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    print(ship(Path(sys.argv[1]), sys.argv[2]))
