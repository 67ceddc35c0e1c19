"""The `cantabile` command line: songs, score-metrics, rollout (and the trainer's commands)."""

import argparse
import json
import sys
from pathlib import Path
from typing import List, Optional

from cantabile_core import constants as C

EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """Bad input from the user: printed without a traceback, exit code 2."""


def _positive(text: str) -> float:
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


def _load_song(name: str):
    from cantabile_core import songs

    try:
        song = songs.load(name)
    except songs.SongError as error:
        raise UsageError(str(error)) from None
    if Path(name).is_file():  # an imported score: show what was read, as `cantabile songs` would
        print("\n".join(_info_table([song.info()])), file=sys.stderr)
    return song


def _info_table(infos) -> List[str]:
    lines = [f"{'name':<26}{'duration_s':>11}{'notes':>7}{'vel_mean':>10}{'vel_std':>9}  {'fingering':<10}source"]
    for i in infos:
        lines.append(
            f"{i.name:<26}{i.duration_s:>11.2f}{i.notes:>7}{i.velocity_mean:>10.1f}{i.velocity_std:>9.1f}  "
            f"{'yes' if i.has_fingering else 'no':<10}{i.source}"
        )
    return lines


def cmd_songs(args) -> int:
    from cantabile_core import songs

    if args.expressive:
        infos = [s.info() for s in songs.expressive_songs(args.pig_dir)]
        if not infos and not args.json:
            print(
                "no PIG songs found: point --pig-dir (or $CANTABILE_PIG_DIR) at a preprocessed "
                "PIG directory (robopianist preprocess output) or the raw data set"
            )
    else:
        infos = [songs.load(name).info() for name in songs.available()]
    if args.json:
        print(json.dumps([i.to_dict() for i in infos], indent=2))
        return 0
    print("\n".join(_info_table(infos)))
    return 0


def _print_metrics(scores: dict, as_json: bool) -> None:
    from cantabile_core.metrics import METRIC_KEYS

    if as_json:
        print(json.dumps({k: scores[k] for k in METRIC_KEYS}))
        return
    for key in METRIC_KEYS:
        value = scores[key]
        print(f"{key:<15}{'n/a (nothing matched)' if value is None else f'{value:.4f}'}")


def cmd_score_metrics(args) -> int:
    from cantabile_core import metrics

    try:
        reference = metrics.load_midi(args.reference)
        performance = metrics.load_midi(args.performance, require_notes=False)
    except metrics.MidiError as error:
        raise UsageError(str(error)) from None
    _print_metrics(metrics.score_midi(reference, performance, args.tau), args.json)
    return 0


def _video_size(text: str):
    from cantabile_core import video

    try:
        return video.parse_size(text)
    except video.VideoError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def cmd_rollout(args) -> int:
    from cantabile_core import env as env_lib, evaluation, rollout

    song = _load_song(args.song)
    if args.checkpoint is not None:
        # The policy plays in the task it trained in (fingering mode included), on one
        # thread: the same rollout `cantabile eval` scores.
        try:
            result, _ = evaluation.checkpoint_rollout(song, evaluation.load(args.checkpoint), args.intensity, args.seed)
        except evaluation.EvalError as error:
            raise UsageError(str(error)) from None
    else:
        if not song.has_fingering:
            print(f"note: {song.name} carries no fingering labels; the label-based fingering reward is disabled for it "
                  "and fingering is discovered by optimal transport instead", file=sys.stderr)
        try:
            env = env_lib.CantabileEnv(song, env_lib.TaskConfig(intensity=args.intensity, fingering=args.fingering),
                                       seed=args.seed)
        except ValueError as error:
            raise UsageError(str(error)) from None
        policy = rollout.untrained_policy(args.policy, env, args.seed)
        result = rollout.rollout(env, policy, seed=args.seed)
    scores = rollout.write_rollout(result, args.out, args.tau)
    print(f"wrote {args.out}/performance.mid, reference.mid, performance.wav, reference.wav, metrics.json")
    _print_metrics(scores, False)
    print(f"{'onsets':<15}{scores['executed_onsets']} executed / {scores['score_onsets']} in the score, {result.steps} steps")
    if args.video is not None:
        _write_video(args, song)
    return 0


def _write_video(args, song) -> None:
    """The same deterministic episode again, rendered at --fps with its audio (video.py)."""
    from cantabile_core import evaluation, rollout, video

    source = args.checkpoint if args.checkpoint is not None else args.policy
    env, policy = rollout.build_policy(source, song, args.intensity, args.seed,
                                       args.fingering if args.checkpoint is None else "auto")
    try:
        with evaluation._one_thread():
            written = video.performance_video(env, policy, args.video, args.fps, args.size, args.camera,
                                              progress=sys.stderr.isatty())
    except video.VideoError as error:
        raise UsageError(str(error)) from None
    print(f"wrote {written['path']}: {written['frames']} frames at {written['fps']} fps "
          f"({written['video_s']:.2f} s) with {written['audio_s']:.2f} s of audio")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cantabile", description="Dynamics-aware robotic piano performance.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("songs", help="list the available songs")
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.add_argument("--expressive", action="store_true", help="list the Expressive subset of PIG")
    p.add_argument("--pig-dir", type=Path, default=None, help="PIG directory (else $CANTABILE_PIG_DIR)")
    p.set_defaults(func=cmd_songs)

    p = sub.add_parser("score-metrics", help="score a performance MIDI against a reference MIDI")
    p.add_argument("--reference", type=Path, required=True)
    p.add_argument("--performance", type=Path, required=True)
    p.add_argument("--tau", type=_positive, default=C.VELOCITY_F1_TOLERANCE, help="Velocity F1 tolerance")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_score_metrics)

    p = sub.add_parser("rollout", help="play one deterministic episode and write MIDI, WAV and metrics")
    p.add_argument("--song", required=True, help="song name (see `cantabile songs`), or a .mid, .musicxml or .mxl path")
    p.add_argument("--policy", choices=("zero", "random", "kinematic"), default="zero",
                   help="a policy that needs no training, without --checkpoint: zero, random, or kinematic "
                        "(the score-driven IK pianist)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="a trained checkpoint directory: its deterministic policy, in the task it trained in")
    p.add_argument("--intensity", type=_positive, default=C.INTENSITY_DEFAULT)
    p.add_argument("--fingering", choices=("auto", "labels", "ot"), default="auto",
                   help="without --checkpoint: the song's labels, or fingering discovered by assignment (ot; "
                        "labels hidden); auto uses labels where the song has them")
    p.add_argument("--seed", type=int, default=0, help="initial state (and the random policy); 0 is what `cantabile eval` plays")
    p.add_argument("--tau", type=_positive, default=C.VELOCITY_F1_TOLERANCE)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--video", type=Path, default=None, metavar="OUT.mp4",
                   help="also write an H.264 MP4 of the episode with its audio (offscreen CPU rendering)")
    p.add_argument("--fps", type=int, default=20, help="video frames per second (20 = one per control step)")
    p.add_argument("--size", type=_video_size, default=(640, 360), metavar="WxH", help="video frame size (default 640x360)")
    p.add_argument("--camera", default="overview",
                   help="overview (the keyboard and both hands, from beyond the keys) or a model camera: "
                        "piano/closeup, piano/left, piano/right, piano/back, piano/egocentric, piano/topdown")
    p.set_defaults(func=cmd_rollout)

    from cantabile_core import sweep_cli, train_cli

    train_cli.add_commands(sub)
    sweep_cli.add_commands(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as error:
        print(f"cantabile: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    # Run the imported module's main, so its exception classes are the ones raised.
    from cantabile_core import cli as _cli

    sys.exit(_cli.main())
