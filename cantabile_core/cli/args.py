"""What every command shares: bad-input errors, argument types, song loading, printing."""

import argparse
import json
import sys
from pathlib import Path
from typing import List

from cantabile_core.metrics import METRIC_KEYS

EXIT_BAD_INPUT = 2
# rollout.UNTRAINED_POLICIES' names, without importing the simulator for --help (a test checks they agree)
UNTRAINED_POLICY_NAMES = ("zero", "random", "kinematic", "kinematic_plan2", "kinematic_plan3", "kinematic_plan4",
                          "kinematic_plan5", "kinematic_plan6", "kinematic_plan7", "kinematic_plan8",
                          "kinematic_plan9", "kinematic_plan10", "kinematic_plan11", "kinematic_plan12")


class UsageError(Exception):
    """Bad input from the user: printed without a traceback, exit code 2."""


def positive_number(text: str) -> float:
    """argparse type: a number above 0 (an intensity, a tolerance)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def positive_int(text: str) -> int:
    """argparse type: a whole number of at least 1 (a count of runs, workers, jobs)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def load_song(name: str):
    """The song `name` (a bundled name or a score's path), or a UsageError naming what is valid."""
    from cantabile_core import songs  # robopianist: 2 s (see the package docstring)

    try:
        song = songs.load(name)
    except songs.SongError as error:
        raise UsageError(str(error)) from None
    if Path(name).is_file():  # an imported score: show what was read, as `cantabile songs` would
        print("\n".join(info_table([song.info()])), file=sys.stderr)
    return song


def info_table(infos) -> List[str]:
    lines = [f"{'name':<26}{'duration_s':>11}{'notes':>7}{'vel_mean':>10}{'vel_std':>9}  {'fingering':<10}source"]
    for i in infos:
        lines.append(
            f"{i.name:<26}{i.duration_s:>11.2f}{i.notes:>7}{i.velocity_mean:>10.1f}{i.velocity_std:>9.1f}  "
            f"{'yes' if i.has_fingering else 'no':<10}{i.source}"
        )
    return lines


def print_metrics(scores: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps({k: scores[k] for k in METRIC_KEYS}))
        return
    for key in METRIC_KEYS:
        value = scores[key]
        print(f"{key:<15}{'n/a (nothing matched)' if value is None else f'{value:.4f}'}")
