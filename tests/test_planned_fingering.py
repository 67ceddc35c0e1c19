"""The fingering planned for what the simulated hand can play (`fingering.split_hands`,
`fingering.plan_hand`), on a few keys a centimetre apart: no simulator."""

import dataclasses

import numpy as np
import pytest

from cantabile_core import fingering
from cantabile_core.fingering import HandModel, HandNote

# Keys along y, 2 cm apart; keys 3 and 8 are black.
KEY_Y = np.arange(12) * 0.02
BLACK = np.zeros(12, dtype=bool)
BLACK[[3, 8]] = True
# A right hand whose fingers sit 2 cm apart, thumb at 0 (key 0 when the hand is at place 0).
HAND = HandModel(offsets=(0.0, 0.02, 0.04, 0.06, 0.08), reach=0.015, no_black=(0,))


def test_a_chord_under_the_hand_is_played_finger_by_key_without_moving():
    notes = [HandNote(k, 0, 10) for k in (0, 1, 2, 4)]
    assert fingering.plan_hand(notes, KEY_Y, BLACK, HAND).fingers == [0, 1, 2, 4]


def test_the_thumb_never_takes_a_black_key_and_fingers_never_cross():
    # five keys in a row need all five fingers, the thumb on the lowest, black key
    notes = [HandNote(k, 0, 10) for k in (3, 4, 5, 6, 7)]
    assert fingering.plan_hand(notes, KEY_Y, BLACK, HandModel(HAND.offsets, HAND.reach)).fingers == [0, 1, 2, 3, 4]
    fingers = fingering.plan_hand(notes, KEY_Y, BLACK, HAND).fingers  # the four fingers take four, one key is left out
    assert fingers[0] != 0 and sum(f is None for f in fingers) == 1
    played = [f for f in fingers if f is not None]
    assert played == [1, 2, 3, 4]
    held = [HandNote(5, 0, 30), HandNote(4, 10, 20)]  # key 4 struck under a held key 5
    first, second = fingering.plan_hand(held, KEY_Y, BLACK, HAND).fingers
    assert second < first, "the finger on the lower key is the one lower on the hand"


def test_a_chord_wider_than_the_hand_leaves_out_its_shortest_note():
    # keys 0 and 11 are 22 cm apart: the hand's five fingers span 8 cm and a reach each side
    notes = [HandNote(0, 0, 40), HandNote(11, 0, 4)]
    fingers = fingering.plan_hand(notes, KEY_Y, BLACK, HAND).fingers
    assert fingers[0] is not None and fingers[1] is None


def test_six_keys_at_once_leave_one_out():
    notes = [HandNote(k, 0, 10 + k) for k in (0, 1, 2, 4, 5, 6)]
    fingers = fingering.plan_hand(notes, KEY_Y, BLACK, HAND).fingers
    assert sum(f is None for f in fingers) == 1 and fingers[0] is None  # the shortest goes
    played = [f for f in fingers if f is not None]
    assert played == sorted(played) and len(set(played)) == 5


def test_two_voices_split_low_to_the_left_hand_and_the_hands_never_cross():
    # a bass line (keys 0-2) under a melody (keys 9-11), each voice within one hand's span
    notes = [HandNote(k, 10 * i, 10 * i + 10) for i, k in enumerate((0, 1, 2, 1))]
    notes += [HandNote(k, 10 * i, 10 * i + 5) for i, k in enumerate((11, 9, 10, 11))]
    hands = fingering.split_hands(notes, KEY_Y, rest=(0.2, 0.0), span=0.1)
    assert hands == [1] * 4 + [0] * 4
    # a chord that spans more than one hand is split at its widest gap, not handed to one hand
    chord = [HandNote(k, 0, 10) for k in (0, 1, 10, 11)]
    assert fingering.split_hands(chord, KEY_Y, rest=(0.2, 0.0), span=0.1) == [1, 1, 0, 0]


def test_a_hand_kept_clear_of_the_other_plays_from_the_side_it_is_allowed():
    # key 2 alone: the middle finger plays it from place 0, where the hand need not move
    note = [HandNote(2, 0, 10)]
    assert fingering.plan_hand(note, KEY_Y, BLACK, HAND).fingers == [2]
    # the other hand's forearm keeps this one at place 0.03 or above (it is the right hand):
    # only the thumb (place 0.04) plays key 2 from there
    steps = np.full(20, 0.03)
    assert fingering.plan_hand(note, KEY_Y, BLACK, HAND, keep_clear=(steps, 1)).fingers == [0]
    # at -0.03 or below (a left hand), the little finger (place -0.04)
    assert fingering.plan_hand(note, KEY_Y, BLACK, HAND, keep_clear=(-steps, -1)).fingers == [4]
    # the limit counts only while the chord's place is held: cleared before the note, free again
    later = np.where(np.arange(20) < 5, 0.03, -1.0)
    assert fingering.plan_hand([HandNote(2, 10, 15)], KEY_Y, BLACK, HAND, keep_clear=(later, 1)).fingers == [2]


def test_a_held_key_is_let_go_for_a_chord_that_needs_its_finger_only_when_the_plan_lets_go():
    # key 2 sounds to step 31; at step 10 a five-note chord above it needs all five fingers
    notes = [HandNote(2, 0, 31)] + [HandNote(k, 10, 40) for k in (4, 5, 6, 7, 8)]
    held = fingering.plan_hand(notes, KEY_Y, BLACK, HAND)  # key 2 binds its finger to step 31
    assert held.releases == [n.release for n in notes]
    assert held.fingers[0] == 0 and sum(f is None for f in held.fingers[1:]) == 1, \
        "key 2 (31 frames) is kept and one note of the chord (30) is left out"
    freed = fingering.plan_hand(notes, KEY_Y, BLACK, HAND, let_go=2)
    assert freed.fingers[0] is not None and freed.fingers[1:] == [0, 1, 2, 3, 4], \
        "key 2 is let go (23 frames) and the chord is played whole"
    assert freed.releases == [8] + [40] * 5, "key 2 ends 2 steps before the chord; the chord keeps its releases"
    # a key is never let go before the step after its onset
    late = [HandNote(2, 9, 31)] + notes[1:]
    assert fingering.plan_hand(late, KEY_Y, BLACK, HAND, let_go=2).releases[0] == 10


def test_each_finger_is_weighed_by_how_far_it_reaches():
    # keys 0 and 5, 10 cm apart: thumb and little finger (8 cm apart on the hand) play them
    # from place 0.01, each 1 cm off its key; index and little, 6 cm apart, 2 cm off each
    chord = [HandNote(0, 0, 10), HandNote(5, 0, 10)]
    assert fingering.plan_hand(chord, KEY_Y, BLACK, HAND).fingers == [0, 4], "1 cm is within the 1.5 cm reach"
    # a thumb that sounds nothing 7.5 mm off its place, fingers that reach 2.5 cm (plan 11's kind of curves)
    thumb, finger = ((0.005, 0.0), (0.0075, 0.8)), ((0.025, 0.0), (0.03, 0.65))
    curved = HandModel(HAND.offsets, HAND.reach, HAND.no_black, misses=(thumb,) + (finger,) * 4)
    assert curved.lost(0, -0.01) == 0.8 and curved.lost(1, 0.01) == 0.0 and curved.lost(1, 0.0275) == pytest.approx(0.325)
    assert curved.lost(2, 0.1) == 0.65, "beyond the last point, the last point's share"
    assert HAND.lost(0, 0.01) == 0.0 and HAND.lost(0, 0.016) == fingering.MISS_FRACTION
    assert fingering.plan_hand(chord, KEY_Y, BLACK, curved).fingers == [1, 4], "the index, not a thumb 1 cm off"


def test_a_chord_the_straight_hand_loses_is_taken_the_way_that_loses_fewest():
    # plan 13's `spread_turns`: turned, the hand's fingers sit further from its thumb
    thumb, finger = ((0.005, 0.0), (0.0075, 0.8)), ((0.015, 0.0), (0.02, 0.65))
    spread = (0.0, 0.025, 0.05, 0.075, 0.1)  # the fingers 2.5 cm apart, not 2
    wider = (0.0, 0.02125, 0.0425, 0.06375, 0.085)
    hand = HandModel(HAND.offsets, HAND.reach, HAND.no_black, misses=(thumb,) + (finger,) * 4, turned=(wider, spread))
    # keys 0 and 5 (10 cm) on thumb and little finger: straight, each 1 cm off its finger,
    # and the thumb loses its frames; turned a little, 7.5 mm, and it still does; turned
    # the most, both are on their keys
    place, way = hand.pose([(KEY_Y[0], 0, 10), (KEY_Y[5], 4, 10)])
    assert (place, way) == (pytest.approx(0.0), 1) and hand.places(way) == spread
    assert hand.places(-1) == HAND.offsets
    # of two ways that lose nothing, the first (a plan lists its turns from the least)
    enough = (0.0, 0.0225, 0.045, 0.0675, 0.09)  # 5 mm off each
    assert dataclasses.replace(hand, turned=(enough, spread)).pose([(KEY_Y[0], 0, 10), (KEY_Y[5], 4, 10)]) == \
        (pytest.approx(0.005), 0)
    # without the thumb a chord stays straight: a turn moves the other fingers much alike
    assert hand.pose([(KEY_Y[1], 1, 10), (KEY_Y[6], 4, 10)]) == (pytest.approx(0.02), -1)
    # a chord the straight hand plays without a loss stays straight, at its mean place
    assert hand.pose([(KEY_Y[0], 0, 10), (KEY_Y[4], 4, 10)]) == (pytest.approx(0.0), -1)
    assert hand.pose([(KEY_Y[2], 1, 10)]) == (pytest.approx(0.02), -1)
    # with no other way, or no curves to weigh one by, the straight mean place
    assert HandModel(HAND.offsets, HAND.reach, misses=hand.misses).pose([(KEY_Y[0], 0, 10), (KEY_Y[5], 4, 10)]) == \
        (pytest.approx(0.01), -1)
    assert HandModel(HAND.offsets, HAND.reach, turned=(spread,)).pose([(KEY_Y[0], 0, 10), (KEY_Y[5], 4, 10)])[1] == -1
    # the planner weighs a chord as the hand will take it: keys 0 and 6 (12 cm), which the
    # straight hand plays only 2 cm off both fingers and so leaves a note out of
    chord = [HandNote(0, 0, 10), HandNote(6, 0, 10)]
    assert fingering.plan_hand(chord, KEY_Y, BLACK, hand).fingers == [0, 4]
    straight = HandModel(HAND.offsets, HAND.reach, misses=hand.misses)
    assert None in fingering.plan_hand(chord, KEY_Y, BLACK, straight).fingers
