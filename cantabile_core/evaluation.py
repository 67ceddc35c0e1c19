"""Evaluation: the main comparison table, the tolerance table and the intensity sweep.

Every row is one deterministic rollout (mean action, seed 0 initial state) of one
checkpoint, scored with the six metrics; relative change is against the row whose
method is `robopianist` (the RoboPianist-reward baseline), when there is one.
"""

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from cantabile_core import checkpoints, metrics, rollout
from cantabile_core import constants as C
from cantabile_core.env import CantabileEnv

SWEEP = tuple(np.round(np.arange(C.INTENSITY_MIN, C.INTENSITY_MAX + 1e-4, 0.1), 2))


class EvalError(ValueError):
    pass


def method_label(config: dict) -> str:
    if config.get("residual"):
        base = config["residual"]["base"]["method"]
        return "residual_" + {"robopianist": "rp", checkpoints.KINEMATIC_BASE: "kinematic",
                              checkpoints.REHEARSED_BASE: "rehearsed"}.get(base, "e2e")
    label = config["method"]
    label += "_ir" if config.get("intensity_randomization") else ""
    # trained with the song's fingering labels hidden (discovered fingering on a labelled song)
    return label + ("_ot" if "labels hidden" in str(config.get("fingering", "")) else "")


# Policies that are the kinematic pianist refined (`method_label`): rehearsed, or a residual
# on it or on a rehearsal. Each is scored in RESULTS.md against the pianist it refines.
REFINES_KINEMATIC = ("kinematic_rehearsed", "residual_kinematic", "residual_rehearsed")


def default_policy(note_f1: Dict[str, float], methods: Dict[str, str]) -> Optional[str]:
    """The policy the studio plays a song with by default, of those scored (id -> Note F1 at
    c = 1, `methods`: id -> `method_label`): of those that refine the kinematic pianist, the
    one with the highest Note F1; where none is scored, the highest of all (the kinematic
    pianist among them); None when nothing is. The refined ones come first because they are
    the kinematic pianist with its strikes, fingers or fingertips corrected, and where the
    plain pianist scores as high on Note F1 (twinkle at c = 1: 0.914 on plan 13 against its
    plan-8 rehearsal's 0.913) the rehearsal still plays the dynamics it was rehearsed for
    (Velocity F1 0.686 against 0.412)."""
    refined = {k: v for k, v in note_f1.items() if methods.get(k) in REFINES_KINEMATIC}
    pool = refined or note_f1
    return max(pool, key=pool.get) if pool else None


def checkpoint_env(song, ckpt: checkpoints.Checkpoint, intensity: float = 1.0, seed: int = 0) -> CantabileEnv:
    """The task a checkpoint's policy plays in (its fingering mode, its look-ahead, ...) on
    `song` at intensity c; EvalError when the song cannot host it."""
    try:
        return CantabileEnv(song, checkpoints.task_config(ckpt.config, intensity), seed=seed)
    except ValueError as error:
        raise EvalError(f"{ckpt.path} cannot play {song.name}: {error}") from None


def checkpoint_rollout(song, ckpt: checkpoints.Checkpoint, intensity: float = 1.0,
                       seed: int = 0) -> Tuple[rollout.RolloutResult, CantabileEnv]:
    """One deterministic rollout of a checkpoint; at seed 0, exactly the one `cantabile eval` scores."""
    env = checkpoint_env(song, ckpt, intensity, seed)
    try:
        policy = checkpoints.load_policy(ckpt, env)
    except checkpoints.CheckpointError as error:
        raise EvalError(str(error)) from None
    with _one_thread():
        return rollout.rollout(env, policy, seed=seed), env


class _one_thread:
    """Policy arithmetic on one thread, so a checkpoint's rollout is bit-for-bit repeatable
    (summation order in a multi-threaded matmul can differ, and physics amplifies it)."""

    def __enter__(self):
        import torch

        self.before = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        import torch

        torch.set_num_threads(self.before)


def load(checkpoint: Path) -> checkpoints.Checkpoint:
    try:
        return checkpoints.load_checkpoint(checkpoint)
    except checkpoints.CheckpointError as error:
        raise EvalError(str(error)) from None


def evaluate_one(song, checkpoint: Path, intensity: float = 1.0, taus: Optional[Sequence[float]] = None) -> Dict:
    ckpt = load(checkpoint)
    result, _ = checkpoint_rollout(song, ckpt, intensity)
    row = {"checkpoint": str(checkpoint), "method": method_label(ckpt.config), "train_steps": ckpt.config["steps"],
           "seed": ckpt.config["seed"], **result.metrics()}  # metrics' "steps" is the episode length
    if taus:
        ref = metrics.onsets_of(metrics.notes_of(result.reference_midi()))
        perf = metrics.onsets_of(metrics.notes_of(result.performance_midi()))
        for tau in taus:
            row[f"velocity_f1@{tau:g}"] = metrics.onset_metrics(ref, perf, tau)["velocity_f1"]
    return row


def evaluate(song, checkpoint_dirs: Sequence[Path], taus=None, intensity: float = 1.0) -> List[Dict]:
    rows = [evaluate_one(song, Path(c), intensity, taus) for c in checkpoint_dirs]
    baseline = next((r for r in rows if r["method"] == "robopianist"), None)
    for row in rows:
        row["relative"] = {}
        if baseline is None:
            continue
        for key in metrics.METRIC_KEYS:
            a, b = row[key], baseline[key]
            row["relative"][key] = None if a is None or b in (None, 0) else (a - b) / abs(b)
    return rows


def _fmt(value, digits=3) -> str:
    return "  n/a" if value is None else f"{value:.{digits}f}"


def format_table(rows: List[Dict], taus=None) -> str:
    head = f"{'method':<16}{'trained':>10}{'NoteF1':>9}{'OnsetF1':>9}{'VelMAE':>9}{'VelF1':>9}{'Mel-L2':>9}{'LoudCorr':>10}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['method']:<16}{r['train_steps']:>10}{_fmt(r['note_f1']):>9}{_fmt(r['onset_f1']):>9}{_fmt(r['velocity_mae'], 2):>9}"
            f"{_fmt(r['velocity_f1']):>9}{_fmt(r['mel_l2'], 1):>9}{_fmt(r['loudness_corr']):>10}"
        )
    if any(r["relative"] for r in rows):
        lines += ["", "relative change vs robopianist (RoboPianist reward):"]
        for r in rows:
            rel = r["relative"]
            lines.append(f"{r['method']:<16}" + "".join(
                f"{k}={'n/a' if rel.get(k) is None else f'{100 * rel[k]:+.1f}%'}  " for k in metrics.METRIC_KEYS))
    if taus:
        lines += ["", f"{'method':<16}" + "".join(f"{'VelF1@' + format(t, 'g'):>11}" for t in taus)]
        for r in rows:
            lines.append(f"{r['method']:<16}" + "".join(f"{_fmt(r[f'velocity_f1@{t:g}']):>11}" for t in taus))
    return "\n".join(lines)


def untrained_rollout(song, name: str, intensity: float = 1.0, fingering: str = "auto",
                      seed: int = 0) -> Tuple[rollout.RolloutResult, CantabileEnv]:
    """One rollout of a policy that needs no checkpoint (the kinematic pianist, say)."""
    try:
        env, policy = rollout.build_policy(name, song, intensity, seed, fingering)
    except ValueError as error:
        raise EvalError(f"{name} cannot play {song.name}: {error}") from None
    return rollout.rollout(env, policy, seed=seed), env


def untrained_method(song, name: str, fingering: str, mode: str) -> str:
    """An untrained policy's method in the table: its name, `_ot` where it played a labelled
    score with the labels hidden (`mode`, the env's fingering mode), `_refingered` refingered."""
    return name + ("_ot" if mode == "ot" and song.has_fingering else "") + ("_refingered" if fingering == "refingered" else "")


def evaluate_untrained(song, name: str, fingering: str = "auto", taus: Optional[Sequence[float]] = None) -> Dict:
    """A table row for an untrained policy: `kinematic` with the song's labels,
    `kinematic_refingered` with the labels' hands and fingers planned for this hand,
    `kinematic_ot` with fingering discovered (labels hidden)."""
    result, env = untrained_rollout(song, name, fingering=fingering)
    row = {"checkpoint": None, "method": untrained_method(song, name, fingering, env.task.fingering_mode), "policy": name, "fingering": fingering, "train_steps": 0,
           "seed": 0, **result.metrics()}
    ref = metrics.onsets_of(metrics.notes_of(result.reference_midi()))
    perf = metrics.onsets_of(metrics.notes_of(result.performance_midi()))
    for tau in taus or ():
        row[f"velocity_f1@{tau:g}"] = metrics.onset_metrics(ref, perf, tau)["velocity_f1"]
    row["relative"] = {}
    return row


def intensity_sweep(song, source, levels: Sequence[float] = SWEEP) -> Dict:
    """Achieved intensity (mean realised / mean written velocity over matched onsets) per c,
    for a checkpoint directory or an untrained policy's name (`kinematic`)."""
    if isinstance(source, str) and source in rollout.UNTRAINED_POLICIES:
        play = lambda c: untrained_rollout(song, source, c)
    else:
        ckpt = load(source)
        play = lambda c: checkpoint_rollout(song, ckpt, c)
    rows = [_sweep_level(*play(float(c)), float(c)) for c in levels]
    pairs = [(r["commanded"], r["achieved"]) for r in rows if r["achieved"] is not None]
    slope = float(np.polyfit(*zip(*pairs), 1)[0]) if len(pairs) >= 2 else None
    return {"checkpoint": str(source), "song": song.name, "rows": rows, "slope": slope}


def _sweep_level(result: rollout.RolloutResult, env: CantabileEnv, c: float) -> Dict:
    """One rollout at commanded intensity c; achieved = mean realised / mean written velocity."""
    onset_velocity = env.task.targets.onset_velocity
    ref = metrics.onsets_of(metrics.notes_of(result.reference_midi()))
    perf = metrics.onsets_of(metrics.notes_of(result.performance_midi()))
    scores = metrics.onset_metrics(ref, perf)
    # Match as the metrics do, but pair each realised velocity with the *written* one.
    written = metrics.match_onsets([(f, k, int(onset_velocity[f, k])) for f, k, _ in ref], perf)
    achieved = float(np.mean([v for _, v in written]) / np.mean([g for g, _ in written])) if written else None
    return {"commanded": c, "achieved": achieved, "velocity_f1": scores["velocity_f1"],
            "matched_onsets": scores["matched_onsets"]}


def format_sweep(sweep: Dict) -> str:
    lines = [f"{'commanded c':>12}{'achieved':>10}{'VelF1':>8}{'matched':>9}"]
    for r in sweep["rows"]:
        lines.append(f"{r['commanded']:>12.2f}{_fmt(r['achieved']):>10}{_fmt(r['velocity_f1']):>8}{r['matched_onsets']:>9}")
    lines.append(f"slope of achieved vs commanded: {_fmt(sweep['slope'])} (1.0 = follows the command exactly)")
    return "\n".join(lines)
