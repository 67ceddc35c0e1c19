"""Checkpoint directories: weights in safetensors, a JSON config, the metrics log.

    DIR/config.json       song, method, observation layout and dims, action names and
                          bounds, reward weights, residual alpha/mask/base, steps, seed,
                          package version
    DIR/policy.safetensors  actor weights (and, for a residual, the frozen base actor's,
                          so a residual checkpoint is self-contained)
    DIR/metrics.jsonl     the training log
    DIR/train_state/      (runs only) learner and replay state for resuming

Every file is replaced atomically (temporary file + rename), weights before config, and
both carry the step count, so a kill at any moment leaves the previous checkpoint or the
new one, never a mix (a mismatch is detected and reported).
"""

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Optional, Tuple, Union

import numpy as np
import torch
from safetensors.torch import load_file, save

from cantabile_core import __version__, kinematic, residual
from cantabile_core.rl import sac
from cantabile_core.env import TaskConfig
from cantabile_core.files import atomic_write_bytes

FORMAT_VERSION = 1
CONFIG = "config.json"
WEIGHTS = "policy.safetensors"
METRICS = "metrics.jsonl"
# Beside a song's shipped checkpoints: Note F1 at c = 1 of each, and of the kinematic
# pianist, by the studio's policy id (scripts/results.py writes it; the studio's default
# policy is its highest).
NOTE_F1_FILE = "note_f1.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message says why."""


# A residual's base that is not stored as weights: the score-driven pianist, rebuilt from
# the song. Its config records the strike calibration's hash and the controller plan's
# fingerprint, so a residual is replayed on the plan it was trained on (`kinematic.PLANS`
# keeps every plan a residual may have learnt on) and never on another calibration.
KINEMATIC_BASE = "kinematic"


def kinematic_base_config(song_name: str) -> dict:
    """The base config of a residual trained now: on the current plan (`kinematic.PLAN`)."""
    return {"path": KINEMATIC_BASE, "method": KINEMATIC_BASE, "steps": 0, "song": song_name,
            "plan": kinematic.PLAN.version, "kinematic": kinematic.fingerprint()}


def kinematic_plan(base: dict, remedy: str = "retrain the residual on the current kinematic pianist") -> "kinematic.Plan":
    """The plan a residual's kinematic base (or a rehearsal) was built with; refuses one
    that no known plan or another strike calibration built."""
    try:
        return kinematic.plan_of(base.get("kinematic", {}))
    except ValueError as error:
        raise CheckpointError(f"{error}; {remedy}") from None


def kinematic_base(env, base: Optional[dict] = None):
    """The frozen kinematic base for `env`: at the plan `base` (a residual's saved base
    config) records, else the current one (the pianist needs the env's physics after a reset)."""
    env.reset()
    plan = kinematic_plan(base) if base is not None else kinematic.PLAN
    return kinematic.KinematicPianist(env, plan=plan)


# A rehearsal (`rehearsal.py`) is a checkpoint too: the kinematic pianist on the plan its
# config records, with the corrections its tensors hold (velocity aims, and leads in time).
REHEARSAL_TENSORS = ("rehearsal.intensities", "rehearsal.strokes", "rehearsal.offsets")
REHEARSAL_LEADS = "rehearsal.leads"  # when each strike starts; absent from rehearsals made before it (all 0)
REHEARSAL_PLACES = "rehearsal.places"  # the hand places it moved; absent from rehearsals made before it (none moved)


def rehearsal_tensors(rehearsal: "kinematic.Rehearsal") -> Dict[str, torch.Tensor]:
    arrays = (rehearsal.intensities, rehearsal.strokes, rehearsal.offsets)
    tensors = {name: torch.as_tensor(np.asarray(a)) for name, a in zip(REHEARSAL_TENSORS, arrays)}
    if rehearsal.leads is not None:
        tensors[REHEARSAL_LEADS] = torch.as_tensor(np.asarray(rehearsal.leads, dtype=np.int64))
    if rehearsal.places is not None:
        tensors[REHEARSAL_PLACES] = torch.as_tensor(np.asarray(rehearsal.places, dtype=np.float64))
    return tensors


def rehearsed_fingering(config: dict) -> str:
    """How a rehearsal's pianist fingers the score: the fingering it rehearsed with
    (`kinematic.FINGERINGS`; its choice of labels or refingered is in its config)."""
    fingering = str(config.get("fingering", "auto"))
    return fingering if fingering in kinematic.FINGERINGS else "auto"


def _search_changes(config: dict) -> list:
    """Every change a rehearsal's searches kept, in order: those of the searches it started
    from (`earlier`, a rehearsal again from another's fingers) and its own."""
    fingers = (config.get("rehearsal") or {}).get("fingers") or {}
    return list(fingers.get("earlier", ())) + list(fingers.get("changed", ()))


def _fingers_changed(config: dict) -> Dict[Tuple[int, int], Tuple[Optional[int], int]]:
    """Per note (onset, key) the searches gave another finger: its finger before the first
    change (None: a note the fingering left out) and after the last."""
    notes: Dict[Tuple[int, int], Tuple[Optional[int], int]] = {}
    for change in _search_changes(config):
        if "to" in change:
            note = (change["onset"], change["key"])
            notes[note] = (notes[note][0] if note in notes else change.get("from"), change["to"])
    return notes


def _finger_counts(config: dict) -> Tuple[int, int]:
    """(moved, added): the counts `fingers_moved` and `notes_added` give."""
    counted = (config.get("rehearsal") or {}).get("against_fingering")
    if counted is not None:
        return int(counted["moved"]), int(counted["added"])
    changed = _fingers_changed(config).values()
    return (sum(first is not None and first != last for first, last in changed),
            sum(first is None for first, _ in changed))


def fingers_moved(config: dict) -> int:
    """How many notes a rehearsal plays with other fingers than its fingering gives them
    (`rehearsal.search_fingers`; 0 for a rehearsal that did not search, or a checkpoint
    that is no rehearsal): as it recorded them against its fingering
    (`rehearsal.against_fingering`), else, for one saved before, from its searches' changes
    note by note (a note one search moved and a later one moved back is not moved)."""
    return _finger_counts(config)[0]


def notes_added(config: dict) -> int:
    """How many notes the fingering left out that a rehearsal plays (`fingers_moved` says
    how they are counted)."""
    return _finger_counts(config)[1]


def place_is_moved(place: float) -> bool:
    """Whether a chord's place (m, the sum of the search's moves for it) is off the plan's:
    moves of -1 and +1 cm add up to 0 only within float rounding."""
    return abs(place) > 1e-9


def places_moved(config: dict) -> int:
    """How many chords a rehearsal's search moved its hand's place for (`kinematic.Rehearsal.places`):
    each chord's last change is its place, and one the search moved back to 0 is not moved."""
    last = {(change["hand"], change["onset"]): change["place"] for change in _search_changes(config) if "place" in change}
    return sum(place_is_moved(place) for place in last.values())


def strikes_retimed(config: dict) -> int:
    """How many strikes a rehearsal starts off their written step (`kinematic.Rehearsal.leads`),
    at its rehearsed intensity nearest 1 (0 for one that moved none, or was made before)."""
    retimed = (config.get("rehearsal") or {}).get("retimed") or {}
    return int(retimed[min(retimed, key=lambda c: abs(float(c) - 1.0))]) if retimed else 0


def rehearsed_pianist(env, config: dict, tensors: Dict[str, torch.Tensor]):
    """The kinematic pianist a rehearsal checkpoint describes, for `env`."""
    return _rehearsed(env, config["rehearsal"]["base"], rehearsed_fingering(config), tensors)


def rehearsal_from_tensors(tensors: Dict[str, torch.Tensor]) -> "kinematic.Rehearsal":
    """The corrections a rehearsal checkpoint's `tensors` hold (`REHEARSAL_TENSORS`, and
    its leads and places where it has them); a ValueError if they do not fit together."""
    optional = {field: tensors[name].numpy() for field, name in (("leads", REHEARSAL_LEADS), ("places", REHEARSAL_PLACES))
                if name in tensors}
    return kinematic.Rehearsal(*(tensors[name].numpy() for name in REHEARSAL_TENSORS), **optional)


def _rehearsed(env, base: dict, fingering: str, tensors: Dict[str, torch.Tensor]):
    """The kinematic pianist on the plan `base` records, fingered `fingering`, with the
    rehearsal's corrections in `tensors` (`REHEARSAL_TENSORS`)."""
    missing = [name for name in REHEARSAL_TENSORS if name not in tensors]
    if missing:
        raise CheckpointError(f"a rehearsal checkpoint lacks the tensors {', '.join(missing)}")
    plan = kinematic_plan(base, "rehearse the song again (cantabile rehearse)")
    env.reset()
    try:
        rehearsal = rehearsal_from_tensors(tensors)
        return kinematic.KinematicPianist(env, plan=plan, rehearsal=rehearsal, fingering=fingering)
    except ValueError as error:
        raise CheckpointError(f"this rehearsal cannot play {env.song.name!r}: {error}; rehearse it again "
                              "(cantabile rehearse)") from None


# A residual may also learn on a rehearsal: the kinematic pianist with its corrections.
# Its config records the rehearsal's plan and fingering; the corrections travel in the
# residual's own tensors (base.rehearsal.*), so the residual is self-contained.
REHEARSED_BASE = "kinematic_rehearsed"
PIANIST_BASES = (KINEMATIC_BASE, REHEARSED_BASE)  # bases rebuilt from the song, not networks


def is_rehearsal(config: dict) -> bool:
    return bool(config.get("rehearsal"))


def rehearsed_base_config(ckpt: "Checkpoint") -> dict:
    """The base config of a residual trained on the rehearsal `ckpt`."""
    config = ckpt.config
    return {"path": str(ckpt.path), "method": REHEARSED_BASE, "steps": config["steps"], "song": config["song"],
            "plan": config["rehearsal"]["base"]["plan"], "kinematic": config["rehearsal"]["base"]["kinematic"],
            "fingering": rehearsed_fingering(config)}


def rehearsal_of(tensors: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """A rehearsal's corrections among a checkpoint's tensors."""
    return {name: tensors[name] for name in (*REHEARSAL_TENSORS, REHEARSAL_LEADS, REHEARSAL_PLACES) if name in tensors}


def pianist_base(env, base: dict, tensors: Optional[Dict[str, torch.Tensor]] = None):
    """A residual's frozen base when it is a pianist rather than a network (`base`: the
    residual config's base; `tensors`: a rehearsal's corrections, unprefixed): the
    kinematic pianist, or the rehearsed one; None for a network base."""
    if base["method"] == KINEMATIC_BASE:
        return kinematic_base(env, base)
    if base["method"] == REHEARSED_BASE:
        return _rehearsed(env, base, str(base.get("fingering", "auto")), tensors or {})
    return None


@dataclass
class Checkpoint:
    path: Path
    config: dict
    tensors: Dict[str, torch.Tensor]


def save_checkpoint(directory: Path, config: dict, tensors: Dict[str, torch.Tensor]) -> None:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = dict(config, format_version=FORMAT_VERSION, package_version=__version__)
    metadata = {"steps": str(config["steps"])}
    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata=metadata)
    atomic_write_bytes(directory / WEIGHTS, data)
    write_config(directory, config)


def write_config(directory: Path, config: dict) -> None:
    """Replaces a checkpoint's config atomically (after its tensors, when both change)."""
    atomic_write_bytes(Path(directory) / CONFIG, (json.dumps(config, indent=2) + "\n").encode())


def is_checkpoint(directory: Path) -> bool:
    return (Path(directory) / CONFIG).is_file() and (Path(directory) / WEIGHTS).is_file()


def _check_files(directory: Path) -> None:
    if not directory.is_dir():
        raise CheckpointError(f"no checkpoint at {directory}: not a directory")
    for name in (CONFIG, WEIGHTS):
        if not (directory / name).is_file():
            raise CheckpointError(f"{directory} is not a checkpoint: {name} is missing")


def read_config(directory: Path) -> dict:
    """A checkpoint's config, checked against its weights' header but without reading
    the weights (what listing policies needs: a few kB, not megabytes)."""
    directory = Path(directory)
    _check_files(directory)
    try:
        config = json.loads((directory / CONFIG).read_text())
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{directory / CONFIG} is not valid JSON: {error}") from None
    try:
        from safetensors import safe_open

        with safe_open(str(directory / WEIGHTS), "pt") as f:
            weight_steps = (f.metadata() or {}).get("steps")
    except Exception as error:
        raise CheckpointError(f"{directory / WEIGHTS} is not readable safetensors: {error}") from None
    if weight_steps is not None and str(config.get("steps")) != weight_steps:
        raise CheckpointError(
            f"{directory}: config is at step {config.get('steps')} but weights at step {weight_steps}"
        )
    return config


def load_checkpoint(directory: Path) -> Checkpoint:
    directory = Path(directory)
    config = read_config(directory)
    try:
        tensors = load_file(str(directory / WEIGHTS))
    except Exception as error:
        raise CheckpointError(f"{directory / WEIGHTS} is not readable safetensors: {error}") from None
    return Checkpoint(directory, config, tensors)


def read_metrics(directory: Path):
    """The metrics log as a list of dicts; a torn last line (a kill mid-write) is skipped."""
    path = Path(directory) / METRICS
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def env_spec(env) -> dict:
    """What a checkpoint's config records of the env its policy acts in (the shapes
    `check_compatible` holds a later env to): observation and action."""
    return {"observation": {"dim": env.observation_dim, "layout": env.observation_layout},
            "action": {"dim": env.action_dim, "names": env.action_names,
                       "low": env.action_low.tolist(), "high": env.action_high.tolist()}}


def check_compatible(config: dict, env) -> None:
    want = int(config["observation"]["dim"])
    if want != env.observation_dim:
        raise CheckpointError(
            f"checkpoint expects observations of shape ({want},) but song {env.song.name!r} gives "
            f"({env.observation_dim},); layouts: checkpoint {config['observation']['layout']} vs "
            f"song {env.observation_layout}"
        )
    if int(config["action"]["dim"]) != env.action_dim:
        raise CheckpointError(
            f"checkpoint acts with shape ({config['action']['dim']},) but the environment expects ({env.action_dim},)"
        )


def build_actor(config: dict, tensors: Dict[str, torch.Tensor], prefix: str, residual_actor: bool = False):
    """The actor saved under `prefix`: a base or plain policy in the env's action box, or
    (`residual_actor`) a residual's, in the residual box."""
    sac_config = sac.SACConfig(**config["sac"])
    obs_dim, act_dim = int(config["observation"]["dim"]), int(config["action"]["dim"])
    if residual_actor:
        actor = residual.residual_actor(obs_dim, act_dim, sac_config)
    else:
        actor = sac.Actor(obs_dim, act_dim, config["action"]["low"], config["action"]["high"], sac_config)
    state = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
    actor.load_state_dict(state)
    actor.eval()
    return actor


def fingering_of(config: dict) -> str:
    """'ot' for a policy trained with the song's labels hidden (its config says "ot ..."),
    else 'labels': the fingering its observation showed."""
    return "ot" if str(config.get("fingering", "")).startswith("ot") else "labels"


def task_config(config: dict, intensity: float = 1.0):
    """The TaskConfig a checkpoint's policy plays in, at a fixed intensity.

    The fingering mode is the one the policy trained with: a run on a song whose labels
    were hidden saw the discovered (OT) assignment in its fingering observation, so it
    plays with `fingering="ot"` even where the song has labels.
    """
    task = {**config["task"], "intensity": intensity, "intensity_randomization": False}
    if fingering_of(config) == "ot":
        task["fingering"] = "ot"
    return TaskConfig(**task)


def load_policy(source: Union[Path, Checkpoint], env) -> Callable[[np.ndarray], np.ndarray]:
    """A deterministic policy (mean action) for `env` from a checkpoint directory, or from
    a checkpoint already loaded (so a caller that read its config does not read it again)."""
    ckpt = source if isinstance(source, Checkpoint) else load_checkpoint(source)
    check_compatible(ckpt.config, env)
    return policy_from(ckpt.config, ckpt.tensors, env)


def policy_from(config: dict, tensors: Dict[str, torch.Tensor], env) -> Callable[[np.ndarray], np.ndarray]:
    """The deterministic policy that a checkpoint config and its tensors describe."""
    if is_rehearsal(config):
        return rehearsed_pianist(env, config, tensors)
    if config.get("residual"):
        res = config["residual"]
        base = pianist_base(env, res["base"], {k[len("base."):]: v for k, v in tensors.items() if k.startswith("base.")})
        if base is None:
            base = build_actor(config, tensors, "base")
        actor = build_actor(config, tensors, "actor", residual_actor=True)
        return residual.ResidualPolicy(base, actor, res["mask"], res["alpha"], env.action_low, env.action_high)
    actor = build_actor(config, tensors, "actor")

    @torch.no_grad()
    def policy(observation: np.ndarray) -> np.ndarray:
        return actor.mean_action(torch.as_tensor(observation, dtype=torch.float32).unsqueeze(0))[0].numpy()

    return policy
