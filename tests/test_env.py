"""The Cantabile task in the real MuJoCo simulation."""

import numpy as np
import pytest

from cantabile_core import env as env_lib
from cantabile_core import songs
from cantabile_core.env import CantabileEnv, TaskConfig
from cantabile_core.sensing import omega_to_velocity
from conftest import tiny_song

KEY_THRESHOLD = 0.00872665  # robopianist's pressed threshold, 0.5 deg


@pytest.fixture(scope="module")
def one_note_env():
    # C3 opens the song at step 0; C4 (key 39) is struck at step 2 and held four steps.
    song = tiny_song([(48, 0.0, 0.05, 40, 6), (60, 0.1, 0.3, 64, 1), (72, 0.5, 0.6, 64, 2)])
    return CantabileEnv(song, TaskConfig())


def test_observation_layout_adds_only_the_velocity_lookahead(one_note_env):
    env = one_note_env
    assert env.observation_layout["velocity_goal"] == 3 * 88  # n_vel = 2 -> steps t..t+2
    assert env.observation_layout["goal"] == 11 * 89  # RoboPianist's n_note = 10
    assert env.observation_dim == sum(env.observation_layout.values())


def test_velocity_lookahead_and_intensity(one_note_env):
    env = one_note_env
    env.set_intensity(1.0)
    obs = env.reset(seed=0)
    start = list(env.observation_layout).index("velocity_goal")
    offset = sum(list(env.observation_layout.values())[:start])
    goal = obs[offset : offset + 264].reshape(3, 88)
    assert goal[2, 39] == pytest.approx(64 / 127)  # the onset at step 2 is two steps ahead
    assert goal[:2, 39].sum() == 0 and goal[0, 27] == pytest.approx(40 / 127)
    env.set_intensity(1.5)  # takes effect for the next control step, in the look-ahead too
    goal = env.observation()[offset : offset + 264].reshape(3, 88)
    assert goal[2, 39] == pytest.approx(96 / 127)
    with pytest.raises(ValueError, match="positive"):
        env.set_intensity(-1)


def _press_key(env, key, force, steps):
    """Steps with zero action while pushing one key down with qfrc_applied."""
    physics = env.physics
    dof = int(physics.bind(env.task.piano.joints[key]).dofadr)
    results = []
    for _ in range(steps):
        physics.data.qfrc_applied[dof] = force
        results.append(env.step(np.zeros(env.action_dim)))
    physics.data.qfrc_applied[dof] = 0.0
    return results


def test_substep_sensing_registers_one_onset_at_the_crossing_speed(one_note_env):
    env = one_note_env
    env.reset(seed=0)
    physics = env.physics
    key = 39
    dof = int(physics.bind(env.task.piano.joints[key]).dofadr)
    qpos_adr = int(physics.bind(env.task.piano.joints[key]).qposadr)
    top = float(physics.bind(env.task.piano.joints[key]).range[1])
    # Replay the same pushes substep by substep to find the crossing speed independently.
    state = physics.get_state().copy()
    ctrl = physics.data.ctrl.copy()
    expected = None
    for substep in range(40):
        physics.data.qfrc_applied[dof] = 2.0
        physics.step()
        q = min(max(physics.data.qpos[qpos_adr], 0.0), top)
        if abs(q - top) <= KEY_THRESHOLD:
            expected = float(physics.data.qvel[dof])
            break
    assert expected is not None, "the push should bottom the key within 40 substeps"
    physics.set_state(state)
    physics.data.ctrl[:] = ctrl
    physics.data.qfrc_applied[:] = 0
    env.reset(seed=0)
    _press_key(env, key, 2.0, 4)
    onsets = [o for o in env.task.performance.onsets if o[1] == key]
    assert len(onsets) == 1, onsets
    step, _, velocity, time = onsets[0]
    assert velocity == omega_to_velocity(expected)
    assert velocity > 1
    assert int(np.floor(time / 0.05 + 1e-6)) == step  # the onset's time lies in its control step


def test_event_rewards_in_the_simulation(one_note_env):
    env = one_note_env
    env.set_intensity(1.0)  # the command persists across resets, like the studio's slider
    env.reset(seed=0)
    env.step(np.zeros(env.action_dim))
    env.step(np.zeros(env.action_dim))  # steps 0, 1: nothing to press
    results = _press_key(env, 39, 10.0, 1)  # step 2: strike the score onset of key 39 hard
    pressed, targets = env.task.step_events
    assert targets == {39: 64}
    assert 39 in pressed, "a hard push bottoms the key within one control step"
    info = results[0].info
    assert info["r_onset"] == 1.0 and info["onset_reward"] == pytest.approx(0.5)
    from cantabile_core.rewards import rho

    expected = (2 * rho(pressed[39] - 64) - 1) / len(pressed)
    assert info["r_vel"] == pytest.approx(expected) and info["velocity_reward"] == pytest.approx(0.2 * expected)


def test_zero_lambdas_give_robopianists_reward():
    """With lambda_vel = lambda_onset = 0 the reward equals RoboPianist's own task's."""
    from mujoco_utils import composer_utils
    from robopianist.suite.tasks.piano_with_shadow_hands import PianoWithShadowHands

    song = songs.load("twinkle")
    ours = CantabileEnv(song, TaskConfig(lambda_vel=0.0, lambda_onset=0.0))
    cfg = ours.config
    theirs = composer_utils.Environment(
        task=PianoWithShadowHands(
            midi=songs.prepare(song), n_steps_lookahead=10, gravity_compensation=cfg.gravity_compensation,
            reduced_action_space=cfg.reduced_action_space, primitive_fingertip_collisions=cfg.primitive_fingertip_collisions,
            change_color_on_activation=True,
        ),
        random_state=0, strip_singleton_obs_buffer_dim=True, legacy_step=True,
    )
    ours.reset(seed=0)
    theirs.reset()
    rng = np.random.default_rng(0)
    for _ in range(40):
        action = rng.uniform(ours.action_low, ours.action_high)
        mine = ours.step(action)
        ref = theirs.step(action)
        assert mine.reward == pytest.approx(float(ref.reward), abs=1e-9)


def test_seeded_resets_are_deterministic():
    song = songs.load("twinkle")
    env = CantabileEnv(song, TaskConfig(intensity_randomization=True))
    runs = []
    for _ in range(2):
        env.reset(seed=3)
        c = env.task.intensity
        rng = np.random.default_rng(1)
        for _ in range(60):
            env.step(rng.uniform(env.action_low, env.action_high))
        runs.append((c, list(env.task.performance.onsets)))
    assert runs[0] == runs[1]
    assert 0.5 <= runs[0][0] <= 1.5
    env.reset(seed=4)
    assert env.task.intensity != runs[0][0]


def test_nan_state_terminates():
    env = env_lib.make_env("twinkle")
    env.reset(seed=0)
    env.physics.data.qvel[:] = np.nan
    result = env.step(np.zeros(env.action_dim))
    assert result.terminated
