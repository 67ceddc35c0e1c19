"""The score-driven pianist (kinematic.py) in the real MuJoCo simulation."""

import argparse
import dataclasses
import importlib
import json
import re
import sys

import numpy as np
import pytest

from cantabile_core import kinematic, rollout, songs
from cantabile_core.env import CantabileEnv, TaskConfig
from conftest import ROOT, tiny_song


def script(name: str):
    """A module of scripts/, imported as the scripts import each other (from that directory)."""
    if str(ROOT / "scripts") not in sys.path:
        sys.path.insert(0, str(ROOT / "scripts"))
    return importlib.import_module(name)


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



def test_a_pianist_built_mid_performance_plans_as_one_built_at_reset():
    # Its geometry (key tops, fingertip places, the hands' rest) is the reset pose's, not the
    # moment's: a pianist built in an env another has just played in plays the same song.
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (72, 1.5, 1.9, 64, 1)])
    env = CantabileEnv(song, TaskConfig())
    observation = env.reset()
    at_reset = kinematic.KinematicPianist(env)
    for _ in range(32):  # key 51 struck at step 30 and still down; the hands have moved
        observation = env.step(at_reset(observation)).observation
    assert env.task.piano.activation[51]
    mid_song = kinematic.KinematicPianist(env)
    for name in ("key_points", "key_tops", "rest_tips", "press_offsets", "forearm_plan"):
        assert np.array_equal(getattr(mid_song, name), getattr(at_reset, name)), name
    assert (mid_song.rest_tx, mid_song.rest_forearm_y, mid_song.tx_sign) == \
        (at_reset.rest_tx, at_reset.rest_forearm_y, at_reset.tx_sign)
    assert mid_song.strokes == at_reset.strokes
    assert np.array_equal(mid_song._slide_phi, at_reset._slide_phi)

def test_intensity_changes_the_next_strike(one_note):
    env, pianist = one_note
    soft = pianist.next_strike(1, 20, 0.5)
    loud = pianist.next_strike(1, 20, 1.5)
    assert soft.stroke == loud.stroke
    assert (soft.target_velocity, loud.target_velocity) == (32, 96)  # clip(round(c * 64))
    assert (loud.height, loud.drive) >= (soft.height, soft.drive)  # a louder strike falls from higher or harder
    assert (soft.height, soft.drive) != (loud.height, loud.drive)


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
        {"finger": f, "height": height, "drive": drive, "velocity": v, "offset": off}
        for f in range(10)
        for height, drive, v, off in [(0.0, 1.0, 10, 0), (0.0, 2.0, 30, 0), (0.0, 4.0, 50, -1), (0.01, 1.0, 25, 0),
                                      (0.01, 2.0, 40, 0), (0.03, 2.0, 80, 0)]
    ]
    cal = kinematic.StrikeCalibration.from_measurements(rows)
    # the early (offset -1) strike is dropped, and so is one softer than a lower strike before it
    assert list(cal.velocities[0]) == [10, 30, 40, 80]
    assert cal.strike_for(0, 20) == (0.0, pytest.approx(1.5), None)  # between two strikes from one height
    assert cal.strike_for(0, 65) == (0.03, 2.0, None)  # else the nearest
    assert cal.strike_for(0, 5) == (0.0, 1.0, None) and cal.strike_for(0, 127) == (0.03, 2.0, None)


def test_a_soft_strike_is_aimed_shallower_into_the_key():
    """Plan 5's calibration: resting on the key, the depth sets the softest strikes; it is
    interpolated between two depths, and the strikes from higher keep the plan's depth."""
    rows = [
        {"finger": f, "height": height, "drive": 1.0, "depth": depth, "velocity": v, "offset": 0}
        for f in range(10)
        for height, depth, v in [(0.0, 0.01, 4), (0.0, 0.015, 16), (0.0, 0.02, 24), (0.0, 0.025, 36), (0.02, 0.025, 70)]
    ]
    cal = kinematic.StrikeCalibration.from_measurements(rows)
    assert list(cal.velocities[3]) == [4, 16, 24, 36, 70]
    assert cal.strike_for(3, 20) == (0.0, 1.0, pytest.approx(0.0175))
    assert cal.strike_for(3, 36) == (0.0, 1.0, 0.025)
    assert cal.strike_for(3, 68) == (0.02, 1.0, 0.025)


def test_an_old_calibration_is_refused_with_the_fix():
    with pytest.raises(ValueError, match="calibrate_strike"):
        kinematic.StrikeCalibration.from_measurements([{"finger": 0, "lead": 0, "drive": 1.0, "velocity": 40, "offset": 0}])


def test_calibration_borrows_for_a_finger_that_never_sounded():
    rows = [{"finger": f, "height": 0.01, "drive": 1.0, "velocity": 40, "offset": 0 if f != 0 else None} for f in range(10)]
    cal = kinematic.StrikeCalibration.from_measurements(rows)
    assert cal.borrowed == {0: 1}


def test_discovered_fingering_gives_every_note_a_finger_of_the_right_hand():
    song = songs.load("twinkle")
    env = CantabileEnv(song, TaskConfig(fingering="ot"))
    env.reset()
    pianist = kinematic.KinematicPianist(env)
    assert pianist.fingering_mode == "ot"
    labelled = kinematic.strokes_from_labels(env.task.targets)
    # twinkle's two voices fit the hands: every note is played
    assert sorted((s.key, s.onset) for s in pianist.strokes) == sorted((s.key, s.onset) for s in labelled)
    for finger in range(10):  # no finger holds two keys at once
        mine = sorted((s.onset, s.release) for s in pianist.strokes if s.finger == finger)
        assert all(a[1] <= b[0] for a, b in zip(mine, mine[1:]))
    # low notes go to the left hand, high ones to the right
    lowest = min(pianist.strokes, key=lambda s: s.key)
    highest = max(pianist.strokes, key=lambda s: s.key)
    assert lowest.finger >= 5 and highest.finger < 5
    # and the plans before 4 still assign by nearest fingertip (their residuals replay on it)
    plan3 = kinematic.KinematicPianist(env, plan=kinematic.PLANS[3])
    assert plan3.strokes == kinematic.strokes_discovered(env.task.targets, plan3.key_points, plan3.press_offsets)


def test_refingered_keeps_the_labels_hands_and_plans_fingers_this_hand_can_play():
    song = songs.load("nocturne")
    env, pianist = rollout.build_policy("kinematic", song, fingering="refingered")
    assert pianist.fingering_mode == "refingered" and env.task.fingering_mode == "labels"
    labelled = {(s.key, s.onset): s for s in kinematic.strokes_from_labels(env.task.targets)}
    for s in pianist.strokes:  # every stroke is a written note, in the hand its label gives it
        assert (s.finger >= 5) == (labelled[s.key, s.onset].finger >= 5)
        assert not (s.finger % 5 == 0 and pianist.key_is_black[s.key]), "a thumb on a black key"
    # the labels give 9 black keys to a thumb; the plan leaves out what this hand cannot play
    assert sum(s.finger % 5 == 0 and pianist.key_is_black[s.key] for s in labelled.values()) == 9
    assert 0.75 * len(labelled) <= len(pianist.strokes) < len(labelled)
    assert sum(s.finger != labelled[s.key, s.onset].finger for s in pianist.strokes) > 0
    # the two forearms are planned apart: never nearer than where they touch (0.149 m)
    right, left = (pianist.rest_forearm_y[h] + pianist.tx_sign[h] * (pianist.forearm_plan[h, :, 0] - pianist.rest_tx[h])
                   for h in (0, 1))
    assert np.min(right - left) > 0.149
    with pytest.raises(ValueError, match="unknown fingering 'thumbs'; valid: auto, labels, refingered, ot"):
        kinematic.KinematicPianist(env, fingering="thumbs")


def test_a_score_with_p_and_f_passages_is_played_softer_and_louder():
    from cantabile_core import metrics

    # Eight notes p (velocity 30), then eight f (95), for the right hand's index to ring finger.
    notes, t = [(36, 0.0, 0.2, 50, 9)], 1.0
    for velocity in (30, 95):
        for pitch, finger in [(72, 1), (74, 2), (76, 3), (74, 2)] * 2:
            notes.append((pitch, t, t + 0.3, velocity, finger))
            t += 0.4
        t += 0.4
    env = CantabileEnv(tiny_song(notes), TaskConfig())
    result = rollout.rollout(env, rollout.untrained_policy("kinematic", env))
    reference = metrics.onsets_of(metrics.notes_of(result.reference_midi()))
    performance = metrics.onsets_of(metrics.notes_of(result.performance_midi()))
    pairs = metrics.match_onsets(reference, performance)
    soft = [v for g, v in pairs if g == 30]
    loud = [v for g, v in pairs if g == 95]
    assert len(soft) >= 4 and len(loud) >= 4, pairs
    assert np.mean(loud) - np.mean(soft) >= 25, (soft, loud)  # the criterion


def test_a_finger_holds_its_key_to_the_written_release_unless_it_is_needed_at_once():
    # The right index plays C5 (key 51) over steps [30, 40) and D5 (key 53) from step 41,
    # one step after: it must lift a step early. Its D5 over [41, 50) has nothing after it.
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (72, 1.5, 2.0, 64, 1), (74, 2.05, 2.5, 64, 1)])
    env = CantabileEnv(song, TaskConfig())
    env.reset()
    held = kinematic.KinematicPianist(env)  # plan 7 on: `Plan.hold_to_release`
    assert [(s.key, s.onset, s.release) for s in held._by_finger[1]] == [(51, 30, 40), (53, 41, 50)]
    assert held._lift_steps[1] == [39, 50]
    assert kinematic.KinematicPianist(env, plan=kinematic.PLANS[6])._lift_steps[1] == [39, 49]  # every note a step early
    result = rollout.rollout(env, held)
    assert result.key_states[30:40, 51].sum() >= 8 and result.key_states[49, 53]  # D5 down to its last written step


def test_a_chord_place_counts_the_keys_its_hand_still_holds():
    # The right little finger holds C6 (key 63) from 1 s, a stretch; the index adds D5 (key 53) at 1.5 s.
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (84, 1.0, 2.5, 64, 4), (74, 1.5, 2.5, 64, 1)])
    env = CantabileEnv(song, TaskConfig())
    env.reset()
    pianist = kinematic.KinematicPianist(env)
    held, added = sorted((s for s in pianist.strokes if s.finger < 5), key=lambda s: s.onset)
    shift = lambda strokes: np.mean([pianist.key_points[s.key, 1] - pianist.press_offsets[s.finger, 1] for s in strokes])
    tx = lambda shift: pianist.rest_tx[0] + pianist.tx_sign[0] * shift
    plan = pianist.forearm_plan[0, :, 0]
    assert plan[added.onset] == pytest.approx(tx(shift([held, added])))  # not where the added key alone would put it
    assert abs(tx(shift([added])) - plan[added.onset]) > 0.005


def test_the_right_forearm_stays_clear_of_the_left_and_the_wrist_reaches_the_rest():
    # The left index holds C4 (key 39) from 0.5 s; the right index adds E4 (key 43) at 1 s,
    # two white keys above: placed under the index, the right forearm would come within
    # 0.113 m of the left one, where the forearms touch (0.149 m) and stop each other.
    song = tiny_song([(60, 0.5, 2.5, 64, 6), (64, 1.0, 2.5, 64, 1)])
    gaps, down = {}, {}
    for version in (9, 10):
        env = CantabileEnv(song, TaskConfig())
        env.reset()
        pianist = kinematic.KinematicPianist(env, plan=kinematic.PLANS[version])
        right, left = (pianist.rest_forearm_y[h] + pianist.tx_sign[h] * (pianist.forearm_plan[h, :, 0] - pianist.rest_tx[h])
                       for h in (0, 1))
        gaps[version] = float(np.min(right[20:50] - left[20:50]))
        down[version] = int(rollout.rollout(env, pianist).key_states[20:50, 43].sum())
    assert gaps[9] < 0.149 and down[9] == 0  # stopped by the left forearm, the key never goes down
    # held back (plan 10) by as much as the wrist makes up (`wrist_reach`), past where they touch
    assert gaps[10] == pytest.approx(gaps[9] + kinematic.PLANS[10].wrist_reach) and gaps[10] > 0.149
    turn = pianist._wrist_turn[20:50]
    assert np.all(turn > 0) and np.all(turn <= pianist.ik[0].high[pianist._wrj2] + 1e-9)  # the wrist turns toward the thumb
    assert down[10] >= 15  # of its 30 frames


def test_the_failure_breakdown_accounts_for_every_note():
    diagnose_kinematic = script("diagnose_kinematic")

    d = diagnose_kinematic.diagnose("twinkle")
    assert sum(d["notes"].values()) == d["strokes"] == 34
    assert d["notes"][("on time", "")] == d["metrics"]["matched_onsets"]
    assert sum(d["extra"].values()) <= d["metrics"]["executed_onsets"] - d["metrics"]["matched_onsets"]
    assert "written notes 34" in diagnose_kinematic.report(d)
    # loudness per key colour over the strokes sounded in their step (twinkle has no black keys)
    assert len(d["loudness"][False]) == d["metrics"]["matched_onsets"] and not d["loudness"][True]
    assert "black keys none" in diagnose_kinematic.report(d)
    # and the thumbs' strokes apart from the other fingers'
    assert sorted(d["loudness_thumbs"][True] + d["loudness_thumbs"][False]) == sorted(d["loudness"][False])
    assert f"thumbs {np.mean([v for v, _ in d['loudness_thumbs'][True]]) / np.mean([g for _, g in d['loudness_thumbs'][True]]):.3f}" \
        in diagnose_kinematic.report(d)
    frames = d["frames"]  # every written frame is down or lost to one cause
    assert frames["down"] + sum(frames[c] for c in diagnose_kinematic.FRAME_CAUSES[:5]) == frames["written"] == 295


def test_the_frame_losses_count_the_notes_left_out_and_a_thumbs_black_keys():
    """`lost_frames` on a made-up performance of three notes: one the fingering left out,
    one a thumb was given on a black key and never pressed, one let go two steps early."""
    lost_frames = script("diagnose_kinematic").lost_frames
    written, down = np.zeros((10, 88), bool), np.zeros((10, 88), bool)
    written[0:4, 40] = written[2:8, 41] = written[5:10, 44] = True  # keys 41 black, 40 and 44 white
    down[5:8, 44] = down[9, 60] = True
    black = np.zeros(88, bool)
    black[41] = True
    strokes = [kinematic.Stroke(0, 41, 2, 8, 64), kinematic.Stroke(2, 44, 5, 10, 64)]
    frames = lost_frames(strokes, written, down, black)
    causes = script("diagnose_kinematic").FRAME_CAUSES
    assert [frames[c] for c in causes] == [4, 6, 0, 2, 0, 1]
    assert frames[script("diagnose_kinematic").THUMB_ON_BLACK] == 6
    assert frames["down"] + sum(frames[c] for c in causes[:5]) == frames["written"] == 15


def test_plans_compare_with_a_setting_changed():
    compare_plans = script("compare_plans")

    plan = compare_plans.variant("6:hold_to_release=2,hold_depth=0.03")
    assert plan == dataclasses.replace(kinematic.PLANS[6], hold_to_release=2, hold_depth=0.03)
    assert plan.calibration_file == kinematic.PLANS[6].calibration_file  # played on plan 6's calibration
    with pytest.raises(argparse.ArgumentTypeError, match="hold_depth"):  # names the settings there are
        compare_plans.variant("6:hold_deep=0.03")
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(f"PLAN one of {sorted(kinematic.PLANS)}")):
        compare_plans.variant(f"{max(kinematic.PLANS) + 1}:hold_depth=0.03")


def test_a_checkpoint_compares_beside_the_plans(capsys, tmp_path):
    compare_plans = script("compare_plans")
    rehearsed = ROOT / "checkpoints" / "twinkle" / "kinematic_rehearsed"
    assert compare_plans.main(["--plans", "7", "--songs", "twinkle", "--intensities", "1",
                               "--checkpoint", str(rehearsed)]) == 0
    line = [l for l in capsys.readouterr().out.splitlines() if l.startswith("twinkle")][0]
    config = json.loads((rehearsed / "config.json").read_text())
    kept = [r for r in (json.loads(l) for l in (rehearsed / "metrics.jsonl").read_text().splitlines())
            if r["intensity"] == 1.0][config["rehearsal"]["chosen"]["1.0"]]
    # its cell is the performance the rehearsal kept at c = 1 (a deterministic replay)
    assert line.split(f"{rehearsed}: ")[1] == " / ".join(
        f"{kept[f'eval/{m}']:.3f}" for m in ("note_f1", "onset_f1", "velocity_f1"))
    assert "plan 7: " in line
    # A policy trained with the labels hidden is scored on the "ot" line, though only labels were asked for.
    hidden = ROOT / "checkpoints" / "nocturne" / "e2e_ot"
    assert compare_plans.main(["--plans", "7", "--songs", "nocturne", "--intensities", "1", "--checkpoint", str(hidden)]) == 0
    lines = {tuple(l.split()[:2]): l for l in capsys.readouterr().out.splitlines() if l.startswith("nocturne")}
    assert set(lines) == {("nocturne", "labels"), ("nocturne", "ot")}
    assert f"{hidden}: " in lines["nocturne", "ot"] and str(hidden) not in lines["nocturne", "labels"]
    with pytest.raises(argparse.ArgumentTypeError, match="not a checkpoint directory"):
        compare_plans.existing_checkpoint(str(tmp_path))


def test_the_thumb_reach_report_covers_each_band_of_a_black_key(capsys):
    thumb_reach = script("thumb_reach")

    assert thumb_reach.main(["--points", "3", "--ty", "0.06", "--press-keys"]) == 0
    out = capsys.readouterr().out
    assert out.count("forearm_ty 0.060, x in") == len(thumb_reach.BANDS)
    assert "THJ3: kp 0.5 N m/rad" in out and "to hold it at the bottom" in out
    assert "pressed on a black key in the simulator" not in out  # --press-keys with none skips it
    for bad, message in ((["--press-keys", "88"], "keys are 0-87"), (["--iterations", "0"], "at least 1")):
        with pytest.raises(SystemExit):
            thumb_reach.main(bad)
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit, match=r"\[53\]: not black keys"):
        thumb_reach.main(["--points", "2", "--ty", "0.06", "--press-keys", "53"])


def test_the_thumb_holds_a_black_key_down_only_from_the_slides_far_end_and_weighed_above_the_posture():
    """The press test (scripts/thumb_reach.py) in the simulator: with the plan's weights the
    right thumb never moves black key 54; with the hand at forearm_ty 0.06, the thumb's
    target weighed 3 and the posture 0.01, it holds the key down through the last second."""
    thumb_reach = script("thumb_reach")
    song = songs.load("twinkle")
    plan = kinematic.PLAN
    fractions, pressed, _ = thumb_reach.press(song, 54, plan.forearm_ty_thumb, plan.role_weights["press"],
                                              plan.posture_weight, 0.03)
    assert max(fractions) < 0.2 and pressed == 0.0
    fractions, pressed, _ = thumb_reach.press(song, 54, 0.06, 3.0, 0.01, 0.03)
    assert min(fractions) > 0.9 and pressed == 1.0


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
    from cantabile_core import checkpoints, evaluation
    from cantabile_core.rl import train

    out = tmp_path / "run"
    config = train.TrainConfig(song="twinkle", method="residual", base="kinematic", out=out, steps=300,
                               concurrent=False, eval_every=300, progress=False, compile="off")
    config.sac.warmup_steps = 100
    train.train(config)
    ckpt = checkpoints.load_checkpoint(out)
    base = ckpt.config["residual"]["base"]
    assert base["method"] == "kinematic" and base["kinematic"] == kinematic.fingerprint()
    assert base["plan"] == kinematic.PLAN.version
    assert evaluation.method_label(ckpt.config) == "residual_kinematic"
    assert not any(name.startswith("base.") for name in ckpt.tensors)  # rebuilt from the song, not stored
    result, _ = evaluation.checkpoint_rollout(songs.load("twinkle"), ckpt)
    assert result.steps == 158
    trained_on = kinematic.PLAN.version
    with monkeypatch.context() as m:  # a run on one plan is not resumed on another
        m.setattr(kinematic, "PLAN", kinematic.PLANS[2])
        with pytest.raises(train.TrainError, match=f"plan {trained_on}"):
            train.train(train.TrainConfig(song="twinkle", method="residual", base="kinematic", out=out, steps=600,
                                          concurrent=False, progress=False, compile="off"))
    changed = tmp_path / "calibration.json"
    data = json.loads(kinematic.calibration_path(kinematic.PLAN).read_text())
    data["measurements"][0]["velocity"] += 1  # one strike measured one step louder
    changed.write_text(json.dumps(data))
    monkeypatch.setattr(kinematic, "calibration_path", lambda plan=None: changed)
    with pytest.raises(evaluation.EvalError, match="calibration"):
        evaluation.checkpoint_rollout(songs.load("twinkle"), ckpt)
    with pytest.raises(train.TrainError, match="calibration"):
        train.train(train.TrainConfig(song="twinkle", method="residual", base="kinematic", out=out, steps=600,
                                      concurrent=False, progress=False, compile="off"))


# The fingerprint plan 2's residuals recorded when they were trained (sessions 12 and 13); a
# plan stays in PLANS, under its fingerprint, for whatever was trained on it.
PLAN_2_FINGERPRINT = {"calibration": "735946ab9fed5eb5", "controller": "45694a0935ec86b1"}


def test_an_earlier_plan_keeps_the_fingerprint_its_residuals_recorded():
    assert kinematic.fingerprint(kinematic.PLANS[2]) == PLAN_2_FINGERPRINT
    assert kinematic.plan_of(PLAN_2_FINGERPRINT) is kinematic.PLANS[2]
    fingerprints = [kinematic.fingerprint(plan)["controller"] for plan in kinematic.PLANS.values()]
    assert len(set(fingerprints)) == len(fingerprints)  # every plan its own
    assert kinematic.PLAN is kinematic.PLANS[max(kinematic.PLANS)]


def test_a_shipped_residual_replays_on_the_plan_it_learnt_on_and_an_unknown_plan_is_refused():
    from cantabile_core import checkpoints

    plans = {}
    for song in ("nocturne", "clair_de_lune"):
        ckpt = checkpoints.load_checkpoint(ROOT / "checkpoints" / song / "residual_kinematic")
        base = ckpt.config["residual"]["base"]
        env = CantabileEnv(songs.load(song), checkpoints.task_config(ckpt.config, 1.0))
        policy = checkpoints.load_policy(ckpt, env)
        assert policy.base.plan is checkpoints.kinematic_plan(base)
        plans[song] = policy.base.plan.version
    assert plans == {"nocturne": 7, "clair_de_lune": 11}
    unknown = dict(base, kinematic=dict(base["kinematic"], controller="0" * 16))
    with pytest.raises(checkpoints.CheckpointError, match="controller"):
        checkpoints.kinematic_base(env, unknown)


def test_the_earlier_plan_plays_as_its_own_policy():
    song = tiny_song([(60, 0.0, 0.5, 64, 1)])
    env, policy = rollout.build_policy("kinematic_plan2", song)
    assert policy.plan is kinematic.PLANS[2]
    env, policy = rollout.build_policy("kinematic", song)
    assert policy.plan is kinematic.PLAN


def test_the_command_line_offers_every_policy_that_needs_no_training():
    from cantabile_core.cli import args

    assert args.UNTRAINED_POLICY_NAMES == tuple(rollout.UNTRAINED_POLICIES)


def test_a_hand_lifts_its_fingers_before_it_slides():
    """Plan 3: a slide command far from where the hand is waits until the hand's free
    fingertips clear the black keys; the leap still lands."""
    # The right index on C4 (key 39), then two octaves up (key 63) 0.5 s after its release.
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (60, 0.5, 1.0, 64, 1), (84, 1.5, 1.9, 64, 1)])
    env = CantabileEnv(song, TaskConfig())
    observation = env.reset()
    pianist = kinematic.KinematicPianist(env)
    plan, ik = pianist.plan, pianist.ik[0]
    held_back = 0
    while True:
        qpos = env.physics.data.qpos.copy()
        tips = env.physics.bind(env.task.right_hand.fingertip_sites).xpos.copy()
        t = env.task.step_index
        action = pianist(observation)
        _, roles, _ = pianist.fingertip_targets(t, env.task.intensity)
        free = [tips[f, 2] for f in range(5) if roles[f] != "press"]
        here = ik.coordinates(qpos)[ik.forearm_tx]
        command = action[ik.action_slice][ik.forearm_tx]
        if free and min(free) < pianist.keys_top + plan.slide_clearance:
            assert abs(command - here) <= plan.lift_before_slide + 1e-6, t
            held_back += abs(pianist.forearm_plan[0, min(t + 2, len(pianist.forearm_plan) - 1), 0] - here) > plan.lift_before_slide
        result = env.step(action)
        observation = result.observation
        if result.truncated or result.terminated:
            break
    assert held_back > 0  # the rule acted on this leap
    assert (30, 63) in [(step, key) for step, key, _, _ in env.task.performance.onsets]


def onsets_on_plans(song, key, versions=(4, kinematic.PLAN.version)):
    """{plan version: [(step, velocity)] of the key's sounded onsets} in one rollout each."""
    sounded = {}
    for version in versions:
        env = CantabileEnv(song, TaskConfig())
        env.reset()
        rollout.rollout(env, kinematic.KinematicPianist(env, plan=kinematic.PLANS[version]))
        sounded[version] = [(step, v) for step, k, v, _ in env.task.performance.onsets if k == key]
    return sounded


def test_a_soft_note_sounds_softer_than_a_strike_from_resting_on_the_key():
    """Plan 5's soft strikes: a note written at velocity 20 is aimed shallower into the key
    and sounds near 20 on time; plan 4, which only strikes from higher or harder, sounds it
    at its floor (29-38 for the fingers)."""
    sounded = onsets_on_plans(tiny_song([(36, 0.0, 0.2, 50, 9), (72, 1.5, 1.9, 20, 1)]), 51)
    assert sounded[4][0][0] == 30 and sounded[4][0][1] >= 29
    assert sounded[kinematic.PLAN.version][0][0] == 30 and sounded[kinematic.PLAN.version][0][1] <= 27


def test_a_finger_lifts_before_it_crosses_to_its_next_key():
    """Plan 5's `travel_lift`: the right index lets go of D5 and must strike C5 0.1 s later.
    Sent across at once it jams against C#5 and its note is held back (plan 4); lifted
    first, it gets there (plan 5 a step late; plan 6, which came down from the reset pose
    unboosted and so is elsewhere when the passage starts, two)."""
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (74, 1.2, 1.4, 64, 1), (72, 1.5, 2.5, 30, 1)])
    onsets = onsets_on_plans(song, 51, versions=(4, 5, kinematic.PLAN.version))
    assert onsets[4] == []
    assert onsets[5] and abs(onsets[5][0][0] - 30) <= 1
    assert onsets[kinematic.PLAN.version] and abs(onsets[kinematic.PLAN.version][0][0] - 30) <= 2


def test_a_fingertip_off_its_white_key_settles_no_lower_than_the_black_keys_tops():
    """Plan 12's `settle_align`: in the 3 steps before its strike, a fingertip bound for C5
    (white, C#5 beside it) comes down to its strike's height only once it is within 7 mm
    of the key's centre line; 1 cm off, toward C#5, it waits at the black keys' tops (plan
    11 came down at once)."""
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (72, 1.5, 1.9, 30, 1)])  # soft: struck from resting on the key
    env = CantabileEnv(song, TaskConfig())
    env.reset()
    pianist, before = kinematic.KinematicPianist(env, plan=kinematic.PLANS[12]), kinematic.KinematicPianist(env, plan=kinematic.PLANS[11])
    assert not pianist.key_is_black[51] and pianist.key_is_black[52]
    strike_height = pianist.key_tops[51]  # resting on the key: below the black keys' tops
    assert strike_height < pianist.keys_top - 0.01
    for t in (27, 28, 29):  # settling; the strike starts at 30
        for off, settled in ((0.003, True), (0.01, False)):
            tips = np.tile(pianist.press_point(1, 51), (10, 1))
            tips[1, 1] += off
            targets, roles, _ = pianist.fingertip_targets(t, 1.0, tips)
            assert roles[1] == "hover"
            assert targets[1, 2] == pytest.approx(strike_height if settled else pianist.keys_top), (t, off)
            assert before.fingertip_targets(t, 1.0, tips)[0][1, 2] == pytest.approx(strike_height)
    targets, roles, _ = pianist.fingertip_targets(30, 1.0, tips)  # 1 cm off still strikes (`strike_align`)
    assert roles[1] == "press" and targets[1, 2] < strike_height


def test_a_held_back_strike_of_a_long_note_is_struck_late_once_over_its_key():
    """Plan 5's `late_strike`: off its key when the note is due, the finger waits; once over
    it, with enough of the note left, it strikes; with too little left it stays silent."""
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (72, 1.5, 2.5, 64, 1)])  # C5 (key 51), 20 steps
    env = CantabileEnv(song, TaskConfig())
    env.reset()
    pianist = kinematic.KinematicPianist(env)
    plan = pianist.plan
    key_y = pianist.key_points[51, 1]
    tips = np.tile(pianist.key_points[51], (10, 1))
    tips[1, 1] = key_y + 2 * plan.strike_align  # off the key at the onset (step 30)
    _, roles, drives = pianist.fingertip_targets(30, 1.0, tips)
    assert roles[1] == "hover" and np.isnan(drives[1])  # held back
    tips[1, 1] = key_y + 2 * plan.late_align
    assert pianist.fingertip_targets(33, 1.0, tips)[1][1] == "hover"  # not over it yet
    tips[1, 1] = key_y + 0.5 * plan.late_align
    _, roles, drives = pianist.fingertip_targets(34, 1.0, tips)
    assert roles[1] == "press" and not np.isnan(drives[1])  # struck late, at its calibrated drive
    _, roles, drives = pianist.fingertip_targets(35, 1.0, tips)
    assert roles[1] == "press" and np.isnan(drives[1])  # then held
    pianist.reset()
    tips[1, 1] = key_y + 2 * plan.strike_align
    pianist.fingertip_targets(30, 1.0, tips)
    tips[1, 1] = key_y
    release = 50
    assert pianist.fingertip_targets(release - plan.late_strike + 1, 1.0, tips)[1][1] == "hover"  # too late now


def test_the_hands_come_down_from_the_reset_pose_without_striking_the_keys_under_them():
    """Plan 6's `start_steps`: the fingertips start 8 cm above the keys. Boosted down to
    hover (plan 5), they overshoot and sound keys that no note asks for at step 1; unboosted
    for the first steps, only the written first note sounds."""
    song = tiny_song([(36, 0.0, 0.2, 50, 9), (72, 1.5, 1.9, 64, 1)])
    unwritten = {}
    for plan in (kinematic.PLANS[5], kinematic.PLAN):
        env = CantabileEnv(song, TaskConfig())
        env.reset()
        pianist = kinematic.KinematicPianist(env, plan=plan)
        for _ in range(6):
            env.step(pianist(None))
        unwritten[plan.version] = [(step, k) for step, k, _, _ in env.task.performance.onsets if k != 15]
    assert len(unwritten[5]) >= 3
    assert unwritten[kinematic.PLAN.version] == []


def test_a_sixth_too_wide_for_the_straight_hand_sounds_with_the_wrist_turned():
    """Plan 13's `spread_turns`: nocturne's left-hand sixth B flat 3 + G4 (keys 37 and 46,
    12.9 cm) on little finger and thumb. With the wrist straight (plan 12) each key lies 1.6
    cm from its finger's place and the thumb never sounds its key; turned toward the little
    finger the fingers spread from the thumb, both keys lie within 1 cm of their places, and
    both sound for the whole note."""
    song = tiny_song([(84, 0.0, 0.2, 50, 4), (58, 1.0, 1.6, 64, 9), (67, 1.0, 1.6, 64, 5)])
    played = {}
    for version in (12, 13):
        env = CantabileEnv(song, TaskConfig())
        env.reset()
        pianist = kinematic.KinematicPianist(env, plan=kinematic.PLANS[version])
        off = [abs(pianist.key_points[s.key, 1] - pianist.finger_place(s.finger, 20)) for s in pianist.strokes if s.finger >= 5]
        down = rollout.rollout(env, pianist).key_states[20:32]
        played[version] = (pianist.turn_plan[1, 20], max(off), int(down[:, 37].sum()), int(down[:, 46].sum()))
    turn, off, little, thumb = played[13]
    assert played[12][0] == 0 and played[12][1] > 0.015 and played[12][3] == 0
    assert turn in kinematic.PLANS[13].spread_turns and off < 0.01
    assert little == thumb == 12
    # a chord the straight hand plays without a loss is not turned: twinkle's fingering
    # planned for this hand never turns, and plays as on plan 12
    env = CantabileEnv(songs.load("twinkle"), TaskConfig())
    pianists = [kinematic.KinematicPianist(env, plan=kinematic.PLANS[v], fingering="refingered") for v in (12, 13)]
    assert not np.any(pianists[1].turn_plan) and pianists[0].strokes == pianists[1].strokes
    assert np.array_equal(pianists[0].forearm_plan, pianists[1].forearm_plan)
