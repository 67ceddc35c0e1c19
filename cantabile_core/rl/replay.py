"""Replay buffer: compact in memory and on disk, safe to persist and resume.

Observations are stored once, as float16 (joint angles lose < 1e-3 rad; the look-ahead
goals are k/127 or 0/1 and survive exactly enough), and each transition points at the
slot of its next observation, so next observations cost nothing extra. The final
observation of an episode gets a slot of its own that is never sampled as a transition.
Several simulation workers can feed one buffer: each has its own chain of slots.
"""

import json
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Dict, Optional

import numpy as np

NO_SLOT = -1


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, extra_dim: int = 0, seed: int = 0):
        if capacity < 2:
            raise ValueError(f"replay capacity must be at least 2, got {capacity}")
        self.capacity, self.obs_dim, self.act_dim, self.extra_dim = capacity, obs_dim, act_dim, extra_dim
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float16)
        self.action = np.zeros((capacity, act_dim), dtype=np.float32)
        self.extra = np.zeros((capacity, extra_dim), dtype=np.float32)  # base action (residual)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminal = np.zeros(capacity, dtype=np.bool_)
        self.next_slot = np.full(capacity, NO_SLOT, dtype=np.int64)
        self.prev_slot = np.full(capacity, NO_SLOT, dtype=np.int64)
        self.ptr = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)
        self._open: Dict[int, int] = {}  # worker -> slot of its last transition awaiting a next obs
        # add() and the index choice in sample() may run on different threads (the trainer
        # samples ahead on a background thread); the row gather itself runs outside the lock.
        self._lock = threading.Lock()

    def _claim(self) -> int:
        slot = self.ptr
        previous = self.prev_slot[slot]
        if previous != NO_SLOT and self.next_slot[previous] == slot:
            self.next_slot[previous] = NO_SLOT  # its next observation is being overwritten
        self.next_slot[slot] = NO_SLOT
        self.prev_slot[slot] = NO_SLOT
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return slot

    def _link(self, slot_from: int, slot_to: int) -> None:
        self.next_slot[slot_from] = slot_to
        self.prev_slot[slot_to] = slot_from

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
        extra: Optional[np.ndarray] = None,
        next_extra: Optional[np.ndarray] = None,
        worker: int = 0,
    ) -> None:
        """Adds (s, a, r, s'); consecutive calls of one worker must follow its episode."""
        with self._lock:
            self._add(obs, action, reward, next_obs, terminated, truncated, extra, next_extra, worker)

    def _add(self, obs, action, reward, next_obs, terminated, truncated, extra, next_extra, worker) -> None:
        slot = self._claim()
        self.obs[slot] = obs
        self.action[slot] = action
        if self.extra_dim:
            self.extra[slot] = extra
        self.reward[slot] = reward
        self.terminal[slot] = terminated
        previous = self._open.pop(worker, None)
        if previous is not None and self.next_slot[previous] == NO_SLOT and self.prev_slot[slot] == NO_SLOT:
            self._link(previous, slot)
        if terminated or truncated:
            final = self._claim()
            self.obs[final] = next_obs
            self.reward[final] = 0.0
            if self.extra_dim:
                self.extra[final] = next_extra
            self._link(slot, final)
        else:
            self._open[worker] = slot

    def valid(self) -> np.ndarray:
        n = self.size
        return self.next_slot[:n] != NO_SLOT

    def restart_episodes(self) -> None:
        """Forgets the episodes being recorded (a resumed run restarts them): their last
        transitions keep no next observation, so they are never sampled."""
        self._open = {}

    @property
    def transitions(self) -> int:
        return int(np.count_nonzero(self.valid()))

    def sample(self, batch_size: int) -> Dict[str, np.ndarray]:
        with self._lock:
            valid = np.flatnonzero(self.valid())
            if len(valid) == 0:
                raise RuntimeError("replay buffer holds no complete transition yet")
            idx = valid[self.rng.integers(0, len(valid), size=batch_size)]
            nxt = self.next_slot[idx]
        batch = {
            "obs": self.obs[idx].astype(np.float32),
            "action": self.action[idx],
            "reward": self.reward[idx],
            "terminal": self.terminal[idx],
            "next_obs": self.obs[nxt].astype(np.float32),
        }
        if self.extra_dim:
            batch["extra"] = self.extra[idx]
            batch["next_extra"] = self.extra[nxt]
        return batch

    # Persistence.

    def save(self, directory: Path) -> None:
        """Writes the filled part to `directory` atomically (a new folder, then a rename)."""
        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}."))
        n = self.size
        try:
            for name in ("obs", "action", "extra", "reward", "terminal", "next_slot", "prev_slot"):
                np.save(tmp / f"{name}.npy", getattr(self, name)[:n])
            meta = {
                "capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "extra_dim": self.extra_dim, "ptr": self.ptr, "size": self.size,
                "open": {str(k): int(v) for k, v in self._open.items()},
                "rng": self.rng.bit_generator.state,
            }
            (tmp / "meta.json").write_text(json.dumps(meta))
            for f in tmp.iterdir():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
            old = directory.with_name(directory.name + ".old")
            if directory.exists():
                if old.exists():
                    shutil.rmtree(old)
                os.replace(directory, old)
            os.replace(tmp, directory)
            if old.exists():
                shutil.rmtree(old)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    @classmethod
    def load(cls, directory: Path, capacity: Optional[int] = None) -> "ReplayBuffer":
        directory = Path(directory)
        if not (directory / "meta.json").exists() and directory.with_name(directory.name + ".old").exists():
            directory = directory.with_name(directory.name + ".old")  # killed mid-swap
        meta = json.loads((directory / "meta.json").read_text())
        buffer = cls(capacity or meta["capacity"], meta["obs_dim"], meta["act_dim"], meta["extra_dim"])
        n = meta["size"]
        for name in ("obs", "action", "extra", "reward", "terminal", "next_slot", "prev_slot"):
            getattr(buffer, name)[:n] = np.load(directory / f"{name}.npy")
        buffer.ptr, buffer.size = meta["ptr"], n
        buffer._open = {int(k): v for k, v in meta["open"].items()}
        buffer.rng.bit_generator.state = meta["rng"]
        return buffer
