"""The score-driven pianist (kinematic.py) in the real MuJoCo simulation."""

import json

import numpy as np
import pytest

from cantabile_core import kinematic, rollout, songs
from cantabile_core.env import CantabileEnv, TaskConfig
from conftest import tiny_song


@pytest.fixture(scope="module")
def one_note():
    # An anchor note for the left hand opens the song; C5 (key 51) for the right index at 1.5 s.
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (72, 1.5, 1.9, 64, 1)])
    env = CantabileEnv(song, TaskConfig())
    env.reset()
    return env, kinematic.KinematicPianist(env)


def test_strokes_follow_the_labels(one_note):
    _, pianist = one_note
    assert [(s.finger, s.key, s.onset) for s in pianist.strokes] == [(9, 15, 0), (1, 51, 30)]


def test_the_assigned_fingertip_is_aimed_at_its_key(one_note):
    env, pianist = one_note
    key = env.physics.bind(env.task.piano.keys[51].geom[0])
    for t in (25, 30, 33):  # waiting over the key, striking, holding
        targets, roles, _ = pianist.fingertip_targets(t, 1.0)
        assert roles[1] in ("hover", "press")
        assert abs(targets[1, 1] - key.xpos[1]) < 1e-9  # across the keys: on the key's centre line
        assert abs(targets[1, 0] - key.xpos[0]) < key.size[0]  # along the key: on it
    targets, roles, _ = pianist.fingertip_targets(30, 1.0)
    assert roles[1] == "press" and targets[1, 2] < key.xpos[2] + key.size[2]  # aimed through the key top


def test_actions_stay_in_the_box_and_the_note_sounds(one_note):
    env, pianist = one_note
    observation = env.reset()
    sounded = []
    while True:
        action = pianist(observation)
        assert action.shape == (env.action_dim,)
        assert np.all(action >= env.action_low) and np.all(action <= env.action_high)
        result = env.step(action)
        sounded += [(step, key) for step, key, _, _ in env.task.performance.onsets if step == env.task.step_index - 1]
        observation = result.observation
        if result.truncated or result.terminated:
            break
    assert (30, 51) in sounded


def test_intensity_changes_the_next_strike(one_note):
    env, pianist = one_note
    soft = pianist.next_strike(1, 20, 0.5)
    loud = pianist.next_strike(1, 20, 1.5)
    assert soft.stroke == loud.stroke
    assert (soft.target_velocity, loud.target_velocity) == (32, 96)  # clip(round(c * 64))
    assert (loud.lead, -loud.drive) <= (soft.lead, -soft.drive)  # a louder strike is driven harder or later
    assert (soft.lead, soft.drive) != (loud.lead, loud.drive)


def test_intensity_set_mid_episode_reaches_the_next_strike(one_note):
    env, pianist = one_note
    env.reset()
    for _ in range(10):
        env.step(pianist(None))
    env.set_intensity(1.5)
    t = env.task.step_index
    assert pianist.next_strike(1, t, env.task.intensity).target_velocity == 96


def test_calibration_inverts_to_the_nearest_measured_strike():
    rows = [
        {"finger": f, "lead": lead, "drive": drive, "velocity": v, "offset": off}
        for f in range(10)
        for lead, drive, v, off in [(1, 0.0, 10, 0), (1, 1.0, 30, 0), (1, 2.0, 50, -1), (0, 2.0, 40, 0), (0, 4.0, 80, 0)]
    ]
    cal = kinematic.StrikeCalibration.from_measurements(rows)
    assert list(cal.velocities[0]) == [10, 30, 40, 80]  # the early (offset -1) strike is dropped
    assert cal.strike_for(0, 20) == (1, pytest.approx(0.5))
    assert cal.strike_for(0, 60) == (0, pytest.approx(3.0))
    assert cal.strike_for(0, 5) == (1, 0.0) and cal.strike_for(0, 127) == (0, 4.0)


def test_calibration_borrows_for_a_finger_that_never_sounded():
    rows = [{"finger": f, "lead": 0, "drive": 1.0, "velocity": 40, "offset": 0 if f != 0 else None} for f in range(10)]
    cal = kinematic.StrikeCalibration.from_measurements(rows)
    assert cal.borrowed == {0: 1}


def test_discovered_fingering_gives_every_note_a_finger_of_the_right_hand():
    song = songs.load("twinkle")
    env = CantabileEnv(song, TaskConfig(fingering="ot"))
    env.reset()
    pianist = kinematic.KinematicPianist(env)
    assert pianist.fingering_mode == "ot"
    labelled = kinematic.strokes_from_labels(env.task.targets)
    assert sorted((s.key, s.onset) for s in pianist.strokes) == sorted((s.key, s.onset) for s in labelled)
    for finger in range(10):  # no finger holds two keys at once
        mine = sorted((s.onset, s.release) for s in pianist.strokes if s.finger == finger)
        assert all(a[1] <= b[0] for a, b in zip(mine, mine[1:]))
    # low notes go to the left hand, high ones to the right
    lowest = min(pianist.strokes, key=lambda s: s.key)
    highest = max(pianist.strokes, key=lambda s: s.key)
    assert lowest.finger >= 5 and highest.finger < 5


@pytest.mark.slow
def test_it_plays_a_two_hand_excerpt():
    """The first bars of twinkle (both hands), no training."""
    song = songs.load("twinkle")
    env = CantabileEnv(song, TaskConfig())
    result = rollout.rollout(env, rollout.untrained_policy("kinematic", env))
    assert result.note_f1() >= MIN_TWINKLE_NOTE_F1


# What the controller reaches on twinkle today (RESULTS.md has the full-song figures);
# the target is 0.8.
MIN_TWINKLE_NOTE_F1 = 0.5


@pytest.mark.slow
def test_a_residual_on_the_kinematic_base_trains_and_refuses_a_changed_calibration(tmp_path, monkeypatch):
    from cantabile_core import checkpoints, evaluation, train

    out = tmp_path / "run"
    config = train.TrainConfig(song="twinkle", method="residual", base="kinematic", out=out, steps=300,
                               concurrent=False, eval_every=300, progress=False, compile="off")
    config.sac.warmup_steps = 100
    train.train(config)
    ckpt = checkpoints.load_checkpoint(out)
    base = ckpt.config["residual"]["base"]
    assert base["method"] == "kinematic" and base["kinematic"] == kinematic.fingerprint()
    assert evaluation.method_label(ckpt.config) == "residual_kinematic"
    assert not any(name.startswith("base.") for name in ckpt.tensors)  # rebuilt from the song, not stored
    result, _ = evaluation.checkpoint_rollout(songs.load("twinkle"), ckpt)
    assert result.steps == 158
    changed = tmp_path / "calibration.json"
    data = json.loads(kinematic.CALIBRATION_PATH.read_text())
    data["measurements"][0]["velocity"] += 1  # one strike measured one step louder
    changed.write_text(json.dumps(data))
    monkeypatch.setattr(kinematic, "CALIBRATION_PATH", changed)
    with pytest.raises(evaluation.EvalError, match="calibration"):
        evaluation.checkpoint_rollout(songs.load("twinkle"), ckpt)
    with pytest.raises(train.TrainError, match="calibration"):
        train.train(train.TrainConfig(song="twinkle", method="residual", base="kinematic", out=out, steps=600,
                                      concurrent=False, progress=False, compile="off"))
