"""`cantabile train`, `cantabile rehearse`, `cantabile eval` and `cantabile intensity-sweep`."""

import dataclasses
import json
from pathlib import Path

from cantabile_core import constants as C
from cantabile_core.cli.args import UNTRAINED_POLICY_NAMES, UsageError, load_song, positive_int, positive_number
from cantabile_core.protocols import METHODS, PROTOCOLS


def add_commands(sub) -> None:
    p = sub.add_parser("train", help="train a policy (resumes DIR if it holds an unfinished run)")
    p.add_argument("--song", required=True)
    p.add_argument("--method", required=True, choices=METHODS)
    p.add_argument("--base", type=str, default=None,
                   help="for --method residual: a base checkpoint directory (a robopianist or e2e policy, or a rehearsal "
                        "of the song: the score-driven pianist with its corrections), or 'kinematic' (the score-driven pianist)")
    p.add_argument("--steps", type=int, default=None, help="environment steps (default: the protocol's)")
    p.add_argument("--protocol", choices=tuple(PROTOCOLS), default="cpu")
    p.add_argument("--intensity-randomization", action="store_true", help=f"draw c ~ U[{C.INTENSITY_MIN}, {C.INTENSITY_MAX}] per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--utd", type=int, default=1, help="updates per environment step")
    p.add_argument("--workers", type=int, default=1, help="simulation worker processes")
    p.add_argument("--sequential", action="store_true", help="plain loop: no simulation worker")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--checkpoint-every", type=int, default=25_000)
    p.add_argument("--save-every-minutes", type=float, default=10.0,
                   help="also save the resumable state this often (0: only every --checkpoint-every steps)")
    p.add_argument("--warmup", type=int, default=None, help="random-action steps before learning (default 5000)")
    p.add_argument("--residual-mask", default="fingers", help="fingers | fingers+wrist | fingers+wrist+forearm")
    p.add_argument("--alpha", type=float, default=C.RESIDUAL_ALPHA, help="residual scale")
    p.add_argument("--hide-fingering", action="store_true", help="train as if the song had no fingering")
    p.add_argument("--fingering", choices=("auto", "labels", "ot"), default="auto",
                   help="the score's labels, or discovered by optimal transport (default: labels if the song has them)")
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=None, help="learner threads (default: every core)")
    p.add_argument("--bf16", choices=("auto", "on", "off"), default="auto",
                   help="bf16 autocast in the learner (auto: where the hardware has bf16 matmuls)")
    p.add_argument("--compile", choices=("auto", "on", "off"), default="auto",
                   help="torch.compile the learner (auto: on CPU for runs of 20k steps or more)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("rehearse", help="the kinematic pianist plays a song over and over and corrects each strike's "
                                        "velocity by the error it heard; writes a checkpoint (no network)")
    p.add_argument("--song", required=True)
    p.add_argument("--iterations", type=positive_int, default=None, help="performances per intensity (default 25, rehearsal.Settings)")
    p.add_argument("--intensities", type=positive_number, nargs="+", default=None,
                   help="the intensities c to rehearse at, increasing (default 0.5 0.75 1 1.25 1.5); between "
                        "them the corrections are interpolated")
    p.add_argument("--tolerance", type=float, default=None,
                   help="errors this small (MIDI velocity) are left alone (default 6, rehearsal.Settings)")
    p.add_argument("--fingering", choices=("auto", "labels", "refingered", "ot"), default="auto",
                   help="the score's labels; the labels' hands with the fingers planned for this hand (refingered); "
                        "planned without the labels (ot); default: whichever of labels and refingered plays the "
                        "song better, for a song with labels")
    p.add_argument("--finger-passes", type=int, default=None,
                   help="passes of the search for fingers that sound the notes the fingering misses, before the "
                        "velocities are rehearsed (default 1, rehearsal.Settings; 0: play the fingering as it is)")
    p.add_argument("--fingers-from", type=Path, default=None, metavar="DIR",
                   help="rehearse with the fingers an earlier rehearsal of this song on this plan found (its "
                        "checkpoint directory): no choice of fingering and no search, only the strikes; with "
                        "--finger-passes, the search starts from its fingers, which may be another plan's")
    p.add_argument("--carry-corrections", action="store_true",
                   help="with --fingers-from a rehearsal on this plan: the search for fingers plays with the "
                        "strikes it corrected, and the velocities start from its corrections, rather than "
                        "both from none (rehearsal.Settings.carry_corrections)")
    p.add_argument("--retime-after", type=int, default=None,
                   help="performances per intensity that correct the velocities alone; the rest also move the "
                        "strikes heard a step or two early or late (default 15, rehearsal.Settings)")
    p.add_argument("--max-lead", type=int, default=None,
                   help="steps those strikes may be moved (default 2, rehearsal.Settings; 0: every strike in "
                        "its written step, the velocities alone go on being corrected)")
    p.add_argument("--retime-softest", type=float, default=None,
                   help="a strike moved in time that sounds this far below g_cmd (MIDI velocity) goes back, and its "
                        "performance is not kept (default 16, rehearsal.Settings; 127: never)")
    p.add_argument("--protect-window", type=int, default=None,
                   help="steps: a correction goes back when, in the next performance, a stroke of its hand due up "
                        "to this many steps after it is lost from its step, or a key beside its own sounds that no "
                        "note asks for (default 0, rehearsal.Settings: only a stroke's own loss sends it back)")
    p.add_argument("--revert-gain", type=float, default=None,
                   help="what a stroke's gain is multiplied by when its correction goes back (default 0.5, "
                        "rehearsal.Settings; 0: it is corrected no more)")
    p.add_argument("--loudness-weight", type=float, default=None,
                   help="keep at each intensity the performance whose Note F1 + Onset F1 + Velocity F1 less this "
                        "times |ln(mean realised / mean commanded velocity)| is highest (default 2, rehearsal.Settings; "
                        "0: the score alone)")
    p.add_argument("--place-moves", type=float, nargs="*", default=None, metavar="M",
                   help="metres the search also moves a missed note's chord's hand place by, one trial each "
                        "(default -0.02 -0.01 0.01 0.02, rehearsal.Settings; none given: the places stay the plan's)")
    p.add_argument("--plan", type=positive_int, default=None,
                   help="the kept plan of the kinematic pianist to rehearse on (default: the current one); "
                        "--fingers-from takes a rehearsal on the same plan, unless --finger-passes searches again")
    p.add_argument("--quiet", action="store_true", help="do not print a line per performance")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(func=cmd_rehearse)

    p = sub.add_parser("eval", help="evaluate checkpoints on a song: the main comparison table")
    p.add_argument("--song", required=True)
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    p.add_argument("--tau", type=positive_number, nargs="+", default=None, help="add the tolerance table")
    p.add_argument("--intensity", type=positive_number, default=C.INTENSITY_DEFAULT)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("intensity-sweep", help="commanded vs achieved intensity, c from 0.5 to 1.5")
    p.add_argument("--song", required=True)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path)
    source.add_argument("--policy", choices=[n for n in UNTRAINED_POLICY_NAMES if n.startswith("kinematic")],
                        help="a policy that needs no checkpoint: the kinematic pianist, or an earlier plan of it")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_intensity_sweep)


def cmd_train(args) -> int:
    from cantabile_core.rl import sac, train  # torch and MuJoCo: 4 s

    song = load_song(args.song)  # validates the name before any work starts
    sac_config = sac.SACConfig() if args.warmup is None else sac.SACConfig(warmup_steps=args.warmup)
    try:
        config = train.TrainConfig(
            song=args.song, method=args.method, out=args.out, steps=args.steps, protocol=args.protocol,
            seed=args.seed, intensity_randomization=args.intensity_randomization, base=args.base, utd=args.utd,
            workers=args.workers, concurrent=not args.sequential, eval_every=args.eval_every,
            checkpoint_every=args.checkpoint_every,
            save_every_s=args.save_every_minutes * 60, residual_alpha=args.alpha, residual_mask=args.residual_mask,
            device=args.device, progress=not args.no_progress, hide_fingering=args.hide_fingering,
            fingering=args.fingering, compile=args.compile, sac=sac_config,
            threads=args.threads, bf16=args.bf16,
        )
        if (not song.has_fingering or args.hide_fingering) and args.fingering != "labels":
            print(f"note: training {song.name} without fingering labels: fingering is discovered (--fingering ot)")
        out = train.train(config)
    except (train.TrainError, ValueError) as error:
        raise UsageError(str(error)) from None
    print(f"checkpoint: {out}")
    return 0


def cmd_rehearse(args) -> int:
    from cantabile_core import checkpoints, kinematic, rehearsal  # MuJoCo: 4 s

    song = load_song(args.song)
    if args.plan is not None and args.plan not in kinematic.PLANS:
        raise UsageError(f"--plan {args.plan}: no such plan; the kept plans are {', '.join(map(str, sorted(kinematic.PLANS)))}")
    plan = kinematic.PLANS[args.plan] if args.plan is not None else None
    try:
        given = {"iterations": args.iterations, "tolerance": args.tolerance, "finger_passes": args.finger_passes,
                 "max_lead": args.max_lead, "retime_after": args.retime_after,
                 "retime_softest": args.retime_softest, "loudness_weight": args.loudness_weight,
                 "protect_window": args.protect_window, "revert_gain": args.revert_gain,
                 "carry_corrections": args.carry_corrections or None,
                 "place_moves": tuple(args.place_moves) if args.place_moves is not None else None,
                 "intensities": tuple(args.intensities) if args.intensities else None}
        settings = rehearsal.Settings(**{k: v for k, v in given.items() if v is not None})
    except ValueError as error:
        raise UsageError(str(error)) from None

    def show(row):
        if not args.quiet:
            print(f"c {row['intensity']:.2f} performance {row['performance']:>2}: Note F1 {row['note_f1']:.3f}  "
                  f"Onset F1 {row['onset_f1']:.3f}  Velocity F1 {row['velocity_f1']:.3f}  "
                  f"on time {row['on_time']}, within 8 of g_cmd {row['within_8']}, a step or two off "
                  f"{row['off_time']}" + (f", {row['retimed']} started off their step ({row['muffled']} of them too soft)"
                                         if row["retimed"] else "")
                  + (f", {row['sent_back']} corrections sent back" if row["sent_back"] else ""), flush=True)

    def moved(change):
        if args.quiet:
            return
        if "place" in change:
            moved_to = (f"moved {change['place'] * 100:+.0f} cm" if checkpoints.place_is_moved(change["place"])
                        else "moved back to the plan's")  # a place is the chord's sum of moves
            what = (f"the {('right', 'left')[change['hand']]} hand's place for key {change['key']} at step "
                    f"{change['onset']} {moved_to}")
        else:
            was = "left out by the fingering" if change["from"] is None else f"from finger {change['from']}"
            what = f"key {change['key']} at step {change['onset']} {was} to finger {change['to']}"
        print(f"fingers: {what}: Note F1 + Onset F1 {change['score']:.3f} ({change['performances']} performances)", flush=True)

    if args.fingers_from is not None and (args.fingering != "auto" or (args.place_moves is not None and not args.finger_passes)):
        raise UsageError("--fingers-from takes the earlier rehearsal's fingering, fingers and hand places: give "
                         "no --fingering with it, and --place-moves only with --finger-passes (a search from them)")
    if args.carry_corrections and args.fingers_from is None:
        raise UsageError("--carry-corrections carries an earlier rehearsal's corrections: give --fingers-from with it")
    if args.fingers_from is not None:
        if not args.finger_passes:  # no search: the earlier rehearsal's fingers as they are
            settings = dataclasses.replace(settings, finger_passes=0)
        try:  # refused before any performance
            rehearsal.fingers_of(args.fingers_from, song, plan, any_plan=settings.finger_passes > 0)
            if settings.carry_corrections:
                rehearsal.corrections_of(args.fingers_from, plan or kinematic.PLAN)
        except ValueError as error:
            raise UsageError(str(error)) from None
    result = rehearsal.rehearse(song, settings, fingering=args.fingering, plan=plan, on_performance=show,
                                on_fingers=moved, fingers_from=args.fingers_from)
    out = rehearsal.save(args.out, song, result)
    kept = ", ".join(f"c {c:g}: performance {i}" for c, i in result.chosen.items())
    print(f"kept {kept}\ncheckpoint: {out}")
    return 0


def cmd_eval(args) -> int:
    from cantabile_core import evaluation  # torch and MuJoCo: 4 s

    song = load_song(args.song)
    try:
        rows = evaluation.evaluate(song, args.checkpoints, taus=args.tau, intensity=args.intensity)
    except evaluation.EvalError as error:
        raise UsageError(str(error)) from None
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(evaluation.format_table(rows, args.tau))
    return 0


def cmd_intensity_sweep(args) -> int:
    from cantabile_core import evaluation  # torch and MuJoCo: 4 s

    song = load_song(args.song)
    try:
        sweep = evaluation.intensity_sweep(song, args.policy or args.checkpoint)
    except evaluation.EvalError as error:
        raise UsageError(str(error)) from None
    if args.json:
        print(json.dumps(sweep, indent=2))
    else:
        print(evaluation.format_sweep(sweep))
    return 0
