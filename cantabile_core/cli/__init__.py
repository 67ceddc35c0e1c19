"""The `cantabile` command line, one module per command group:

  score.py   songs, score-metrics, rollout
  train.py   train, eval, intensity-sweep
  sweep.py   sweep, report
  args.py    what they share: UsageError, argument types, song loading, printing

Building the parser imports nothing heavy, so `cantabile --help` and `cantabile
score-metrics` answer in well under a second. A command imports the machinery it runs on
(robopianist for songs: 2 s; torch and MuJoCo for rollouts and training: 4 s) when it
runs, inside its function, each such import marked with its cost.
"""

import argparse
import sys
from typing import List, Optional

from cantabile_core.cli import score, sweep, train
from cantabile_core.cli.args import EXIT_BAD_INPUT, UsageError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cantabile", description="Dynamics-aware robotic piano performance.")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (score, train, sweep):
        group.add_commands(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UsageError as error:
        print(f"cantabile: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
