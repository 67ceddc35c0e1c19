"""`cantabile songs`, `cantabile score-metrics` and `cantabile rollout`."""

import argparse
import json
import sys
from pathlib import Path

from cantabile_core import constants as C
from cantabile_core import metrics
from cantabile_core.cli.args import (UNTRAINED_POLICY_NAMES, UsageError, info_table, load_song, positive_number,
                                     print_metrics)



def cmd_songs(args) -> int:
    from cantabile_core import songs  # robopianist: 2 s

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
    print("\n".join(info_table(infos)))
    return 0


def cmd_score_metrics(args) -> int:
    try:
        reference = metrics.load_midi(args.reference)
        performance = metrics.load_midi(args.performance, require_notes=False)
    except metrics.MidiError as error:
        raise UsageError(str(error)) from None
    print_metrics(metrics.score_midi(reference, performance, args.tau), args.json)
    return 0


def _video_size(text: str):
    from cantabile_core import video  # numpy only, but it sets the GL backend up for MuJoCo

    try:
        return video.parse_size(text)
    except video.VideoError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def cmd_rollout(args) -> int:
    from cantabile_core import env as env_lib, evaluation, rollout  # torch and MuJoCo: 4 s

    song = load_song(args.song)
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
            env = env_lib.CantabileEnv(song, env_lib.TaskConfig(intensity=args.intensity,
                                                                fingering=rollout.task_fingering(args.fingering)),
                                       seed=args.seed)
            env.reset(seed=args.seed)
            policy = rollout.untrained_policy(args.policy, env, args.seed, args.fingering)
        except ValueError as error:
            raise UsageError(str(error)) from None
        result = rollout.rollout(env, policy, seed=args.seed)
    scores = rollout.write_rollout(result, args.out, args.tau)
    print(f"wrote {args.out}/performance.mid, reference.mid, performance.wav, reference.wav, metrics.json")
    print_metrics(scores, False)
    print(f"{'onsets':<15}{scores['executed_onsets']} executed / {scores['score_onsets']} in the score, {result.steps} steps")
    if args.video is not None:
        _write_video(args, song)
    return 0


def _write_video(args, song) -> None:
    """The same deterministic episode again, rendered at --fps with its audio (video.py)."""
    from cantabile_core import evaluation, rollout, video  # torch and MuJoCo: 4 s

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


def add_commands(sub) -> None:
    p = sub.add_parser("songs", help="list the available songs")
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.add_argument("--expressive", action="store_true", help="list the Expressive subset of PIG")
    p.add_argument("--pig-dir", type=Path, default=None, help="PIG directory (else $CANTABILE_PIG_DIR)")
    p.set_defaults(func=cmd_songs)

    p = sub.add_parser("score-metrics", help="score a performance MIDI against a reference MIDI")
    p.add_argument("--reference", type=Path, required=True)
    p.add_argument("--performance", type=Path, required=True)
    p.add_argument("--tau", type=positive_number, default=C.VELOCITY_F1_TOLERANCE, help="Velocity F1 tolerance")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_score_metrics)

    p = sub.add_parser("rollout", help="play one deterministic episode and write MIDI, WAV and metrics")
    p.add_argument("--song", required=True, help="song name (see `cantabile songs`), or a .mid, .musicxml or .mxl path")
    p.add_argument("--policy", choices=UNTRAINED_POLICY_NAMES, default="zero",
                   help="a policy that needs no training, without --checkpoint: zero, random, kinematic "
                        "(the score-driven IK pianist), or kinematic_planN (an earlier plan of it, the base "
                        "a shipped residual learnt on)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="a trained checkpoint directory: its deterministic policy, in the task it trained in")
    p.add_argument("--intensity", type=positive_number, default=C.INTENSITY_DEFAULT)
    p.add_argument("--fingering", choices=("auto", "labels", "refingered", "ot"), default="auto",
                   help="without --checkpoint: the song's labels; the labels' hands with the kinematic pianist's "
                        "fingers planned for this hand (refingered); or fingering discovered without them (ot; "
                        "labels hidden: the kinematic pianist plans it for the hand, its plans 2-3 and "
                        "trained policies assign by nearest fingertip); auto uses labels where the song has them")
    p.add_argument("--seed", type=int, default=0, help="initial state (and the random policy); 0 is what `cantabile eval` plays")
    p.add_argument("--tau", type=positive_number, default=C.VELOCITY_F1_TOLERANCE)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--video", type=Path, default=None, metavar="OUT.mp4",
                   help="also write an H.264 MP4 of the episode with its audio (offscreen CPU rendering)")
    p.add_argument("--fps", type=int, default=20, help="video frames per second (20 = one per control step)")
    p.add_argument("--size", type=_video_size, default=(640, 360), metavar="WxH", help="video frame size (default 640x360)")
    p.add_argument("--camera", default="overview",
                   help="overview (the keyboard and both hands, from beyond the keys) or a model camera: "
                        "piano/closeup, piano/left, piano/right, piano/back, piano/egocentric, piano/topdown")
    p.set_defaults(func=cmd_rollout)
