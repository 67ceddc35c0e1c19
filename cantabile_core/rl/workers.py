"""Where the trainer's experience comes from: simulation worker processes, and a thread that
samples the learner's next batches.

The learner is the bottleneck, so simulation runs in worker processes (one per core left
over) while the learner updates. A worker steps while it has credit (`allowed`), picks up
new actor weights when their version changes, and ships transitions in small chunks.
"""

import os
import queue as queue_lib
import signal
import threading
import time
import traceback
from typing import List, Optional

import numpy as np
import torch

from cantabile_core import checkpoints, residual
from cantabile_core.env import CantabileEnv
from cantabile_core.rl import sac as sac_lib
from cantabile_core.rl.config import TrainConfig


class Acting:
    """What a simulation worker needs to act: the actor (and a frozen base, for a residual)."""

    def __init__(self, env: CantabileEnv, config: TrainConfig, base_state: Optional[dict],
                 base_config: Optional[dict] = None):
        self.env = env
        self.residual = config.method == "residual"
        act_dim = env.action_dim
        if self.residual:
            if base_config is not None:  # a pianist base (kinematic, or a rehearsal: base_state holds its corrections)
                base = checkpoints.pianist_base(env, base_config, base_state)
            else:
                base = sac_lib.Actor(env.observation_dim, act_dim, env.action_low, env.action_high, config.sac)
                base.load_state_dict(base_state)
                base.eval()
            self.actor = residual.residual_actor(env.observation_dim, act_dim, config.sac)
            self.policy = residual.ResidualPolicy(base, self.actor, residual.action_mask(env.action_names, config.residual_mask),
                                                  config.residual_alpha, env.action_low, env.action_high)
        else:
            self.actor = sac_lib.Actor(env.observation_dim, act_dim, env.action_low, env.action_high, config.sac)
        self.actor.eval()

    def base_action(self, obs: np.ndarray) -> Optional[np.ndarray]:
        return self.policy.base_action(obs) if self.residual else None

    @torch.no_grad()
    def act(self, obs: np.ndarray, a_base: Optional[np.ndarray], random: bool, rng: np.random.Generator):
        """Returns (learned action, executed action)."""
        if self.residual:
            if random:
                a_res = rng.uniform(*residual.BOX, self.env.action_dim).astype(np.float32)
            else:
                a_res = self.policy.residual_action(obs, a_base, sample=True)
            return a_res, self.policy.executed(a_base, a_res)
        if random:
            a = rng.uniform(self.env.action_low, self.env.action_high).astype(np.float32)
        else:
            a = self.actor.sample(torch.as_tensor(obs).unsqueeze(0))[0][0].numpy()
        return a, a


def episode_seed(seed: int, worker: int, episode: int) -> int:
    return (seed * 1_000_003 + worker * 10_007 + episode) % (2**31)


class Simulator:
    """Steps one environment with the current actor, yielding transitions."""

    def __init__(self, config: TrainConfig, worker: int, base_state: Optional[dict], episode: int = 0,
                 base_config: Optional[dict] = None):
        torch.set_num_threads(1)
        self.config, self.worker = config, worker
        self.env = CantabileEnv(config.load_song(), config.task_config(), seed=config.seed)
        self.acting = Acting(self.env, config, base_state, base_config)
        self.rng = np.random.default_rng(episode_seed(config.seed, worker, 10**6 + episode))
        self.episode = episode
        self._start_episode()

    def _start_episode(self) -> None:
        self.obs = self.env.reset(seed=episode_seed(self.config.seed, self.worker, self.episode))
        self.a_base = self.acting.base_action(self.obs)
        self.episode_return, self.episode_length, self.terms = 0.0, 0, {}

    def step(self, random: bool) -> dict:
        learned, executed = self.acting.act(self.obs, self.a_base, random, self.rng)
        result = self.env.step(executed)
        next_base = self.acting.base_action(result.observation)
        self.episode_return += result.reward
        self.episode_length += 1
        for k, v in result.info.items():
            self.terms[k] = self.terms.get(k, 0.0) + float(v)
        done = result.terminated or result.truncated
        transition = {
            "obs": self.obs, "action": learned, "reward": result.reward,
            "terminated": result.terminated, "truncated": result.truncated,
            "next_obs": result.observation if done else None,
            "extra": self.a_base, "next_extra": next_base if done else None,
            "worker": self.worker,
        }
        if done:
            transition["episode"] = {
                "episode_return": self.episode_return, "episode_length": self.episode_length,
                **{f"reward/{k}": v for k, v in self.terms.items()},
            }
            self.episode += 1
            self._start_episode()
        else:
            self.obs, self.a_base = result.observation, next_base
        return transition


# The signals that stop a run: the learner's alone to act on (`worker_main`).
STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})


def worker_main(config, worker, base_state, episode, shared, version, lock, allowed, produced, out_queue, stop,
                base_config=None):
    """Simulation process: step while credit lasts, pick up new actor weights, ship transitions."""
    # Ctrl-C and a SIGTERM to the group (the studio's stop, `kill -TERM -PGID`) are the learner's
    # to handle: it saves and then stops us. Killed by one, we could die holding the weights'
    # lock or a shared counter's, and the learner would wait on it for ever. The learner starts
    # us with both blocked (`STOP_SIGNALS`), so none is lost to, or kills, our start-up.
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    try:
        sim = Simulator(config, worker, base_state, episode, base_config)
        seen_version = -1
        chunk: List[dict] = []
        parent = os.getppid()
        while not stop.is_set():
            if os.getppid() != parent:  # the learner died (e.g. kill -9): do not linger, and do not
                out_queue.cancel_join_thread()  # wait at exit to flush transitions nobody will read
                return
            if version.value != seen_version:
                with lock:
                    seen_version = version.value
                    sim.acting.actor.load_state_dict({k: v.clone() for k, v in shared.items()})
            with produced.get_lock():
                if produced.value >= allowed.value:
                    can_step = False
                else:
                    produced.value += 1
                    can_step = True
            if not can_step:
                if chunk:
                    out_queue.put(chunk)
                    chunk = []
                time.sleep(0.0005)
                continue
            chunk.append(sim.step(random=seen_version < 1))
            if len(chunk) >= 4 or "episode" in chunk[-1]:
                out_queue.put(chunk)
                chunk = []
        # Stopped: the learner reads no more, so what is still queued is dropped rather than
        # flushed at exit (a full pipe would block the exit until the learner's join gave up).
        out_queue.cancel_join_thread()
    except Exception as error:  # report, do not hang the learner
        out_queue.put({"error": f"worker {worker}: {error}\n{traceback.format_exc()}"})


class Prefetcher:
    """Samples the next batches on a background thread while the learner updates.

    Gathering 2 x 256 random rows of the float16 replay and widening them to float32 takes
    about 4 ms at a few hundred thousand transitions; the update's kernels release the GIL,
    so on the core the simulation leaves mostly idle the gather overlaps the update. A batch
    is at most `depth` updates older than the buffer's newest transitions.
    """

    def __init__(self, sample, depth: int = 2):
        self._sample = sample
        self._queue: "queue_lib.Queue" = queue_lib.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name="batch-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                batch = self._sample()
                while not self._stop.is_set():
                    try:
                        self._queue.put(batch, timeout=0.1)
                        break
                    except queue_lib.Full:
                        continue
        except BaseException as error:  # handed to the learner, which raises it
            self._error = error

    def get(self) -> sac_lib.Batch:
        while True:
            try:
                return self._queue.get(timeout=0.5)
            except queue_lib.Empty:
                if self._error is not None:
                    raise RuntimeError(f"batch sampling failed: {self._error!r}") from self._error
                if not self._thread.is_alive():
                    raise RuntimeError("the batch sampling thread stopped")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
