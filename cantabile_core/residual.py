"""Residual policy on a frozen base: only the fingers move.

    a = clip(a_base + alpha * (m_f ⊙ a_res), a_min, a_max)

a_base is the frozen base policy's deterministic (mean) action, a_res in [-1, 1]^|A| the
residual actor's output, m_f a binary mask that keeps only the finger actuators (no
forearm, no wrist, no sustain), alpha = 0.2. The residual's actor and critics see the
observation concatenated with a_base. Wrist and forearm masks exist for the ablation.

`ResidualPolicy` is that composition as one object: the trainer's simulation workers act
with it and a residual checkpoint replays with it (`checkpoints.policy_from`).
"""

from typing import Callable, Sequence, Tuple, Union

import numpy as np
import torch

from cantabile_core import constants as C
from cantabile_core.rl import sac

MASKS = ("fingers", "fingers+wrist", "fingers+wrist+forearm")


def _is_wrist(name: str) -> bool:
    return "_A_WRJ" in name


def _is_forearm(name: str) -> bool:
    return name.endswith("forearm_tx") or name.endswith("forearm_ty") or "forearm" in name.split("/")[-1]


def action_mask(action_names: Sequence[str], variant: str = "fingers") -> np.ndarray:
    """m over the action vector: 1 where the residual may act."""
    if variant not in MASKS:
        raise ValueError(f"unknown residual mask {variant!r}; valid: {', '.join(MASKS)}")
    mask = []
    for name in action_names:
        if name == "sustain":
            mask.append(0.0)
        elif _is_forearm(name):
            mask.append(1.0 if variant == "fingers+wrist+forearm" else 0.0)
        elif _is_wrist(name):
            mask.append(0.0 if variant == "fingers" else 1.0)
        else:
            mask.append(1.0)
    return np.asarray(mask, dtype=np.float32)


def compose(a_base, a_res, mask, low, high, alpha: float = C.RESIDUAL_ALPHA) -> np.ndarray:
    """The executed action: base plus the masked, alpha-scaled residual, clipped to the box."""
    a = np.asarray(a_base, dtype=np.float32) + alpha * (np.asarray(mask, np.float32) * np.asarray(a_res, np.float32))
    return np.clip(a, low, high).astype(np.float32)


BOX = (-1.0, 1.0)  # the residual actor's action range in every dimension (alpha scales it)


def box(act_dim: int) -> Tuple[np.ndarray, np.ndarray]:
    """The residual actor's action box: BOX in each of `act_dim` dimensions."""
    return np.full(act_dim, BOX[0]), np.full(act_dim, BOX[1])


def residual_actor(obs_dim: int, act_dim: int, config: sac.SACConfig, split=None) -> sac.Actor:
    """The residual's actor: it sees the observation and a_base, and acts in `box`."""
    low, high = box(act_dim)
    return sac.Actor(obs_dim, act_dim, low, high, config, split, act_dim)


class ResidualPolicy:
    """a = clip(a_base + alpha * (m ⊙ a_res), low, high) with a frozen base.

    `base` is a frozen `sac.Actor` (its mean action) or any callable from the observation
    to an action (the kinematic pianist, which reads the env's state)."""

    def __init__(self, base: Union[sac.Actor, Callable[[np.ndarray], np.ndarray]], actor: sac.Actor, mask, alpha: float,
                 low, high):
        self.base, self.actor = base, actor
        self.mask, self.alpha, self.low, self.high = np.asarray(mask, dtype=np.float32), alpha, low, high

    @torch.no_grad()
    def base_action(self, obs: np.ndarray) -> np.ndarray:
        if isinstance(self.base, sac.Actor):
            return self.base.mean_action(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0].numpy()
        return self.base(obs)  # called once per step: the kinematic pianist advances with it

    @torch.no_grad()
    def residual_action(self, obs: np.ndarray, a_base: np.ndarray, sample: bool = False) -> np.ndarray:
        """a_res: drawn from the actor while training (`sample`), else its mean."""
        o, b = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0), torch.as_tensor(a_base).unsqueeze(0)
        return (self.actor.sample(o, b)[0] if sample else self.actor.mean_action(o, b))[0].numpy()

    def executed(self, a_base: np.ndarray, a_res: np.ndarray) -> np.ndarray:
        return compose(a_base, a_res, self.mask, self.low, self.high, self.alpha)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic composed action (what evaluation and the studio play)."""
        a_base = self.base_action(obs)
        return self.executed(a_base, self.residual_action(obs, a_base))
