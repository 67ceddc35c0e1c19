"""Random search over the kinematic pianist's gains and margins, scored on the bundled songs.

Each trial sets some of `cantabile_core.kinematic`'s constants, plays every bundled song
once (no training, seed 0) and scores mean(Note F1 + 0.5 Onset F1) over the songs. Most
trials perturb one to three constants of the best trial so far, the rest perturb the
current defaults. One JSON line per trial goes to --out; the best is printed at the end.
The defaults in kinematic.py were chosen this way (then `scripts/calibrate_strike.py`
was run on them, since the strike calibration depends on them).

    python scripts/tune_kinematic.py --trials 40 --seed 0 --out tune.jsonl
"""

import argparse
import json
import random
import sys
import time
from pathlib import Path

import numpy as np

from cantabile_core import kinematic, rollout, songs

SPACE = {
    "SLIDE_OVERSHOOT": [0.02, 0.05, 0.1],
    "TRAVEL_STEPS": [4, 6, 8, 10],
    "ARRIVE_EARLY": [0, 1, 2],
    "FOREARM_TY": [0.0, 0.01, 0.02, 0.03],
    "FOREARM_TY_THUMB": [0.02, 0.03, 0.035, 0.045],
    "THUMB_PRESS_X": [0.05, 0.06, 0.07],
    "THUMB_TUCK": [0.03, 0.04, 0.055],
    "TRACKING_BOOST": [1.0, 1.5, 2.0, 2.5],
    "HOVER_HEIGHT": [0.01, 0.015, 0.02, 0.025],
    "STRIKE_DEPTH": [0.015, 0.025, 0.035],
    "HOLD_DEPTH": [0.01, 0.02, 0.03],
    "RELEASE_LEAD": [0, 1],
    "HOLD_REACH": [0.02, 0.03, 0.05],
    "WHITE_PRESS_X": [0.02, 0.035, 0.045],
    "NEAR_STEPS": [4, 12],
    "POSTURE_WEIGHT": [0.01, 0.03, 0.1],
    "IK_ITERATIONS": [2, 3, 5],
}


def score(envs) -> dict:
    out = {}
    for name, env in envs.items():
        env.reset()
        m = rollout.rollout(env, kinematic.KinematicPianist(env)).metrics(with_audio=False)
        out[name] = {"note_f1": m["note_f1"], "onset_f1": m["onset_f1"], "velocity_f1": m["velocity_f1"]}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    defaults = {name: getattr(kinematic, name) for name in SPACE}
    envs = {name: rollout.build_policy("zero", songs.load(name))[0] for name in songs.BUNDLED}
    best = None
    for trial in range(args.trials):
        config = dict(defaults)
        if trial > 0:
            if best is not None and rng.random() < 0.7:
                config = dict(best[1])
            for name in rng.sample(list(SPACE), rng.choice([1, 2, 3])):
                config[name] = rng.choice(SPACE[name])
        for name, value in config.items():
            setattr(kinematic, name, value)
        started = time.time()
        scores = score(envs)
        total = float(np.mean([s["note_f1"] + 0.5 * s["onset_f1"] for s in scores.values()]))
        if best is None or total > best[0]:
            best = (total, config)
        with open(args.out, "a") as f:
            f.write(json.dumps({"trial": trial, "score": total, "scores": scores, "config": config,
                                "seconds": round(time.time() - started, 1)}) + "\n")
        print(f"trial {trial}: score {total:.3f}", flush=True)
    print("best:", json.dumps({"score": best[0], "config": best[1]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
