"""Rehearsal (`rehearsal.py`): corrections learnt by playing a song, kept as a checkpoint."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cantabile_core import checkpoints, evaluation, kinematic, rehearsal, rollout, songs
from cantabile_core.cli import main as cli_main
from cantabile_core.env import CantabileEnv, TaskConfig
from cantabile_core.rl import train
from conftest import embedded


def _stroke(finger, onset, key):
    return kinematic.Stroke(finger=finger, key=key, onset=onset, release=onset + 4, velocity=60)


def test_corrections_interpolate_between_rehearsed_intensities_and_hold_beyond():
    r = kinematic.Rehearsal(np.array([0.5, 1.0, 1.5]), np.array([[1, 10, 40], [6, 12, 30]]),
                            np.array([[-10.0, 4.0], [0.0, 8.0], [20.0, 12.0]]))
    assert r.offset(_stroke(1, 10, 40), 0.75) == pytest.approx(-5.0)
    assert r.offset(_stroke(1, 10, 40), 1.25) == pytest.approx(10.0)
    assert r.offset(_stroke(6, 12, 30), 0.3) == pytest.approx(4.0)  # below the lowest: the lowest's
    assert r.offset(_stroke(6, 12, 30), 1.5) == pytest.approx(12.0)
    assert r.offset(_stroke(2, 10, 40), 1.0) == 0.0  # a stroke it never rehearsed
    with pytest.raises(ValueError, match="other strokes"):
        r.check([_stroke(1, 10, 40)])
    # it plays each note with the finger it rehearsed it with
    assert [s.finger for s in r.fingered([_stroke(2, 10, 40), _stroke(6, 12, 30)])] == [1, 6]
    with pytest.raises(ValueError, match="other strokes"):
        r.fingered([_stroke(1, 10, 40), _stroke(6, 13, 30)])
    with pytest.raises(ValueError, match="increasing intensities"):
        kinematic.Rehearsal(np.array([1.0, 0.5]), np.array([[1, 10, 40]]), np.zeros((2, 1)))


def test_a_rehearsal_carried_into_another_corrects_each_note_as_it_did():
    """By note (onset, key): a note moved to another finger keeps its correction, a note
    the earlier rehearsal did not play starts uncorrected; aims interpolated, leads the
    nearest rehearsed intensity's."""
    earlier = kinematic.Rehearsal(np.array([0.5, 1.5]), np.array([[1, 10, 40], [6, 12, 30]]),
                                  np.array([[-10.0, 4.0], [10.0, 8.0]]), leads=np.array([[1, 0], [2, -1]]),
                                  places=np.array([[1, 12, 0.01]]))
    strokes = np.array([[2, 10, 40], [6, 12, 30], [7, 20, 33]])  # the first note on another finger, a note added
    carried = rehearsal._carried(earlier, 1.25, strokes, earlier.places)
    assert carried.offsets.tolist() == [[5.0, 7.0, 0.0]] and carried.leads.tolist() == [[2, -1, 0]]
    assert carried.place(1, 12) == 0.01 and np.array_equal(carried.strokes, strokes)
    plain = rehearsal._carried(None, 1.25, strokes)
    assert not plain.offsets.any() and plain.leads is None


def test_a_rehearsal_plays_a_note_the_fingering_left_out_on_the_finger_it_found():
    env = CantabileEnv(songs.load("twinkle"), TaskConfig(intensity=1.0), seed=0)
    targets = env.task.targets
    labelled = kinematic.strokes_from_labels(targets)
    left_out = max(labelled, key=lambda s: s.release - s.onset)
    played = [s for s in labelled if s is not left_out]  # as a fingering that cannot play it gives
    table = np.array([(s.finger, s.onset, s.key) for s in played] + [(7, left_out.onset, left_out.key)])
    r = kinematic.Rehearsal(np.array([1.0]), table, np.zeros((1, len(table))))
    strokes = r.fingered(played, targets)
    assert len(strokes) == len(labelled) and strokes == sorted(strokes, key=lambda s: (s.onset, s.key))
    (added,) = [s for s in strokes if (s.onset, s.key) == (left_out.onset, left_out.key)]
    assert added == kinematic.Stroke(7, left_out.key, left_out.onset, left_out.release, left_out.velocity)
    with pytest.raises(ValueError, match="other strokes"):
        r.fingered(played)  # without the score, the added note is not one of the fingering's
    foreign = np.vstack([table, [[1, left_out.onset + 1, left_out.key]]])  # no note starts there
    with pytest.raises(ValueError, match="other strokes"):
        kinematic.Rehearsal(np.array([1.0]), foreign, np.zeros((1, len(foreign)))).fingered(played, targets)


def test_the_search_tries_a_note_on_its_hand_and_on_the_fingers_within_reach():
    env = CantabileEnv(songs.load("twinkle"), TaskConfig(intensity=1.0), seed=0)
    env.reset(seed=0)
    pianist = kinematic.KinematicPianist(env)
    some_busy = False
    for s in pianist.strokes:
        black = pianist.key_is_black[s.key]
        tried = rehearsal.candidate_fingers(pianist, s.onset, s.key, s.finger)
        hand = range(5 * (s.finger // 5), 5 * (s.finger // 5) + 5)
        # a finger that plays another key while this note sounds is never tried (a step's
        # overlap is a finger letting go early to strike the next note)
        lead = pianist.plan.release_lead
        busy = {o.finger for o in pianist.strokes if o is not s and o.onset < s.release - lead and s.onset < o.release - lead}
        some_busy |= bool(busy & set(hand))
        assert not busy & set(tried)
        assert set(hand) - {s.finger} - busy - ({hand[0]} if black else set()) <= set(tried)
        assert s.finger not in tried and not any(f % 5 == 0 and black for f in tried)
        for f in set(tried) - set(hand):  # the other hand's: within reach at the onset
            place = pianist.press_offsets[f, 1] + pianist.hand_shift(f, s.onset)
            assert abs(pianist.key_points[s.key, 1] - place) <= rehearsal.SEARCH_REACH
        # a note the fingering left out is tried only on fingers within reach, of either hand
        assert set(rehearsal.candidate_fingers(pianist, s.onset, s.key, None)) <= set(tried) | {s.finger}
    assert any(set(rehearsal.candidate_fingers(pianist, s.onset, s.key, None)) for s in pianist.strokes)
    assert some_busy  # twinkle's left hand holds keys under the right hand's notes: the rule is exercised


def test_a_rehearsed_hand_place_moves_its_chord_and_no_other():
    """`Rehearsal.places` moves a hand's place for one chord by its metres across the keys
    (the hand's shift, where its fingers press), and leaves the hand's other chords where
    the plan puts them."""
    env = CantabileEnv(songs.load("twinkle"), TaskConfig(intensity=1.0), seed=0)
    env.reset(seed=0)
    plain = kinematic.KinematicPianist(env)
    onsets = sorted({s.onset for s in plain.strokes if s.finger < 5})
    onset = onsets[len(onsets) // 2]
    table = np.array([(s.finger, s.onset, s.key) for s in plain.strokes])
    moved = kinematic.Rehearsal(np.array([1.0]), table, np.zeros((1, len(table))), places=np.array([[0, onset, 0.01]]))
    assert moved.place(0, onset) == 0.01 and moved.place(1, onset) == 0.0 and moved.place(0, onset + 1) == 0.0
    env.reset(seed=0)
    pianist = kinematic.KinematicPianist(env, rehearsal=moved)
    assert pianist.hand_shift(0, onset) - plain.hand_shift(0, onset) == pytest.approx(0.01)
    assert pianist.finger_place(2, onset) - plain.finger_place(2, onset) == pytest.approx(0.01)
    assert np.array_equal(pianist.forearm_plan[1], plain.forearm_plan[1])  # the other hand stays
    differs = np.flatnonzero(np.abs(pianist.forearm_plan[0, :, 0] - plain.forearm_plan[0, :, 0]) > 1e-9)
    before, after = onsets[onsets.index(onset) - 1], onsets[onsets.index(onset) + 1]
    assert before < differs.min() and differs.max() < after  # only while it goes to, holds and leaves that chord
    for bad in (np.array([[2, onset, 0.01]]), np.array([0, onset, 0.01])):
        with pytest.raises(ValueError, match="places must be rows of"):
            kinematic.Rehearsal(np.array([1.0]), table, np.zeros((1, len(table))), places=bad)


def test_a_rehearsed_lead_starts_a_strike_that_many_steps_early_and_it_sounds_then():
    """A lead moves the step a strike is driven in (the nearest rehearsed intensity's),
    never before the finger lets go of its previous key; in the simulator the key then
    sounds that much earlier."""
    env = CantabileEnv(songs.load("twinkle"), TaskConfig(intensity=1.0), seed=0)
    env.reset(seed=0)
    plain = kinematic.KinematicPianist(env)
    rollout.rollout(env, plain, seed=0)
    timing = rehearsal.stroke_timing(plain, env)
    assert sum(d == 0 for d in timing.values()) == sum(e is not None for e in rehearsal.stroke_errors(plain, env, 1.0).values())
    # a stroke on time whose finger has waited long since its last note: strike it a step early
    strokes = plain.strokes
    gap = {}
    for s in strokes:
        before = [o for o in strokes if o.finger == s.finger and o.onset < s.onset]
        gap[s] = s.onset - max((o.release for o in before), default=0)
    moved = max((s for s in strokes if timing[(s.finger, s.onset, s.key)] == 0), key=lambda s: gap[s])
    table = np.array([(s.finger, s.onset, s.key) for s in strokes])
    leads = np.zeros((2, len(strokes)), dtype=np.int64)
    leads[0, strokes.index(moved)] = 1  # at c = 1 only; c = 1.5 strikes it in its step
    r = kinematic.Rehearsal(np.array([1.0, 1.5]), table, np.zeros((2, len(strokes))), leads=leads)
    assert r.lead(moved, 1.2) == 1 and r.lead(moved, 1.4) == 0
    assert r.lead(next(s for s in strokes if s != moved), 1.0) == 0
    env.reset(seed=0)
    early = kinematic.KinematicPianist(env, rehearsal=r)
    assert early.next_strike(moved.finger, moved.onset - 1, 1.0).start == moved.onset - 1
    assert early.next_strike(moved.finger, moved.onset - 1, 1.5).start == moved.onset
    rollout.rollout(env, early, seed=0)
    assert rehearsal.stroke_timing(early, env)[(moved.finger, moved.onset, moved.key)] == -1
    # a lead never starts a strike before its finger lets go of the key before it
    second = next(s for s in strokes if early._by_finger[s.finger].index(s) > 0 and s != moved)
    lift = early._lift_steps[second.finger][early._by_finger[second.finger].index(second) - 1]
    leads[0, strokes.index(second)] = second.onset - lift + 2
    env.reset(seed=0)
    crowded = kinematic.KinematicPianist(env, rehearsal=kinematic.Rehearsal(r.intensities, table, r.offsets, leads=leads))
    assert crowded.next_strike(second.finger, lift, 1.0).start == lift
    with pytest.raises(ValueError, match="leads must have the offsets' shape"):
        kinematic.Rehearsal(np.array([1.0]), table, np.zeros((1, len(strokes))), leads=np.zeros((2, len(strokes))))


def test_settings_refuse_what_cannot_be_rehearsed():
    with pytest.raises(ValueError, match="increasing"):
        rehearsal.Settings(intensities=(1.0, 0.5))
    with pytest.raises(ValueError, match="intensity"):
        rehearsal.Settings(intensities=(1.0, 3.0))
    with pytest.raises(ValueError, match="iterations"):
        rehearsal.Settings(iterations=0)
    with pytest.raises(ValueError, match="tolerance must be at least 0"):
        rehearsal.Settings(tolerance=-1)
    with pytest.raises(ValueError, match="finger_passes must be at least 0"):
        rehearsal.Settings(finger_passes=-1)
    with pytest.raises(ValueError, match="max_lead must be from 0 to 2 steps"):
        rehearsal.Settings(max_lead=3)
    with pytest.raises(ValueError, match="retime_after must be at least 1"):
        rehearsal.Settings(retime_after=0)
    with pytest.raises(ValueError, match="retime_softest must be above 0"):
        rehearsal.Settings(retime_softest=0)
    for moves in ((0.0,), (0.06,), (-0.01, -0.2)):
        with pytest.raises(ValueError, match="place_moves must each be non-zero and at most 0.05 m"):
            rehearsal.Settings(place_moves=moves)
    assert rehearsal.Settings(place_moves=()).place_moves == ()
    with pytest.raises(ValueError, match="protect_window must be at least 0 steps"):
        rehearsal.Settings(protect_window=-1)
    for gain in (-0.1, 1.5):
        with pytest.raises(ValueError, match=r"revert_gain must be in \[0, 1\]"):
            rehearsal.Settings(revert_gain=gain)


def test_a_correction_is_harmful_where_its_neighbours_lose_their_step_or_a_key_beside_it_sounds():
    corrected = [(1, 10, 40), (2, 12, 42), (6, 10, 20), (3, 30, 50)]
    lost = [(4, 13, 44)]  # a right-hand stroke 3 steps after the first, 1 after the second
    assert rehearsal.harmful(corrected, lost, [], window=3) == {(1, 10, 40), (2, 12, 42)}
    assert rehearsal.harmful(corrected, lost, [], window=2) == {(2, 12, 42)}
    assert rehearsal.harmful(corrected, [(7, 11, 22)], [], window=3) == {(6, 10, 20)}  # the left hand's own
    assert rehearsal.harmful(corrected, [(0, 9, 38)], [], window=3) == set()  # lost before any of them
    assert rehearsal.harmful(corrected, [], [(31, 52)], window=3) == {(3, 30, 50)}  # two keys beside, a step after
    assert rehearsal.harmful(corrected, [], [(29, 49)], window=3) == {(3, 30, 50)}  # a step before
    assert rehearsal.harmful(corrected, [], [(31, 50)], window=3) == set()  # its own key a step late: itself
    assert rehearsal.harmful(corrected, [], [(34, 50), (30, 53)], window=3) == set()  # too late, too far


def test_with_a_protect_window_a_correction_that_cost_a_neighbour_goes_back():
    """Twinkle's labels at c = 1: the performances agree until one in which a correction is
    judged harmful (measured: 1 at the third performance, 6 performances), and it is sent
    back, so the next performance differs."""
    song = songs.load("twinkle")
    histories = []
    for window in (0, 3):
        settings = rehearsal.Settings(iterations=4, intensities=(1.0,), finger_passes=0, loudness_weight=0.0,
                                      protect_window=window, revert_gain=0.0)
        histories.append(rehearsal.rehearse(song, settings, fingering="labels").history)
    plain, protected = histories
    assert all(row["sent_back"] == 0 for row in plain)
    first = next(i for i, row in enumerate(protected) if row["sent_back"])
    assert first < 3
    same = ("note_f1", "onset_f1", "velocity_f1", "on_time", "within_8")
    assert [[r[k] for k in same] for r in plain[: first + 1]] == [[r[k] for k in same] for r in protected[: first + 1]]
    assert [plain[first + 1][k] for k in same] != [protected[first + 1][k] for k in same]


@pytest.fixture(scope="module")
def rehearsed(tmp_path_factory):
    """Twinkle rehearsed at c = 1 for two performances (the second is the corrected one), on
    its labels (no choice of fingering, no search for fingers, no strike moved in time), the
    performance kept on its score alone (no loudness weight)."""
    song = songs.load("twinkle")
    settings = rehearsal.Settings(iterations=2, intensities=(1.0,), finger_passes=0, loudness_weight=0.0)
    result = rehearsal.rehearse(song, settings, fingering="labels")
    directory = rehearsal.save(tmp_path_factory.mktemp("rehearsal") / "twinkle", song, result)
    return song, result, directory


def test_rehearsal_brings_more_strikes_within_8_of_their_velocity(rehearsed):
    _, result, _ = rehearsed
    first, second = result.history
    assert first["performance"] == 0 and second["performance"] == 1
    # Measured (plan 7, tolerance 6): 14 of 27 on-time strikes within 8 of g_cmd uncorrected, 16 of 26
    # after one correction (tolerance 2 gave 19, and then wandered: 16, 17, 19, 18, ...).
    assert second["within_8"] > first["within_8"]
    assert second["velocity_f1"] > first["velocity_f1"]
    assert result.chosen == {1.0: 1}
    assert np.any(result.rehearsal.offsets != 0)
    assert np.all(np.abs(result.rehearsal.offsets) <= rehearsal.Settings().limit)


def test_a_correction_moves_only_the_strikes_heard_beyond_the_tolerance(rehearsed):
    """After one performance each on-time stroke aims off g_cmd by -gain x its error, unless
    that error was within the tolerance: a strike already near its velocity is left alone,
    so it stops changing the context of the strikes after it."""
    song, result, _ = rehearsed
    settings = rehearsal.Settings()
    env = CantabileEnv(song, TaskConfig(intensity=1.0), seed=0)
    env.reset(seed=0)
    pianist = kinematic.KinematicPianist(env)
    rollout.rollout(env, pianist, seed=0)
    errors = rehearsal.stroke_errors(pianist, env, 1.0)
    assert result.chosen == {1.0: 1}  # so the kept offsets are those of the first correction
    kept = dict(zip((tuple(int(x) for x in row) for row in result.rehearsal.strokes), result.rehearsal.offsets[0]))
    left_alone = [k for k, e in errors.items() if e is not None and abs(e) <= settings.tolerance]
    corrected = [k for k, e in errors.items() if e is not None and abs(e) > settings.tolerance]
    assert left_alone and corrected
    for k in left_alone:
        assert kept[k] == 0.0
    for k in corrected:
        assert kept[k] == pytest.approx(np.clip(-settings.gain * errors[k], -settings.limit, settings.limit))
    unheard = [k for k, e in errors.items() if e is None]
    assert all(kept[k] == 0.0 for k in unheard)


def test_a_rehearsal_checkpoint_replays_the_performance_it_kept(rehearsed):
    song, result, directory = rehearsed
    config = checkpoints.read_config(directory)
    # two performances to rehearse it (the fingering was given, not chosen by playing)
    assert config["method"] == rehearsal.METHOD and config["steps"] == result.env_steps == 2 * 158
    assert config["rehearsal"]["base"]["kinematic"] == kinematic.fingerprint()
    env, policy = rollout.build_policy(directory, song, 1.0)
    assert isinstance(policy, kinematic.KinematicPianist) and policy.rehearsal is not None
    scores = rollout.rollout(env, policy).metrics(with_audio=False)
    kept = result.history[result.chosen[1.0]]
    assert (scores["note_f1"], scores["onset_f1"], scores["velocity_f1"]) == (
        kept["note_f1"], kept["onset_f1"], kept["velocity_f1"])
    logged = checkpoints.read_metrics(directory)
    assert [r["performance"] for r in logged] == [0, 1]


def test_a_rehearsal_counts_its_fingers_against_its_fingering(rehearsed, tmp_path):
    """A note on another finger is moved, one moved and moved back is not, a note the
    fingering left out that it plays is added; a rehearsal records the counts when it is
    saved, and one saved before they were recorded is counted by planning its fingering again."""
    planned = np.array([(1, 0, 40), (2, 4, 42), (3, 8, 44), (6, 8, 30)])
    played = np.array([(2, 0, 40), (2, 4, 42), (3, 8, 44), (7, 8, 30), (8, 12, 28)])
    assert rehearsal.against_fingering(planned, played) == {"moved": 2, "added": 1}
    song, result, directory = rehearsed
    assert result.against_fingering == {"moved": 0, "added": 0}  # the labels, no search
    assert checkpoints.read_config(directory)["rehearsal"]["against_fingering"] == {"moved": 0, "added": 0}
    # the fixture with two notes on other fingers, saved as a rehearsal before the counts were
    table = result.rehearsal.strokes.copy()
    table[[0, 3], 0] = [f + 1 if f % 5 < 4 else f - 1 for f in table[[0, 3], 0]]  # a finger of the same hand
    moved = dataclasses.replace(result, rehearsal=dataclasses.replace(result.rehearsal, strokes=table), against_fingering=None)
    old = rehearsal.save(tmp_path / "twinkle", song, moved)
    config = checkpoints.read_config(old)
    del config["rehearsal"]["against_fingering"]
    checkpoints.write_config(old, config)
    assert checkpoints.fingers_moved(checkpoints.read_config(old)) == 0  # no search recorded a change
    assert rehearsal.record_against_fingering(old) == {"moved": 2, "added": 0}
    assert checkpoints.fingers_moved(checkpoints.read_config(old)) == 2
    checkpoints.load_checkpoint(old)  # still a checkpoint that loads
    with pytest.raises(ValueError, match="not a rehearsal"):
        rehearsal.record_against_fingering(Path(checkpoints.__file__).parents[1] / "checkpoints" / "nocturne" / "e2e")


def test_a_rehearsal_keeps_the_performance_whose_loudness_follows_the_command():
    """With a loudness weight, the performance kept is the best on Note F1 + Onset F1 +
    Velocity F1 less the weight times |ln(loudness)|, loudness being the on-time strikes'
    mean velocity over their mean g_cmd: not the best on the score alone where that one
    plays softer than asked. The strike times are rehearsed from the best on the score
    alone, played again first."""
    song = songs.load("twinkle")
    settings = rehearsal.Settings(iterations=5, intensities=(1.0,), finger_passes=0, retime_after=4,
                                  loudness_weight=1.0)
    plan = kinematic.PLANS[11]  # where the best on the score alone plays softer than asked (plan 12's is the one kept)
    result = rehearsal.rehearse(song, settings, fingering="labels", plan=plan)
    history = result.history
    # the first performance's loudness, from its onsets: uncorrected, the same performance
    env = CantabileEnv(song, TaskConfig(intensity=1.0, fingering="labels"), seed=0)
    env.reset(seed=0)
    pianist = kinematic.KinematicPianist(env, fingering="labels", plan=plan)
    rollout.rollout(env, pianist, seed=0)
    sounded = {(step, key): v for step, key, v, _ in env.task.performance.onsets}
    on_time = [(s.velocity, sounded[(s.onset, s.key)]) for s in pianist.strokes if (s.onset, s.key) in sounded]
    assert on_time and history[0]["loudness"] == pytest.approx(sum(v for _, v in on_time) / sum(g for g, _ in on_time))
    scores = [h["note_f1"] + h["onset_f1"] + h["velocity_f1"] for h in history]
    weighed = [s - abs(np.log(h["loudness"])) for s, h in zip(scores, history)]
    # measured (plan 11): of the four velocity rehearsals the fourth scores best, 2.193, at
    # loudness 0.815, and the third, 2.134 at 1.001, is kept
    assert result.chosen[1.0] == int(np.argmax(weighed)) != int(np.argmax(scores[:4]))
    best_played = int(np.argmax(scores[:4]))
    assert {k: history[4][k] for k in ("note_f1", "onset_f1", "velocity_f1", "loudness")} == \
        {k: history[best_played][k] for k in ("note_f1", "onset_f1", "velocity_f1", "loudness")}
    with pytest.raises(ValueError, match="loudness_weight must be at least 0"):
        rehearsal.Settings(loudness_weight=-1)


def test_a_rehearsal_plays_with_the_fingering_that_scored_better_uncorrected(tmp_path):
    song = songs.load("twinkle")
    # On plan 11 twinkle refingered scores 2.096 uncorrected at c = 1, its labels 2.078 (on
    # plan 10, whose fingering for this hand weighed every finger alike, 2.00 against 2.08;
    # on plan 12 2.098 against 2.106): the plan on which the choice is not the labels.
    result = rehearsal.rehearse(song, rehearsal.Settings(iterations=1, intensities=(1.0,), finger_passes=0),
                                plan=kinematic.PLANS[11])
    directory = rehearsal.save(tmp_path / "twinkle", song, result)
    tried = result.fingerings
    assert set(tried) == {"labels", "refingered"} and result.fingering == max(tried, key=tried.get)
    assert result.fingering == "refingered" and result.env_steps == 3 * 158
    first = result.history[0]  # the same uncorrected performance the choice scored
    assert tried["refingered"] == pytest.approx(first["note_f1"] + first["onset_f1"] + first["velocity_f1"])
    config = checkpoints.read_config(directory)
    assert config["fingering"] == "refingered"
    assert config["rehearsal"]["fingerings"] == {k: round(v, 4) for k, v in tried.items()}
    # a rehearsal checkpoint replays with the fingering it chose
    assert checkpoints.rehearsed_fingering({**config, "fingering": "refingered"}) == "refingered"
    with pytest.raises(ValueError, match="unknown fingering 'thumbs'; valid: auto, labels, refingered, ot"):
        rehearsal.rehearse(song, rehearsal.Settings(iterations=1, intensities=(1.0,)), fingering="thumbs")


def test_a_rehearsal_refuses_another_calibration_and_another_song(rehearsed, tmp_path):
    song, _, directory = rehearsed
    changed = tmp_path / "changed"
    changed.mkdir()
    (changed / checkpoints.WEIGHTS).write_bytes((directory / checkpoints.WEIGHTS).read_bytes())
    config = json.loads((directory / checkpoints.CONFIG).read_text())
    config["rehearsal"]["base"]["kinematic"]["calibration"] = "0" * 16
    (changed / checkpoints.CONFIG).write_text(json.dumps(config))
    with pytest.raises(checkpoints.CheckpointError, match="calibration.*rehearse"):
        rollout.build_policy(changed, song, 1.0)
    # Nocturne's strokes are not twinkle's (the observation shapes agree: both are two-hand songs).
    with pytest.raises(checkpoints.CheckpointError, match="rehearsed on other strokes"):
        rollout.build_policy(directory, songs.load("nocturne"), 1.0)


@pytest.mark.slow
def test_a_residual_learns_on_a_rehearsal_and_carries_its_corrections(rehearsed, tmp_path):
    """`--base` a rehearsal checkpoint: the residual's frozen base is the rehearsed pianist,
    its corrections travel in the residual's tensors, and a base rehearsed again is not resumed on."""
    song, result, directory = rehearsed
    base_dir = tmp_path / "rehearsal"
    shutil.copytree(directory, base_dir)
    out = tmp_path / "run"
    config = train.TrainConfig(song="twinkle", method="residual", base=str(base_dir), out=out, steps=200,
                               eval_every=200, progress=False, compile="off")  # concurrent: a worker process rebuilds the base
    config.sac.warmup_steps = 100
    train.train(config)
    ckpt = checkpoints.load_checkpoint(out)
    base = ckpt.config["residual"]["base"]
    assert base["method"] == checkpoints.REHEARSED_BASE and base["fingering"] == result.fingering
    assert base["kinematic"] == kinematic.fingerprint() and base["plan"] == kinematic.PLAN.version
    assert evaluation.method_label(ckpt.config) == "residual_rehearsed"
    stored = {k: v for k, v in ckpt.tensors.items() if k.startswith("base.")}
    assert set(stored) == {f"base.{name}" for name in checkpoints.REHEARSAL_TENSORS}
    assert np.array_equal(stored["base.rehearsal.offsets"].numpy(), result.rehearsal.offsets)
    env, policy = rollout.build_policy(out, song, 1.0)
    assert isinstance(policy.base, kinematic.KinematicPianist)
    assert np.array_equal(policy.base.rehearsal.offsets, result.rehearsal.offsets)
    assert rollout.rollout(env, policy).steps == 158
    # Rehearsed again (here: one correction changed), the base is not the one the run learnt on.
    tensors = checkpoints.load_checkpoint(base_dir).tensors
    tensors["rehearsal.offsets"] = tensors["rehearsal.offsets"] + 1.0
    checkpoints.save_checkpoint(base_dir, checkpoints.read_config(base_dir), tensors)
    with pytest.raises(train.TrainError, match="rehearsed again"):
        train.train(train.TrainConfig(song="twinkle", method="residual", base=str(base_dir), out=out, steps=400,
                                      concurrent=False, progress=False, compile="off"))
    # A rehearsal of another song is refused before any step.
    with pytest.raises(train.TrainError, match="rehearsed on other strokes"):
        train.train(train.TrainConfig(song="nocturne", method="residual", base=str(directory), out=tmp_path / "n",
                                      steps=200, concurrent=False, progress=False, compile="off"))
    assert not (tmp_path / "n" / checkpoints.CONFIG).exists()


@pytest.mark.slow
def test_a_search_for_fingers_keeps_what_sounds_more_and_the_rehearsal_replays_it(tmp_path):
    """Twinkle rehearsed on its labels at c = 1 with one pass of the search for fingers and hand places,
    then one performance: each change the search kept raised Note F1 + Onset F1, never puts
    a thumb on a black key, and the checkpoint plays the notes with those fingers, the
    hands at those places."""
    song = songs.load("twinkle")
    # On plan 11 (`auto` would choose refingered there): it keeps fingers and places both
    # (on plan 12, places alone).
    result = rehearsal.rehearse(song, rehearsal.Settings(iterations=1, intensities=(1.0,), finger_passes=1),
                                fingering="labels", plan=kinematic.PLANS[11])
    search = result.fingers
    changed = search["changed"]
    assert search["intensity"] == 1.0 and search["passes"] == 1
    # Measured (plans 8 and 9): the labels score 1.672 uncorrected; two fingers and three places raise it to 1.796 (38 performances).
    assert changed and search["score_after"] > search["score_before"]
    assert [c["score"] for c in changed] == sorted(c["score"] for c in changed) and changed[-1]["score"] == search["score_after"]
    labelled = {(s.onset, s.key): s.finger for s in kinematic.strokes_from_labels(
        CantabileEnv(song, TaskConfig(intensity=1.0), seed=0).task.targets)}
    fingers = {(int(o), int(k)): int(f) for f, o, k in result.rehearsal.strokes}
    moved = {note for note in fingers if fingers[note] != labelled[note]}
    refingered = [c for c in changed if "to" in c]
    placed = [c for c in changed if "place" in c]
    assert refingered and placed and len(refingered) + len(placed) == len(changed)
    assert moved == {(c["onset"], c["key"]) for c in refingered}
    for c in refingered:
        assert labelled[(c["onset"], c["key"])] == c["from"] and fingers[(c["onset"], c["key"])] == c["to"]
        assert c["to"] != c["from"]  # which fingers it tries: test_the_search_tries_a_note_on_its_hand_...
    # each place kept is its chord's last move, a sum of the settings' moves, and the hand is the note's
    last = {(c["hand"], c["onset"]): c["place"] for c in placed}
    assert {(int(h), int(o)): d for h, o, d in result.rehearsal.places} == pytest.approx(last)
    assert all(fingers[(c["onset"], c["key"])] // 5 == c["hand"] for c in placed)
    # The one performance at c = 1 is uncorrected, on the fingers the search kept: its score.
    (performance,) = result.history
    assert performance["note_f1"] + performance["onset_f1"] == pytest.approx(search["score_after"], abs=1e-4)
    directory = rehearsal.save(tmp_path / "twinkle", song, result)
    assert checkpoints.read_config(directory)["rehearsal"]["fingers"] == search
    assert checkpoints.places_moved(checkpoints.read_config(directory)) == sum(abs(d) > 1e-9 for d in last.values())
    assert checkpoints.fingers_moved(checkpoints.read_config(directory)) == len(moved)
    env, policy = rollout.build_policy(directory, song, 1.0)
    assert {(s.onset, s.key): s.finger for s in policy.strokes} == fingers
    assert np.array_equal(policy.rehearsal.places, result.rehearsal.places)
    _, strokes, places, _ = rehearsal.fingers_of(directory, song, kinematic.PLANS[11])  # a rehearsal again on them takes the places too
    assert np.array_equal(strokes, result.rehearsal.strokes) and np.array_equal(places, result.rehearsal.places)
    assert not any(c["to"] % 5 == 0 and policy.key_is_black[c["key"]] for c in refingered)  # no thumb on a black key
    scores = rollout.rollout(env, policy).metrics(with_audio=False)
    assert (scores["note_f1"], scores["onset_f1"]) == (performance["note_f1"], performance["onset_f1"])


def test_a_rehearsal_again_with_an_earlier_ones_fingers_plays_them_and_refuses_another_song(rehearsed, capsys, tmp_path):
    song, result, directory = rehearsed
    again = rehearsal.rehearse(song, rehearsal.Settings(iterations=3, retime_after=1, intensities=(1.0,),
                                                        finger_passes=0), fingers_from=directory)
    assert np.array_equal(again.rehearsal.strokes, result.rehearsal.strokes)
    assert again.fingering == result.fingering and again.fingerings == {result.fingering: None}
    # three performances (no choice of fingering, no search), and those the fixture's fingers
    # took before its rehearsal: none (its fingering was given, not chosen by playing)
    assert again.env_steps == 3 * 158 and again.fingers["from"]["env_steps"] == 0
    first, replay, retimed = again.history
    assert first["note_f1"] == result.history[0]["note_f1"]
    # The strike times are rehearsed from the best performance so far, played again first;
    # each strike heard off its step there is then started that much sooner or later.
    assert {k: v for k, v in replay.items() if k not in ("performance", "env_steps")} == \
        {k: v for k, v in first.items() if k not in ("performance", "env_steps")}
    assert first["retimed"] == replay["retimed"] == 0 and retimed["retimed"] == replay["off_time"] > 0
    rehearsal.save(tmp_path / "retimed", song, again)
    config = checkpoints.read_config(tmp_path / "retimed")
    kept = again.chosen[1.0]
    assert again.history[kept]["muffled"] == 0  # none of its strikes moved in time sounds far softer than asked
    assert checkpoints.strikes_retimed(config) == again.history[kept]["retimed"] == np.count_nonzero(again.rehearsal.leads)
    env, policy = rollout.build_policy(tmp_path / "retimed", song, 1.0)  # replays with the leads it kept
    scores = rollout.rollout(env, policy).metrics(with_audio=False)
    assert scores["onset_f1"] == again.history[kept]["onset_f1"]
    with pytest.raises(ValueError, match="it rehearsed 'twinkle', not 'nocturne'"):
        rehearsal.fingers_of(directory, songs.load("nocturne"))
    with pytest.raises(ValueError, match="not plan 7"):
        rehearsal.fingers_of(directory, song, kinematic.PLANS[7])
    out = tmp_path / "again"
    assert cli_main(["rehearse", "--song", "nocturne", "--fingers-from", str(directory), "--out", str(out)]) == 2
    assert "not 'nocturne'" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--fingers-from", str(directory), "--fingering", "labels",
                     "--out", str(out)]) == 2
    assert "give no --fingering with it" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--fingers-from", str(directory), "--place-moves",
                     "--out", str(out)]) == 2
    assert "--place-moves only with --finger-passes" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--fingers-from", str(tmp_path), "--out", str(out)]) == 2
    assert "cannot take fingers from" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--plan", "7", "--fingers-from", str(directory), "--out", str(out)]) == 2
    assert "not plan 7" in capsys.readouterr().err  # its fingers sounded on its own plan
    assert not out.exists()


def test_a_search_from_another_plans_rehearsal_starts_from_its_fingers_on_this_plan(rehearsed, capsys, tmp_path):
    """A rehearsal's fingers sounded on its plan, so another plan takes them only to search
    again from them: twinkle's labels rehearsed on plan 12 (the fixture), searched on plan 11."""
    song, result, directory = rehearsed
    plan = kinematic.PLANS[11]
    settings = rehearsal.Settings(iterations=1, intensities=(1.0,), finger_passes=1, place_moves=())
    again = rehearsal.rehearse(song, settings, plan=plan, fingers_from=directory)
    search = again.fingers
    assert search["from"]["path"] == str(directory) and search["from"]["plan"] == kinematic.PLAN.version
    # it started from the fixture's fingers as plan 11 plays them ...
    env = CantabileEnv(song, TaskConfig(intensity=1.0), seed=0)
    played = rollout.rollout(env, kinematic.KinematicPianist(env, plan=plan, fingering="labels"), seed=0)
    scores = played.metrics(with_audio=False)
    assert search["score_before"] == pytest.approx(scores["note_f1"] + scores["onset_f1"], abs=1e-4)
    # ... and kept what sounded more there (plan 11 keeps changes of finger on twinkle's labels)
    assert search["changed"] and search["score_after"] > search["score_before"]
    fingers = {(int(o), int(k)): int(f) for f, o, k in again.rehearsal.strokes}
    assert {(c["onset"], c["key"]) for c in search["changed"]} == \
        {n for n, f in fingers.items() if f != {(int(o), int(k)): int(f) for f, o, k in result.rehearsal.strokes}.get(n)}
    (performance,) = again.history
    assert performance["note_f1"] + performance["onset_f1"] == pytest.approx(search["score_after"], abs=1e-4)
    saved = rehearsal.save(tmp_path / "plan11", song, again)
    assert checkpoints.read_config(saved)["rehearsal"]["base"]["plan"] == 11
    assert search["from"]["added"] == 0  # every note plan 11's fingering plays, the fixture played
    # A note the earlier rehearsal did not play (another plan's fingering leaves out other
    # notes) and this plan's fingering plays starts on this plan's finger.
    kept = result.rehearsal
    partial = rehearsal.Result(rehearsal=kinematic.Rehearsal(kept.intensities, kept.strokes[1:], kept.offsets[:, 1:]),
                               history=result.history, fingering=result.fingering, plan=result.plan,
                               settings=result.settings, env_spec=result.env_spec, fingerings=result.fingerings)
    rehearsal.save(tmp_path / "partial", song, partial)
    finger, onset, key = (int(x) for x in kept.strokes[0])
    with pytest.raises(ValueError, match="rehearsed on other strokes"):  # played as it is, it lacks the note
        rollout.build_policy(tmp_path / "partial", song, 1.0)
    from_partial = rehearsal.rehearse(song, dataclasses.replace(settings, iterations=1), plan=plan,
                                      fingers_from=tmp_path / "partial")
    assert from_partial.fingers["from"]["added"] == 1
    played = {(int(o), int(k)): int(f) for f, o, k in from_partial.rehearsal.strokes}
    assert (onset, key) in played and len(played) == len(kept.strokes)
    # with no search, another plan's fingers are refused, from the API and the CLI alike
    with pytest.raises(ValueError, match="not plan 11"):
        rehearsal.rehearse(song, rehearsal.Settings(iterations=1, intensities=(1.0,), finger_passes=0), plan=plan,
                           fingers_from=directory)
    out = tmp_path / "refused"
    assert cli_main(["rehearse", "--song", "twinkle", "--plan", "11", "--fingers-from", str(directory),
                     "--out", str(out)]) == 2
    assert "not plan 11" in capsys.readouterr().err and not out.exists()


def test_a_rehearsal_that_carries_an_earlier_ones_corrections_starts_from_the_performance_it_kept(
        rehearsed, capsys, tmp_path):
    song, result, directory = rehearsed
    kept = result.history[result.chosen[1.0]]
    assert kept["velocity_f1"] != result.history[0]["velocity_f1"]  # the fixture's correction changed something
    settings = rehearsal.Settings(iterations=1, intensities=(1.0,), finger_passes=0, carry_corrections=True)
    again = rehearsal.rehearse(song, settings, fingers_from=directory)
    (first,) = again.history  # plays the fixture's kept performance again, not its uncorrected one
    assert [first[k] for k in ("note_f1", "onset_f1", "velocity_f1")] == [kept[k] for k in ("note_f1", "onset_f1", "velocity_f1")]
    assert np.array_equal(again.rehearsal.offsets, result.rehearsal.offsets)
    assert checkpoints.read_config(rehearsal.save(tmp_path / "carried", song, again))["rehearsal"]["settings"]["carry_corrections"]
    # The search for fingers scores a fingering as it is played: with those corrections.
    env = CantabileEnv(song, TaskConfig(intensity=1.0), seed=0)
    earlier = rehearsal.corrections_of(directory, kinematic.PLAN)
    *_, search, _ = rehearsal.search_fingers(env, earlier.strokes, kinematic.PLAN, result.fingering, passes=0,
                                             corrections=earlier)
    assert search["score_before"] == pytest.approx(kept["note_f1"] + kept["onset_f1"], abs=1e-4)
    # Refused: nothing to carry, or another plan's corrections (a search from its fingers may start on plan 11)
    with pytest.raises(ValueError, match="give fingers_from"):
        rehearsal.rehearse(song, settings)
    with pytest.raises(ValueError, match="cannot carry the corrections .* not plan 11"):
        rehearsal.rehearse(song, dataclasses.replace(settings, finger_passes=1), plan=kinematic.PLANS[11],
                           fingers_from=directory)
    out = tmp_path / "refused"
    assert cli_main(["rehearse", "--song", "twinkle", "--carry-corrections", "--out", str(out)]) == 2
    assert "give --fingers-from with it" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--plan", "11", "--fingers-from", str(directory), "--finger-passes",
                     "1", "--carry-corrections", "--out", str(out)]) == 2
    assert "not plan 11" in capsys.readouterr().err and not out.exists()


def test_cli_rehearses_on_the_plan_it_is_given(capsys, tmp_path):
    out = tmp_path / "plan8"
    assert cli_main(["rehearse", "--song", "twinkle", "--plan", "8", "--fingering", "labels", "--finger-passes", "0",
                     "--iterations", "1", "--intensities", "1", "--quiet", "--out", str(out)]) == 0
    base = checkpoints.read_config(out)["rehearsal"]["base"]
    assert base["plan"] == 8 and base["kinematic"] == kinematic.fingerprint(kinematic.PLANS[8])
    env, policy = rollout.build_policy(out, songs.load("twinkle"), 1.0)
    assert policy.plan == kinematic.PLANS[8]
    assert cli_main(["rehearse", "--song", "twinkle", "--plan", "99", "--out", str(tmp_path / "x")]) == 2
    assert f"--plan 99: no such plan; the kept plans are {', '.join(map(str, sorted(kinematic.PLANS)))}" in \
        capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_cli_rehearse_names_bad_intensities(capsys, tmp_path):
    assert cli_main(["rehearse", "--song", "twinkle", "--intensities", "1.5", "1.0", "--out", str(tmp_path)]) == 2
    assert "distinct and increasing" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--tolerance", "-1", "--out", str(tmp_path)]) == 2
    assert "tolerance must be at least 0" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--finger-passes", "-1", "--out", str(tmp_path)]) == 2
    assert "finger_passes must be at least 0" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--max-lead", "3", "--out", str(tmp_path)]) == 2
    assert "max_lead must be from 0 to 2 steps" in capsys.readouterr().err
    assert cli_main(["rehearse", "--song", "twinkle", "--place-moves", "0.1", "--out", str(tmp_path)]) == 2
    assert "place_moves must each be non-zero" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_cli_rehearse_writes_a_checkpoint_that_eval_scores(capsys, tmp_path):
    out = tmp_path / "rehearsed"
    assert cli_main(["rehearse", "--song", "twinkle", "--iterations", "1", "--intensities", "1", "--finger-passes", "0",
                     "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    # it plays the fingering it chose (refingered on plan 11), whose RESULTS.md row is kinematic_refingered
    row_name = {"labels": "kinematic", "refingered": "kinematic_refingered"}[checkpoints.read_config(out)["fingering"]]
    kinematic_row = next(r for r in embedded()["songs"]["twinkle"]["rows"] if r["method"] == row_name)
    assert f"c 1.00 performance  0: Note F1 {kinematic_row['note_f1']:.3f}" in printed and f"checkpoint: {out}" in printed
    assert cli_main(["eval", "--song", "twinkle", "--checkpoints", str(out), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    # One performance, nothing corrected yet: exactly the kinematic pianist's c = 1 row.
    assert row["method"] == rehearsal.METHOD
    assert (row["note_f1"], row["velocity_f1"]) == (kinematic_row["note_f1"], kinematic_row["velocity_f1"])


def test_cli_help_names_the_default_settings():
    from cantabile_core.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["rehearse"]
    helps = {a.dest: a.help for a in sub._actions}
    assert f"default {rehearsal.Settings().iterations}," in helps["iterations"]
    assert "default " + " ".join(f"{c:g}" for c in rehearsal.Settings().intensities) in helps["intensities"]
    assert f"default {rehearsal.Settings().tolerance:g}," in helps["tolerance"]
    assert f"default {rehearsal.Settings().finger_passes}," in helps["finger_passes"]
    assert f"default {rehearsal.Settings().max_lead}," in helps["max_lead"]
    assert f"default {rehearsal.Settings().retime_after}," in helps["retime_after"]
    assert f"default {rehearsal.Settings().retime_softest:g}," in helps["retime_softest"]
    assert f"default {rehearsal.Settings().loudness_weight:g}," in helps["loudness_weight"]


def test_cli_offers_the_pianists_fingerings():
    from cantabile_core.cli import build_parser

    commands = next(a for a in build_parser()._actions if a.dest == "command").choices
    for command in ("rehearse", "rollout"):
        (choice,) = [a.choices for a in commands[command]._actions if a.dest == "fingering"]
        assert tuple(choice) == kinematic.FINGERINGS, command


def test_a_chord_or_note_the_search_moved_back_is_not_counted_as_moved():
    # the search moved the left hand's place for the chord at step 10 by 1 cm, then back to 0
    # (a later trial of another of its notes), and the right hand's at step 20 by -2 cm
    changed = [{"onset": 10, "key": 40, "hand": 1, "place": 0.01}, {"onset": 20, "key": 50, "hand": 0, "place": -0.02},
               {"onset": 10, "key": 41, "hand": 1, "place": 0.0}, {"onset": 30, "key": 45, "from": 6, "to": 7}]
    config = {"rehearsal": {"fingers": {"changed": changed}}}
    assert checkpoints.places_moved(config) == 1 and checkpoints.fingers_moved(config) == 1
    # a rehearsal searched again from it counts its changes first: the chord at step 20 moved
    # back, a note left out given a finger
    again = {"rehearsal": {"fingers": {"earlier": changed, "changed": [
        {"onset": 20, "key": 50, "hand": 0, "place": 0.0}, {"onset": 40, "key": 47, "from": None, "to": 8}]}}}
    assert checkpoints.places_moved(again) == 0 and checkpoints.fingers_moved(again) == 1
    assert checkpoints.notes_added(again) == 1
    # a third search moves the note at step 30 back to its first finger and the added note
    # at step 40 to another: neither counts as moved, and the added note is still added once
    third = {"rehearsal": {"fingers": {"earlier": changed + again["rehearsal"]["fingers"]["changed"], "changed": [
        {"onset": 30, "key": 45, "from": 7, "to": 6}, {"onset": 40, "key": 47, "from": 8, "to": 9}]}}}
    assert checkpoints.fingers_moved(third) == 0 and checkpoints.notes_added(third) == 1
