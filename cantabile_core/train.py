"""Training: SAC base policies and finger-only residuals, concurrent and resumable.

One function, `train(TrainConfig)`, serves the CLI, the studio's jobs and the tests.

The methods and their compute-matched budgets are in `protocols.py`. A baseline run
(robopianist or e2e) saves a base checkpoint at 8/11 of its steps in DIR/base, so the
residual methods reuse the baselines' runs.

Throughput: the learner is the bottleneck, so simulation runs in worker processes
(one per core left over) while the learner updates; the worker may run at most
`lead` steps ahead of `updates / utd`, which keeps one update per environment step.
`concurrent=False` is the plain sequential loop (step, then update) for comparison.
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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np
import torch

from cantabile_core import checkpoints, hardware, layers, learner_state, residual, rollout, songs
from cantabile_core import constants as C
from cantabile_core import sac as sac_lib
from cantabile_core.env import CantabileEnv, TaskConfig
from cantabile_core.files import atomic_write_bytes
from cantabile_core.protocols import BASE_FRACTION, METHODS, PROTOCOLS
from cantabile_core.replay import ReplayBuffer

KINEMATIC_BASE = checkpoints.KINEMATIC_BASE
LEAD_STEPS = 16  # how far simulation may run ahead of the learner


COMPILE_MIN_STEPS = 20_000


def _use_bf16(config: "TrainConfig", device: torch.device) -> bool:
    if config.bf16 != "auto":
        return config.bf16 == "on"
    return hardware.native_bf16(device)


def core_share(runs: int = 1, reserved: int = 0) -> int:
    """Learner threads for each of `runs` runs sharing this machine's cores, less
    `reserved` cores kept for other work (at least one thread each)."""
    return max(1, ((os.cpu_count() or 1) - reserved) // max(runs, 1))


def learner_threads(config: "TrainConfig") -> int:
    """The learner's torch threads: `config.threads`, or else every core. The simulation
    workers take little of theirs (3 ms a step against a learner's 30-90 ms update), and
    an update on two threads measured 52 against 87 ms on one (Skylake, fp32)."""
    return config.threads or core_share()


def _use_compile(config: "TrainConfig", device: torch.device) -> bool:
    if config.compile != "auto":
        return config.compile == "on"
    has_compiler = any(shutil.which(cc) for cc in ("g++", "c++", "clang++"))
    return device.type == "cpu" and has_compiler and config.steps >= COMPILE_MIN_STEPS


class TrainError(ValueError):
    """Bad training input; the message names the problem and what is valid."""


@dataclass
class TrainConfig:
    song: str
    method: str
    out: Path
    steps: Optional[int] = None
    """environment steps; default: the protocol's budget for the method"""
    protocol: str = "cpu"
    seed: int = 0
    intensity_randomization: bool = False
    base: Optional[Union[Path, str]] = None
    """base for --method residual: a checkpoint directory, or "kinematic" (the
    score-driven pianist, rebuilt from the song rather than stored as weights)"""
    utd: int = 1
    """updates per environment step"""
    workers: int = 1
    """simulation worker processes (concurrent mode)"""
    concurrent: bool = True
    eval_every: int = 10_000
    checkpoint_every: int = 25_000
    save_every_s: float = 600.0
    """also save the resumable state at least this often (wall clock; 0 disables), so an
    interruption costs minutes of training rather than up to `checkpoint_every` steps"""
    residual_alpha: float = C.RESIDUAL_ALPHA
    residual_mask: str = "fingers"
    device: str = "auto"
    threads: Optional[int] = None
    """torch threads for the learner; None: every core (see `learner_threads`)"""
    progress: bool = True
    hide_fingering: bool = False
    """train as if the song had no fingering labels (then fingering is discovered)"""
    fingering: str = "auto"
    """labels | ot | auto (labels when the song has them, else ot)"""
    compile: str = "auto"
    """on | off | auto: torch.compile the learner's losses (auto: on a CPU with a C++
    compiler, for runs of at least COMPILE_MIN_STEPS, where the compile time pays back)"""
    bf16: str = "auto"
    """on | off | auto: bf16 autocast in the learner (auto: where the device has native
    bf16 matmuls, `hardware.native_bf16`; emulated bf16 is slower than fp32)"""
    sac: sac_lib.SACConfig = field(default_factory=sac_lib.SACConfig)
    learner: sac_lib.LearnerOptions = field(default_factory=sac_lib.LearnerOptions)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.base is not None and str(self.base) != KINEMATIC_BASE:
            self.base = Path(self.base)
        if self.method not in METHODS:
            raise TrainError(f"unknown method {self.method!r}; valid: {', '.join(METHODS)}")
        if self.protocol not in PROTOCOLS:
            raise TrainError(f"unknown protocol {self.protocol!r}; valid: {', '.join(PROTOCOLS)}")
        if self.method == "residual" and self.base is None:
            raise TrainError("--method residual needs --base CHECKPOINT (a robopianist or e2e checkpoint) or --base kinematic")
        if self.method != "residual" and self.base is not None:
            raise TrainError(f"--base is only for --method residual, not {self.method!r}")
        if self.steps is None:
            budget = PROTOCOLS[self.protocol]
            self.steps = budget["residual"] if self.method == "residual" else budget["baseline"]
        if self.steps <= 0:
            raise TrainError(f"--steps must be positive, got {self.steps}")
        if self.utd < 1:
            raise TrainError(f"--utd must be at least 1, got {self.utd}")
        if self.workers < 1:
            raise TrainError(f"--workers must be at least 1, got {self.workers}")
        for option, value in (("--eval-every", self.eval_every), ("--checkpoint-every", self.checkpoint_every)):
            if value < 1:
                raise TrainError(f"{option} must be a positive number of steps, got {value}")
        if self.save_every_s < 0:
            raise TrainError(f"--save-every-minutes must be 0 (off) or positive, got {self.save_every_s / 60:g}")
        for option in ("compile", "bf16"):
            if getattr(self, option) not in ("auto", "on", "off"):
                raise TrainError(f"--{option} must be auto, on or off, got {getattr(self, option)!r}")
        if self.threads is not None and self.threads < 1:
            raise TrainError(f"--threads must be at least 1, got {self.threads}")
        residual.action_mask([], self.residual_mask)  # validates the name

    def reward_weights(self):
        if self.method == "robopianist":
            return 0.0, 0.0
        return C.LAMBDA_VEL, C.LAMBDA_ONSET

    def task_config(self) -> TaskConfig:
        lambda_vel, lambda_onset = self.reward_weights()
        return TaskConfig(
            lambda_vel=lambda_vel,
            lambda_onset=lambda_onset,
            intensity_randomization=self.intensity_randomization,
            fingering=self.fingering,
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["out"], d["base"] = str(self.out), (str(self.base) if self.base else None)
        return d

    @property
    def kinematic_base(self) -> bool:
        return self.method == "residual" and str(self.base) == KINEMATIC_BASE


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def load_song(config: TrainConfig):
    song = songs.load(config.song)
    if config.hide_fingering:
        from robopianist.music import midi_file

        seq = type(song.midi.seq)()
        seq.CopyFrom(song.midi.seq)
        for note in seq.notes:
            note.part = 0
        song = songs.Song(song.name, midi_file.MidiFile(seq=seq), song.source + " (fingering hidden)")
    return song


# --- Policies as the simulation sees them --------------------------------------------


class Acting:
    """What a simulation worker needs to act: the actor (and a frozen base, for a residual)."""

    def __init__(self, env: CantabileEnv, config: TrainConfig, base_state: Optional[dict]):
        self.env = env
        self.residual = config.method == "residual"
        act_dim = env.action_dim
        if self.residual:
            if config.kinematic_base:
                base = checkpoints.kinematic_base(env)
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


def _episode_seed(seed: int, worker: int, episode: int) -> int:
    return (seed * 1_000_003 + worker * 10_007 + episode) % (2**31)


class Simulator:
    """Steps one environment with the current actor, yielding transitions."""

    def __init__(self, config: TrainConfig, worker: int, base_state: Optional[dict], episode: int = 0):
        torch.set_num_threads(1)
        self.config, self.worker = config, worker
        self.env = CantabileEnv(load_song(config), config.task_config(), seed=config.seed)
        self.acting = Acting(self.env, config, base_state)
        self.rng = np.random.default_rng(_episode_seed(config.seed, worker, 10**6 + episode))
        self.episode = episode
        self._start_episode()

    def _start_episode(self) -> None:
        self.obs = self.env.reset(seed=_episode_seed(self.config.seed, self.worker, self.episode))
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


def _worker_main(config, worker, base_state, episode, shared, version, lock, allowed, produced, out_queue, stop):
    """Simulation process: step while credit lasts, pick up new actor weights, ship transitions."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the learner stops us
    try:
        sim = Simulator(config, worker, base_state, episode)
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
    except Exception as error:  # report, do not hang the learner
        import traceback

        out_queue.put({"error": f"worker {worker}: {error}\n{traceback.format_exc()}"})


# --- Persistence ---------------------------------------------------------------------


def _swap_in(tmp: Path, final: Path) -> None:
    """Replaces directory `final` by `tmp` so that a kill leaves one of them whole."""
    old = final.with_name(final.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


def _exclusive_lock(out: Path):
    """One trainer per run directory: a second one (an orphan, a double click) fails fast."""
    import fcntl

    handle = open(out / ".train.lock", "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise TrainError(f"{out} is being trained by another process; wait for it or use another --out") from None
    return handle


def _train_state_dir(out: Path) -> Optional[Path]:
    for candidate in (out / "train_state", out / "train_state.old"):
        if (candidate / "state.json").is_file():
            return candidate
    return None


def _append_log(out: Path, row: dict) -> None:
    with open(out / checkpoints.METRICS, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()


def _truncate_log(out: Path, step: int) -> None:
    rows = [r for r in checkpoints.read_metrics(out) if r.get("step", 0) <= step]
    atomic_write_bytes(out / checkpoints.METRICS, "".join(json.dumps(r) + "\n" for r in rows).encode())


# --- The trainer ---------------------------------------------------------------------


class Trainer:
    def __init__(self, config: TrainConfig):
        self.config = config
        self.device = resolve_device(config.device)
        torch.set_num_threads(learner_threads(config))
        self.out = config.out
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = _exclusive_lock(self.out)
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
        self.song = load_song(config)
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
                raise TrainError(f"{config.base} is itself a residual; a base must be a robopianist or e2e checkpoint")
            self.base_state = {k[len("actor.") :]: v for k, v in base.tensors.items() if k.startswith("actor.")}
            self.base_config = base.config
            extra_dim = env.action_dim
            low, high = residual.box(env.action_dim)
        else:
            low, high = env.action_low, env.action_high
        layout = env.observation_layout
        sparse_columns = self._sparse_columns(layout)
        saved = _train_state_dir(self.out)
        if saved is not None:  # a resumed run keeps its critics' and optimisers' layout
            previous = json.loads((saved / "state.json").read_text())["config"].get("learner")
            if previous:  # compile and bf16 are decided afresh (the saved state depends on neither)
                previous.pop("compile", None)
                previous.pop("bf16", None)
                config.learner = sac_lib.LearnerOptions(**previous)
        config.learner = replace(config.learner, compile=_use_compile(config, self.device),
                                 bf16=_use_bf16(config, self.device))
        self._new_learner = lambda options: sac_lib.SACLearner(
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
        self._prefetch: Optional["_Prefetcher"] = None
        self.resumed_from: Optional[int] = None
        self.base_at = int(round(config.steps * BASE_FRACTION)) if config.method != "residual" else None
        self._replay_cls = ReplayBuffer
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
            "observation": {"dim": env.observation_dim, "layout": env.observation_layout},
            "action": {
                "dim": env.action_dim, "names": env.action_names,
                "low": env.action_low.tolist(), "high": env.action_high.tolist(),
            },
            "reward": {"lambda_vel": lambda_vel, "lambda_onset": lambda_onset},
            "task": {**asdict(cfg.task_config()), "fingering": self.eval_env.task.fingering_mode
                     if self.eval_env.task.fingering_mode in ("ot", "labels") else cfg.fingering},
            "sac": cfg.sac.to_dict(),
            "residual": None,
            "device": str(self.device),
            "host": {"cpus": os.cpu_count(), "machine": platform.machine(), "cpu_model": hardware.cpu_info()["model"],
                     "gpu": torch.cuda.get_device_name(self.device) if self.device.type == "cuda" else None},
            "learner": {"bf16": cfg.learner.bf16, "compiled": cfg.learner.compile, "threads": learner_threads(cfg)},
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
                    **({"kinematic": self.base_config["kinematic"]} if cfg.kinematic_base else {}),
                },
            }
        return config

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
            from safetensors.torch import save_file

            save_file({k: v.detach().cpu().contiguous() for k, v in self.learner.state_tensors().items()}, str(tmp / "learner.safetensors"))
            state = {
                "steps": self.steps, "episodes": self.episodes, "worker_episodes": self.worker_episodes,
                "wall_time": self.wall_time(), "torch_rng": torch.get_rng_state().tolist(),
                "config": self.config.to_dict(),
            }
            (tmp / "state.json").write_text(json.dumps(state))
            _swap_in(tmp, self.out / "train_state")
            self._last_save = time.time()
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def _resume(self) -> None:
        state_dir = _train_state_dir(self.out)
        if state_dir is None:
            if (self.out / checkpoints.METRICS).exists():
                (self.out / checkpoints.METRICS).unlink()  # a run that never checkpointed starts over
            return
        from safetensors.torch import load_file

        state = json.loads((state_dir / "state.json").read_text())
        previous = state["config"]
        for key, before, now in _run_identity(previous, self.config):
            if before != now:
                raise TrainError(
                    f"{self.out} holds a run with {key}={before!r}, not {now!r}; "
                    "use another --out or the same settings to resume"
                )
        if self.config.kinematic_base and checkpoints.is_checkpoint(self.out):
            saved_base = checkpoints.load_checkpoint(self.out).config["residual"]["base"]
            try:
                checkpoints.check_kinematic_base(saved_base)
            except checkpoints.CheckpointError as error:
                raise TrainError(f"{self.out}: cannot resume: {error}") from None
        tensors = load_file(str(state_dir / "learner.safetensors"))
        if learner_state.is_legacy_state(tensors):
            # Saved before the layout-free format, in the layout it trained in (the sparse
            # one, compiled or not): read it into that layout, then carry it over.
            legacy = self._new_learner(replace(self.config.learner, compile=False))
            legacy.load_state_tensors(tensors)
            tensors = legacy.state_tensors()
        self.learner.load_state_tensors(tensors)
        self.buffer = self._replay_cls.load(state_dir / "replay")
        self.buffer._open = {}  # the interrupted episodes restart
        self.steps, self.episodes = state["steps"], state["episodes"]
        self.worker_episodes = {int(k): v for k, v in state["worker_episodes"].items()}
        self.wall_offset = state["wall_time"]
        torch.set_rng_state(torch.tensor(state["torch_rng"], dtype=torch.uint8))
        _truncate_log(self.out, self.steps)
        self.resumed_from = self.steps

    def wall_time(self) -> float:
        return self.wall_offset + (time.time() - self._t0 if hasattr(self, "_t0") else 0.0)

    # Learning.

    def _batch(self) -> sac_lib.Batch:
        b = self.buffer.sample(self.config.sac.batch_size)
        t = lambda x: torch.as_tensor(x, device=self.device)
        discount = self.config.sac.discount * (1.0 - b["terminal"].astype(np.float32))
        return sac_lib.Batch(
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
            _append_log(self.out, row)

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
            _append_log(self.out, row)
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

        return {sig: signal.signal(sig, request_stop) for sig in (signal.SIGTERM, signal.SIGINT)}

    def run(self) -> Path:
        cfg = self.config
        self._t0 = self._last_save = time.time()
        self._start_steps = self.steps
        self._stop_signal: Optional[str] = None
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
            _append_log(self.out, final)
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
            self._prefetch = _Prefetcher(self._batch)
        for _ in range(owed):
            batch = self._prefetch.get() if self._prefetch is not None else self._batch()
            self.last_losses = self.learner.update(batch)

    def _run_sequential(self, bar) -> None:
        sim = Simulator(self.config, 0, self.base_state, self.worker_episodes.get(0, 0))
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
                target=_worker_main,
                args=(cfg, w, self.base_state, self.worker_episodes.get(w, 0), shared, version, lock, allowed, produced, out_queue, stop),
                daemon=True,
            )
            for w in range(cfg.workers)
        ]
        for p in procs:
            p.start()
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


_IDENTITY = ("song", "method", "seed", "intensity_randomization", "hide_fingering", "fingering")
_RESIDUAL_IDENTITY = ("base", "residual_alpha", "residual_mask")


def _run_identity(saved: dict, config: TrainConfig):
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


class _Prefetcher:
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


def train(config: TrainConfig) -> Path:
    """Trains (or resumes) a run; returns its checkpoint directory."""
    return Trainer(config).run()
