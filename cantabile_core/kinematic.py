"""The score-driven pianist: fingertip targets planned from the score, reached by IK.

A base policy that needs no training. At every 50 ms control step it

1. **plans** where each of the ten fingertips should be, from the score and its
   fingering: the score's labels (`strokes_from_labels`); the labels' hands with the
   fingers planned for this hand (`refingered`, `KinematicPianist._strokes_refingered`,
   which a rehearsal chooses where it plays the song better); or for a score without
   labels one planned for this hand (`strokes_planned`: each note to a hand, then to the
   finger that loses the fewest frames of sounding keys, a thumb never on a black key;
   plans 2 and 3 used RP1M's nearest-fingertip assignment, `strokes_discovered`):
   * a finger whose next note is near waits above that key, at the height its strike
     falls from;
   * at the written onset it is driven through the key, with a strike (that height,
     and how hard its servo is driven) chosen for the commanded velocity
     g_cmd = clip(round(c g), 1, 127) (`StrikeCalibration`);
   * a finger not over its key when the note is due holds the strike back (it would
     sound the neighbouring key instead);
   * a finger holding a key keeps it at `Plan.hold_depth` until the written release;
   * every other fingertip rests above the keys under its place on the hand;
   * each hand's slide along the keyboard (`forearm_tx`) follows the mean of its
     upcoming keys less each finger's offset on the hand (HandelBot's scripted wrist
     path), smoothed over the look-ahead; its command comes from the slide servo's
     model, so that the hand is there on time, and it lifts its fingers clear of the
     black keys before a slide;
   * the sustain pedal follows the score;
2. **solves** damped least squares IK from the current simulated state toward those
   targets, over each hand's own 19 actuated coordinates (`HandIK`):

       min_dq  sum_f || W_f (J_f dq - e_f) ||^2 + w_post^2 || q + dq - q_post ||^2 + lambda^2 || dq ||^2

   with J_f the fingertip site Jacobian (`mj_jacSite`) restricted to the hand's
   coordinates, and a coupled distal tendon (J1 + J2) as one coordinate;
3. **acts**: position servos take the solved joint targets directly, the tendon
   actuators take J1 + J2, and everything is clipped to the action box.

The solver is closed loop: every step starts from the physics state the simulator
reached, so a finger held back by a key or pushed off course is corrected next step.

Every setting is a field of one `Plan`; `PLANS` keeps each plan a shipped residual was
trained on, and `PLAN` is the one that plays when none is named. A `Rehearsal`
(`rehearsal.py`: corrections learnt by playing the song) moves each strike's aim off
g_cmd by what the pianist heard it sound at in its own performances.
"""

from dataclasses import dataclass, field
import dataclasses
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple
import bisect
import hashlib
import json

import mujoco
import numpy as np
import scipy.linalg

from cantabile_core import constants as C
from cantabile_core import fingering as fingering_lib
from cantabile_core.targets import command_velocity

# --- The plan: the controller's settings, each with its reason --------------------------


@dataclass(frozen=True)
class Plan:
    """Every setting of the controller. A residual is trained on one plan and replays on
    that plan only, so each plan that a shipped residual was trained on is kept in
    `PLANS`, and a new one (a new behaviour, or new values) gets the next version.

    Geometry and servo figures are measured on the model; the gains and margins among them
    (boosts, heights, depths, leads, the thumb's tuck) were chosen by
    scripts/tune_kinematic.py, a random search scored on all three bundled songs.
    A setting that is None is a behaviour the plan does not have."""

    version: int  # 2: a chord's place counts the keys its hand still holds, the slides are commanded through the servo's model, a strike is a calibrated height and drive
    hover_height: float = 0.015  # m above the highest key top: where a resting fingertip waits
    strike_depth: float = 0.025  # m below the top: where a striking fingertip is aimed
    hold_depth: float = 0.02  # m below the top: a held key's target (the finger servos are too weak to hold it from the top)
    release_lead: int = 1  # steps before the written release that the finger starts to lift
    near_steps: int = 12  # a finger whose next note is within 0.6 s waits over that key
    # m across the keys: a finger further than this from its key's centre line when its note
    # is due does not strike it (it would sound the neighbour, a wrong note, and the right one
    # late); a white key is 23.5 mm wide.
    strike_align: float = 0.0125
    settle_steps: int = 3  # and drops to its strike's height 0.15 s before (lower, it would catch the keys as the hand moves)
    hold_reach: float = 0.02  # m: a key is let go once the hand's place moves this far from where it was struck (the finger would drag over the keys)
    # m: the slide command may overshoot the planned place by this much to bring the hand
    # there on time (the servo's model gives the command; held keys can stall a hand, and
    # the command must not then fling it when it comes free).
    slide_overshoot: float = 0.05
    travel_steps: int = 4  # a hand leaves a chord at least this many steps (0.2 s) before the next one
    arrive_early: int = 1  # and arrives this many steps before it
    white_press_x: float = 0.035  # m, world x on a white key: in front of the black keys (their front is at +0.015)
    thumb_press_x: float = 0.06  # m: the thumb sits 9 cm nearer the player than the fingers and reaches the keys' front
    # m: the thumb's tip gets 1 cm below a key top only 4-10 cm from its rest place toward the
    # index finger (sampled joint configurations, forearm_ty 0.04), so it strikes tucked under.
    thumb_tuck: float = 0.04
    black_press_x: float = 0.015  # m from its centre (-0.03, half-length 0.045): the black key's front half
    ik_iterations: int = 2  # per control step, warm-started from the last step's solution
    ik_damping: float = 1e-3  # lambda^2 in the damped least squares normal equations
    posture_weight: float = 0.03  # pull toward a pianist's curled hand, which resolves the 19 - 15 spare coordinates
    # IK weights on (x along the key, y across the keys, z height) per fingertip role: y picks
    # the key; a resting fingertip only has to stay clear of the keys.
    role_weights: Dict[str, Tuple[float, float, float]] = field(default_factory=lambda: {
        "press": (0.5, 1.0, 1.0),
        "hover": (0.3, 1.0, 1.0),
        "rest": (0.1, 0.3, 1.0),
    })
    rest_x: float = 0.02  # m: a resting fingertip over the white keys, short of the black keys' front (+0.015)
    # forearm_ty (m toward the fallboard, travel [0, 0.06]) per chord: the fingers reach the
    # white keys' front (x 0.035) best near 0, the thumb reaches any white key only from 0.02 on.
    forearm_ty: float = 0.01  # chords without the thumb
    forearm_ty_thumb: float = 0.035  # chords with the thumb
    tracking_boost: float = 1.5  # command q + b (q - q_actual): the servos' effective stiffness times (1 + b), their lag / (1 + b)
    fixed_weight: float = 10.0  # posture weight that keeps a coordinate where the simulator has it (the slides)
    # Added in plan 3.
    # m: a slide command further than this from where the hand is waits (is held to this
    # far) while a free fingertip of the hand is lower than `slide_clearance` above the black
    # keys' tops (negative: below them): pushed sideways there, a fingertip jams against a
    # black key's side, and friction then holds it down and the hand in place.
    lift_before_slide: Optional[float] = None
    slide_clearance: Optional[float] = None
    # Added in plan 4. m: a score without fingering is fingered for this hand
    # (`strokes_planned`), whose fingertips sound 83% of their strokes within this distance
    # across the keys of their places on the hand and 37% beyond (the three bundled songs'
    # labels, scripts/diagnose_kinematic.py); None: RP1M's nearest-fingertip assignment
    # (`strokes_discovered`).
    finger_reach: Optional[float] = None
    # Added in plan 5. m below the top: a strike from resting on its key (height 0) may also
    # be aimed this shallow, for the notes softer than one aimed `strike_depth` deep sounds
    # (velocity 29-38 on the fingers, a third of the nocturne's and Clair de Lune's notes are
    # softer); the fingertip then pushes the key only just past its threshold. Each depth is
    # measured, so the plan has its own strike calibration file (in cantabile_core/data).
    soft_depths: Optional[Tuple[float, ...]] = None
    calibration_file: Optional[str] = None
    # Added in plan 5. steps: a strike held back (`strike_align`) is struck late, as soon as
    # its fingertip is within `late_align` of the key's centre line, while at least this
    # many steps of the note are left (a held-back note was otherwise silent: 34 of the
    # nocturne's 117 strokes in plan 4). The alignment is a quarter of a white key: at
    # `strike_align` (half a key) the late strikes sounded neighbours, and Clair de Lune
    # with its labels hidden lost 0.09 Note F1.
    late_strike: Optional[int] = None
    late_align: Optional[float] = None
    # Added in plan 5. m across the keys: a fingertip bound for a key further than this away
    # that is below the black keys' tops first rises straight up to `hover_height` above
    # them, then crosses. Sent across at once, a fingertip that has just let go of a white
    # key jams against the black key beside it and stays there (the same finger's next
    # note a tone lower, 0.1 s later, was never struck).
    travel_lift: Optional[float] = None
    # Added in plan 6. steps: for the first this many steps of an episode no joint gets the
    # `tracking_boost`. The hands start 8 cm above the keys (the reset pose), and boosted
    # down to hover the fingertips overshoot into the keys under them: 4-6 keys sounded
    # at step 1 of every bundled song that no note asks for.
    start_steps: Optional[int] = None
    # Added in plan 7. steps: a finger lifts `release_lead` steps early only when it must
    # strike again within this many steps of the written release, or its key is struck
    # again then; else it holds its key to the written release. Lifted a step early
    # everywhere, twinkle's keys were up for 47 of the 56 frames it lost.
    hold_to_release: Optional[int] = None
    # Added in plan 9. steps: the fingering planned for this hand (`refingered`, and a
    # score without labels) may let a held key go this many steps before a chord, its lost
    # frames counted, to free its finger, or the fingers beside it, for the chord
    # (`fingering.plan_hand`); the stroke then ends there. None: a held key binds its
    # finger to the written release.
    let_go: Optional[int] = None
    # Added in plan 10. m across the keys: the right forearm's path is held back, by up to
    # this much, to stay `FOREARM_CLEARANCE` clear of the left's, and the right wrist turns
    # toward the thumb to bring the fingers the rest of the way (`WRIST_SHIFT` at its limit;
    # the fingertips' own sideways reach adds to it); the fingering planned for the labels'
    # hands (`refingered`) counts only the overlap beyond it. None: the forearm goes to the
    # chord's place, and a right hand planned into the left one is stopped short by it.
    wrist_reach: Optional[float] = None
    # Added in plan 11. The fingering for this hand (`refingered`, and a score without
    # labels) weighs a stroke by how far its key lies across the keys from its finger's
    # place on the hand: (thumb, each other finger) curves of (distance m, share of the
    # stroke's frames lost), `fingering.HandModel.misses`. None: `finger_reach` for every
    # finger, and MISS_FRACTION of the frames beyond it.
    miss_curves: Optional[Tuple[fingering_lib.Curve, fingering_lib.Curve]] = None
    # Added in plan 12. m across the keys: a fingertip settling to strike a white key
    # (`settle_steps`) while further than this from its key's centre line stays at the black
    # keys' tops or above: lower, it sounds the black key beside its own as it comes across.
    # None: it settles at once.
    settle_align: Optional[float] = None
    # Added in plan 13. rad: the wrist turns (WRJ2, toward the little finger) a chord may be
    # taken with, which spread the fingers from the thumb (at -0.4 the index fingertip moves
    # 2.7 cm further from the thumb than at 0, the little one 1.9 cm): where the straight
    # hand loses frames of a chord the thumb plays in by the `miss_curves`, the turn that
    # loses fewest (`fingering.HandModel.pose`), for the pianist and the fingering it plans
    # alike. None: the wrist straight.
    spread_turns: Optional[Tuple[float, ...]] = None

    def fingerprint_text(self) -> str:
        """The settings as the residual fingerprint hashes them: each under its name in
        capitals (how plan 2 kept them, as module constants), the version as PLAN_VERSION,
        and none of the behaviours the plan lacks."""
        values = {("PLAN_VERSION" if name == "version" else name.upper()): value
                  for name, value in dataclasses.asdict(self).items() if value is not None}
        return json.dumps(values, sort_keys=True, default=list)


PLANS: Dict[int, Plan] = {2: Plan(version=2)}
# 3: a hand lifts its fingers before it slides, and its slide may be commanded further
# ahead (the left hand's leaps in the nocturne are 20-35 cm in 0.3 s).
PLANS[3] = Plan(version=3, slide_overshoot=0.3, lift_before_slide=0.015, slide_clearance=-0.005)
# 4: plan 3, and a score without fingering is fingered for this hand (labelled scores play as in 3).
PLANS[4] = dataclasses.replace(PLANS[3], version=4, finger_reach=0.015)
# 5: plan 4, and the soft strikes (aimed shallower into the key, not only from lower), and a
# held-back strike of a long note is struck late rather than never.
PLANS[5] = dataclasses.replace(PLANS[4], version=5, soft_depths=(0.01, 0.0125, 0.015, 0.0175, 0.02, 0.0225),
                               calibration_file="strike_calibration_5.json", late_strike=10, late_align=0.006,
                               travel_lift=0.012)
# 6: plan 5, and the hands come down from the reset pose unboosted (`start_steps`). That
# changes where the hand is when the probe's note comes, and half the probe's strikes sound
# differently (2.2 apart on average, up to 25), so plan 6 is measured on its own.
PLANS[6] = dataclasses.replace(PLANS[5], version=6, start_steps=2, calibration_file="strike_calibration_6.json")
# 7: plan 6, and a finger holds its key to the written release unless it, or its key, is
# needed again at once (`hold_to_release`); held keys are pressed 3 cm below the top, not 2
# (a held key crept back over the threshold and the note ended early: `early release`,
# scripts/diagnose_kinematic.py); a strike is held back beyond 10.5 mm off its key's centre
# line, not 12.5 (fewer neighbours sounded). Means over c = 0.8-1.2, labels, Note F1 /
# Onset F1: twinkle 0.840 / 0.754 -> 0.902 / 0.778, nocturne 0.604 / 0.451 -> 0.637 / 0.456,
# Clair de Lune 0.661 / 0.506 -> 0.669 / 0.568.
PLANS[7] = dataclasses.replace(PLANS[6], version=7, hold_to_release=2, hold_depth=0.03, strike_align=0.0105,
                               calibration_file="strike_calibration_7.json")
# 8: plan 7, and a black key is pressed 3 cm in front of its centre, 1.5 cm behind its
# front edge (not 1.5 cm in front of the centre): its spring needs 0.21 N m about the hinge
# at the bottom, 3.5 N on the fingertip at the old point and 2.8 N here, and the weak
# finger servos held black keys below the pressed threshold (a left index's key 47 in Clair
# de Lune sank back to 70-94% of its travel). At c = 1, Note F1 / Onset F1, refingered
# nocturne 0.693 / 0.525 -> 0.719 / 0.544, Clair de Lune 0.648 / 0.609 -> 0.696 / 0.671
# (twinkle has no black keys); 2.5, 3.5 and 4 cm sounded fewer onsets on time (README).
# It plays on plan 7's strike calibration: the probe strikes white keys only (measured
# again on plan 8, the file came out byte-identical).
PLANS[8] = dataclasses.replace(PLANS[7], version=8, black_press_x=0.03)
# 9: plan 8, and the fingering planned for this hand may let a held key go 2 steps before a
# chord that needs its finger, or the fingers beside it (`let_go`). Means over c = 0.8-1.2,
# uncorrected, Note F1 / Onset F1: Clair de Lune refingered 0.738 / 0.422 -> 0.789 / 0.456
# (52 of its 79 notes played, not 43), nocturne with its labels hidden 0.645 / 0.476 ->
# 0.681 / 0.512, nocturne refingered 0.712 / 0.522 -> 0.701 / 0.520; labelled scores play as
# in plan 8, and so does twinkle. 1 step played as 2 on nocturne, and lower on Clair de Lune
# (0.777 / 0.454); on nocturne refingered 3 played as 2 and 4 0.703 / 0.517 (README).
PLANS[9] = dataclasses.replace(PLANS[8], version=9, let_go=2)
# 10: plan 9, and the right forearm is held clear of the left one, the wrist turned toward
# the thumb to reach the rest, and the fingering for this hand may plan the right hand's
# place up to 4 cm nearer the left than the forearms allow (`wrist_reach`). Means over c =
# 0.8-1.2, uncorrected, Note F1 / Onset F1 / Velocity F1: Clair de Lune refingered 0.789 /
# 0.456 / 0.184 -> 0.844 / 0.466 / 0.189 (69 of 79 notes played at c = 1, not 52; the
# forearms touch in no step), with its labels hidden 0.629 / 0.275 / 0.093 -> 0.666 / 0.228 /
# 0.095, nocturne with its labels hidden 0.681 / 0.512 / 0.214 -> 0.693 / 0.526 / 0.234,
# Clair de Lune labelled 0.702 / 0.631 / 0.254 -> 0.697 / 0.631 / 0.265; nocturne refingered
# and labelled, and twinkle, play as on plan 9. 2.5, 3, 3.5 and 4.5 cm gave Clair de Lune
# refingered 0.820, 0.812, 0.817 and 0.820 Note F1 (README).
PLANS[10] = dataclasses.replace(PLANS[9], version=10, wrist_reach=0.04)
# 11: plan 10, and the fingering for this hand weighs each stroke by how often a finger
# sounds a key that far across the keys from its place (`miss_curves`), not 65% of its
# frames lost beyond 1.5 cm for every finger. On plan 10 a thumb sounded 1 of 29 strokes
# more than 1 cm off its place, the other fingers 81-87% to 2 cm, 70% to 2.5 cm and 22-40%
# beyond (`python scripts/reach_curve.py`; nocturne refingered's 12 strokes beyond 1.5 cm
# were all its left hand's two-note chords a sixth or a seventh wide, 2.7-4.3 cm off each
# side, and 1 of them sounded). The fingers' curve as measured (none lost to 2 cm) played
# Clair de Lune refingered 0.752, not 0.844: the strokes measured there were the few the
# planner let through, so theirs starts at 1.5 cm, graded. Means over
# c = 0.8-1.2, uncorrected, Note F1 / Onset F1 / Velocity F1: nocturne refingered 0.701 /
# 0.520 / 0.248 -> 0.741 / 0.528 / 0.221, with its labels hidden 0.693 / 0.526 / 0.234 ->
# 0.728 / 0.525 / 0.236, twinkle (both) 0.893 / 0.707 / 0.365 -> 0.914 / 0.768 / 0.371, Clair
# de Lune refingered 0.844 / 0.466 / 0.189 -> 0.837 / 0.480 / 0.200, with its labels hidden
# 0.666 / 0.228 / 0.095 -> 0.649 / 0.248 / 0.099; labelled scores play as on plan 10 (README).
PLANS[11] = dataclasses.replace(PLANS[10], version=11, miss_curves=(
    ((0.01, 0.0), (0.0125, 0.8), (0.02, 1.0)),  # the thumb
    ((0.015, 0.0), (0.0175, 0.5), (0.02, 0.65), (0.03, 0.7), (0.05, 0.8))))  # the other fingers
# 12: plan 11, and a fingertip settling to strike a white key stays at the black keys' tops
# until it is within 7 mm of its key's centre line (`settle_align`). Of nocturne's 21
# sounded onsets that match no note (rehearsed, c = 1), 14 were black keys beside a
# striking or holding finger: a left little finger over white keys 32 and 34, settling
# from 5-6 mm off toward the black key, sounded 33 and 35 2-3 steps before its own note.
# Means over c = 0.8-1.2, uncorrected, Note F1 / Onset F1 / Velocity F1: refingered
# nocturne 0.741 / 0.528 / 0.221 -> 0.740 / 0.541 / 0.238, Clair de Lune 0.837 / 0.480 /
# 0.200 -> 0.849 / 0.520 / 0.211, twinkle 0.914 / 0.768 / 0.371 -> 0.922 / 0.788 / 0.348;
# labelled nocturne 0.646 / 0.473 / 0.207 -> 0.642 / 0.467 / 0.193, Clair de Lune 0.697 /
# 0.631 / 0.265 -> 0.701 / 0.644 / 0.283, twinkle 0.902 / 0.778 / 0.421 -> 0.917 / 0.799 /
# 0.468; with the labels hidden nocturne 0.728 / 0.525 / 0.236 -> 0.705 / 0.498 / 0.237
# (lower), Clair de Lune 0.649 / 0.248 / 0.099 -> 0.668 / 0.251 / 0.095, twinkle as
# refingered. 4 mm: refingered 0.743 / 0.548 / 0.256, 0.841 / 0.524 / 0.185, 0.921 / 0.772 /
# 0.387; 1 cm with the labels hidden 0.700 / 0.502 / 0.229, 0.663 / 0.261 / 0.100, 0.922 /
# 0.788 / 0.377 (README). It plays on plan 7's strike calibration: the probe's fingertips
# settle on their keys' centre lines, and measured again on plan 12 the file came out
# byte-identical (`python scripts/calibrate_strike.py --plan 12 --out FILE`).
PLANS[12] = dataclasses.replace(PLANS[11], version=12, settle_align=0.007)
# 13: plan 12, and a chord with the thumb that loses frames at the hand's mean place with
# the wrist straight may be taken with the wrist turned toward the little finger, 0.15 or
# 0.3 rad, which spreads the fingers from the thumb (`spread_turns`), where the hand model
# says that loses fewer (`fingering.HandModel.pose`), for the fingering planned for this
# hand as for the pianist. In a song made of nocturne's left-hand sixth B flat 3 + G4 (12.9
# cm), plan 12's thumb never sounds its key; here both sound the whole note. Means over c =
# 0.8-1.2, uncorrected, Note F1 / Onset F1 / Velocity F1: nocturne refingered 0.740 / 0.541 /
# 0.238 -> 0.737 / 0.606 / 0.304, labelled 0.642 / 0.467 / 0.193 -> 0.669 / 0.505 / 0.214,
# with its labels hidden 0.705 / 0.498 / 0.237 -> 0.680 / 0.576 / 0.260; Clair de Lune
# labelled 0.701 / 0.644 / 0.283 -> 0.674 / 0.634 / 0.228, twinkle labelled 0.917 / 0.799 /
# 0.468 -> 0.919 / 0.822 / 0.455; Clair de Lune refingered and with its labels hidden, and
# twinkle refingered and with its labels hidden, play as on plan 12 (README). It plays on
# plan 7's strike calibration (measured again on plan 13, the file came out byte-identical).
PLANS[13] = dataclasses.replace(PLANS[12], version=13, spread_turns=(-0.15, -0.3))
PLAN = PLANS[max(PLANS)]  # the pianist that plays when none is named, and that new residuals train on


# --- Strokes: the score, finger by finger -----------------------------------------------


@dataclass(frozen=True)
class Stroke:
    """One written note as one finger plays it: key down from `onset` until `release`
    (control steps, release exclusive), at written velocity `velocity`."""

    finger: int  # 0-4 right thumb..little, 5-9 left
    key: int
    onset: int
    release: int
    velocity: int


@dataclass(frozen=True)
class Strike:
    """How a stroke is to be struck: commanded velocity g_cmd, and the calibrated
    (height, drive, depth) expected to sound at it."""

    stroke: Stroke
    target_velocity: int
    height: float
    drive: float
    depth: Optional[float] = None  # m below the key top it is aimed; None: the plan's strike_depth
    # The step its strike is driven in: the written onset, or as many steps before it (or
    # after) as rehearsal taught (`Rehearsal.leads`), never before the finger lets go of its
    # previous key.
    start: Optional[int] = None

    def __post_init__(self):
        if self.start is None:
            object.__setattr__(self, "start", self.stroke.onset)


@dataclass(frozen=True, eq=False)
class Rehearsal:
    """What rehearsing a song taught the pianist (`cantabile_core/rehearsal.py`): per
    stroke, how far from the commanded velocity g_cmd to aim its strike so that it sounds
    at g_cmd, at each intensity rehearsed. In the song, a strike does not start from the
    calibration probe's state (the hand is moving, the finger has not reached its height,
    neighbours hold keys), and most strikes sound more than 8 off the probe's velocity; the
    error is the finger's context, so it repeats from one performance to the next and a correction
    learnt by playing the song carries over. Between two rehearsed intensities the
    correction is interpolated, beyond them the nearest one's is used.

    Its strokes also say which finger plays each note: a rehearsal may have moved a note
    the pianist did not sound in time to another finger, and given a finger to a note the
    fingering left out (`rehearsal.search_fingers`); the pianist plays these notes with
    these fingers.

    And when to strike each (`leads`): a strike that sounded a step or two after its
    written step is started that much earlier (one before it, later). The sensed onset is
    the step the key crosses its threshold, and a soft strike, or one whose finger arrives
    late, takes longer than a control step to get there. A lead is a whole number of
    steps, so between intensities the nearest rehearsed one's is used.

    And where a hand goes for some of its chords (`places`): the plan puts a chord's place
    at the mean of where its keys want the hand, which can leave one key beyond its
    finger's reach or the forearm against the other hand's; the search moves a chord's
    place where playing showed that more of it sounds (`rehearsal.search_fingers`). A place
    is the same at every intensity."""

    intensities: np.ndarray  # (k,) increasing
    strokes: np.ndarray  # (n, 3) int: finger, onset, key of each stroke rehearsed
    offsets: np.ndarray  # (k, n): aim - g_cmd, in MIDI velocity
    leads: Optional[np.ndarray] = None  # (k, n) int: steps before the written onset its strike starts; None: all 0
    # (m, 3): hand (0 right, 1 left), onset, and how far (m, across the keys, the way the
    # hand's shift grows) the hand's place for its chord at that onset is moved from where
    # the plan puts it (`KinematicPianist._plan_poses`); None: no place moved.
    places: Optional[np.ndarray] = None

    def __post_init__(self):
        k, n = len(self.intensities), len(self.strokes)
        if self.offsets.shape != (k, n) or (k > 1 and np.any(np.diff(self.intensities) <= 0)):
            raise ValueError(f"a rehearsal needs increasing intensities and offsets of shape ({k}, {n}); "
                             f"got intensities {list(self.intensities)} and offsets {self.offsets.shape}")
        if self.leads is not None and np.shape(self.leads) != (k, n):
            raise ValueError(f"a rehearsal's leads must have the offsets' shape ({k}, {n}); got {np.shape(self.leads)}")
        if self.places is not None and (np.ndim(self.places) != 2 or np.shape(self.places)[1] != 3
                                        or not np.isin(np.asarray(self.places)[:, 0], (0, 1)).all()):
            raise ValueError(f"a rehearsal's places must be rows of (hand 0 or 1, onset, metres); got shape {np.shape(self.places)}")
        object.__setattr__(self, "_index", {tuple(int(x) for x in row): i for i, row in enumerate(self.strokes)})
        object.__setattr__(self, "_finger", {(onset, key): finger for finger, onset, key in self._index})
        object.__setattr__(self, "_place", {} if self.places is None else
                           {(int(h), int(o)): float(d) for h, o, d in self.places})

    def offset(self, stroke: "Stroke", intensity: float) -> float:
        i = self._index.get((stroke.finger, stroke.onset, stroke.key))
        if i is None:
            return 0.0
        return float(np.interp(intensity, self.intensities, self.offsets[:, i]))

    def place(self, hand: int, onset: int) -> float:
        """How far (m, along the hand's shift) the hand's place for its chord at `onset` moves."""
        return self._place.get((hand, onset), 0.0)

    def lead(self, stroke: "Stroke", intensity: float) -> int:
        """Steps before its written onset that the stroke's strike starts, at the rehearsed
        intensity nearest `intensity` (negative: after it)."""
        i = self._index.get((stroke.finger, stroke.onset, stroke.key))
        if i is None or self.leads is None:
            return 0
        return int(self.leads[int(np.argmin(np.abs(self.intensities - intensity))), i])

    def check(self, strokes: Sequence["Stroke"], written: Iterable[Tuple[int, int]] = ()) -> None:
        """A ValueError unless it was rehearsed on these notes (onset, key: the same score,
        and a fingering that plays the same notes), and perhaps on some of the score's other
        `written` notes (onset, key): notes the fingering left out that the search for
        fingers found a finger for."""
        mine = {(s.onset, s.key) for s in strokes}
        rehearsed = set(self._finger)
        missing, foreign = mine - rehearsed, rehearsed - mine - set(written)
        if missing or foreign:
            raise ValueError(f"it was rehearsed on other strokes ({len(rehearsed)} strokes, {len(foreign)} of them "
                             f"not in this score, and {len(missing)} of the {len(mine)} this fingering plays "
                             "not rehearsed: another score or fingering)")

    def fingered(self, strokes: Sequence["Stroke"], targets=None) -> List["Stroke"]:
        """`strokes` played with the fingers it was rehearsed with (`check`ed first), and the
        notes of the score (`targets`) that the fingering left out and the rehearsal plays."""
        written = {} if targets is None else {(onset, key): release for key, onset, release in note_runs(targets.active)}
        self.check(strokes, written)
        played = [dataclasses.replace(s, finger=self._finger[(s.onset, s.key)]) for s in strokes]
        mine = {(s.onset, s.key) for s in strokes}
        played += [Stroke(finger, key, onset, written[(onset, key)], int(targets.onset_velocity[onset, key]))
                   for (onset, key), finger in self._finger.items() if (onset, key) not in mine]
        return sorted(played, key=lambda s: (s.onset, s.key))


def note_runs(active: np.ndarray) -> List[Tuple[int, int, int]]:
    """(key, onset, release) for every run of consecutive active steps: the written notes."""
    runs = []
    steps = len(active)
    for key in range(active.shape[1]):
        column = active[:, key].astype(np.int8)
        edges = np.diff(np.concatenate([[0], column, [0]]))
        for start, end in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            runs.append((key, int(start), int(min(end, steps))))
    return sorted(runs, key=lambda r: (r[1], r[0]))


def strokes_from_labels(targets) -> List[Stroke]:
    """The score's own fingering (RoboPianist's `part`: 0-9)."""
    strokes = []
    for key, onset, release in note_runs(targets.active):
        finger = int(targets.fingering[onset, key])
        if finger < 0:
            raise ValueError(f"key {key} at step {onset} has no fingering label")
        strokes.append(Stroke(finger, key, onset, release, int(targets.onset_velocity[onset, key])))
    return strokes


def strokes_discovered(targets, key_positions: np.ndarray, rest_tips: np.ndarray) -> List[Stroke]:
    """Fingering discovered by assignment (`fingering.assign`, RP1M-style) on planned
    fingertips: at each onset step the new keys go to the free fingertips nearest them,
    where each hand's fingertips sit at their rest offsets around the hand's last place."""
    runs = note_runs(targets.active)
    by_onset: Dict[int, List[Tuple[int, int]]] = {}
    for key, onset, release in runs:
        by_onset.setdefault(onset, []).append((key, release))
    offsets = rest_tips.copy()
    hand_shift = np.zeros(2)  # lateral (y) shift of each hand from its rest place
    busy_until = np.zeros(10, dtype=np.int64)
    strokes = []
    for onset in sorted(by_onset):
        notes = by_onset[onset]
        tips = offsets.copy()
        tips[:5, 1] += hand_shift[0]
        tips[5:, 1] += hand_shift[1]
        unavailable = busy_until > onset
        pairs = fingering_lib.assign(tips, key_positions[[k for k, _ in notes]], unavailable=unavailable)
        for index, finger in pairs:
            key, release = notes[index]
            busy_until[finger] = release
            strokes.append(Stroke(finger, key, onset, release, int(targets.onset_velocity[onset, key])))
        for hand in (0, 1):
            mine = [(notes[i][0], f) for i, f in pairs if (f >= 5) == bool(hand)]
            if mine:
                hand_shift[hand] = np.mean([key_positions[k, 1] - rest_tips[f, 1] for k, f in mine])
    return sorted(strokes, key=lambda s: (s.onset, s.key))


def hand_model(press_offsets: np.ndarray, hand: int, plan: Plan,
               turned: Optional[np.ndarray] = None) -> fingering_lib.HandModel:
    """What hand 0 (right) or 1 (left) can play, for the fingering planner: its fingers'
    places across the keys (`press_offsets`' y), the plan's `finger_reach` either side (or,
    with its `miss_curves`, the thumb's curve and the other fingers'), no black key to the
    thumb, and the other ways it may take a chord (plan 13): `turned` (turns, 10), the
    fingers' places with the wrist at each of the plan's `spread_turns`."""
    curves = plan.miss_curves
    misses = None if curves is None else (curves[0],) + (curves[1],) * 4
    mine = slice(5 * hand, 5 * hand + 5)
    return fingering_lib.HandModel(tuple(press_offsets[mine, 1]), plan.finger_reach, no_black=(0,), misses=misses,
                                   turned=() if turned is None else tuple(tuple(row[mine]) for row in turned))


def strokes_planned(targets, key_positions: np.ndarray, key_black: np.ndarray, press_offsets: np.ndarray,
                    plan: Plan, turned: Optional[np.ndarray] = None) -> List[Stroke]:
    """Fingering planned for this hand model (`fingering.split_hands`, `fingering.plan_hand`):
    each note goes to a hand, then to the finger that loses the fewest frames of sounding
    keys, where a fingertip reaches as far across the keys from its place on the hand
    (`press_offsets`) as the plan's `hand_model` says, and a thumb never takes a black key.
    Notes no finger can play are left out; with the plan's `let_go` (steps), a held key may
    be let go that long before a chord that needs its finger, or the fingers beside it (the
    stroke ends there). `turned`: the fingers' places with the wrist turned (`hand_model`)."""
    runs = [fingering_lib.HandNote(key, onset, release) for key, onset, release in note_runs(targets.active)]
    key_y = key_positions[:, 1]
    hands = fingering_lib.split_hands(runs, key_y, (float(np.mean(press_offsets[:5, 1])), float(np.mean(press_offsets[5:, 1]))))
    strokes = []
    for hand in (0, 1):
        mine = [n for n, h in zip(runs, hands) if h == hand]
        planned = fingering_lib.plan_hand(mine, key_y, key_black, hand_model(press_offsets, hand, plan, turned),
                                          let_go=plan.let_go)
        for n, finger, release in zip(mine, planned.fingers, planned.releases):
            if finger is not None:
                strokes.append(Stroke(5 * hand + finger, n.key, n.onset, release, int(targets.onset_velocity[n.onset, n.key])))
    return sorted(strokes, key=lambda s: (s.onset, s.key))


# --- Strike calibration: velocity -> depth ----------------------------------------------


@dataclass
class StrikeCalibration:
    """Sensed MIDI velocity of a strike as a function of how it is driven, per finger:
    measured by `scripts/calibrate_strike.py`, inverted by interpolation.

    A strike is (height, drive, depth): the finger waits `height` m above its key's top,
    and in the written onset's step its joint targets lead the IK solution (aimed `depth`
    into the key, `Plan.strike_depth` where the calibration names none) by `drive` times
    the finger's tracking error, q_cmd = q + drive (q - q_actual) (the other joints use
    `tracking_boost`). The height sets most of the loudness (a finger resting on the key
    only pushes it down, softly; one falling from a few centimetres hits it), the drive
    the rest; from resting on the key, a shallower depth pushes it softer still (plan 5).
    Only strikes that sounded in the written onset's step are kept."""

    velocities: List[np.ndarray]  # per finger: (n,) measured velocities, increasing
    heights: List[np.ndarray]  # per finger: (n,) height of each
    drives: List[np.ndarray]  # per finger: (n,) drive of each
    depths: List[np.ndarray]  # per finger: (n,) depth of each, NaN: the plan's strike_depth
    borrowed: Dict[int, int] = field(default_factory=dict)  # finger -> the finger whose curve it uses

    @classmethod
    def default(cls, plan: Optional[Plan] = None) -> "StrikeCalibration":
        path = calibration_path(plan)
        if path.is_file():
            return cls.load(path)
        raise FileNotFoundError(f"no strike calibration at {path}; run scripts/calibrate_strike.py"
                                + (f" --plan {plan.version}" if plan is not None and plan.calibration_file else ""))

    @classmethod
    def from_measurements(cls, rows: Sequence[dict]) -> "StrikeCalibration":
        """rows: {finger, height, drive, velocity, offset} and optionally depth; keeps
        on-time strikes and, per finger, the monotone envelope (each louder point needs a
        stronger strike: from higher, deeper, then harder)."""
        missing = [r for r in rows if not {"finger", "height", "drive", "velocity", "offset"} <= set(r)]
        if missing:
            raise ValueError(f"strike calibration row {missing[0]} lacks one of finger, height, drive, velocity, "
                             "offset (a calibration from an older controller?); run scripts/calibrate_strike.py")
        curves = []
        borrowed = {}
        for finger in range(10):
            mine = sorted(((r["height"], r.get("depth", np.inf), r["drive"], r["velocity"]) for r in rows
                           if r["finger"] == finger and r["offset"] == 0 and r["velocity"] > 0),
                          key=lambda x: x[:3])  # from the lowest, shallowest, softest strike
            kept, loudest = [], 0
            for height, depth, drive, velocity in mine:
                if velocity > loudest:
                    kept.append((velocity, height, drive, np.nan if depth == np.inf else depth))
                    loudest = velocity
            curves.append(tuple(np.array(x, dtype=np.float64) for x in zip(*kept)) if kept else None)
        for finger in range(10):
            if curves[finger] is None:  # never sounded on time: use the nearest finger of its hand that did
                hand = range(5 * (finger // 5), 5 * (finger // 5) + 5)
                donors = sorted((abs(f - finger), f) for f in hand if curves[f] is not None)
                if not donors:
                    raise ValueError(f"no finger of hand {finger // 5} landed a strike on time; calibration failed")
                curves[finger] = curves[donors[0][1]]
                borrowed[finger] = donors[0][1]
        velocities, heights, drives, depths = (list(x) for x in zip(*curves))
        return cls(velocities, heights, drives, depths, borrowed)

    @classmethod
    def load(cls, path: Path) -> "StrikeCalibration":
        return cls.from_measurements(json.loads(Path(path).read_text())["measurements"])

    def strike_for(self, finger: int, velocity: float) -> Tuple[float, float, Optional[float]]:
        """(height, drive, depth) of the strike expected to sound at `velocity`; depth None:
        the plan's strike_depth. Between two strikes that differ in drive alone, or in depth
        alone, that setting is interpolated; else the nearer strike is taken."""
        v, heights, drives, depths = self.velocities[finger], self.heights[finger], self.drives[finger], self.depths[finger]

        def strike(i, drive=None, depth=None):
            d = depths[i] if depth is None else depth
            return float(heights[i]), float(drives[i] if drive is None else drive), None if np.isnan(d) else float(d)

        i = int(np.searchsorted(v, velocity))
        if i == 0:
            return strike(0)
        if i == len(v):
            return strike(-1)
        lo, hi = i - 1, i
        w = (velocity - v[lo]) / (v[hi] - v[lo])
        same_depth = np.isnan(depths[lo]) and np.isnan(depths[hi]) or depths[lo] == depths[hi]
        if heights[lo] == heights[hi] and same_depth:
            return strike(lo, drive=drives[lo] + w * (drives[hi] - drives[lo]))
        if heights[lo] == heights[hi] and drives[lo] == drives[hi] and not (np.isnan(depths[lo]) or np.isnan(depths[hi])):
            return strike(lo, depth=depths[lo] + w * (depths[hi] - depths[lo]))
        return strike(lo if velocity - v[lo] <= v[hi] - velocity else hi)


CALIBRATION_PATH = Path(__file__).parent / "data" / "strike_calibration.json"  # plans 2-4's


def calibration_path(plan: Optional[Plan] = None) -> Path:
    """The strike calibration file a plan plays with (`PLAN`'s when none is named)."""
    plan = plan or PLAN
    return CALIBRATION_PATH if plan.calibration_file is None else CALIBRATION_PATH.parent / plan.calibration_file


def calibration_hash(path: Path) -> str:
    path = Path(path)
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else "uncalibrated"


def _controller_hash(plan: Plan) -> str:
    return hashlib.sha256(plan.fingerprint_text().encode()).hexdigest()[:16]


def fingerprint(plan: Optional[Plan] = None) -> Dict[str, str]:
    """What defines the pianist a residual trains on: the strike calibration file and the
    controller's plan (a residual learnt on one is not valid on another)."""
    plan = plan or PLAN
    return {"calibration": calibration_hash(calibration_path(plan)), "controller": _controller_hash(plan)}


def plan_of(saved: Dict[str, str]) -> Plan:
    """The plan whose fingerprint a residual saved, under that plan's calibration today;
    a ValueError that names what differs when there is none."""
    kept = {_controller_hash(plan): plan for plan in PLANS.values()}
    plan = kept.get(saved.get("controller"))
    now = fingerprint(plan)
    changed = [k for k in ("calibration", "controller") if saved.get(k) != now[k]]
    if not changed:
        return plan
    raise ValueError(f"its kinematic base was built with another {' and '.join(changed)} "
                     f"(saved {[saved.get(k) for k in changed]}, now {[now.get(k) for k in changed]}; "
                     f"known plans {sorted(PLANS)})")


# --- IK over one hand --------------------------------------------------------------------


class HandIK:
    """Damped least squares over one hand's actuated coordinates (one per actuator of the
    hand, a coupled tendon counting as one coordinate J1 + J2)."""

    def __init__(self, physics, hand, action_slice: slice, damping: float):
        model = physics.model.ptr
        self.hand = hand
        self.damping = damping
        self.action_slice = action_slice
        self.site_ids = np.asarray(physics.bind(hand.fingertip_sites).element_id, dtype=np.int64)
        columns: List[List[Tuple[int, float]]] = []  # per coordinate: (dof, weight)
        low, high = [], []
        for actuator in hand.actuators:
            b = physics.bind(actuator)
            low.append(float(b.ctrlrange[0]))
            high.append(float(b.ctrlrange[1]))
            if actuator.joint is not None:
                j = physics.bind(actuator.joint)
                columns.append([(int(j.dofadr), 1.0)])
            else:  # tendon J1 + J2: both joints move by half the coordinate's change
                joints = [physics.bind(t.joint) for t in actuator.tendon.joint]
                columns.append([(int(j.dofadr), 0.5) for j in joints])
        self.low, self.high = np.array(low), np.array(high)
        self.n = len(columns)
        names = [a.name for a in hand.actuators]
        self.forearm_tx = names.index("forearm_tx")
        self.forearm_ty = names.index("forearm_ty")
        prefixes = ("TH", "FF", "MF", "RF", "LF")
        self.finger_coordinates = [np.array([i for i, n in enumerate(names) if n.split("_A_")[-1].startswith(p)])
                                   for p in prefixes]
        dofs = sorted({d for c in columns for d, _ in c})
        self._dofs = np.array(dofs)  # the hand's joints (hinges and slides: qpos and dof addresses agree)
        # (joints, coordinates): a coordinate's change moves a tendon's two joints by half each.
        self._select = np.zeros((len(dofs), self.n))
        for i, c in enumerate(columns):
            for dof, w in c:
                self._select[dofs.index(dof), i] = w
        self._sum = (self._select > 0).astype(np.float64)  # a coordinate is the sum of its joints
        self._jac = np.zeros((3, model.nv))
        self._jac_rows = np.zeros((15, len(dofs)))

    def coordinates(self, qpos: np.ndarray) -> np.ndarray:
        return qpos[self._dofs] @ self._sum

    def set(self, qpos: np.ndarray, coordinates: np.ndarray) -> None:
        """Writes coordinates into qpos (a tendon's J1 + J2 split evenly)."""
        qpos[self._dofs] = self._select @ coordinates

    def apply(self, qpos: np.ndarray, dq: np.ndarray) -> None:
        qpos[self._dofs] += self._select @ dq

    def jacobians(self, model, data) -> np.ndarray:
        """(15, n) fingertip position Jacobians (5 sites x xyz) in the hand's coordinates."""
        for i, sid in enumerate(self.site_ids):
            mujoco.mj_jacSite(model, data, self._jac, None, int(sid))
            self._jac_rows[3 * i : 3 * i + 3] = self._jac[:, self._dofs]
        return self._jac_rows @ self._select

    def step(self, model, data, targets: np.ndarray, weights: np.ndarray, posture: np.ndarray,
             posture_weights: np.ndarray) -> np.ndarray:
        """One damped least squares step on the data's current kinematics; returns dq."""
        q = self.coordinates(data.qpos)
        jac = self.jacobians(model, data)
        error = (targets - data.site_xpos[self.site_ids]).reshape(15)
        w = weights.reshape(15)
        wj = w[:, None] * jac
        p2 = posture_weights**2
        h = wj.T @ wj + np.diag(p2 + self.damping)
        dq = np.linalg.solve(h, wj.T @ (w * error) + p2 * (posture - q))
        # Stay inside the actuator box.
        return np.clip(q + dq, self.low, self.high) - q


# --- The pianist ------------------------------------------------------------------------

# How the pianist fingers a score: its labels; the labels' choice of hand with the fingers
# planned for this hand (`KinematicPianist._strokes_refingered`); planned without the labels
# (`strokes_planned`, the labels hidden); auto: the labels where the score has them.
FINGERINGS = ("auto", "labels", "refingered", "ot")
# m across the keys: the two forearms touch when their bodies come within 0.149 m of each
# other (measured: 0.1487-0.1495 m at contact in Clair de Lune's labelled performance,
# never nearer), and a hand stopped there misses its keys; planned hands keep 5 mm more.
FOREARM_CLEARANCE = 0.155
# m: the index to little fingertips move this far toward the other hand, the forearm
# still, when the wrist turns toward the thumb from straight to its limit (WRJ2 +0.17
# rad; 2.5-2.6 cm, the thumb's 1.2, measured on the nominal posture).
WRIST_SHIFT = 0.025


class KinematicPianist:
    """A policy(observation) -> action that plays the env's song from its score.

    Reads the task's step index, intensity and physics state; the observation itself is
    not needed (the score is the plan)."""

    def __init__(self, env, calibration: Optional[StrikeCalibration] = None, fingering: str = "auto",
                 plan: Optional[Plan] = None, rehearsal: Optional[Rehearsal] = None):
        self.env = env
        self.plan = plan or PLAN
        self.task = env.task
        self.calibration = calibration or StrikeCalibration.default(self.plan)
        physics = env.physics
        self.model = physics.model.ptr
        self._data = mujoco.MjData(self.model)
        hands = (self.task.right_hand, self.task.left_hand)
        n_right = len(hands[0].actuators)
        slices = (slice(0, n_right), slice(n_right, n_right + len(hands[1].actuators)))
        self.ik = [HandIK(physics, h, s, self.plan.ik_damping) for h, s in zip(hands, slices)]
        # Geometry is measured at the model's reset pose (qpos0, at rest: what `env.reset`
        # gives), not at the env's current state: a pianist built at the end of another's
        # episode, keys still down and hands away, would otherwise plan from that state.
        rest = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, rest)
        self._key_geometry(physics, rest)
        self._rest(physics, rest)
        targets = self.task.targets
        if fingering not in FINGERINGS:
            raise ValueError(f"unknown fingering {fingering!r}; valid: {', '.join(FINGERINGS)}")
        mode = fingering
        if mode == "auto":
            mode = self.task.fingering_mode if self.task.fingering_mode in ("labels", "ot") else "ot"
        if mode == "labels":
            self.strokes = strokes_from_labels(targets)
        elif mode == "refingered":
            self.strokes = self._strokes_refingered(targets)
        elif self.plan.finger_reach is not None:
            self.strokes = strokes_planned(targets, self.key_points, self.key_is_black, self.press_offsets, self.plan,
                                           self.turned_offsets)
        else:
            self.strokes = strokes_discovered(targets, self.key_points, self.press_offsets)
        self.fingering_mode = mode
        if rehearsal is not None:
            self.strokes = rehearsal.fingered(self.strokes, targets)
        self.rehearsal = rehearsal
        self._by_finger: List[List[Stroke]] = [[s for s in self.strokes if s.finger == f] for f in range(10)]
        self._lift_steps = self._plan_lifts()
        self._strikes: Dict[Tuple[int, int, float], Strike] = {}
        self.forearm_plan, self.turn_plan = self._plan_poses(targets.steps)
        """(hand, step, [tx, ty]): where each hand's forearm should be at each step, and
        (hand, step): its wrist's turn to spread the fingers, rad (`_plan_poses`)"""
        self._nominal = [self._nominal_posture(ik) for ik in self.ik]
        # Per step, the right wrist's turn toward the thumb (rad, added to its posture).
        self._wrist_turn = self._keep_right_clear() if self.plan.wrist_reach is not None else None
        # The slide servo over one control step, x(t + dt) = Phi x(t) + Gamma u: its gain
        # (300 N/m), the joint's damping (67.5 N s/m) and the mass it moves (the forearm
        # and hand, ~3.8 kg, read from the mass matrix): critically damped, 0.11 s.
        slide = self.task.right_hand.actuators[self.ik[0].forearm_tx]
        kp = float(physics.bind(slide).gainprm[0])
        dof = int(physics.bind(slide.joint).dofadr)
        damping = float(physics.model.dof_damping[dof])
        inertia = np.zeros((physics.model.nv, physics.model.nv))
        mujoco.mj_fullM(self.model, rest, inertia)
        mass = float(inertia[dof, dof])
        system = np.array([[0.0, 1.0], [-kp / mass, -damping / mass]])
        self._slide_phi = scipy.linalg.expm(system * C.CONTROL_TIMESTEP)
        self._slide_gamma = (np.eye(2) - self._slide_phi) @ np.linalg.solve(system, np.array([0.0, kp / mass])) * -1
        self._slide_dofs = [[int(ik._dofs[list(ik._select[:, c]).index(1.0)]) for c in (ik.forearm_tx, ik.forearm_ty)]
                            for ik in self.ik]
        self.reset()

    def _plan_lifts(self) -> List[List[int]]:
        """Per finger, the step it lifts off each of its strokes (and turns to the next).
        The hand's path (`_plan_poses`) still counts a key free `release_lead` steps
        before its release, as every plan did: `hold_to_release` keeps the finger down,
        not the hand in place (a hand leaving sooner lets go by `hold_reach`)."""
        gap = self.plan.hold_to_release
        struck_at: Dict[int, set] = {}
        for s in self.strokes:
            struck_at.setdefault(s.key, set()).add(s.onset)
        lifts = []
        for mine in self._by_finger:
            steps = []
            for i, s in enumerate(mine):
                early = gap is None or (i + 1 < len(mine) and mine[i + 1].onset - s.release < gap) \
                    or bool(struck_at[s.key] & {s.release, s.release + 1})
                steps.append(s.release - (self.plan.release_lead if early else 0))
            lifts.append(steps)
        return lifts

    def reset(self) -> None:
        """Forgets the warm start and the strikes held back (call at the start of an episode)."""
        self._solution = [q.copy() for q in self._nominal]
        self._held_back: set = set()  # (finger, onset) of strokes not struck: the finger was off its key
        self._struck_late: Dict[Tuple[int, int], int] = {}  # (finger, onset) -> the step a held-back stroke was struck

    @staticmethod
    def _nominal_posture(ik: "HandIK") -> np.ndarray:
        """A pianist's hand: wrist flexed toward the keys, fingers curled at the knuckle and
        the distal joints (the keys lie 10 cm below the fingertips at rest)."""
        names = [a.name.split("_A_")[-1] for a in ik.hand.actuators]
        nominal = {"WRJ1": 0.45, "WRJ2": 0.0, "THJ4": 0.8, "THJ2": 0.4}
        q = np.zeros(ik.n)
        for i, name in enumerate(names):
            if name in nominal:
                q[i] = nominal[name]
            elif name.endswith("J3"):
                q[i] = 0.6
            elif name.endswith("J0"):
                q[i] = 0.5
        return np.clip(q, ik.low, ik.high)

    # Geometry.

    def _key_geometry(self, physics, rest) -> None:
        """Each key's press point and top, at rest (`rest`: the reset pose's MjData)."""
        points, tops, blacks = [], [], []
        for key in range(C.NUM_KEYS):
            geom = physics.bind(self.task.piano.keys[key].geom[0])
            centre, size = rest.geom_xpos[geom.element_id].copy(), geom.size
            black = size[0] < 0.06
            blacks.append(black)
            centre[0] = (centre[0] + self.plan.black_press_x) if black else self.plan.white_press_x
            tops.append(centre[2] + size[2])
            centre[2] = centre[2] + size[2]
            points.append(centre)
        self.key_points = np.array(points)  # press point on each key's top surface
        self.key_tops = np.array(tops)
        self.keys_top = float(self.key_tops.max())  # the black keys' tops: what a fingertip clears to pass over the keys
        self.key_is_black = np.array(blacks)

    def _rest(self, physics, rest) -> None:
        """Fingertip places on the hand, measured at the reset pose (`rest`)."""
        self.rest_tips = np.concatenate([rest.site_xpos[ik.site_ids] for ik in self.ik]).copy()
        # Where on the hand each fingertip presses: at rest, except the thumb, which reaches
        # the keys only tucked under the palm, the plan's `thumb_tuck` toward the index finger.
        self.press_offsets = self.rest_tips.copy()
        for thumb, index in ((0, 1), (5, 6)):
            self.press_offsets[thumb, 1] += self.plan.thumb_tuck * np.sign(self.rest_tips[index, 1] - self.rest_tips[thumb, 1])
        data = self._data
        data.qpos[:] = rest.qpos
        # d(fingertip y)/d(forearm_tx) per hand (+1 or -1: the hands are mirrored).
        self.tx_sign = []
        for ik in self.ik:
            mujoco.mj_kinematics(self.model, data)
            y0 = data.site_xpos[ik.site_ids, 1].copy()
            ik.apply(data.qpos, np.eye(ik.n)[ik.forearm_tx] * 0.01)
            mujoco.mj_kinematics(self.model, data)
            self.tx_sign.append(float(np.sign(np.mean(data.site_xpos[ik.site_ids, 1] - y0))))
            ik.apply(data.qpos, -np.eye(ik.n)[ik.forearm_tx] * 0.01)
        self.rest_tx = [float(ik.coordinates(rest.qpos)[ik.forearm_tx]) for ik in self.ik]
        # Each forearm's place across the keys at rest (where a hand shift of 0 puts it).
        self.rest_forearm_y = [float(rest.xpos[physics.bind(ik.hand.root_body).element_id, 1]) for ik in self.ik]
        # (turns, 10): the fingers' places across the keys with the wrist at each of the
        # plan's `spread_turns`, the forearm at rest (press offsets moved as the fingertips move).
        self._wrj2 = [a.name.split("_A_")[-1] for a in self.ik[0].hand.actuators].index("WRJ2")
        self.turned_offsets = None
        if self.plan.spread_turns:
            rows = []
            for turn in self.plan.spread_turns:
                data.qpos[:] = rest.qpos
                for ik in self.ik:
                    ik.apply(data.qpos, np.eye(ik.n)[self._wrj2] * turn)
                mujoco.mj_kinematics(self.model, data)
                tips = np.concatenate([data.site_xpos[ik.site_ids] for ik in self.ik])
                rows.append(self.press_offsets[:, 1] + tips[:, 1] - self.rest_tips[:, 1])
            self.turned_offsets = np.array(rows)
            data.qpos[:] = rest.qpos
            # the turns, the straight wrist among them, rising, and the places at each (`finger_offset`)
            order = np.argsort(np.r_[self.plan.spread_turns, 0.0])
            self._turn_grid = (np.r_[self.plan.spread_turns, 0.0][order],
                               np.vstack([self.turned_offsets, self.press_offsets[:, 1]])[order])

    def _strokes_refingered(self, targets) -> List[Stroke]:
        """The score's labels choose the hand of every note; the fingers within each hand are
        planned for this hand, as for a score without labels (`fingering.plan_hand`, with
        the plan's `finger_reach`, a thumb never on a black key, notes it cannot play left
        out). A score's fingering is written for a human hand: on nocturne the labels give
        9 notes to a thumb on a black key and ask 47 strokes of a fingertip beyond its reach.
        The left hand is planned first (its leaps are the longer), then the right hand kept
        `FOREARM_CLEARANCE` clear of the left's path (`fingering.COLLIDE`), less what its
        wrist makes up from plan 10 (`Plan.wrist_reach`): fingered freely, Clair de Lune's
        hands would be planned into each other in 679 of its 748 steps."""
        if self.plan.finger_reach is None:
            raise ValueError(f"plan {self.plan.version} has no fingering for this hand (finger_reach); "
                             f"refingered needs plan 4 or later")
        labels = strokes_from_labels(targets)
        key_y = self.key_points[:, 1]
        strokes: List[Stroke] = []
        for hand in (1, 0):
            mine = [s for s in labels if (s.finger >= 5) == bool(hand)]
            notes = [fingering_lib.HandNote(s.key, s.onset, s.release) for s in mine]
            model = hand_model(self.press_offsets, hand, self.plan, self.turned_offsets)
            keep_clear = None
            if hand == 0:  # the right hand's place (its shift) stays clear of the left forearm's path
                limit = self._clear_of_left(self._plan_poses(targets.steps, strokes)[0])
                keep_clear = (limit - (self.plan.wrist_reach or 0.0), 1)
            planned = fingering_lib.plan_hand(notes, key_y, self.key_is_black, model, keep_clear=keep_clear,
                                              let_go=self.plan.let_go)
            strokes += [Stroke(5 * hand + f, s.key, s.onset, release, s.velocity)
                        for s, f, release in zip(mine, planned.fingers, planned.releases) if f is not None]
        return sorted(strokes, key=lambda s: (s.onset, s.key))

    def _keep_right_clear(self) -> np.ndarray:
        """Holds the right forearm's planned path `FOREARM_CLEARANCE` clear of the left's
        (plan 10), by at most `wrist_reach`, and returns per step how far to turn the right wrist
        toward the thumb (WRJ2, rad) to bring its fingers the rest of the way: the share of
        `WRIST_SHIFT` the forearm was held back, of the turn to the joint's limit."""
        ik = self.ik[0]
        shift = (self.forearm_plan[0, :, 0] - self.rest_tx[0]) * self.tx_sign[0]
        # By at most `wrist_reach`: held back as far as the clearance asks, Clair de Lune with
        # its labels hidden (no clearance in its plan) lost Note F1 at c = 1 (0.614 -> 0.585; 0.660 so).
        clear = np.clip(self._clear_of_left(self.forearm_plan), shift, shift + self.plan.wrist_reach)
        self.forearm_plan[0, :, 0] = np.clip(self.rest_tx[0] + self.tx_sign[0] * clear,
                                             ik.low[ik.forearm_tx], ik.high[ik.forearm_tx])
        wrist = self._wrj2
        return np.clip((clear - shift) / WRIST_SHIFT, 0.0, 1.0) * (ik.high[wrist] - self._nominal[0][wrist])

    def _clear_of_left(self, forearm_plan: np.ndarray) -> np.ndarray:
        """Per step, the least shift of the right hand that keeps its forearm
        `FOREARM_CLEARANCE` clear of the left's on `forearm_plan`'s path."""
        left = (forearm_plan[1, :, 0] - self.rest_tx[1]) * self.tx_sign[1]
        return left + self.rest_forearm_y[1] + FOREARM_CLEARANCE - self.rest_forearm_y[0]

    def _plan_poses(self, steps: int, strokes: Optional[Sequence[Stroke]] = None) -> Tuple[np.ndarray, np.ndarray]:
        """(2, steps, 2): where each hand's forearm (tx, ty) should be at each step (after
        HandelBot's scripted wrist path), and (2, steps): how far its wrist turns to spread
        the fingers (rad, WRJ2; plan 13's `spread_turns`, else 0). A chord's place is the
        mean of (key y - the finger's place y) over the keys the hand sounds at its onset
        (the chord's, and those it still holds: a hand holding a key cannot slide, its
        fingertips grip), or from plan 13 the pose the hand model gives (`hand_model`,
        `fingering.HandModel.pose`), with ty at `forearm_ty_thumb` when the thumb plays in
        it. The hand holds a chord's place while any of its keys is held, then glides (a
        cosine ramp) to the next chord's place and turn, arriving `arrive_early` steps before it;
        it leaves no later than `travel_steps` before the next chord, so a held key is let go
        for a leap rather than the leap arriving late. `strokes`: the pianist's own when None,
        and then a chord's place moves as its rehearsal says (`Rehearsal.places`)."""
        plan = np.zeros((2, steps, 3))
        for hand in (0, 1):
            model = hand_model(self.press_offsets, hand, self.plan, self.turned_offsets) if self.plan.spread_turns else None
            chords: Dict[int, List[Stroke]] = {}
            for s in self.strokes if strokes is None else strokes:
                if (s.finger >= 5) == bool(hand):
                    chords.setdefault(s.onset, []).append(s)
            times = sorted(chords)
            if not times:
                plan[hand, :, 0], plan[hand, :, 1] = self.rest_tx[hand], self.plan.forearm_ty
                continue
            # The keys the hand sounds at each onset: the chord's own and those it still holds.
            sounding, held = {}, []
            for o in times:
                held = [s for s in held if s.release - self.plan.release_lead > o] + chords[o]
                sounding[o] = held
            def pose(chord):
                if model is None:
                    return np.mean([self.key_points[s.key, 1] - self.press_offsets[s.finger, 1] for s in chord]), 0.0
                place, way = model.pose([(self.key_points[s.key, 1], s.finger % 5, s.release - s.onset) for s in chord])
                return place, 0.0 if way < 0 else self.plan.spread_turns[way]

            rows = []  # per chord: place, ty, turn
            for o in times:
                place, turn = pose(sounding[o])
                ty = self.plan.forearm_ty_thumb if any(s.finger % 5 == 0 for s in sounding[o]) else self.plan.forearm_ty
                rows.append([place, ty, turn])
            places = np.array(rows)
            if strokes is None and self.rehearsal is not None:  # a place rehearsal moved (`Rehearsal.places`)
                places[:, 0] += [self.rehearsal.place(hand, o) for o in times]
            free = [max(s.release - self.plan.release_lead for s in chords[o]) for o in times]
            path = np.repeat(places[:1], steps, axis=0)
            for i, onset in enumerate(times):
                path[onset:] = places[i]
                if i + 1 == len(times):
                    break
                following = times[i + 1]
                arrive = max(following - self.plan.arrive_early, onset + 1)
                depart = min(max(onset + 1, min(free[i], following - self.plan.travel_steps)), arrive)
                path[onset:depart] = places[i]
                span = np.arange(depart, min(arrive, steps))
                if len(span):
                    w = 0.5 - 0.5 * np.cos(np.pi * (span - depart + 1) / (arrive - depart + 1))
                    path[span] = places[i] + w[:, None] * (places[i + 1] - places[i])
                path[arrive:] = places[i + 1]
            ik = self.ik[hand]
            tx = self.rest_tx[hand] + self.tx_sign[hand] * path[:, 0]
            plan[hand, :, 0] = np.clip(tx, ik.low[ik.forearm_tx], ik.high[ik.forearm_tx])
            plan[hand, :, 1] = np.clip(path[:, 1], ik.low[ik.forearm_ty], ik.high[ik.forearm_ty])
            plan[hand, :, 2] = path[:, 2]
        return plan[:, :, :2].copy(), plan[:, :, 2].copy()

    def _slide_command(self, hand: int, t: int, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """The slides' command at step t: the command that, held over this step and the
        next, brings the slides to the planned place and speed at the end of step t + 1 (a
        one-command model predictive step on the servo's exact discrete model, which a
        plain position command lags by 2 / 8.9 s), clipped to within `slide_overshoot` of
        that place."""
        plan = self.forearm_plan[hand]
        at = lambda i: plan[min(max(i, 0), len(plan) - 1)]
        goal = at(t + 2)
        goal_velocity = (at(t + 3) - at(t + 1)) / (2 * C.CONTROL_TIMESTEP)
        phi, gamma = self._slide_phi, self._slide_gamma
        state = np.stack([position, velocity])  # (2, slides)
        free = phi @ phi @ state  # where two steps of a zero command would leave it
        # [x; v](t+2) = Phi^2 s + (Phi Gamma + Gamma) u for one u held over both steps:
        # least squares over position (weight 1) and speed (weight dt).
        g = phi @ gamma + gamma
        w = np.array([1.0, C.CONTROL_TIMESTEP])
        error = np.stack([goal, goal_velocity]) - free
        u = ((w * g) @ (w[:, None] * error)) / float((w * g) @ (w * g))
        return np.clip(u, goal - self.plan.slide_overshoot, goal + self.plan.slide_overshoot)

    def _slide_prediction(self, position: np.ndarray, velocity: np.ndarray, command: np.ndarray) -> np.ndarray:
        """Where the slides will be at the end of this control step: the slide servo
        (m x'' = kp (u - x) - d x') solved exactly over one step from the present state."""
        state = np.stack([position, velocity])  # (2, slides)
        return (self._slide_phi @ state + self._slide_gamma[:, None] * command)[0]

    # Planning one step.

    def fingertip_targets(self, t: int, intensity: float, tips: Optional[np.ndarray] = None):
        """(10, 3) fingertip targets, their roles, and each striking finger's drive (NaN
        for a finger not striking) for the action applied during step t; `tips`, the
        fingertips' present positions (10, 3), lets a strike be held back (`strike_align`)."""
        targets, drives = np.zeros((10, 3)), np.full(10, np.nan)
        roles = []
        for finger in range(10):
            tip = None if tips is None else tips[finger]
            targets[finger], role, drives[finger] = self._finger_target(finger, t, intensity, tip)
            roles.append(role)
        return targets, roles, drives

    def hand_shift(self, finger: int, t: int) -> float:
        """How far the finger's hand is planned to be, at step t, from its rest place across
        the keys (m, along key y): the finger's place is its press offset plus this."""
        hand = 1 if finger >= 5 else 0
        plan = self.forearm_plan[hand]
        tx = plan[min(t, len(plan) - 1), 0]
        return (tx - self.rest_tx[hand]) * self.tx_sign[hand]

    def finger_offset(self, finger: int, t: int) -> float:
        """The finger's place on the hand at step t, across the keys (m): its press offset,
        moved as far as its wrist is planned to turn then (`turn_plan`, plan 13)."""
        turn = self.turn_plan[finger // 5, min(t, self.turn_plan.shape[1] - 1)]
        if not turn:
            return float(self.press_offsets[finger, 1])
        turns, places = self._turn_grid
        return float(np.interp(turn, turns, places[:, finger]))

    def finger_place(self, finger: int, t: int) -> float:
        """Where the finger is planned to press at step t, across the keys (world y, m): its
        place on the hand (`finger_offset`) plus the hand's planned shift (`hand_shift`)."""
        return float(self.finger_offset(finger, t) + self.hand_shift(finger, t))

    def _out_of_reach(self, stroke: Stroke, t: int) -> bool:
        """Whether the hand has left (or not yet reached) the place it plays `stroke` from."""
        return abs(self.hand_shift(stroke.finger, t) - self.hand_shift(stroke.finger, stroke.onset)) > self.plan.hold_reach

    def press_point(self, finger: int, key: int) -> np.ndarray:
        """Where `finger` presses `key` (world xyz): the key's point, or for a thumb on a
        white key the front of it, where a thumb reaches below the key top."""
        point = self.key_points[key].copy()
        if finger % 5 == 0 and not self.key_is_black[key]:
            point[0] = self.plan.thumb_press_x
        return point

    def forget_strikes(self) -> None:
        """Drops the strikes chosen so far (after the calibration is replaced)."""
        self._strikes.clear()

    def next_strike(self, finger: int, t: int, intensity: float) -> Optional["Strike"]:
        """The finger's stroke sounding or due at step t (not yet released), with the
        strike chosen for it at intensity c (aimed off g_cmd, and started off its written
        step, by what rehearsal taught, if it rehearsed); None when the finger has nothing left."""
        strokes = self._by_finger[finger]
        i = bisect.bisect_right(self._lift_steps[finger], t)  # the first stroke not yet lifted off
        if i == len(strokes):
            return None
        key = (finger, i, intensity)
        if key not in self._strikes:
            g = int(command_velocity([strokes[i].velocity], intensity)[0])
            aim = g if self.rehearsal is None else float(np.clip(g + self.rehearsal.offset(strokes[i], intensity), 1, 127))
            lead = 0 if self.rehearsal is None else self.rehearsal.lead(strokes[i], intensity)
            start = strokes[i].onset - lead
            if lead:  # not before the finger lets go of its previous key, nor after the note
                start = min(max(start, self._lift_steps[finger][i - 1] if i else 0), strokes[i].release - 1)
            self._strikes[key] = Strike(strokes[i], g, *self.calibration.strike_for(finger, aim), start=start)
        return self._strikes[key]

    def _finger_target(self, finger: int, t: int, intensity: float, tip: Optional[np.ndarray] = None):
        point, role, drive = self._finger_goal(finger, t, intensity, tip)
        lift = self.plan.travel_lift
        if (role != "press" and lift is not None and tip is not None and abs(tip[1] - point[1]) > lift
                and tip[2] < self.keys_top):
            point = np.array([tip[0], tip[1], self.keys_top + self.plan.hover_height])  # up first (`travel_lift`)
        return point, role, drive

    def _finger_goal(self, finger: int, t: int, intensity: float, tip: Optional[np.ndarray] = None):
        current, upcoming, height, drive, depth = None, None, self.plan.hover_height, np.nan, self.plan.strike_depth
        strike = self.next_strike(finger, t, intensity)
        start = None  # the step its strike is driven in (the written onset unless rehearsed)
        if strike is not None:
            height, drive, start = strike.height, strike.drive, strike.start
            depth = self.plan.strike_depth if strike.depth is None else strike.depth
            if start <= t:
                current = strike.stroke
            else:
                upcoming = strike.stroke
        if current is not None and t > max(current.onset, start) and self._out_of_reach(current, t):
            current = None  # the hand has moved on to its next chord: let the key go
        if current is not None and t == start and tip is not None:
            if abs(tip[1] - self.key_points[current.key, 1]) > self.plan.strike_align:
                self._held_back.add((finger, current.onset))
        if current is not None and (finger, current.onset) in self._held_back:
            late = self.plan.late_strike
            if (late is not None and tip is not None and current.release - t >= late
                    and abs(tip[1] - self.key_points[current.key, 1]) <= self.plan.late_align):
                self._held_back.discard((finger, current.onset))  # over its key now: strike it late
                self._struck_late[(finger, current.onset)] = t
            else:
                point = self.press_point(finger, current.key)  # wait over the key, silent, until the note is over
                point[2] += max(height, self.plan.hover_height)
                return point, "hover", np.nan
        if current is not None:
            struck = self._struck_late.get((finger, current.onset), start)
            point = self.press_point(finger, current.key)
            point[2] -= depth if t <= struck else self.plan.hold_depth
            return point, "press", drive if t <= struck else np.nan
        if upcoming is not None and start - t <= self.plan.near_steps and not self._out_of_reach(upcoming, t):
            point = self.press_point(finger, upcoming.key)
            settling = start - t <= self.plan.settle_steps
            point[2] += height if settling else max(height, self.plan.hover_height)
            align = self.plan.settle_align
            if (settling and align is not None and tip is not None and not self.key_is_black[upcoming.key]
                    and abs(tip[1] - point[1]) > align):
                point[2] = max(point[2], self.keys_top)  # off its key: not below the black keys' tops yet (`settle_align`)
            return point, "hover", np.nan
        point = self.rest_tips[finger].copy()
        point[1] += self.hand_shift(finger, t) + self.finger_offset(finger, t) - self.press_offsets[finger, 1]
        point[0] = self.plan.rest_x
        point[2] = self.keys_top + self.plan.hover_height
        return point, "rest", np.nan

    # Acting.

    def __call__(self, observation=None) -> np.ndarray:
        return self.act()

    def act(self) -> np.ndarray:
        t = self.task.step_index
        if t == 0:
            self.reset()  # a new episode: no warm start from the last one
        intensity = self.task.intensity
        physics = self.env.physics
        data = self._data
        data.qpos[:] = physics.data.qpos
        tips = np.concatenate([physics.data.site_xpos[ik.site_ids] for ik in self.ik])
        targets, roles, drives = self.fingertip_targets(t, intensity, tips)
        weights = np.array([self.plan.role_weights[r] for r in roles], dtype=np.float64)
        action = np.zeros(self.env.action_dim, dtype=np.float64)
        postures, commands = [], []
        for hand, ik in enumerate(self.ik):
            # Closed loop on the slides: where the hand is, moved on by the part of the way to
            # its command that the slide servo covers in this step; warm start for the rest.
            q = self._solution[hand].copy()
            actual = ik.coordinates(data.qpos)
            slides = [ik.forearm_tx, ik.forearm_ty]
            velocity = physics.data.qvel[self._slide_dofs[hand]]
            command = self._slide_command(hand, t, actual[slides], velocity)
            lift = self.plan.lift_before_slide
            if lift is not None:
                free = [tips[5 * hand + f, 2] for f in range(5) if roles[5 * hand + f] != "press"]
                if free and min(free) < self.keys_top + self.plan.slide_clearance:
                    here = actual[ik.forearm_tx]  # lift first, then slide (`lift_before_slide`)
                    command[0] = here + np.clip(command[0] - here, -lift, lift)
            commands.append(command)
            q[slides] = self._slide_prediction(actual[slides], velocity, command)
            ik.set(data.qpos, q)
            posture = self._nominal[hand].copy()
            if hand == 0 and self._wrist_turn is not None:  # the wrist reaches where the forearm was held back
                posture[self._wrj2] += self._wrist_turn[min(t, len(self._wrist_turn) - 1)]
            posture[self._wrj2] = np.clip(posture[self._wrj2] + self.turn_plan[hand, min(t, self.turn_plan.shape[1] - 1)],
                                          ik.low[self._wrj2], ik.high[self._wrj2])  # spread the fingers (plan 13)
            posture[[ik.forearm_tx, ik.forearm_ty]] = q[[ik.forearm_tx, ik.forearm_ty]]
            pw = np.full(ik.n, self.plan.posture_weight)
            pw[[ik.forearm_tx, ik.forearm_ty]] = self.plan.fixed_weight
            postures.append((posture, pw))
        for _ in range(self.plan.ik_iterations):
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            for hand, ik in enumerate(self.ik):
                sl = slice(5 * hand, 5 * hand + 5)
                dq = ik.step(self.model, data, targets[sl], weights[sl], *postures[hand])
                ik.apply(data.qpos, dq)
        starting = self.plan.start_steps is not None and t < self.plan.start_steps
        for hand, ik in enumerate(self.ik):
            q = ik.coordinates(data.qpos)
            self._solution[hand] = q.copy()
            boost = np.full(ik.n, 0.0 if starting else self.plan.tracking_boost)
            for finger in range(5):
                drive = drives[5 * hand + finger]
                if not np.isnan(drive):  # striking: the calibrated boost sets how fast it goes down
                    boost[ik.finger_coordinates[finger]] = drive
            actual = ik.coordinates(physics.data.qpos)
            q = q + boost * (q - actual)
            q[[ik.forearm_tx, ik.forearm_ty]] = commands[hand]
            action[ik.action_slice] = q
        t_sustain = min(t, len(self.task.targets.sustain) - 1)
        action[-1] = float(self.task.targets.sustain[t_sustain] > 0)
        return np.clip(action, self.env.action_low, self.env.action_high).astype(np.float32)
