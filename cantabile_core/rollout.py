"""One deterministic episode: song -> environment -> performance -> audio -> metrics.

The CLI, the trainer's evaluation and the studio all call `rollout`; `write_rollout`
writes the files the CLI promises (performance/reference MIDI and WAV, metrics.json).
"""

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from cantabile_core import audio, checkpoints, kinematic, metrics, performance as perf_io
from cantabile_core.env import CantabileEnv, TaskConfig
from cantabile_core.files import atomic_write_bytes

Policy = Callable[[np.ndarray], np.ndarray]


def zero_policy(env: CantabileEnv) -> Policy:
    action = np.clip(np.zeros(env.action_dim, dtype=np.float32), env.action_low, env.action_high)
    return lambda observation: action


def random_policy(env: CantabileEnv, seed: int = 0) -> Policy:
    rng = np.random.default_rng(seed)
    return lambda observation: rng.uniform(env.action_low, env.action_high).astype(np.float32)


def kinematic_policy(env: CantabileEnv, seed: int = 0, plan: Optional[int] = None, fingering: str = "auto") -> Policy:
    """The score-driven pianist (`kinematic.py`): IK toward fingertip targets planned from
    the score, at the current plan or an earlier one (the base a shipped residual learnt on),
    fingered as `fingering` says (`kinematic.FINGERINGS`)."""
    return kinematic.KinematicPianist(env, plan=kinematic.PLANS[plan] if plan is not None else None, fingering=fingering)


def _earlier_plan(version: int) -> Callable[[CantabileEnv, int, str], Policy]:
    return lambda env, seed, fingering: kinematic_policy(env, seed, version, fingering=fingering)


UNTRAINED_POLICIES = {"zero": lambda env, seed, fingering: zero_policy(env),
                      "random": lambda env, seed, fingering: random_policy(env, seed),
                      "kinematic": lambda env, seed, fingering: kinematic_policy(env, seed, fingering=fingering),
                      **{f"kinematic_plan{v}": _earlier_plan(v) for v in kinematic.PLANS if v != kinematic.PLAN.version}}


def task_fingering(fingering: str) -> str:
    """The env's fingering mode for a pianist's fingering: a refingered score keeps its
    labels (the env observes and rewards those); the others are the env's own."""
    return "labels" if fingering == "refingered" else fingering


def untrained_policy(name: str, env: CantabileEnv, seed: int = 0, fingering: str = "auto") -> Policy:
    """A policy that needs no checkpoint, by name (the CLI's --policy); `fingering` is the
    kinematic pianist's (the others play without one)."""
    if name not in UNTRAINED_POLICIES:
        raise ValueError(f"unknown policy {name!r}; valid: {', '.join(UNTRAINED_POLICIES)}")
    return UNTRAINED_POLICIES[name](env, seed, fingering)


def build_policy(source, song, intensity: float = 1.0, seed: int = 0,
                 fingering: str = "auto") -> Tuple[CantabileEnv, Policy]:
    """The one place a policy is built, with the environment it plays in: `source` names
    an untrained policy (zero, random, kinematic) or is a checkpoint (directory or loaded),
    which plays in the task it trained in (fingering mode included)."""
    if isinstance(source, str) and source in UNTRAINED_POLICIES:
        env = CantabileEnv(song, TaskConfig(intensity=intensity, fingering=task_fingering(fingering)), seed=seed)
        env.reset(seed=seed)  # dm_control builds the final Physics on the first reset
        return env, untrained_policy(source, env, seed, fingering)
    ckpt = source if isinstance(source, checkpoints.Checkpoint) else checkpoints.load_checkpoint(Path(source))
    env = CantabileEnv(song, checkpoints.task_config(ckpt.config, intensity), seed=seed)
    return env, checkpoints.load_policy(ckpt, env)


@dataclass
class RolloutResult:
    env: CantabileEnv
    steps: int
    episode_return: float
    key_states: np.ndarray  # (steps, 88) bool, piano activation after each step
    reward_terms: Dict[str, float] = field(default_factory=dict)  # summed over the episode

    @property
    def performance(self):
        return self.env.task.performance

    @property
    def targets(self):
        return self.env.task.targets

    def performance_midi(self):
        return perf_io.performance_midi(self.performance, self.steps)

    def reference_midi(self):
        return perf_io.reference_midi(self.targets, self.performance.intensity or [self.env.task.intensity])

    def note_f1(self) -> float:
        """RoboPianist's key-press F1 from the simulated key states."""
        return metrics.frame_f1(self.targets.active[: self.steps], self.key_states)

    def metrics(self, tau: float = 8, with_audio: bool = True) -> Dict[str, Optional[float]]:
        reference, performance = self.reference_midi(), self.performance_midi()
        ref_onsets = metrics.onsets_of(metrics.notes_of(reference))
        perf_onsets = metrics.onsets_of(metrics.notes_of(performance))
        result: Dict[str, Optional[float]] = {"note_f1": self.note_f1()}
        result.update(metrics.onset_metrics(ref_onsets, perf_onsets, tau))
        if with_audio:
            result.update(
                metrics.audio_metrics(audio.render(reference), audio.render(performance), audio.SAMPLE_RATE)
            )
        result["steps"] = self.steps
        result["episode_return"] = self.episode_return
        return result


def rollout(
    env: CantabileEnv,
    policy: Policy,
    seed: int = 0,
    on_step: Optional[Callable[[CantabileEnv, object], None]] = None,
) -> RolloutResult:
    """Plays one full episode from the seeded initial state (at the env's intensity);
    `on_step(env, step_result)` sees each step as it is played (diagnostics)."""
    observation = env.reset(seed=seed)
    key_states: List[np.ndarray] = []
    total, terms = 0.0, {}
    while True:
        result = env.step(policy(observation))
        key_states.append(env.task.piano.activation.copy())
        total += result.reward
        for name, value in result.info.items():
            terms[name] = terms.get(name, 0.0) + float(value)
        if on_step is not None:
            on_step(env, result)
        observation = result.observation
        if result.terminated or result.truncated:
            break
    return RolloutResult(env, len(key_states), total, np.array(key_states), terms)


def write_rollout(result: RolloutResult, out: Path, tau: float = 8) -> Dict[str, Optional[float]]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reference, performance = result.reference_midi(), result.performance_midi()
    perf_io.write_midi(performance, out / "performance.mid")
    perf_io.write_midi(reference, out / "reference.mid")
    # Metrics are computed from the files just written, exactly as score-metrics would.
    reference_file = metrics.load_midi(out / "reference.mid")
    performance_file = metrics.load_midi(out / "performance.mid", require_notes=False)
    reference_audio, performance_audio = audio.render(reference_file), audio.render(performance_file)
    audio.write_wav(performance_audio, out / "performance.wav")
    audio.write_wav(reference_audio, out / "reference.wav")
    scores = metrics.score_midi(reference_file, performance_file, tau, reference_audio, performance_audio)
    scores["note_f1"] = result.note_f1()
    scores["steps"] = result.steps
    scores["episode_return"] = result.episode_return
    atomic_write_bytes(out / "metrics.json", (json.dumps(scores, indent=2) + "\n").encode())
    return scores
