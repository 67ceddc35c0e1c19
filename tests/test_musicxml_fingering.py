"""MusicXML import (dynamics, hairpins, repeats, fingering) and the optimal-transport fingering."""

import subprocess
import sys

import numpy as np
import pytest

from cantabile_core import fingering, songs
from cantabile_core.songs.musicxml import load_musicxml


def note(step, octave, duration=4, staff=1, finger=None, chord=False, alter=0):
    technical = f"<notations><technical><fingering>{finger}</fingering></technical></notations>" if finger else ""
    return (f"<note>{'<chord/>' if chord else ''}<pitch><step>{step}</step>{f'<alter>{alter}</alter>' if alter else ''}"
            f"<octave>{octave}</octave></pitch><duration>{duration}</duration><voice>{staff}</voice>"
            f"<type>quarter</type><staff>{staff}</staff>{technical}</note>")


def backup(duration):
    return f"<backup><duration>{duration}</duration></backup>"


def direction(inner, staff=1):
    return f"<direction placement='below'><direction-type>{inner}</direction-type><staff>{staff}</staff></direction>"


def score(measures):
    body = "".join(f"<measure number='{i + 1}'>{m}</measure>" for i, m in enumerate(measures))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE score-partwise PUBLIC "-//Recordare//DTD MusicXML 3.1 Partwise//EN" "http://www.musicxml.org/dtds/partwise.dtd">
<score-partwise version="3.1"><part-list><score-part id="P1"><part-name>Piano</part-name></score-part></part-list>
<part id="P1">{body}</part></score-partwise>"""


ATTRS = ("<attributes><divisions>4</divisions><key><fifths>0</fifths></key><time><beats>4</beats><beat-type>4</beat-type></time>"
         "<staves>2</staves><clef number='1'><sign>G</sign><line>2</line></clef><clef number='2'><sign>F</sign><line>4</line></clef></attributes>")
TEMPO = "<direction><direction-type><metronome><beat-unit>quarter</beat-unit><per-minute>60</per-minute></metronome></direction-type><sound tempo='60'/></direction>"


def write(tmp_path, xml, name="score.musicxml"):
    path = tmp_path / name
    path.write_text(xml)
    return path


def test_dynamics_hairpin_repeat_and_fingering(tmp_path):
    m1 = (ATTRS + TEMPO + "<barline location='left'><repeat direction='forward'/></barline>"
          + direction("<dynamics><p/></dynamics>")
          + note("C", 5, finger=1) + note("D", 5, finger=2)
          + direction("<wedge type='crescendo'/>") + note("E", 5, finger=3) + note("F", 5, finger=4)
          + direction("<wedge type='stop'/>")
          + backup(16) + note("C", 3, 16, staff=2, finger=5)
          + "<barline location='right'><repeat direction='backward'/></barline>")
    m2 = (direction("<dynamics><f/></dynamics>") + note("G", 5, 16, finger=5)
          + backup(16) + note("G", 2, 16, staff=2, finger=1))
    song = load_musicxml(write(tmp_path, score([m1, m2])))
    notes = sorted(song.midi.seq.notes, key=lambda n: (n.start_time, n.pitch))
    right = [n for n in notes if n.part < 5]
    left = [n for n in notes if n.part >= 5]
    # the repeat plays bar 1 twice: 2 x (4 right + 1 left) + bar 2 (1 + 1)
    assert len(right) == 9 and len(left) == 3
    assert [n.pitch for n in right[:4]] == [72, 74, 76, 77] and [n.pitch for n in right[4:8]] == [72, 74, 76, 77]
    # one second per quarter at 60 bpm
    assert right[1].start_time == pytest.approx(1.0) and right[4].start_time == pytest.approx(4.0)
    # p = 49 before the hairpin; the crescendo (offsets 2..4 in written order) rises toward
    # the next marking, the f (96) of bar 2; the repeat replays the written dynamics
    assert right[0].velocity == 49 and right[1].velocity == 49
    assert right[2].velocity == 49 and right[3].velocity == round(49 + (96 - 49) * 0.5)
    assert [n.velocity for n in right[4:8]] == [n.velocity for n in right[:4]]
    assert right[-1].velocity == 96
    # fingering: right hand 1-5 -> 0-4, left hand (staff 2) 1-5 -> 5-9
    assert [n.part for n in right[:4]] == [0, 1, 2, 3] and right[-1].part == 4
    assert left[0].part == 9 and left[-1].part == 5
    assert song.has_fingering


def test_substitution_fingering_is_the_finger_that_strikes(tmp_path):
    """'4-3' (strike with 4, change to 3 while holding) is not a number; it is finger 4."""
    m1 = ATTRS + TEMPO + note("C", 5, finger="4-3") + note("E", 5, finger=2) + note("G", 5, finger=3) + note("C", 6, finger=5)
    song = load_musicxml(write(tmp_path, score([m1])))
    assert song.has_fingering
    assert [n.part for n in sorted(song.midi.seq.notes, key=lambda n: n.start_time)] == [3, 1, 2, 4]


def test_partial_fingering_falls_back_to_discovery(tmp_path):
    m1 = ATTRS + TEMPO + direction("<dynamics><mf/></dynamics>") + note("C", 5, finger=1) + note("E", 5) + note("G", 5) + note("C", 6)
    song = load_musicxml(write(tmp_path, score([m1])))
    assert not song.has_fingering and "discovered by optimal transport" in song.source
    assert {n.velocity for n in song.midi.seq.notes} == {80}
    from cantabile_core.env import CantabileEnv, TaskConfig

    assert CantabileEnv(song, TaskConfig()).task.fingering_mode == "ot"


def test_bad_scores(tmp_path):
    empty = ATTRS + "<note><rest/><duration>16</duration><type>whole</type></note>"
    with pytest.raises(songs.SongError, match="no notes"):
        load_musicxml(write(tmp_path, score([empty]), "empty.musicxml"))
    high = ATTRS + note("C", 9)
    with pytest.raises(songs.SongError, match="transpose it by -12 semitones"):
        load_musicxml(write(tmp_path, score([high]), "high.musicxml"))
    cluster = ATTRS + note("C", 4, 16) + "".join(note(s, o, 16, chord=True) for s, o in
                                                  [("D", 4), ("E", 4), ("F", 4), ("G", 4), ("A", 4)])
    with pytest.raises(songs.SongError, match="more than 5 simultaneous notes in the right hand"):
        load_musicxml(write(tmp_path, score([cluster]), "cluster.musicxml"))
    # a score too wide to transpose by octaves: the shift named must bring both ends onto the keys
    wide = ATTRS + note("C", 9) + note("G", 0, chord=True)  # MIDI 120 and 19 (A0 is 21, C8 108)
    with pytest.raises(songs.SongError, match="wider than the 88 keys|transpose it by"):
        load_musicxml(write(tmp_path, score([wide]), "wide.musicxml"))
    from cantabile_core.songs.musicxml import _transposition

    assert _transposition(19, 103) == 2  # no octave fits; +12 would give 31..115
    assert _transposition(110, 120) == -12 and _transposition(10, 40) == 12
    corrupt = write(tmp_path, "<score-partwise><part id='P1'><measure", "corrupt.musicxml")
    with pytest.raises(songs.SongError, match="not a readable MusicXML file"):
        load_musicxml(corrupt)
    r = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "rollout", "--song", str(corrupt), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not a readable MusicXML file" in r.stderr


# --- Optimal-transport fingering -------------------------------------------------------

RIGHT = np.array([[0.0, 0.10 + 0.02 * i, 0.0] for i in range(5)])
LEFT = np.array([[0.0, -0.30 + 0.02 * i, 0.0] for i in range(5)])
TIPS = np.concatenate([RIGHT, LEFT])


def test_nearest_free_fingertip_wins():
    key = np.array([[0.0, 0.141, 0.0]])  # right hand finger 2 is at y = 0.14
    assert fingering.assign(TIPS, key) == [(0, 2)]
    two = np.array([[0.0, 0.141, 0.0], [0.0, 0.139, 0.0]])  # both closest to finger 2: one goes to a neighbour
    pairs = dict(fingering.assign(TIPS, two))
    assert sorted(pairs.values()) in ([1, 2], [2, 3]) and len(set(pairs.values())) == 2


def test_key_out_of_reach_goes_to_the_other_hand():
    # one key near the left hand and four under the right: each goes to its own hand
    keys = np.array([[0.0, -0.28, 0.0]] + [[0.0, 0.10 + 0.02 * i, 0.0] for i in range(4)])
    pairs = dict(fingering.assign(TIPS, keys))
    assert pairs[0] >= 5, "the key near the left hand is the left hand's"
    assert all(pairs[i] < 5 for i in range(1, 5))
    far_left = np.array([[0.0, -0.26, 0.0]])
    # even if a right fingertip were closer in raw distance, reach decides
    tips = TIPS.copy()
    tips[0] = [0.0, -0.25, 0.0]  # right thumb stretched far left (hand centre still far away)
    assert dict(fingering.assign(tips, far_left))[0] >= 5


def test_ot_reward_and_limits():
    assert fingering.ot_reward([]) == 0.0
    assert fingering.ot_reward([0.0, 0.005]) == 1.0
    assert 0 < fingering.ot_reward([0.05]) < 1
    with pytest.raises(ValueError, match="11 keys"):
        fingering.assign(TIPS, np.zeros((11, 3)))


def test_discovered_fingering_in_the_environment():
    from conftest import tiny_song
    from cantabile_core.env import CantabileEnv, TaskConfig

    song = tiny_song([(60, 0.0, 0.5, 60, 0), (64, 0.0, 0.5, 60, 0), (48, 0.0, 0.5, 60, 0)], fingering=False)
    env = CantabileEnv(song, TaskConfig())
    assert env.task.fingering_mode == "ot" and env.observation_layout["fingering"] == 10
    obs = env.reset(seed=0)
    result = env.step(np.zeros(env.action_dim))
    assert "fingering_reward" in result.info and result.info["fingering_reward"] == result.info["r_ot_fingering"]
    start = sum(list(env.observation_layout.values())[: list(env.observation_layout).index("fingering")])
    assignment = obs[start : start + 10]
    assert assignment.sum() == 3  # three keys, three distinct fingertips


def test_a_checkpoint_trained_with_hidden_labels_plays_with_discovered_fingering():
    """Evaluation and the studio rebuild the task a policy trained in: labels hidden means
    its fingering observation was the OT assignment, even on a song that has labels."""
    from cantabile_core import checkpoints
    from cantabile_core.env import TaskConfig
    from dataclasses import asdict

    task = asdict(TaskConfig(intensity_randomization=True))  # fingering "auto", as older runs wrote it
    hidden = checkpoints.task_config({"task": task, "fingering": "ot (labels hidden)"}, intensity=1.2)
    assert hidden.fingering == "ot" and hidden.intensity == 1.2 and not hidden.intensity_randomization
    labelled = checkpoints.task_config({"task": task, "fingering": "labels"})
    assert labelled.fingering == "auto"
