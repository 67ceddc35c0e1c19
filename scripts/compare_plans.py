"""Compares kept plans of the kinematic pianist over several intensities: the figures a new plan is judged on.

A single rollout at c = 1 moves by 0.02-0.05 Note F1 under any change of a setting (a
strike a step late, or a finger a few millimetres off, sets off the rest of the song
differently), so a plan is judged on the mean over several intensities, each its own
deterministic rollout (seed 0, no training). One line per song and fingering, a cell
per plan: Note F1, Onset F1 and Velocity F1, each the mean over the intensities. A
`--variant` is a kept plan with some settings changed (played with that plan's strike
calibration), the way a new plan is tried before it is kept. A `--checkpoint` (a residual
or a rehearsal, shipped or a training run's directory) is scored the same way on its own
song and fingering, beside the plans: how a residual is judged against its base.

    python scripts/compare_plans.py [--plans 6 7] [--variant 6:hold_to_release=2 ...]
                                    [--checkpoint DIR ...]
                                    [--songs twinkle nocturne clair_de_lune]
                                    [--intensities 0.8 0.9 1 1.1 1.2] [--fingerings labels refingered ot]
"""

import argparse
import ast
import dataclasses
import re
import sys
from pathlib import Path

import numpy as np

from cantabile_core import checkpoints, kinematic, rollout, songs
from cantabile_core.env import CantabileEnv, TaskConfig
from tune_kinematic import score  # one rollout of a plan per env (this directory)

METRICS = ("note_f1", "onset_f1", "velocity_f1")


def variant(text: str) -> kinematic.Plan:
    """'6:hold_to_release=2,hold_depth=0.03': kept plan 6 with those settings (a value may be
    a tuple: '11:miss_curves=(((0.01, 0), (0.02, 1)), ((0.02, 0), (0.03, 0.6)))')."""
    base, _, changes = text.partition(":")
    try:
        plan = kinematic.PLANS[int(base)]
        items = re.split(r",\s*(?=[a-z_]+\s*=)", changes) if changes else []  # the commas before a name=
        settings = dict(item.split("=", 1) for item in items)
        return dataclasses.replace(plan, **{k.strip(): ast.literal_eval(v.strip()) for k, v in settings.items()})
    except (KeyError, ValueError, TypeError, SyntaxError) as error:
        names = ", ".join(f.name for f in dataclasses.fields(kinematic.Plan) if f.name != "version")
        raise argparse.ArgumentTypeError(f"{text!r}: expected PLAN:SETTING=VALUE,... with PLAN one of "
                                         f"{sorted(kinematic.PLANS)} and settings among {names} ({error})")


def means(per_intensity) -> np.ndarray:
    """(Note F1, Onset F1, Velocity F1), each averaged over the rollouts' metrics."""
    return np.mean([[scores[m] or 0.0 for m in METRICS] for scores in per_intensity], axis=0)


def mean_scores(plan: kinematic.Plan, envs, fingering: str = "auto") -> np.ndarray:
    """A plan's means over the envs (one per intensity), played with `fingering` (the pianist's)."""
    return means(score(envs, plan, fingering).values())


def checkpoint_scores(directory: Path, song, intensities) -> np.ndarray:
    """A checkpoint's means: one deterministic rollout per intensity, in the env its config names."""
    runs = []
    for c in intensities:
        env, policy = rollout.build_policy(directory, song, c)
        runs.append(rollout.rollout(env, policy, seed=0).metrics(with_audio=False))
    return means(runs)


def existing_checkpoint(text: str) -> Path:
    path = Path(text)
    try:
        checkpoints.read_config(path)
    except (OSError, ValueError, checkpoints.CheckpointError) as error:
        raise argparse.ArgumentTypeError(f"{text!r} is not a checkpoint directory (config.json and "
                                         f"policy.safetensors): {error}")
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plans", type=int, nargs="+", default=sorted(kinematic.PLANS)[-2:], choices=sorted(kinematic.PLANS))
    parser.add_argument("--variant", type=variant, nargs="+", default=[], metavar="PLAN:SETTING=VALUE,...",
                        help="a kept plan with settings changed, e.g. 6:hold_to_release=2")
    parser.add_argument("--checkpoint", type=existing_checkpoint, nargs="+", default=[], metavar="DIR",
                        help="a checkpoint directory, scored on its own song and fingering")
    parser.add_argument("--songs", nargs="+", default=["twinkle", "nocturne", "clair_de_lune"])
    parser.add_argument("--intensities", type=float, nargs="+", default=[0.8, 0.9, 1.0, 1.1, 1.2])
    parser.add_argument("--fingerings", nargs="+", default=["labels"], choices=["labels", "refingered", "ot"],
                        help="the labels; the labels' hands with the fingers planned for this hand (refingered); "
                             "planned without the labels (ot)")
    args = parser.parse_args(argv)
    configs = [(d, checkpoints.read_config(d)) for d in args.checkpoint]
    names = list(dict.fromkeys(list(args.songs) + [config["song"] for _, config in configs]))
    loaded = {name: songs.load(name) for name in names}
    plans = [(f"plan {p}", kinematic.PLANS[p]) for p in args.plans] + [
        (f"variant {i + 1}", v) for i, v in enumerate(args.variant)]
    for i, v in enumerate(args.variant):
        changed = {k: x for k, x in dataclasses.asdict(v).items() if x != getattr(kinematic.PLANS[v.version], k)}
        print(f"variant {i + 1}: plan {v.version} with {changed}")
    print(f"mean over c = {', '.join(f'{c:g}' for c in args.intensities)}: Note F1 / Onset F1 / Velocity F1")
    # A checkpoint is scored on its own fingering's line, asked for or not (it is never left out); a
    # rehearsal that refingered the labels plays on the labels' line, and says so.
    fingerings = list(dict.fromkeys(list(args.fingerings) + [checkpoints.fingering_of(config) for _, config in configs]))
    for fingering in fingerings:
        for name, song in loaded.items():
            if fingering in ("labels", "refingered") and not song.has_fingering:
                continue
            envs = {c: CantabileEnv(song, TaskConfig(intensity=c, fingering=rollout.task_fingering(fingering)), seed=0)
                    for c in args.intensities}
            cells = [f"{label}: " + " / ".join(f"{x:.3f}" for x in mean_scores(plan, envs, fingering))
                     for label, plan in plans]
            cells += [f"{d}{' (refingered)' if checkpoints.rehearsed_fingering(config) == 'refingered' else ''}: "
                      + " / ".join(f"{x:.3f}" for x in checkpoint_scores(d, song, args.intensities))
                      for d, config in configs if config["song"] == name and checkpoints.fingering_of(config) == fingering]
            print(f"{name:14s} {fingering:10s} " + "   ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
