"""Where the kinematic pianist loses its notes: one rollout per song, every failure counted by cause.

For each written note (stroke) it reports whether the key sounded in the written step,
within two steps of it, or not at all, and for the misses the likeliest cause, judged at
the written onset:

* `thumb on black key`: the fingering gives a black key to a thumb (this hand's thumb
  reaches below a key top only near the white keys' front);
* `hand not in place`: the hand's slide (forearm_tx) is more than 1 cm from its plan;
* `fingertip off key`: the hand is in place but the fingertip is more than 8 mm across the
  keys from its key;
* `other`: in place and over the key, and still not sounded in time (depth, speed).

Then Note F1's losses in frames (steps x keys): the frames of the notes the fingering
leaves out, each played note's frames its key was not down, by where in the note (never
down, and of those a thumb's on a black key; late; an early release; let go in between),
and the frames a key was down that no note asks for. Then every sounded onset that matches no written one, by cause: a re-strike of a key
while it is held (split into keys that crept back over the threshold, sensed at velocity
5 or less, and keys struck again), a key struck by a finger that is striking or holding
its own (a neighbour hit), or by a finger at rest. Then how loud the strokes sounded in their step
are against their written velocity, white keys and black keys apart (the strike calibration
probes white keys), and the thumbs' strokes and the other fingers' apart (a thumb strikes
at most velocity 28 on the calibration's probe, `scripts/thumb_strike.py`). Last, the steps in which the two forearms are
in contact (MuJoCo contact distance below zero), which stops a hand short of its place,
and how often a stroke sounds with its key within 1.5 cm across the keys of its finger's
planned place on the hand and beyond it (the reach the planned fingering assumes).

    python scripts/diagnose_kinematic.py [--songs twinkle nocturne clair_de_lune] [--fingering auto|labels|refingered|ot] [--plan N]
    python scripts/diagnose_kinematic.py --songs nocturne --checkpoint checkpoints/nocturne/kinematic_rehearsed [--intensity 1.5]
"""

import argparse
import collections
import sys
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from cantabile_core import kinematic, rollout, songs

PLACE_TOLERANCE = 0.01  # m
TIP_TOLERANCE = 0.008  # m, a third of a white key's width
REACH = kinematic.PLAN.finger_reach  # m: the planned fingering's reach, whose hit rates the report gives
# A re-strike this soft (|omega| under 0.9 rad/s) is a held key that rose just past the
# pressed threshold (0.5 deg from the bottom) and sank back: the finger holding it pushes
# with about the key spring's force at the bottom, not a new strike.
CREEP_VELOCITY = 5
FRAME_CAUSES = ("a note the fingering left out", "a note never down", "before it went down (late)",
                "after it came up (early release)", "in between (let go and struck again)",
                "unwritten (a key down that no note asks for)")
THUMB_ON_BLACK = "  of the notes never down, a thumb's on a black key"


def thumb_on_black(stroke, key_is_black: np.ndarray) -> bool:
    """Whether the stroke gives a black key to a thumb (which this hand's thumb never sounds)."""
    return stroke.finger % 5 == 0 and bool(key_is_black[stroke.key])


def diagnose(name: str, fingering: str = "auto", plan: Optional[kinematic.Plan] = None,
             checkpoint: Optional[Path] = None, intensity: float = 1.0) -> Dict[str, object]:
    """One rollout at `intensity` of the kinematic pianist on `plan`, or of the rehearsal in `checkpoint`."""
    env, pianist = rollout.build_policy("zero" if checkpoint is None else checkpoint, songs.load(name), intensity)
    env.reset()
    if checkpoint is None:
        pianist = kinematic.KinematicPianist(env, fingering=fingering, plan=plan)
    elif not isinstance(pianist, kinematic.KinematicPianist):
        raise SystemExit(f"{checkpoint} is not a rehearsal of the kinematic pianist: only those are diagnosed")
    model = env.physics.model
    forearms = {model.body("rh_shadow_hand/rh_forearm").id, model.body("lh_shadow_hand/lh_forearm").id}
    tips, slides, contact = [], [], []

    def on_step(env, result):
        physics = env.physics
        tips.append(np.concatenate([physics.bind(h.fingertip_sites).xpos
                                    for h in (env.task.right_hand, env.task.left_hand)]).copy())
        slides.append([ik.coordinates(physics.data.qpos)[ik.forearm_tx] for ik in pianist.ik])
        data = physics.data
        contact.append(any({model.geom_bodyid[data.contact[i].geom1], model.geom_bodyid[data.contact[i].geom2]} == forearms
                           and data.contact[i].dist < 0 for i in range(data.ncon)))

    result = rollout.rollout(env, pianist, on_step=on_step)
    metrics = result.metrics(with_audio=False)
    tips, slides = np.array(tips), np.array(slides)
    sounded = [(step, key, velocity) for step, key, velocity, _ in env.task.performance.onsets]
    by_key = collections.defaultdict(list)
    for step, key, _ in sounded:
        by_key[key].append(step)

    loudness = {False: [], True: []}  # black? -> (realised, written) of the strokes sounded in their step
    thumbs = {False: [], True: []}  # a thumb's? -> the same
    in_step = {(step, key): velocity for step, key, velocity in sounded}
    for stroke in pianist.strokes:
        if (stroke.onset, stroke.key) in in_step:
            pair = (in_step[stroke.onset, stroke.key], stroke.velocity)
            loudness[bool(pianist.key_is_black[stroke.key])].append(pair)
            thumbs[stroke.finger % 5 == 0].append(pair)
    notes = collections.Counter()
    matched = set()
    reach = collections.Counter()  # (within REACH of the finger's place?, sounded within 2 steps?)
    distances = []  # per stroke (thumbs on black keys aside): (finger, distance m, sounded within 2 steps?, share of its frames down)
    for stroke in pianist.strokes:
        offsets = [step - stroke.onset for step in by_key[stroke.key]]
        offset = min(offsets, key=abs, default=None)
        t = min(stroke.onset, len(tips) - 1)
        hand = stroke.finger // 5
        if offset == 0:
            outcome = "on time"
        elif offset is not None and abs(offset) <= 2:
            outcome = "within 2 steps"
        else:
            outcome = "missed"
        if offset is not None and abs(offset) <= 2:
            matched.add((stroke.onset + offset, stroke.key))
        if not thumb_on_black(stroke, pianist.key_is_black):
            distance = abs(float(pianist.key_points[stroke.key, 1] - pianist.finger_place(stroke.finger, stroke.onset)))
            near = offset is not None and abs(offset) <= 2  # sounded within 2 steps
            reach[(distance <= REACH, near)] += 1
            down = result.key_states[stroke.onset : stroke.release, stroke.key]
            distances.append((stroke.finger, distance, near, float(down.mean()) if len(down) else 0.0))
        if outcome == "on time":
            notes[(outcome, "")] += 1
            continue
        point = pianist.press_point(stroke.finger, stroke.key)
        if thumb_on_black(stroke, pianist.key_is_black):
            cause = "thumb on black key"
        elif abs(slides[t, hand] - pianist.forearm_plan[hand, t, 0]) > PLACE_TOLERANCE:
            cause = "hand not in place"
        elif abs(tips[t, stroke.finger, 1] - point[1]) > TIP_TOLERANCE:
            cause = "fingertip off key"
        else:
            cause = "other"
        notes[(outcome, cause)] += 1

    extra = collections.Counter()
    for step, key, velocity in sounded:
        if (step, key) in matched:
            continue
        if any(s.key == key and s.onset < step < s.release + 2 for s in pianist.strokes):
            creep = velocity <= CREEP_VELOCITY
            extra["re-strike while held: the key crept back over the threshold" if creep else
                  "re-strike while held: struck again"] += 1
            continue
        finger = int(np.argmin(np.abs(tips[min(step, len(tips) - 1), :, 1] - pianist.key_points[key, 1])))
        busy = any(s.finger == finger and s.onset - 3 <= step <= s.release for s in pianist.strokes)
        extra["neighbour of a striking or holding finger" if busy else "a resting finger"] += 1
    return {"song": name, "fingering": pianist.fingering_mode, "metrics": metrics, "notes": notes,
            "extra": extra, "loudness": loudness, "loudness_thumbs": thumbs, "intensity": intensity,
            "frames": lost_frames(pianist.strokes, env.task.targets.active, result.key_states, pianist.key_is_black),
            "contact_steps": int(np.sum(contact)), "steps": len(contact),
            "strokes": len(pianist.strokes), "reach": reach, "distances": distances, "written": len(kinematic.note_runs(env.task.targets.active))}


def lost_frames(strokes, written: np.ndarray, down: np.ndarray,
                key_is_black: Optional[np.ndarray] = None) -> collections.Counter:
    """Note F1's losses, in frames (steps x keys): the written frames no stroke plays (the
    notes the fingering leaves out), each stroke's written frames its key was not down, by
    where in the note (a note never down, before it first went down, after it last came
    up, in between), and the frames a key was down that no note asks for. With
    `key_is_black`, also the frames of the notes never down that a thumb was given on a
    black key (`THUMB_ON_BLACK`, a part of those never down)."""
    written, down = np.asarray(written[: len(down)], bool), np.asarray(down, bool)
    lost = collections.Counter({"written": int(written.sum()), "down": int((written & down).sum()),
                                **{cause: 0 for cause in FRAME_CAUSES}, THUMB_ON_BLACK: 0})
    played = np.zeros_like(written)
    for s in strokes:
        played[s.onset : s.release, s.key] = True
        held = down[s.onset : s.release, s.key]
        if not held.any():
            lost[FRAME_CAUSES[1]] += len(held)
            if key_is_black is not None and thumb_on_black(s, key_is_black):
                lost[THUMB_ON_BLACK] += len(held)
            continue
        first, last = int(np.argmax(held)), len(held) - int(np.argmax(held[::-1]))
        lost[FRAME_CAUSES[2]] += first
        lost[FRAME_CAUSES[3]] += len(held) - last
        lost[FRAME_CAUSES[4]] += int((~held[first:last]).sum())
    lost[FRAME_CAUSES[0]] = int((written & ~played).sum())
    lost[FRAME_CAUSES[5]] = int((down & ~written).sum())
    return lost


def report(d: Dict[str, object]) -> str:
    m = d["metrics"]
    lines = [f"## {d['song']} (fingering {d['fingering']}): Note F1 {m['note_f1']:.3f}, Onset F1 {m['onset_f1']:.3f}, "
             f"Velocity F1 {m['velocity_f1']:.3f}",
             f"written notes {d['written']}, {d['written'] - d['strokes']} of them left out by the fingering; "
             f"the {d['strokes']} played:"]
    for (outcome, cause), n in sorted(d["notes"].items()):
        lines.append(f"  {outcome:15s} {cause:20s} {n}")
    lines.append(f"sounded onsets matching no written note {sum(d['extra'].values())} (of {m['executed_onsets']}):")
    for cause, n in d["extra"].most_common():
        lines.append(f"  {cause:62s} {n}")
    frames = d["frames"]
    lines.append(f"frames (steps x keys) written {frames['written']}, down {frames['down']}; lost:")
    for cause in FRAME_CAUSES:
        lines.append(f"  {cause:62s} {frames[cause]}")
        if cause == FRAME_CAUSES[1]:
            lines.append(f"  {THUMB_ON_BLACK:62s} {frames[THUMB_ON_BLACK]}")
    parts = []
    for split, key, name in ((d["loudness"], False, "white keys"), (d["loudness"], True, "black keys"),
                             (d["loudness_thumbs"], True, "thumbs"), (d["loudness_thumbs"], False, "other fingers")):
        pairs = np.array(split[key]).reshape(-1, 2)
        parts.append(f"{name} {pairs[:, 0].mean() / pairs[:, 1].mean():.3f} ({len(pairs)} strokes)" if len(pairs)
                     else f"{name} none")
    lines.append(f"mean realised over written velocity of the strokes sounded in their step, at c = {d['intensity']:g}: "
                 + ", ".join(parts))
    lines.append(f"forearms in contact in {d['contact_steps']} of {d['steps']} steps")
    lines.append(reach_line(d["reach"]))
    return "\n".join(lines)


def reach_line(reach: collections.Counter) -> str:
    """How often a stroke sounds (within 2 steps) with its key within REACH across the keys
    of its finger's planned place on the hand, and beyond (thumbs on black keys aside)."""
    parts = []
    for within, name in ((True, f"within {REACH * 100:.1f} cm"), (False, "beyond")):
        n = reach[(within, True)] + reach[(within, False)]
        parts.append(f"{name}: {reach[(within, True)]} of {n} sounded" + (f" ({reach[(within, True)] / n:.0%})" if n else ""))
    return "strokes whose key lies, across the keys, from their finger's place on the hand " + "; ".join(parts)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--songs", nargs="+", default=list(songs.BUNDLED))
    parser.add_argument("--fingering", default="auto", choices=kinematic.FINGERINGS)
    parser.add_argument("--plan", type=int, default=kinematic.PLAN.version, choices=sorted(kinematic.PLANS),
                        help="the controller plan to diagnose (default: the current one)")
    parser.add_argument("--intensity", type=float, default=1.0, help="the intensity command c it plays at (default 1)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="diagnose this rehearsal (checkpoints/SONG/kinematic_rehearsed) instead; one song only")
    args = parser.parse_args(argv)
    if args.checkpoint is not None and len(args.songs) != 1:
        parser.error("--checkpoint diagnoses one song: give --songs with the rehearsal's song")
    total = collections.Counter()
    for name in args.songs:
        d = diagnose(name, args.fingering, kinematic.PLANS[args.plan], args.checkpoint, args.intensity)
        total += d["reach"]
        print(report(d), flush=True)
    if len(args.songs) > 1:
        print(f"## all {len(args.songs)} songs\n{reach_line(total)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
