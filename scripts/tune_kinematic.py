"""Random search over the kinematic pianist's gains and margins, scored on the bundled songs.

Each trial changes some settings of the current plan (`cantabile_core.kinematic.PLAN`), plays every bundled song
once (no training, seed 0) and scores mean(Note F1 + 0.5 Onset F1) over the songs. Most
trials perturb one to three settings of the best trial so far, the rest perturb the
current plan. One JSON line per trial goes to --out; the best is printed at the end.
Plan 2's gains and margins were chosen this way (then `scripts/calibrate_strike.py`
was run on them, since the strike calibration depends on them). A plan chosen this way
is added to `kinematic.PLANS` under the next version, never written over a kept one.

    python scripts/tune_kinematic.py --trials 40 --seed 0 --out tune.jsonl
"""

import argparse
import dataclasses
import json
import random
import sys
import time
from pathlib import Path

import numpy as np

from cantabile_core import kinematic, rollout, songs

SPACE = {
    "slide_overshoot": [0.05, 0.1, 0.2, 0.3, 0.4],
    "lift_before_slide": [0.01, 0.015, 0.025],
    "slide_clearance": [-0.01, -0.005, 0.0],
    "strike_align": [0.008, 0.01, 0.0125, 0.015],
    "settle_steps": [2, 3, 4],
    "travel_steps": [4, 6, 8, 10],
    "arrive_early": [0, 1, 2],
    "forearm_ty": [0.0, 0.01, 0.02, 0.03],
    "forearm_ty_thumb": [0.02, 0.03, 0.035, 0.045],
    "thumb_press_x": [0.05, 0.06, 0.07],
    "thumb_tuck": [0.03, 0.04, 0.055],
    "tracking_boost": [1.0, 1.5, 2.0, 2.5],
    "hover_height": [0.01, 0.015, 0.02, 0.025],
    "strike_depth": [0.015, 0.025, 0.035],
    "hold_depth": [0.01, 0.02, 0.03],
    "release_lead": [0, 1],
    "hold_reach": [0.02, 0.03, 0.05],
    "white_press_x": [0.02, 0.035, 0.045],
    "near_steps": [4, 12],
    "posture_weight": [0.01, 0.03, 0.1],
    "ik_iterations": [2, 3, 5],
}


def score(envs, plan: kinematic.Plan, fingering: str = "auto") -> dict:
    out = {}
    for name, env in envs.items():
        env.reset()
        m = rollout.rollout(env, kinematic.KinematicPianist(env, plan=plan, fingering=fingering)).metrics(with_audio=False)
        out[name] = {"note_f1": m["note_f1"], "onset_f1": m["onset_f1"], "velocity_f1": m["velocity_f1"]}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    defaults = {name: getattr(kinematic.PLAN, name) for name in SPACE}
    envs = {name: rollout.build_policy("zero", songs.load(name))[0] for name in songs.BUNDLED}
    best = None
    for trial in range(args.trials):
        config = dict(defaults)
        if trial > 0:
            if best is not None and rng.random() < 0.7:
                config = dict(best[1])
            for name in rng.sample(list(SPACE), rng.choice([1, 2, 3])):
                config[name] = rng.choice(SPACE[name])
        started = time.time()
        scores = score(envs, dataclasses.replace(kinematic.PLAN, **config))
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
