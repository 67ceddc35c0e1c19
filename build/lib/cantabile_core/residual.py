"""Residual policy on a frozen base: only the fingers move.

    a = clip(a_base + alpha * (m_f ⊙ a_res), a_min, a_max)

a_base is the frozen base policy's deterministic (mean) action, a_res in [-1, 1]^|A| the
residual actor's output, m_f a binary mask that keeps only the finger actuators (no
forearm, no wrist, no sustain), alpha = 0.2. The residual's actor and critics see the
observation concatenated with a_base. Wrist and forearm masks exist for the ablation.
"""

from typing import Sequence

import numpy as np

from cantabile_core import constants as C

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
