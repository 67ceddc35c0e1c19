"""The method's formulas on hand-computed cases: no simulator."""

import math

import numpy as np
import pytest

from cantabile_core import constants as C
from cantabile_core.rewards import onset_reward, rho, velocity_reward
from cantabile_core.env import first_strikes
from cantabile_core.targets import ScoreTargets, command_velocity
from cantabile_core.sensing import omega_to_velocity


def test_velocity_map_endpoints_and_midpoints():
    assert omega_to_velocity(0.0) == 1
    assert omega_to_velocity(0.39) == 1
    assert omega_to_velocity(8.0) == 127
    assert omega_to_velocity(20.0) == 127
    mid = (0.39 + 8.0) / 2  # half of 126 above 1
    assert omega_to_velocity(mid) == 64
    assert omega_to_velocity(-mid) == 64  # |omega|
    quarter = 0.39 + 0.25 * (8.0 - 0.39)  # 31.5 + 1 = 32.5 -> banker's rounding to 32
    assert omega_to_velocity(quarter) == round(0.25 * 126 + 1)
    assert omega_to_velocity(0.39 + 7.61 / 126) == 2


def test_velocity_map_arrays():
    out = omega_to_velocity(np.array([0.0, 0.39, 4.195, -8.0, 100.0]))
    assert out.dtype.kind == "i"
    assert out.tolist() == [1, 1, 64, 127, 127]
    assert isinstance(omega_to_velocity(3.0), int)
    with pytest.raises(ValueError, match="finite"):
        omega_to_velocity(float("nan"))


def test_omega_max_derivation():
    assert C.OMEGA_MAX == pytest.approx(8.0)


def test_rho():
    assert rho(0) == pytest.approx(1.0)
    assert rho(20) == pytest.approx(0.05)
    assert rho(-20) == pytest.approx(0.05)
    assert rho(10) == pytest.approx(0.05**0.25)
    assert rho(40) == pytest.approx(0.05**4)


def test_velocity_reward_hand_cases():
    # one exact hit: (2*1 - 1) / 1
    assert velocity_reward({40: 64}, {40: 64}) == pytest.approx(1.0)
    # a hit 20 off: 2*0.05 - 1 = -0.9
    assert velocity_reward({40: 84}, {40: 64}) == pytest.approx(-0.9)
    # an exact hit plus an extra press: 1 / |K_t| = 1/2
    assert velocity_reward({40: 64, 41: 100}, {40: 64}) == pytest.approx(0.5)
    # a miss (score onset not pressed) contributes nothing to r_vel
    assert velocity_reward({40: 64}, {40: 64, 50: 30}) == pytest.approx(1.0)
    # wrong key only
    assert velocity_reward({41: 64}, {40: 64}) == 0.0
    # empty step
    assert velocity_reward({}, {}) == 0.0
    # two hits, 10 off and exact, over three presses
    expected = ((2 * 0.05**0.25 - 1) + 1) / 3
    assert velocity_reward({1: 50, 2: 60, 3: 10}, {1: 60, 2: 60}) == pytest.approx(expected)


def test_onset_reward_hand_cases():
    assert onset_reward({40: 1}, {40: 64}) == 1.0
    assert onset_reward({40: 1}, {40: 64, 50: 30}) == 0.5  # one miss
    assert onset_reward({40: 1, 41: 2}, {40: 64}) == 1.0  # extras do not reduce coverage
    assert onset_reward({41: 2}, {40: 64}) == 0.0
    assert onset_reward({41: 2}, {}) == 0.0  # no score onset at t
    assert onset_reward({}, {}) == 0.0


def test_intensity_command_clips_and_keeps_zeros():
    assert command_velocity([100, 0, 1, 64], 1.5).tolist() == [127, 0, 2, 96]
    assert command_velocity([1, 3, 127], 0.5).tolist() == [1, 2, 64]  # round(0.5)=0 -> clipped to 1
    assert command_velocity([80], 1.0).tolist() == [80]
    with pytest.raises(ValueError, match="positive"):
        command_velocity([80], 0.0)


def test_intensity_command_takes_one_c_per_target():
    assert command_velocity([100, 100, 0], [0.5, 1.5, 1.0]).tolist() == [50, 127, 0]
    with pytest.raises(ValueError, match="positive number, got -1.0"):
        command_velocity([80, 80], [1.0, -1.0])


def _two_note_score():
    """Key 3 struck at step 0 (g 100) and held to step 2; key 5 struck at step 2 (g 40)."""
    active = np.zeros((4, C.NUM_KEYS), dtype=bool)
    velocity = np.zeros((4, C.NUM_KEYS), dtype=np.int64)
    active[0:2, 3], velocity[0, 3] = True, 100
    active[2:4, 5], velocity[2, 5] = True, 40
    return ScoreTargets(active, velocity, np.zeros(4, dtype=np.int64), np.full((4, C.NUM_KEYS), -1))


def test_every_notes_commanded_target_uses_c_at_its_step():
    targets = _two_note_score()
    assert [tuple(n) for n in targets.notes()] == [(0, 2, 3, 100), (2, 4, 5, 40)]
    assert targets.commanded(1.2).tolist() == [120, 48]
    # c was 0.5 at steps 0-1; the steps not yet played keep the last c given (1.5).
    assert targets.commanded([0.5, 0.5, 1.5]).tolist() == [50, 60]
    assert targets.commanded([0.5]).tolist() == [50, 20]


def test_a_key_struck_twice_in_a_step_counts_its_first_strike():
    assert first_strikes([(40, 30), (41, 90), (40, 70)]) == {40: 30, 41: 90}
    assert first_strikes([]) == {}


def test_constants_are_the_methods():
    assert (C.LAMBDA_VEL, C.LAMBDA_ONSET, C.N_VEL_LOOKAHEAD, C.RESIDUAL_ALPHA) == (0.2, 0.5, 2, 0.2)
    assert math.exp(C.RHO_LOG) == pytest.approx(0.05)
