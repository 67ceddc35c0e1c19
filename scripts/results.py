"""Regenerates RESULTS.md from the shipped checkpoints (`cantabile eval` on each song).

Every number in RESULTS.md comes from this script; tests/test_results.py re-runs the
evaluation and checks it reproduces the embedded JSON exactly.

    python scripts/results.py                      # writes RESULTS.md
    python scripts/results.py --songs nocturne     # evaluates these songs again, keeps the others' numbers
"""

import argparse
import hashlib
import json
import re
import platform
import sys
from pathlib import Path

import numpy as np

from cantabile_core import checkpoints, evaluation, kinematic, metrics, protocols, rehearsal, rollout, songs
from cantabile_core import constants as C
from cantabile_core.files import atomic_write_bytes
from cantabile_core.rl import hardware

ROOT = Path(__file__).resolve().parents[1]
ORDER = ("robopianist", "e2e", "residual_rp", "residual_e2e", "e2e_ir", "e2e_ot", "residual_kinematic", rehearsal.METHOD)
SWEPT = ("residual_kinematic", rehearsal.METHOD)  # shipped policies whose intensity sweep is reported
KINEMATIC_SWEEP_SONGS = ("twinkle", "clair_de_lune", "nocturne")  # 11 rollouts each
FINGERING_BIN = 10_000  # steps per bin of the discovered-fingering reward curve
PROBE_STEPS = 20  # of each trained policy's rollout, hashed (`policy_probe`)


def shipped():
    """{song: [checkpoint dirs]} in the table's method order."""
    out = {}
    for song_dir in sorted((ROOT / "checkpoints").iterdir()):
        dirs = [d for d in song_dir.iterdir() if checkpoints.is_checkpoint(d)]
        dirs.sort(key=lambda d: ORDER.index(d.name) if d.name in ORDER else len(ORDER))
        if dirs:
            out[song_dir.name] = dirs
    return out


def untrained_row(song, policy: str, fingering: str, baseline, trained_on: str = "no training") -> dict:
    """A policy that needs no training, evaluated like a checkpoint, with its change
    against the song's baseline row where there is one."""
    row = evaluation.evaluate_untrained(song, policy, fingering, taus=C.TAU_TABLE)
    row.update(trained_on=trained_on, budget_steps=0, protocol=None, device=None, base_steps=None)
    if baseline is not None:
        row["relative"] = {k: None if row[k] is None or baseline[k] in (None, 0) else (row[k] - baseline[k]) / abs(baseline[k])
                           for k in metrics.METRIC_KEYS}
    return row


def kinematic_rows(song, baseline):
    """The score-driven pianist, no training: with the song's labels, refingered for this
    hand (the labels' hands), and with the labels hidden."""
    return [untrained_row(song, "kinematic", mode, baseline)
            for mode in (("labels", "refingered", "ot") if song.has_fingering else ("ot",))]


def base_plan(config: dict) -> int:
    """The plan of the kinematic pianist a shipped residual refines, or a rehearsal corrects."""
    base = config["residual"]["base"] if config.get("residual") else config["rehearsal"]["base"]
    return checkpoints.kinematic_plan(base).version


def base_fingering(song, config: dict) -> str:
    """The fingering of the kinematic pianist a shipped residual refines (the labels, or for
    a score without them the planned one) or a rehearsal corrects (the one it rehearsed)."""
    if config.get("residual"):
        return "labels" if song.has_fingering else "ot"
    return "refingered" if checkpoints.rehearsed_fingering(config) == "refingered" else "labels"


def base_name(song, config: dict) -> str:
    """The row (method) of the kinematic pianist a shipped residual or rehearsal is compared
    with: its plan (`kinematic_plan<N>` when not today's) and its fingering."""
    plan, fingering = base_plan(config), base_fingering(song, config)
    name = "kinematic" if plan == kinematic.PLAN.version else f"kinematic_plan{plan}"
    return evaluation.untrained_method(song, name, fingering, rollout.task_fingering(fingering))


def earlier_base_rows(song, configs, baseline):
    """A shipped residual or rehearsal made on an earlier plan of the kinematic pianist is
    compared with that plan (`kinematic_plan<N>`, with its fingering), the base it refines
    or corrects, not with today's."""
    wanted = {}  # (plan, fingering) -> what it is the base of
    for c in configs:
        what = {"residual_kinematic": "residual", rehearsal.METHOD: "rehearsal"}.get(evaluation.method_label(c))
        if what is not None:
            wanted.setdefault((base_plan(c), base_fingering(song, c)), what)
    return [untrained_row(song, f"kinematic_plan{v}", fingering, baseline,
                          trained_on=f"no training (plan {v}, the shipped {what}'s base)")
            for (v, fingering), what in sorted(wanted.items()) if v != kinematic.PLAN.version]


def made_on() -> dict:
    """The machine kind and Python the numbers are made with (the float kernels differ between them)."""
    return {"machine": platform.machine(), "python": platform.python_version(), **arithmetic()}


def arithmetic() -> dict:
    """What decides whether this machine rolls the trained policies out to RESULTS.md's last
    digit: the CPU and torch's kernels (`hardware.arithmetic_kind`), and `policy_probe`."""
    return {**hardware.arithmetic_kind(), "policy_probe": policy_probe()}


def policy_probe() -> str:
    """What torch computes on this machine for each shipped trained policy's first
    `PROBE_STEPS` actions on its song, hashed. Two 2-core AMD EPYC VMs, torch dispatching
    to AVX512 kernels on both, rolled nocturne's RoboPianist-reward policy out to Note F1
    0.343 and 0.346: the CPU's model name and the kernels do not tell whether a machine
    computes a network to the last bit as another does (the contact dynamics amplify that
    bit into other notes), and the actions themselves do."""
    digest = hashlib.sha256()
    for song_name, dirs in shipped().items():
        song = songs.load(song_name)
        for directory in dirs:
            if directory.name == rehearsal.METHOD:
                continue  # the kinematic pianist: no torch in it
            env, policy = rollout.build_policy(directory, song)
            observation = env.reset()
            for _ in range(PROBE_STEPS):
                action = np.asarray(policy(observation), dtype=np.float32)
                digest.update(action.tobytes())
                observation = env.step(action).observation
    return digest.hexdigest()[:16]


def collect(made: dict, only=None, kept=None):
    """Every song's rows and sweeps, made on `made` (`made_on()`); with `only`, just those
    songs are evaluated, the others' numbers are taken from `kept` (RESULTS.md's embedded ones)."""
    data = {"songs": {}, **made}
    checkpointed = shipped()
    for song_name in sorted(set(checkpointed) | set(songs.BUNDLED)):
        if only is not None and song_name not in only:
            data["songs"][song_name] = kept["songs"][song_name]
            continue
        dirs = checkpointed.get(song_name, [])
        song = songs.load(song_name)
        rows = evaluation.evaluate(song, dirs, taus=C.TAU_TABLE)
        configs = [checkpoints.load_checkpoint(d).config for d in dirs]
        for row, d, config in zip(rows, dirs, configs):
            row["checkpoint"] = str(d.relative_to(ROOT))
            row["budget_steps"] = config.get("budget_steps")
            row["protocol"] = config.get("protocol")
            row["device"] = config.get("device")
            row["trained_on"] = trained_on(config)
            # a residual's compute includes its frozen base's training
            row["base_steps"] = config["residual"]["base"].get("steps") if config.get("residual") else None
        sweeps = [evaluation.intensity_sweep(song, d) for d, config in zip(dirs, configs)
                  if config.get("intensity_randomization") or evaluation.method_label(config) in SWEPT]
        for sweep in sweeps:
            sweep["checkpoint"] = str(Path(sweep["checkpoint"]).relative_to(ROOT))
        baseline = next((r for r in rows if r["method"] == "robopianist"), None)
        rows += kinematic_rows(song, baseline)
        rows += earlier_base_rows(song, configs, baseline)
        if song_name in KINEMATIC_SWEEP_SONGS:
            sweeps.append(evaluation.intensity_sweep(song, "kinematic"))
        data["songs"][song_name] = {"rows": rows, "sweeps": sweeps, "fingering": fingering_comparison(dirs, rows)}
    return data


def trained_on(config: dict) -> str:
    """The machine a checkpoint trained on, as far as its config records it (runs saved
    before the trainer recorded its host say only the device)."""
    host = config.get("host")
    if not host:
        return f"{config.get('device', '?')} (cores not recorded)"
    if host.get("gpu"):
        return f"{host['gpu']}, {host['cpus']} cores"
    model = f" ({host['cpu_model']})" if host.get("cpu_model") else ""
    return f"{config.get('device', '?')}, {host['cpus']} cores{model}"


def fingering_curve(directory: Path):
    """Mean per-step OT fingering reward of the training episodes in each FINGERING_BIN steps."""
    bins = {}
    for r in checkpoints.read_metrics(directory):
        if "reward/fingering_reward" in r and r.get("episode_length"):
            bins.setdefault(r["step"] // FINGERING_BIN, []).append(r["reward/fingering_reward"] / r["episode_length"])
    return [{"steps_from": b * FINGERING_BIN, "steps_to": (b + 1) * FINGERING_BIN, "episodes": len(v),
             "mean_per_step": sum(v) / len(v)} for b, v in sorted(bins.items())]


def fingering_comparison(dirs, rows):
    """The e2e policy trained with the song's labels against the one trained with them hidden."""
    by_name = {d.name: (d, r) for d, r in zip(dirs, rows)}
    if "e2e_ot" not in by_name:
        return None
    out = {"curve": fingering_curve(by_name["e2e_ot"][0]), "ot": by_name["e2e_ot"][1]["note_f1"],
           "ot_steps": by_name["e2e_ot"][1]["train_steps"], "budget": by_name["e2e_ot"][1]["budget_steps"]}
    if "e2e" in by_name:
        out.update(labels=by_name["e2e"][1]["note_f1"], labels_steps=by_name["e2e"][1]["train_steps"])
        # The same comparison at equal steps, from each run's own periodic evaluation.
        evals = [{r["step"]: r["eval/note_f1"] for r in checkpoints.read_metrics(by_name[name][0]) if "eval/note_f1" in r}
                 for name in ("e2e", "e2e_ot")]
        common = sorted(set(evals[0]) & set(evals[1]))
        if common:
            out["equal_steps"] = {"step": common[-1], "labels": evals[0][common[-1]], "ot": evals[1][common[-1]]}
    return out


def _f(v, d=3):
    return "n/a" if v is None else f"{v:.{d}f}"


def _steps(row) -> str:
    """Steps trained against the budget; for a residual, its base's steps plus its own."""
    if row.get("checkpoint") is None:
        return "no training"
    if row["method"] == rehearsal.METHOD:  # performances of the kinematic pianist, no network
        return f"no training; rehearsed: {row['train_steps']:,} env steps"
    if row.get("base_steps") is None:
        return f"{row['train_steps']:,} / {row['budget_steps']:,}"
    budget = protocols.PROTOCOLS[row["protocol"]]
    if row["method"] == "residual_kinematic":  # the base is the score-driven pianist: nothing to train
        return f"kinematic base + {row['train_steps']:,} / {budget['residual']:,} (the {row['protocol']} residual budget)"
    return f"{row['base_steps']:,} + {row['train_steps']:,} / {budget['base']:,} + {row['budget_steps']:,}"


def _full_budget(row) -> bool:
    base_done = row.get("base_steps") is None or row["base_steps"] >= protocols.PROTOCOLS[row["protocol"]]["base"]
    return base_done and row["train_steps"] >= row["budget_steps"]


def velocity_verdict(rows):
    """The method's comparison: residual-on-e2e against the RoboPianist-reward baseline on Velocity F1."""
    by_method = {r["method"]: r for r in rows}
    if "robopianist" not in by_method or "residual_e2e" not in by_method:
        return None
    res, rp = by_method["residual_e2e"], by_method["robopianist"]
    full = _full_budget(res) and _full_budget(rp)
    higher = "higher than" if res["velocity_f1"] > rp["velocity_f1"] else "not higher than"
    when = "at the full cpu budget" if full else (
        f"not yet the compute-matched test (residual {_steps(res)} steps, baseline {_steps(rp)})")
    return (f"Velocity F1 (tau 8) of the residual on e2e, {_f(res['velocity_f1'])} ({res['matched_onsets']} onsets matched), "
            f"is {higher} the RoboPianist-reward baseline's, {_f(rp['velocity_f1'])} ({rp['matched_onsets']} matched): {when}.")


def _cpu(data) -> str:
    return f" ({data['cpu_model']}, torch's {data['torch_kernels']} kernels)" if data.get("cpu_model") else ""


def _name(row) -> str:
    """A row's method, and where a shipped checkpoint's directory is named otherwise (two
    rehearsals of one song), its directory."""
    directory = Path(row.get("checkpoint") or "").name
    return row["method"] if directory in ("", row["method"]) else f"{row['method']} (`{directory}`)"


def render(data) -> str:
    budget = protocols.PROTOCOLS["cpu"]
    lines = [
        "# Results",
        "",
        "Generated by `python scripts/results.py` from the checkpoints shipped in `checkpoints/`;",
        "every row is one deterministic rollout (mean action, seed-0 initial state) scored by",
        "`cantabile eval --song SONG --checkpoints ... --tau 4 8 12 15`. `tests/test_results.py`",
        "re-runs it and checks the numbers below are reproduced exactly: the kinematic pianist's rows",
        "(MuJoCo and NumPy) on any machine, a trained policy's on one whose torch computes the shipped",
        "networks' first actions bit for bit as this one did (the embedded `policy_probe`). Elsewhere",
        "torch's matmuls round differently, the contact dynamics amplify it, and a trained policy's",
        "Note F1 is checked to within 0.05.",
        "",
        f"Evaluated on {data['machine']}{_cpu(data)}, Python {data['python']}. Each row's \"trained on\" column is the machine its",
        "checkpoint recorded. Checkpoints saved before the trainer recorded its host give only the device;",
        "those runs trained on this repo's development machine, a 2-core CPU VM with no GPU.",
        f"Protocol `cpu` budget: baselines {budget['baseline']:,} steps, base {budget['base']:,} + residual {budget['residual']:,}.",
        "",
    ]
    for song, block in data["songs"].items():
        rows = block["rows"]
        lines += [f"## {song}", "",
                  "| method | steps trained / budget | seed | trained on | Note F1 | Onset F1 | onsets matched / written | Vel MAE | Vel F1 (tau 8) | Mel-L2 | Loudness corr |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {_name(r)} | {_steps(r)} | {r['seed']} | {r['trained_on']} | {_f(r['note_f1'])} | {_f(r['onset_f1'])} | "
                         f"{r['matched_onsets']} / {r['score_onsets']} | {_f(r['velocity_mae'], 2)} | {_f(r['velocity_f1'])} | "
                         f"{_f(r['mel_l2'], 1)} | {_f(r['loudness_corr'])} |")
        verdict = velocity_verdict(rows)
        if verdict:
            lines += ["", verdict]
        score = songs.load(song)
        residual_note = residual_on_kinematic_note(score, rows)
        if residual_note:
            lines += ["", residual_note]
        rehearsal_line = rehearsal_note(score, rows, block["sweeps"])
        if rehearsal_line:
            lines += ["", rehearsal_line]
        if any(r["relative"] for r in rows):
            lines += ["", "Relative change against the RoboPianist-reward row:", "",
                      "| method | Note F1 | Onset F1 | Vel MAE | Vel F1 | Mel-L2 | Loudness corr |", "|---|---|---|---|---|---|---|"]
            for r in rows:
                rel = r["relative"]
                cell = lambda k: "n/a" if rel.get(k) is None else f"{100 * rel[k]:+.1f}%"
                lines.append(f"| {_name(r)} | " + " | ".join(cell(k) for k in ("note_f1", "onset_f1", "velocity_mae", "velocity_f1", "mel_l2", "loudness_corr")) + " |")
        lines += ["", "Velocity F1 at tolerance tau:", "", "| method | " + " | ".join(f"tau {t}" for t in C.TAU_TABLE) + " |",
                  "|---|" + "---|" * len(C.TAU_TABLE)]
        for r in rows:
            lines.append(f"| {_name(r)} | " + " | ".join(_f(r[f'velocity_f1@{t}']) for t in C.TAU_TABLE) + " |")
        for sweep in block["sweeps"]:
            name = "the kinematic pianist" if sweep["checkpoint"] == "kinematic" else f"`{sweep['checkpoint']}`"
            lines += ["", f"Intensity sweep of {name} (achieved = mean realised / mean written velocity over matched onsets; slope {_f(sweep['slope'])}):", "",
                      "| commanded c | achieved | Vel F1 vs commanded | matched onsets |", "|---|---|---|---|"]
            for s in sweep["rows"]:
                lines.append(f"| {s['commanded']:.1f} | {_f(s['achieved'])} | {_f(s['velocity_f1'])} | {s['matched_onsets']} |")
        hidden = kinematic_fingering_note(rows)
        if hidden:
            lines += ["", hidden]
        fing = block.get("fingering")
        if fing:
            lines += ["", "Discovered fingering: the `e2e_ot` row trained with the song's fingering labels hidden "
                      "(`--hide-fingering`, so `--fingering ot`), beside `e2e` trained with them.", ""]
            if "labels" in fing:
                gap = fing["ot"] - fing["labels"]
                full = fing["ot_steps"] >= fing["budget"] and fing["labels_steps"] >= fing["budget"]
                verdict = (("within" if abs(gap) <= 0.1 else "not within") + " 0.1 at the full cpu budget") if full else \
                    "not yet a test of the 0.1 criterion: it applies at the full cpu budget"
                lines.append(f"Note F1 with labels {_f(fing['labels'])} ({fing['labels_steps']:,} steps), discovered "
                             f"{_f(fing['ot'])} ({fing['ot_steps']:,} steps): difference {gap:+.3f}, {verdict}.")
                same = fing.get("equal_steps")
                if same:
                    lines.append(f"At equal steps ({same['step']:,}), the runs' own periodic evaluations "
                                 f"(`eval/note_f1` in their metrics logs) give {_f(same['labels'])} with labels and "
                                 f"{_f(same['ot'])} discovered.")
            lines += ["", "Its OT fingering reward over training (mean per control step of the training episodes; "
                      "the first 5,000 steps are random warm-up actions):", "",
                      "| steps | episodes | OT fingering reward per step |", "|---|---|---|"]
            for b in fing["curve"]:
                lines.append(f"| {b['steps_from']:,}-{b['steps_to']:,} | {b['episodes']} | {b['mean_per_step']:.3f} |")
        lines.append("")
    lines += ["## What the studio plays by default", "", default_policy_note(data), "",
              "## Where the small budget falls short", "", SHORTFALL, "",
              "<!-- results-json", json.dumps(data, sort_keys=True), "-->", ""]
    return "\n".join(lines)


SHORTFALL = Path(__file__).with_name("results_notes.md").read_text().strip() if Path(__file__).with_name("results_notes.md").exists() else ""


def kinematic_fingering_note(rows) -> str:
    """The kinematic pianist with the song's labels against with them hidden (the
    discovered-fingering criterion: Note F1 within 0.05 of the labelled run)."""
    labels = next((r for r in rows if r["method"] == "kinematic"), None)
    hidden = next((r for r in rows if r["method"] == "kinematic_ot"), None)
    if not (labels and hidden):
        return ""
    gap = hidden["note_f1"] - labels["note_f1"]
    return (f"The kinematic pianist with the labels hidden (`kinematic_ot`: fingering planned for the hand, "
            f"`fingering.plan_hand`) against with them (`kinematic`): Note F1 {_f(labels['note_f1'])} -> "
            f"{_f(hidden['note_f1'])} ({gap:+.3f}), Onset F1 {_f(labels['onset_f1'])} -> {_f(hidden['onset_f1'])}, "
            f"Velocity F1 {_f(labels['velocity_f1'])} -> {_f(hidden['velocity_f1'])}: "
            + ("within" if gap >= -0.05 else "not within") + " 0.05 of the labelled run on Note F1.")


def residual_on_kinematic_note(song, rows) -> str:
    """The residual on the kinematic base against the base it refines, whichever way it goes."""
    res = next((r for r in rows if r["method"] == "residual_kinematic"), None)
    if res is None:
        return ""
    base = base_name(song, checkpoints.read_config(ROOT / res["checkpoint"]))
    kin = next((r for r in rows if r["method"] == base), None)
    if kin is None:
        return ""
    parts = []
    for key, name, digits in (("note_f1", "Note F1", 3), ("onset_f1", "Onset F1", 3), ("velocity_f1", "Velocity F1", 3),
                              ("velocity_mae", "Vel MAE", 2)):
        a, b = kin[key], res[key]
        if a is None or b is None:
            continue
        parts.append(f"{name} {_f(a, digits)} -> {_f(b, digits)} ({b - a:+.{digits}f})")
    held = all(res[k] is not None and kin[k] is not None and res[k] >= kin[k] for k in ("note_f1", "velocity_f1"))
    return (f"The residual on the kinematic base (`residual_kinematic`, {res['train_steps']:,} steps) against that base "
            f"(`{kin['method']}`) "
            f"at c = 1: " + ", ".join(parts) + ". Its Note F1 and Velocity F1 are "
            + ("each at least the base's." if held else "not both at least the base's."))


def rehearsal_note(song, rows, sweeps) -> str:
    """The rehearsed kinematic pianist against the kinematic pianist it corrects (with the
    fingering it chose, `rehearsal.choose_fingering`, on the plan it was rehearsed on)."""
    reh = next((r for r in rows if r["method"] == rehearsal.METHOD), None)
    if reh is None:
        return ""
    config = checkpoints.read_config(ROOT / reh["checkpoint"])
    fingering = checkpoints.rehearsed_fingering(config)
    moved, added, places = checkpoints.fingers_moved(config), checkpoints.notes_added(config), checkpoints.places_moved(config)
    base = base_name(song, config)
    kin = next((r for r in rows if r["method"] == base), None)
    if kin is None:
        return ""
    parts = [f"{name} {_f(kin[key])} -> {_f(reh[key])} ({reh[key] - kin[key]:+.3f})"
             for key, name in (("note_f1", "Note F1"), ("onset_f1", "Onset F1"), ("velocity_f1", "Velocity F1"))]
    slopes = {s["checkpoint"]: s["slope"] for s in sweeps}
    slope = slopes.get(reh["checkpoint"])
    swept = ("" if slope is None else f"; intensity slope {_f(slope)}" if base != "kinematic" or "kinematic" not in slopes
             else f"; intensity slope {_f(slopes['kinematic'])} -> {_f(slope)}")
    plan = base_plan(config)
    chose = (" It plays refingered (the labels' hands, the fingers planned for this hand), which scored better "
             "uncorrected than the labels" if fingering == "refingered" else "")
    if plan != kinematic.PLAN.version:
        chose += (", and" if chose else " It") + f" was rehearsed on plan {plan}, on which it replays"
    chose += f", so it is compared with `{base}`." if chose else ""
    found = ", ".join(part for part in (f"moving {moved} of them" if moved else "",
                                        f"giving {added} that the fingering left out a finger" if added else "",
                                        f"moving its hand's place for {places} chord{'s' * (places != 1)}" if places else "")
                      if part)
    reach = ((config.get("rehearsal") or {}).get("fingers") or {}).get("reach")
    where = "the other fingers of its hand" + ("" if reach is None else f" and those of either hand within {reach * 100:g} cm")
    where += " and with its hand's place moved" if places else ""
    searched = (f", after playing each note it missed on {where}, {found} where that sounded more "
                f"(`rehearsal.search_fingers`)" if found else "")
    retimed = checkpoints.strikes_retimed(config)
    timed = (f", and {retimed} strike{'s' * (retimed != 1)} heard a step or two early or late started that much "
             f"sooner or later (at c = 1)" if retimed else "")
    return (f"The rehearsed kinematic pianist (`kinematic_rehearsed`: the same controller, each strike's velocity "
            f"corrected by what it heard in {reh['train_steps']:,} env steps of its own performances{searched}{timed}, "
            f"`cantabile rehearse`) against the kinematic pianist at c = 1: " + ", ".join(parts) + swept + "." + chose)


def default_policy_note(data) -> str:
    """Which approach the studio defaults to, and the numbers behind it."""
    pairs, defaults = [], []
    for song, block in data["songs"].items():
        kin = next((r for r in block["rows"] if r["method"] == "kinematic"), None)
        trained = [r for r in block["rows"] if r.get("checkpoint") and r["method"] not in SWEPT]
        if kin and trained:
            best = max(trained, key=lambda r: r["note_f1"])
            pairs.append(f"{song} {_f(kin['note_f1'])} against {_f(best['note_f1'])} ({best['method']})")
    for song, scores in note_f1_scores(data).items():
        methods = {f"shipped:{Path(r['checkpoint']).name}": r["method"] for r in data["songs"][song]["rows"]
                   if r.get("checkpoint")}
        pick = evaluation.default_policy(scores, {"kinematic": "kinematic", **methods})
        if pick is not None:
            name = "the kinematic pianist" if pick == "kinematic" else f"`{pick.split(':', 1)[1]}`"
            defaults.append(f"{song} {name} ({_f(scores[pick])})")
    return (
        "The studio (`studio.library.Library.default_policy`, `evaluation.default_policy`) plays, of the "
        "policies shipped for the song that refine the kinematic pianist (a rehearsal, a residual on it), the one "
        "with the highest Note F1 here, and where none ships the highest of the kinematic pianist and the "
        "shipped policies (`checkpoints/<song>/note_f1.json`, written with this file): " + "; ".join(defaults)
        + ". A refined one keeps the default where the plain pianist, on a later plan, scores as high on Note F1: "
        "it plays the dynamics it was rehearsed or trained for. The kinematic pianist plays every song, uploads "
        "included, from the first second and with no checkpoint, and is the default where nothing ships. "
        "Note F1 of the kinematic pianist against the best shipped policy trained from scratch: "
        + ("; ".join(pairs) if pairs else "no song has both") + "."
    )


def embedded_numbers() -> dict:
    """The numbers RESULTS.md embeds (what `render` writes them from)."""
    match = re.search(r"<!-- results-json\n(.*)\n-->", (ROOT / "RESULTS.md").read_text(), re.S)
    if not match:
        raise SystemExit("RESULTS.md has no embedded numbers; run python scripts/results.py")
    return json.loads(match.group(1))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--render-only", action="store_true",
                        help="re-render the embedded numbers (after a change of wording)")
    parser.add_argument("--songs", nargs="+", choices=sorted(set(shipped()) | set(songs.BUNDLED)),
                        help="evaluate only these songs again (their checkpoints changed); the others keep "
                             "RESULTS.md's numbers")
    args = parser.parse_args(argv)
    if args.render_only:
        data = embedded_numbers()
    elif args.songs:
        kept, made = embedded_numbers(), made_on()  # the probe rolls every trained policy out: once
        if {k: v for k, v in kept.items() if k != "songs"} != made:
            raise SystemExit("RESULTS.md's numbers were made on another machine kind or Python: run "
                             "python scripts/results.py without --songs")
        data = collect(made, only=set(args.songs), kept=kept)
    else:
        data = collect(made_on())
    atomic_write_bytes(ROOT / "RESULTS.md", render(data).encode())
    print(f"wrote {ROOT / 'RESULTS.md'}")
    for song, scores in note_f1_scores(data).items():
        path = ROOT / "checkpoints" / song / checkpoints.NOTE_F1_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, (json.dumps(scores, indent=2, sort_keys=True) + "\n").encode())
        print(f"wrote {path}")


def note_f1_scores(data) -> dict:
    """Per song, Note F1 at c = 1 of the kinematic pianist (labels where the song has them)
    and of every shipped checkpoint, by the name the studio lists it under."""
    out = {}
    for song, block in data["songs"].items():
        scores = {}
        for row in block["rows"]:
            if row.get("checkpoint"):
                scores[f"shipped:{Path(row['checkpoint']).name}"] = row["note_f1"]
            elif row["method"] in ("kinematic", "kinematic_ot") and "kinematic" not in scores:
                scores["kinematic"] = row["note_f1"]
        out[song] = scores
    return out


if __name__ == "__main__":
    sys.exit(main())
