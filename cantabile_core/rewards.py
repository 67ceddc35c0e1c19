"""Event rewards of the Cantabile method: velocity fidelity and onset coverage.

With K_t the keys newly pressed during control step t (realised velocity v_hat_k),
O_t the score onsets at step t (commanded target velocity g_k) and M_t = K_t ∩ O_t
(same key, same control step, no wider window):

    rho(e)   = exp(ln(0.05) * (e / 20)^2)                         velocity tolerance
    r_vel    = sum_{k in M_t} (2 rho(v_hat_k - g_k) - 1) / max(|K_t|, 1)
    r_onset  = |M_t| / max(|O_t|, 1)                               (0 when O_t is empty)
    r        = r_note + lambda_vel * r_vel + lambda_onset * r_onset

r_note is RoboPianist's unmodified reward. Dividing r_vel by |K_t| (not |M_t|) means
extra presses dilute it, and r_onset rewards covering the score, so loudness cannot be
improved by skipping hard notes. Pure functions of small dicts: no simulator needed.
"""

from typing import Mapping

import numpy as np

from cantabile_core import constants as C


def rho(error) -> np.ndarray:
    """Velocity tolerance: 1 at zero error, 0.05 at +-20 MIDI steps, Gaussian in between."""
    e = np.asarray(error, dtype=np.float64)
    return np.exp(C.RHO_LOG * (e / C.RHO_TOLERANCE) ** 2)


def velocity_reward(pressed: Mapping[int, float], targets: Mapping[int, float]) -> float:
    """r_vel for one step. `pressed`: key -> realised velocity (K_t);
    `targets`: key -> commanded target velocity (O_t)."""
    matched = [k for k in pressed if k in targets]
    if not matched:
        return 0.0
    errors = np.array([pressed[k] - targets[k] for k in matched], dtype=np.float64)
    return float(np.sum(2.0 * rho(errors) - 1.0) / max(len(pressed), 1))


def onset_reward(pressed: Mapping[int, float], targets: Mapping[int, float]) -> float:
    """r_onset for one step: the fraction of score onsets hit in the same step."""
    if not targets:
        return 0.0
    matched = sum(1 for k in pressed if k in targets)
    return matched / max(len(targets), 1)


def composite_reward(
    r_note: float,
    r_vel: float,
    r_onset: float,
    lambda_vel: float = C.LAMBDA_VEL,
    lambda_onset: float = C.LAMBDA_ONSET,
) -> float:
    """r = r_note + lambda_vel * r_vel + lambda_onset * r_onset."""
    return float(r_note + lambda_vel * r_vel + lambda_onset * r_onset)
