"""Training: SAC base policies and finger-only residuals, concurrent and resumable.

One function, `train(TrainConfig)`, serves the CLI, the studio's jobs and the tests.

The methods and their compute-matched budgets are in `protocols.py`. A baseline run
(robopianist or e2e) saves a base checkpoint at 8/11 of its steps in DIR/base, so the
residual methods reuse the baselines' runs.

Throughput: the learner is the bottleneck, so simulation runs in worker processes
(`workers.py`) while the learner updates; the workers may run at most LEAD_STEPS ahead of
`updates / utd`, which keeps one update per environment step. `concurrent=False` is the
plain sequential loop (step, then update) for comparison.
"""

import json
import multiprocessing as mp
import os
import platform
import queue as queue_lib
import shutil
import signal
import tempfile
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from cantabile_core import checkpoints, kinematic, residual, rollout
from cantabile_core.env import CantabileEnv
from cantabile_core.files import atomic_write_bytes
from cantabile_core.protocols import BASE_FRACTION
from cantabile_core.rl import hardware, layers, learner_state, run_dir
from cantabile_core.rl.config import TrainConfig, TrainError
from cantabile_core.rl.replay import ReplayBuffer
from cantabile_core.rl.sac import Batch, SACLearner
from cantabile_core.rl.speed import LearnerOptions
from cantabile_core.rl.workers import STOP_SIGNALS, Prefetcher, Simulator, worker_main

LEAD_STEPS = 16  # how far simulation may run ahead of the learner

__all__ = ["TrainConfig", "TrainError", "Trainer", "train"]


class Trainer:
    def __init__(self, config: TrainConfig):
        self.config = config
        self.device = hardware.resolve_device(config.device)
        torch.set_num_threads(hardware.learner_threads(config))
        self.out = config.out
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = run_dir.exclusive_lock(self.out)
        try:
            self._build(config)
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        """Gives up the run directory's lock (at the end of `run`, or when setting up fails)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def _build(self, config: TrainConfig) -> None:
        self.song = config.load_song()
        self.eval_env = CantabileEnv(self.song, config.task_config(), seed=config.seed)
        env = self.eval_env
        self.base_state, self.base_config = None, None
        extra_dim = 0
        if config.kinematic_base:
            self.base_config = checkpoints.kinematic_base_config(self.song.name)
            extra_dim = env.action_dim
            low, high = residual.box(env.action_dim)
        elif config.method == "residual":
            base = checkpoints.load_checkpoint(config.base)
            checkpoints.check_compatible(base.config, env)
            if base.config.get("residual"):
                raise TrainError(f"{config.base} is itself a residual; a base must be a robopianist, e2e or "
                                 "rehearsal checkpoint, or kinematic")
            if checkpoints.is_rehearsal(base.config):
                self._rehearsed_base(base, env)
            else:
                self.base_state = {k[len("actor.") :]: v for k, v in base.tensors.items() if k.startswith("actor.")}
                self.base_config = base.config
            extra_dim = env.action_dim
            low, high = residual.box(env.action_dim)
        else:
            low, high = env.action_low, env.action_high
        layout = env.observation_layout
        sparse_columns = self._sparse_columns(layout)
        saved = run_dir.train_state_dir(self.out)
        if saved is not None:  # a resumed run keeps its critics' and optimisers' layout
            previous = json.loads((saved / "state.json").read_text())["config"].get("learner")
            if previous:  # compile and bf16 are decided afresh (the saved state depends on neither)
                previous.pop("compile", None)
                previous.pop("bf16", None)
                config.learner = LearnerOptions(**previous)
        config.learner = replace(config.learner, compile=hardware.use_compile(config, self.device),
                                 bf16=hardware.use_bf16(config, self.device))
        self._new_learner = lambda options: SACLearner(
            env.observation_dim, env.action_dim, low, high, config.sac, options,
            sparse_columns, extra_dim, str(self.device), config.seed,
        )
        self.learner = self._new_learner(config.learner)
        self.buffer = None
        self.extra_dim = extra_dim
        self.steps = 0
        self.episodes = 0
        self.worker_episodes: Dict[int, int] = {}
        self.wall_offset = 0.0
        self.last_losses: Dict[str, float] = {}
        self.last_return: Optional[float] = None
        self._prefetch: Optional[Prefetcher] = None
        self.resumed_from: Optional[int] = None
        self._t0: Optional[float] = None  # when `run` started (wall clock), and the steps then
        self._start_steps = 0
        self._last_save = 0.0
        self._stop_signal: Optional[str] = None  # the signal that asked the run to stop
        self.base_at = int(round(config.steps * BASE_FRACTION)) if config.method != "residual" else None
        self._resume()
        if self.buffer is None:
            capacity = min(config.sac.replay_capacity, config.steps * 2 + 16)
            self.buffer = ReplayBuffer(capacity, env.observation_dim, env.action_dim, extra_dim, config.seed)

    @staticmethod
    def _sparse_columns(layout: Dict[str, int]) -> List[int]:
        columns, start = [], 0
        for key, size in layout.items():
            if key in ("goal", "velocity_goal"):
                columns += list(range(start, start + size))
            start += size
        return columns

    # Checkpoints.

    def _rehearsed_base(self, base: "checkpoints.Checkpoint", env: CantabileEnv) -> None:
        """A rehearsal as the frozen base: it must play this song, in the task it played in."""
        played_in = base.config["task"]["fingering"]
        if played_in != env.task.fingering_mode:
            raise TrainError(f"{self.config.base} was rehearsed in the task with fingering {played_in!r}, and this run's "
                             f"is {env.task.fingering_mode!r}; train with --fingering {played_in}")
        self.base_config = checkpoints.rehearsed_base_config(base)
        self.base_state = checkpoints.rehearsal_of(base.tensors)
        try:
            checkpoints.pianist_base(env, self.base_config, self.base_state)
        except checkpoints.CheckpointError as error:
            raise TrainError(f"{self.config.base}: {error}") from None

    def checkpoint_config(self, steps: int) -> dict:
        env, cfg = self.eval_env, self.config
        lambda_vel, lambda_onset = cfg.reward_weights()
        config = {
            "song": self.song.name,
            "song_source": self.song.source,
            "method": cfg.method,
            "steps": steps,
            "seed": cfg.seed,
            "protocol": cfg.protocol,
            "budget_steps": cfg.steps,
            "intensity_randomization": cfg.intensity_randomization,
            "fingering": self.eval_env.task.fingering_mode + (" (labels hidden)" if cfg.hide_fingering else ""),
            **checkpoints.env_spec(env),
            "reward": {"lambda_vel": lambda_vel, "lambda_onset": lambda_onset},
            "task": {**asdict(cfg.task_config()), "fingering": self.eval_env.task.fingering_mode
                     if self.eval_env.task.fingering_mode in ("ot", "labels") else cfg.fingering},
            "sac": asdict(cfg.sac),
            "residual": None,
            "device": str(self.device),
            "host": {"cpus": os.cpu_count(), "machine": platform.machine(), "cpu_model": hardware.cpu_info()["model"],
                     "gpu": torch.cuda.get_device_name(self.device) if self.device.type == "cuda" else None},
            "learner": {"bf16": cfg.learner.bf16, "compiled": cfg.learner.compile, "threads": hardware.learner_threads(cfg)},
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        if cfg.method == "residual":
            config["residual"] = {
                "alpha": cfg.residual_alpha,
                "mask_variant": cfg.residual_mask,
                "mask": residual.action_mask(env.action_names, cfg.residual_mask).tolist(),
                "base": {
                    "path": str(cfg.base), "method": self.base_config["method"],
                    "steps": self.base_config["steps"], "song": self.base_config["song"],
                    **({k: self.base_config[k] for k in ("plan", "kinematic", "fingering") if k in self.base_config}
                       if self.base_config["method"] in checkpoints.PIANIST_BASES else {}),
                },
            }
        return config

    def _pianist_base_config(self) -> Optional[dict]:
        """The base config the simulation workers rebuild a pianist base from (None: a network)."""
        pianist = self.base_config is not None and self.base_config["method"] in checkpoints.PIANIST_BASES
        return self.base_config if pianist else None

    def policy_tensors(self) -> Dict[str, torch.Tensor]:
        tensors = {f"actor.{k}": v for k, v in layers.export_actor_state(self.learner.actor).items()}
        if self.base_state is not None:
            tensors.update({f"base.{k}": v for k, v in self.base_state.items()})
        return tensors

    def save(self, with_train_state: bool = True) -> None:
        checkpoints.save_checkpoint(self.out, self.checkpoint_config(self.steps), self.policy_tensors())
        if not with_train_state:
            return
        tmp = Path(tempfile.mkdtemp(dir=self.out, prefix=".train_state."))
        try:
            self.buffer.save(tmp / "replay")
            save_file({k: v.detach().cpu().contiguous() for k, v in learner_state.state_tensors(self.learner).items()}, str(tmp / "learner.safetensors"))
            state = {
                "steps": self.steps, "episodes": self.episodes, "worker_episodes": self.worker_episodes,
                "wall_time": self.wall_time(), "torch_rng": torch.get_rng_state().tolist(),
                "config": self.config.to_dict(),
            }
            (tmp / "state.json").write_text(json.dumps(state))
            run_dir.swap_in(tmp, self.out / "train_state")
            self._last_save = time.time()
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def _resume(self) -> None:
        state_dir = run_dir.train_state_dir(self.out)
        if state_dir is None:
            if (self.out / checkpoints.METRICS).exists():
                (self.out / checkpoints.METRICS).unlink()  # a run that never checkpointed starts over
            return
        state = json.loads((state_dir / "state.json").read_text())
        previous = state["config"]
        for key, before, now in run_dir.run_identity(previous, self.config):
            if before != now:
                raise TrainError(
                    f"{self.out} holds a run with {key}={before!r}, not {now!r}; "
                    "use another --out or the same settings to resume"
                )
        if self.base_config is not None and self.base_config["method"] == checkpoints.REHEARSED_BASE \
                and checkpoints.is_checkpoint(self.out):
            saved = checkpoints.load_checkpoint(self.out).tensors
            if any(not torch.equal(saved.get(f"base.{k}", torch.empty(0)), v) for k, v in self.base_state.items()):
                raise TrainError(f"{self.out}: cannot resume: {self.config.base} is not the rehearsal this run "
                                 "started on (it was rehearsed again); use another --out")
        if self.config.kinematic_base and checkpoints.is_checkpoint(self.out):
            saved_base = checkpoints.load_checkpoint(self.out).config["residual"]["base"]
            try:
                plan = checkpoints.kinematic_plan(saved_base)
            except checkpoints.CheckpointError as error:
                raise TrainError(f"{self.out}: cannot resume: {error}") from None
            if plan != kinematic.PLAN:
                raise TrainError(f"{self.out}: cannot resume: it trains on the kinematic pianist's plan {plan.version}, "
                                 f"and new training uses plan {kinematic.PLAN.version}; use another --out")
        tensors = load_file(str(state_dir / "learner.safetensors"))
        if learner_state.is_legacy_state(tensors):
            # Saved before the layout-free format, in the layout it trained in (the sparse
            # one, compiled or not): read it into that layout, then carry it over.
            legacy = self._new_learner(replace(self.config.learner, compile=False))
            learner_state.load_state_tensors(legacy, tensors)
            tensors = learner_state.state_tensors(legacy)
        learner_state.load_state_tensors(self.learner, tensors)
        self.buffer = ReplayBuffer.load(state_dir / "replay")
        self.buffer.restart_episodes()
        self.steps, self.episodes = state["steps"], state["episodes"]
        self.worker_episodes = {int(k): v for k, v in state["worker_episodes"].items()}
        self.wall_offset = state["wall_time"]
        torch.set_rng_state(torch.tensor(state["torch_rng"], dtype=torch.uint8))
        run_dir.truncate_log(self.out, self.steps)
        self.resumed_from = self.steps

    def wall_time(self) -> float:
        return self.wall_offset + (time.time() - self._t0 if self._t0 is not None else 0.0)

    # Learning.

    def _batch(self) -> Batch:
        b = self.buffer.sample(self.config.sac.batch_size)
        t = lambda x: torch.as_tensor(x, device=self.device)
        discount = self.config.sac.discount * (1.0 - b["terminal"].astype(np.float32))
        return Batch(
            obs=t(b["obs"]), action=t(b["action"]), reward=t(b["reward"]), discount=t(discount),
            next_obs=t(b["next_obs"]), extra=t(b["extra"]) if self.extra_dim else None,
            next_extra=t(b["next_extra"]) if self.extra_dim else None,
        )

    def _learning_started(self) -> bool:
        return self.steps >= self.config.sac.warmup_steps

    def _owed_updates(self) -> int:
        if not self._learning_started():
            return 0
        return (self.steps - self.config.sac.warmup_steps + 1) * self.config.utd - self.learner.updates

    def _add(self, tr: dict) -> None:
        self.buffer.add(
            tr["obs"], tr["action"], tr["reward"], tr["next_obs"], tr["terminated"], tr["truncated"],
            tr["extra"], tr["next_extra"], tr["worker"],
        )
        self.steps += 1
        if "episode" in tr:
            self.episodes += 1
            self.worker_episodes[tr["worker"]] = self.worker_episodes.get(tr["worker"], 0) + 1
            self.last_return = tr["episode"]["episode_return"]
            row = {"step": self.steps, "wall_time": round(self.wall_time(), 2), "episode": self.episodes,
                   **tr["episode"], **self.last_losses, "sps": round(self._sps(), 2)}
            run_dir.append_log(self.out, row)

    def _sps(self) -> float:
        elapsed = time.time() - self._t0
        return (self.steps - self._start_steps) / elapsed if elapsed > 0 else 0.0

    def evaluate(self) -> dict:
        """Deterministic rollout from the fixed initial state; F1s without audio."""
        policy = self.deterministic_policy(self.eval_env)
        result = rollout.rollout(self.eval_env, policy, seed=self.config.seed)
        m = result.metrics(with_audio=False)
        return {f"eval/{k}": m[k] for k in ("note_f1", "onset_f1", "velocity_f1", "velocity_mae", "episode_return")}

    def deterministic_policy(self, env: CantabileEnv):
        return checkpoints.policy_from(self.checkpoint_config(self.steps), self.policy_tensors(), env)

    def _maybe_milestones(self, previous_steps: int) -> None:
        cfg = self.config
        if self.base_at is not None and previous_steps < self.base_at <= self.steps:
            checkpoints.save_checkpoint(self.out / "base", self.checkpoint_config(self.steps), self.policy_tensors())
            if (self.out / checkpoints.METRICS).exists():
                atomic_write_bytes(self.out / "base" / checkpoints.METRICS, (self.out / checkpoints.METRICS).read_bytes())
        if previous_steps // cfg.eval_every < self.steps // cfg.eval_every and self._learning_started():
            row = {"step": self.steps, "wall_time": round(self.wall_time(), 2), **self.evaluate()}
            run_dir.append_log(self.out, row)
        if previous_steps // cfg.checkpoint_every < self.steps // cfg.checkpoint_every:
            self.save()
        elif cfg.save_every_s and time.time() - self._last_save >= cfg.save_every_s:
            self.save()

    def _running(self) -> bool:
        return self.steps < self.config.steps and self._stop_signal is None

    def _install_stop_handlers(self):
        """SIGTERM / SIGINT end the run cleanly: the loop stops, the state is saved, and a
        later `cantabile train` with the same arguments resumes from exactly there."""
        if threading.current_thread() is not threading.main_thread():
            return {}

        def request_stop(signum, _frame):
            self._stop_signal = signal.Signals(signum).name

        return {sig: signal.signal(sig, request_stop) for sig in STOP_SIGNALS}

    def run(self) -> Path:
        cfg = self.config
        self._t0 = self._last_save = time.time()
        self._start_steps = self.steps
        self._stop_signal = None
        previous_handlers = self._install_stop_handlers()
        if self.resumed_from is not None:
            print(f"resuming {self.out} at step {self.resumed_from:,} of {cfg.steps:,}", flush=True)
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=self.steps, unit="step", dynamic_ncols=True, desc=f"{self.song.name}/{cfg.method}")
        try:
            if self.steps < cfg.steps:
                if cfg.concurrent:
                    self._run_concurrent(bar)
                else:
                    self._run_sequential(bar)
            if self._stop_signal is not None:
                self.save()
                print(f"{self._stop_signal}: stopped at step {self.steps:,} of {cfg.steps:,}; state saved in "
                      f"{self.out}; the same command resumes it", flush=True)
                return self.out
            final = {"step": self.steps, "wall_time": round(self.wall_time(), 2), **self.evaluate(), "final": True}
            run_dir.append_log(self.out, final)
            self.save()
        finally:
            for sig, handler in previous_handlers.items():
                signal.signal(sig, handler)
            if bar is not None:
                bar.close()
            self.release()
        return self.out

    def _progress(self, bar, n: int) -> None:
        if bar is None:
            return
        bar.update(n)
        if self.steps % 50 == 0:
            bar.set_postfix(sps=f"{self._sps():.1f}", ret="-" if self.last_return is None else f"{self.last_return:.1f}")

    def _learn(self) -> None:
        owed = max(self._owed_updates(), 0)
        if owed and self.config.concurrent and self._prefetch is None:
            self._prefetch = Prefetcher(self._batch)
        for _ in range(owed):
            batch = self._prefetch.get() if self._prefetch is not None else self._batch()
            self.last_losses = self.learner.update(batch)

    def _run_sequential(self, bar) -> None:
        sim = Simulator(self.config, 0, self.base_state, self.worker_episodes.get(0, 0), self._pianist_base_config())
        while self._running():
            sim.acting.actor.load_state_dict(layers.export_actor_state(self.learner.actor))
            previous = self.steps
            self._add(sim.step(random=not self._learning_started()))
            self._learn()
            self._maybe_milestones(previous)
            self._progress(bar, 1)

    def _run_concurrent(self, bar) -> None:
        cfg = self.config
        ctx = mp.get_context("spawn")
        shared = {k: v.clone().share_memory_() for k, v in layers.export_actor_state(self.learner.actor).items()}
        version, lock = ctx.Value("q", 1 if self._learning_started() else 0), ctx.Lock()
        allowed, produced = ctx.Value("q", 0), ctx.Value("q", self.steps)
        out_queue, stop = ctx.Queue(), ctx.Event()
        allowed.value = self._allowance()
        procs = [
            ctx.Process(
                target=worker_main,
                args=(cfg, w, self.base_state, self.worker_episodes.get(w, 0), shared, version, lock, allowed, produced, out_queue, stop,
                      self._pianist_base_config()),
                daemon=True,
            )
            for w in range(cfg.workers)
        ]
        # Blocked while they start (the mask is inherited): a stop signal then waits for the
        # learner's handler rather than killing a worker before it can ignore it.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            for p in procs:
                p.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        updates_since_sync = 0
        try:
            while self._running():
                chunk = self._next_chunk(out_queue, procs)
                if chunk is None:  # asked to stop while waiting
                    break
                if isinstance(chunk, dict):
                    raise RuntimeError(chunk["error"])
                for tr in chunk:
                    if not self._running():
                        break
                    previous = self.steps
                    self._add(tr)
                    before = self.learner.updates
                    self._learn()
                    updates_since_sync += self.learner.updates - before
                    if updates_since_sync >= 25 or (version.value == 0 and self._learning_started()):
                        with lock:
                            for k, v in layers.export_actor_state(self.learner.actor).items():
                                shared[k].copy_(v)
                            version.value += 1
                        updates_since_sync = 0
                    self._maybe_milestones(previous)
                    self._progress(bar, 1)
                    allowed.value = self._allowance()
        finally:
            if self._prefetch is not None:
                self._prefetch.close()
                self._prefetch = None
            stop.set()
            for p in procs:
                p.join(timeout=10)
                if p.is_alive():
                    p.terminate()

    def _next_chunk(self, out_queue, procs, poll_s: float = 0.5, patience_polls: int = 240):
        """The workers' next transitions; None when a stop was requested meanwhile.

        Patience counts consecutive empty polls (240 x 0.5 s: two minutes of the learner's
        own waiting), not wall-clock time: a run paused with SIGSTOP, or a machine that
        slept, resumes with its clock far ahead, and must not take that for workers that
        stopped responding.
        """
        empty_polls = 0
        while self._stop_signal is None:
            try:
                return out_queue.get(timeout=poll_s)
            except queue_lib.Empty:
                if self._stop_signal is not None:
                    break
                empty_polls += 1
                dead = [p.exitcode for p in procs if not p.is_alive()]
                if len(dead) == len(procs) or empty_polls >= patience_polls:
                    raise RuntimeError(f"simulation workers stopped responding (exit codes {dead})")
        return None

    def _allowance(self) -> int:
        """Environment steps the workers may have taken so far."""
        warmup = self.config.sac.warmup_steps
        if self.steps < warmup:
            return warmup + LEAD_STEPS
        return max(self.steps, warmup + self.learner.updates // self.config.utd) + LEAD_STEPS




def train(config: TrainConfig) -> Path:
    """Trains (or resumes) a run; returns its checkpoint directory."""
    return Trainer(config).run()
