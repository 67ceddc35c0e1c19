"""Measures how hard each finger strikes for each strike height and drive, in the simulator.

For every finger (right thumb..little, left thumb..little) and every (height, drive) in
a grid, a two-note song is played by the kinematic pianist: an anchor note at the start (so the
song's trimmed start leaves the measured note a second of lead-in) and the measured
note, a white key under that finger's place on the hand. The sensed MIDI velocity
(Eq. 2) and the step the key crossed its threshold, relative to the written onset, are
recorded. A plan with soft strikes (`Plan.soft_depths`, plan 5) is also measured resting
on the key (height 0, drive 1) at each of its shallower depths. The result is written to
the plan's calibration file (`kinematic.calibration_path`: cantabile_core/data/
strike_calibration.json for plans 2-4, strike_calibration_<N>.json for plan N from 5 to 7, plan 7's for plans 8 to 12), which
`kinematic.StrikeCalibration` inverts to choose a strike for a commanded velocity.

    python scripts/calibrate_strike.py [--plan 6] [--heights 0 0.005 ...] [--drives 0.5 1 ...] [--out PATH]
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from note_seq.protobuf import music_pb2
from robopianist.music import midi_file

from cantabile_core import kinematic, songs
from cantabile_core.env import CantabileEnv, TaskConfig
from cantabile_core.files import atomic_write_bytes

# m above the key top the finger waits at. In the shipped calibration (drive 1, the
# fingers other than the thumbs): resting on the key (0) sounds velocity 29-38, from 1 cm
# 29-54, from 3 cm 60-81, from 5 cm 77-97. The thumbs reach only 3-22 at any height.
HEIGHTS = (0.0, 0.002, 0.004, 0.007, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05)
# Drives below 1 sound softer on the probe but land a step late in real passages, where
# the finger is still moving when the strike begins (nocturne's onset F1 0.338 with them
# in the calibration, 0.400 without), so the grid starts at 1.
DRIVES = (1.0, 2.0, 4.0)
MEASURED_AT_S = 1.5  # s after the anchor note: the hand has settled over the key
NOTE_S = 0.4  # s held


def probe_song(finger: int, pitch: int, velocity: int = 64) -> songs.Song:
    seq = music_pb2.NoteSequence()
    anchor_finger, anchor_pitch = (9, 24) if finger < 5 else (4, 105)  # far away, the other hand
    seq.notes.add(pitch=anchor_pitch, start_time=0.0, end_time=0.2, velocity=velocity, part=anchor_finger)
    seq.notes.add(pitch=pitch, start_time=MEASURED_AT_S, end_time=MEASURED_AT_S + NOTE_S, velocity=velocity, part=finger)
    seq.total_time = MEASURED_AT_S + NOTE_S
    return songs.Song(f"probe-f{finger}-p{pitch}", midi_file.MidiFile(seq=seq), "calibration probe")


def rest_pitch(env: CantabileEnv, finger: int) -> int:
    """The white key nearest the finger's rest place along the keyboard."""
    physics = env.physics
    hands = (env.task.right_hand, env.task.left_hand)
    tip = physics.bind(hands[finger // 5].fingertip_sites[finger % 5]).xpos
    best, best_d = None, np.inf
    for key in range(88):
        geom = physics.bind(env.task.piano.keys[key].geom[0])
        if geom.size[0] < 0.06:
            continue  # black
        d = abs(float(geom.xpos[1]) - float(tip[1]))
        if d < best_d:
            best, best_d = key, d
    return best + 21


def one_strike(height: float, drive: float, depth: float = np.nan) -> kinematic.StrikeCalibration:
    """A calibration that strikes every note the same way: the strike under measurement."""
    return kinematic.StrikeCalibration([np.array([1.0])] * 10, [np.array([height])] * 10, [np.array([drive])] * 10,
                                       [np.array([depth])] * 10)


class Probe:
    """One finger's probe song, its environment and a pianist, reused for every strike."""

    def __init__(self, finger: int, pitch: int, plan: kinematic.Plan):
        self.env = CantabileEnv(probe_song(finger, pitch), TaskConfig(fingering="labels"))
        self.env.reset()
        self.pianist = kinematic.KinematicPianist(self.env, calibration=one_strike(0.0, 1.0), plan=plan)
        self.key = pitch - 21
        self.stroke = [s for s in self.pianist.strokes if s.key == self.key][0]

    def measure(self, height: float, drive: float, depth: float = np.nan):
        """(velocity, onset offset in steps) of one strike, or (0, None) if the key never sounded."""
        self.pianist.calibration = one_strike(height, drive, depth)
        self.pianist.forget_strikes()
        observation = self.env.reset()
        while True:
            result = self.env.step(self.pianist(observation))
            observation = result.observation
            if result.terminated or result.truncated:
                break
        for step, k, velocity, _ in self.env.task.performance.onsets:
            if k == self.key and step >= self.stroke.onset - 3:
                return velocity, step - self.stroke.onset
        return 0, None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--heights", type=float, nargs="+", default=list(HEIGHTS))
    parser.add_argument("--drives", type=float, nargs="+", default=list(DRIVES))
    parser.add_argument("--fingers", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--plan", type=int, default=kinematic.PLAN.version, choices=sorted(kinematic.PLANS),
                        help="the controller plan to measure (default: the current one)")
    parser.add_argument("--out", type=Path, help="default: the plan's calibration file")
    args = parser.parse_args(argv)
    plan = kinematic.PLANS[args.plan]
    out = args.out or kinematic.calibration_path(plan)
    # (height, drive, depth): the grid, then the soft strikes from resting on the key
    strikes = [(float(h), float(d), plan.strike_depth if plan.soft_depths else None)
               for h in sorted(args.heights) for d in sorted(args.drives)]
    strikes += [(0.0, 1.0, depth) for depth in (plan.soft_depths or ())]
    env = CantabileEnv(probe_song(0, 60), TaskConfig(fingering="labels"))
    env.reset()
    rows = []
    started = time.time()
    for finger in args.fingers:
        pitch = rest_pitch(env, finger)
        probe = Probe(finger, pitch, plan)
        for height, drive, depth in strikes:
            velocity, offset = probe.measure(height, drive, np.nan if depth is None else depth)
            row = {"finger": finger, "pitch": pitch, "height": height, "drive": drive}
            if depth is not None:
                row["depth"] = depth
            rows.append({**row, "velocity": int(velocity), "offset": offset})
            print(f"finger {finger} pitch {pitch} height {height:.3f} drive {drive:.2f}"
                  + (f" depth {depth:.4f}" if depth is not None else "")
                  + f": velocity {velocity:3d} onset offset {offset}", flush=True)
    kinematic.StrikeCalibration.from_measurements(rows)  # refuses a calibration a finger cannot use
    data = {
        "about": "one strike per row, played by the kinematic pianist on a two-note probe song; "
                 "offset is the sensed onset's step minus the written one; written by scripts/calibrate_strike.py",
        "measurements": rows,
    }
    atomic_write_bytes(out, (json.dumps(data, indent=0) + "\n").encode())
    print(f"wrote {out} in {time.time() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
