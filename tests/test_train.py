"""Training for real, at toy scale: checkpoints, residuals, frozen bases, resume after kill -9."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from cantabile_core import checkpoints, residual, rollout
from cantabile_core.rl import hardware, sac, train
from cantabile_core import songs as songs_lib
from cantabile_core.env import CantabileEnv, TaskConfig, make_env

TINY = sac.SACConfig(hidden_dim=32, batch_size=32, warmup_steps=60)


def tiny_config(out, **kw):
    args = dict(song="twinkle", method="e2e", out=out, steps=200, eval_every=150, checkpoint_every=100,
                concurrent=False, progress=False, sac=TINY)
    args.update(kw)
    return train.TrainConfig(**args)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("base")
    train.train(tiny_config(out, method="robopianist"))
    return out


def test_base_run_writes_a_complete_checkpoint(base_run):
    ckpt = checkpoints.load_checkpoint(base_run)
    cfg = ckpt.config
    assert cfg["steps"] == 200 and cfg["method"] == "robopianist" and cfg["reward"] == {"lambda_vel": 0.0, "lambda_onset": 0.0}
    assert cfg["observation"]["dim"] == sum(cfg["observation"]["layout"].values())
    assert (base_run / "policy.safetensors").stat().st_size < 10 * 2**20
    # the base snapshot at 8/11 of the run
    assert checkpoints.load_checkpoint(base_run / "base").config["steps"] == round(200 * 8 / 11)
    rows = checkpoints.read_metrics(base_run)
    assert any("episode_return" in r for r in rows)
    assert any("eval/note_f1" in r for r in rows)
    assert any("losses/qf_loss" in r for r in rows), "updates happened and were logged"


def test_checkpoint_round_trip_and_deterministic_eval(base_run):
    env = make_env("twinkle")
    policy = checkpoints.load_policy(base_run, env)
    obs = env.reset(seed=0)
    a1, a2 = policy(obs), policy(obs)
    assert np.array_equal(a1, a2) and a1.shape == (env.action_dim,)
    from cantabile_core import evaluation, songs

    r1 = evaluation.evaluate_one(songs.load("twinkle"), base_run)
    r2 = evaluation.evaluate_one(songs.load("twinkle"), base_run)
    assert {k: r1[k] for k in ("note_f1", "onset_f1", "velocity_f1", "mel_l2")} == {k: r2[k] for k in ("note_f1", "onset_f1", "velocity_f1", "mel_l2")}


def test_mismatched_observation_shape_is_rejected(base_run, tmp_path):
    # Without any fingering term the fingering observation disappears: 10 values fewer.
    env = CantabileEnv(songs_lib.load("twinkle"), TaskConfig(disable_fingering_reward=True))
    with pytest.raises(checkpoints.CheckpointError) as info:
        checkpoints.load_policy(base_run, env)
    message = str(info.value)
    assert f"({env.observation_dim},)" in message and "(1388,)" in message


def test_torn_checkpoint_is_detected(base_run, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(base_run, copy, ignore=shutil.ignore_patterns("train_state*"))
    cfg = json.loads((copy / "config.json").read_text())
    cfg["steps"] = 999
    (copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(checkpoints.CheckpointError, match="step"):
        checkpoints.load_checkpoint(copy)


def test_residual_moves_only_fingers_by_at_most_alpha():
    env = make_env("twinkle")
    mask = residual.action_mask(env.action_names)
    names = np.array(env.action_names)
    assert not mask[[("WRJ" in n) or ("forearm" in n) or n == "sustain" for n in names]].any()
    assert mask.sum() == 30  # 15 finger actuators per hand with the reduced action space
    rng = np.random.default_rng(0)
    for _ in range(100):
        base = rng.uniform(env.action_low, env.action_high)
        a = residual.compose(base, rng.uniform(-1, 1, env.action_dim), mask, env.action_low, env.action_high)
        diff = np.abs(a - base.astype(np.float32))
        assert np.all(diff[mask == 0] == 0)
        assert np.all(diff <= 0.2 + 1e-6)
        assert np.all((a >= env.action_low) & (a <= env.action_high))
    with pytest.raises(ValueError, match="valid"):
        residual.action_mask(env.action_names, "elbows")


def test_residual_training_keeps_the_base_frozen(base_run, tmp_path):
    before = (base_run / "policy.safetensors").read_bytes()
    out = tmp_path / "residual"
    train.train(tiny_config(out, method="residual", base=base_run, steps=120))
    assert (base_run / "policy.safetensors").read_bytes() == before, "the base checkpoint is untouched"
    res = checkpoints.load_checkpoint(out)
    base = checkpoints.load_checkpoint(base_run)
    for k, v in base.tensors.items():
        assert torch.equal(res.tensors["base." + k[len("actor."):]], v), k
    assert res.config["residual"]["alpha"] == 0.2 and res.config["residual"]["base"]["method"] == "robopianist"
    env = make_env("twinkle")
    base_policy = checkpoints.load_policy(base_run, env)
    res_policy = checkpoints.load_policy(out, env)
    mask = np.asarray(res.config["residual"]["mask"])
    obs = env.reset(seed=0)
    for _ in range(20):
        a_base, a = base_policy(obs), res_policy(obs)
        diff = np.abs(a - a_base)
        assert np.all(diff[mask == 0] < 1e-6) and np.all(diff <= 0.2 + 1e-5)
        obs = env.step(a).observation


def test_bad_training_input():
    with pytest.raises(train.TrainError, match="needs --base"):
        train.TrainConfig(song="twinkle", method="residual", out="/tmp/x")
    with pytest.raises(train.TrainError, match="valid: robopianist, e2e, residual"):
        train.TrainConfig(song="twinkle", method="ppo", out="/tmp/x")
    r = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "train", "--song", "nope", "--method", "e2e", "--out", "/tmp/x"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "unknown song" in r.stderr


@pytest.mark.slow
def test_concurrent_training_and_resume_after_kill(tmp_path):
    """A concurrent run killed with SIGKILL resumes from its last checkpoint and finishes."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cantabile_core.cli", "train", "--song", "twinkle", "--method", "e2e", "--steps", "500",
           "--warmup", "60", "--checkpoint-every", "100", "--eval-every", "1000", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.time() + 240
    state = out / "train_state" / "state.json"
    while time.time() < deadline:
        if state.exists() and json.loads(state.read_text())["steps"] >= 200:
            break
        time.sleep(0.5)
    else:
        proc.kill()
        pytest.fail("the run did not reach its second checkpoint in time")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = json.loads((out / "train_state" / "state.json").read_text())["steps"]
    assert checkpoints.load_checkpoint(out).config["steps"] == killed_at  # still loadable
    kept = [row for row in checkpoints.read_metrics(out) if row["step"] <= killed_at]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"resuming {out} at step {killed_at:,} of 500" in r.stdout  # continued, not restarted
    final = checkpoints.load_checkpoint(out).config
    assert final["steps"] == 500
    rows = checkpoints.read_metrics(out)
    assert rows[: len(kept)] == kept  # what was logged before the kill is kept as it was
    steps = [row["step"] for row in rows if "episode_return" in row]
    assert steps == sorted(steps) and steps[-1] <= 500


@pytest.mark.slow
def test_sigterm_stops_cleanly_and_the_run_resumes_where_it_stopped(tmp_path):
    """SIGTERM (what a scheduler or a session's end sends) saves the state at the current
    step, not the last checkpoint milestone, exits 0, and the same command resumes."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cantabile_core.cli", "train", "--song", "twinkle", "--method", "e2e", "--steps", "400",
           "--warmup", "60", "--checkpoint-every", "100000", "--save-every-minutes", "0", "--eval-every", "100000",
           "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    metrics = out / checkpoints.METRICS
    deadline = time.time() + 240
    while time.time() < deadline:  # wait for the first finished episode
        if metrics.exists() and metrics.read_text().strip():
            break
        time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("the run logged no episodes in time")
    proc.send_signal(signal.SIGTERM)
    log, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, log
    assert "SIGTERM: stopped at step" in log
    stopped_at = json.loads((out / "train_state" / "state.json").read_text())["steps"]
    assert 60 < stopped_at < 400  # saved where it stopped: no milestone fell in between
    assert checkpoints.load_checkpoint(out).config["steps"] == stopped_at
    assert not any(row.get("final") for row in checkpoints.read_metrics(out))  # no final evaluation yet
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"resuming {out} at step {stopped_at:,} of 400" in r.stdout
    assert checkpoints.load_checkpoint(out).config["steps"] == 400


@pytest.mark.slow
def test_a_simulation_worker_outlives_a_sigterm_and_the_learner_stops_it(tmp_path):
    """A SIGTERM to the trainer's process group (the studio's stop) reaches the simulation
    worker too. The worker leaves it to the learner: killed by it, the worker could die
    holding the actor weights' lock or a shared counter's, and the learner would wait on it
    for ever. So a SIGTERM sent to the worker alone leaves it running, and the run finishes."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cantabile_core.cli", "train", "--song", "twinkle", "--method", "e2e", "--steps", "300",
           "--warmup", "60", "--checkpoint-every", "100000", "--save-every-minutes", "0", "--eval-every", "100000",
           "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def simulation_workers():
        found = []
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                stat = Path(f"/proc/{pid}/stat").read_text()
                cmdline = Path(f"/proc/{pid}/cmdline").read_text()
            except OSError:  # a process that ended meanwhile
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == proc.pid and "multiprocessing.spawn" in cmdline:
                found.append(int(pid))
        return found

    deadline = time.time() + 240
    while not simulation_workers() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    workers = simulation_workers()
    if not workers:
        proc.kill()
        pytest.fail("the run started no simulation worker in time")
    os.kill(workers[0], signal.SIGTERM)
    time.sleep(2)
    try:
        state = Path(f"/proc/{workers[0]}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        state = "gone"
    assert state not in ("Z", "X", "gone"), f"the worker died of the SIGTERM (state {state})"
    log, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0, log
    assert checkpoints.load_checkpoint(out).config["steps"] == 300


def test_bad_save_interval_is_refused(tmp_path):
    with pytest.raises(train.TrainError, match="save-every-minutes"):
        tiny_config(tmp_path, save_every_s=-60)
    for option, key in (("--eval-every", "eval_every"), ("--checkpoint-every", "checkpoint_every")):
        with pytest.raises(train.TrainError, match=f"{option} must be a positive number of steps, got 0"):
            tiny_config(tmp_path, **{key: 0})


@pytest.mark.parametrize("changed, setting", [
    (dict(hide_fingering=True), "hide_fingering"),
    (dict(fingering="ot"), "fingering"),
    (dict(seed=1), "seed"),
    (dict(method="e2e"), "method"),
])
def test_resuming_with_other_settings_is_refused(base_run, tmp_path, changed, setting):
    """The same --out with settings that define another run must not quietly go on
    training the saved one under them."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(base_run, out)
    before = (out / checkpoints.METRICS).read_bytes()
    with pytest.raises(train.TrainError, match=f"holds a run with {setting}="):
        train.Trainer(tiny_config(out, **{"method": "robopianist", "steps": 300, **changed}))
    assert (out / checkpoints.METRICS).read_bytes() == before


@pytest.mark.slow
def test_workers_exit_when_the_learner_is_killed(tmp_path):
    """kill -9 of the learner alone must not leave simulation workers behind (they used to
    hang at exit, flushing transitions into a queue nobody reads)."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cantabile_core.cli", "train", "--song", "twinkle", "--method", "e2e", "--steps", "100000",
           "--warmup", "60", "--eval-every", "100000", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    metrics = out / checkpoints.METRICS
    deadline = time.time() + 240
    while not (metrics.exists() and metrics.read_text().strip()):
        if time.time() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail("the run logged no episode in time")
        time.sleep(0.2)
    proc.kill()  # the learner only, not its process group
    proc.wait()

    def group_alive():
        r = subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True, text=True)
        return r.stdout.split()

    deadline = time.time() + 30
    while group_alive() and time.time() < deadline:
        time.sleep(0.5)
    left = group_alive()
    if left:
        os.killpg(proc.pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"


def _wait_for_chunk(stop_signal=None):
    """Trainer._next_chunk on a real multiprocessing queue, with one real (sleeping) worker."""
    ctx = torch.multiprocessing.get_context("spawn")
    out_queue, worker = ctx.Queue(), ctx.Process(target=time.sleep, args=(30,), daemon=True)
    worker.start()
    return out_queue, worker, types.SimpleNamespace(_stop_signal=stop_signal)


def test_a_paused_run_does_not_take_the_pause_for_dead_workers(monkeypatch):
    """After SIGSTOP/SIGCONT (or a machine's sleep) the clock jumps ahead by the pause; the
    learner's patience counts its own empty polls, so the run goes on instead of failing
    with 'simulation workers stopped responding'."""
    out_queue, worker, waiting = _wait_for_chunk()
    real, calls = time.monotonic, []

    def clock():  # a 1000 s pause just after the wait began
        calls.append(1)
        return real() + (1000.0 if len(calls) > 1 else 0.0)

    monkeypatch.setattr(time, "monotonic", clock)
    threading.Timer(0.3, out_queue.put, args=(["transition"],)).start()
    try:
        assert train.Trainer._next_chunk(waiting, out_queue, [worker], poll_s=0.05, patience_polls=40) == ["transition"]
    finally:
        monkeypatch.undo()
        worker.terminate()


def test_waiting_for_workers_gives_up_on_silence_and_stops_on_request():
    out_queue, worker, waiting = _wait_for_chunk()
    try:
        with pytest.raises(RuntimeError, match="stopped responding"):  # alive but silent
            train.Trainer._next_chunk(waiting, out_queue, [worker], poll_s=0.02, patience_polls=5)
        threading.Timer(0.1, setattr, args=(waiting, "_stop_signal", "SIGTERM")).start()
        assert train.Trainer._next_chunk(waiting, out_queue, [worker], poll_s=0.02, patience_polls=10**6) is None
        worker.terminate()
        worker.join()
        waiting._stop_signal = None
        with pytest.raises(RuntimeError, match=r"exit codes \[-15\]"):  # every worker gone: at once
            train.Trainer._next_chunk(waiting, out_queue, [worker], poll_s=0.02, patience_polls=10**6)
    finally:
        worker.terminate()


@pytest.mark.slow
def test_rollout_of_a_checkpoint_is_the_rollout_eval_scores(tmp_path):
    """`cantabile rollout --checkpoint` plays the policy in the task it trained in: a run
    with its labels hidden sees the discovered (OT) assignment, not the song's labels."""
    from cantabile_core import evaluation

    out = tmp_path / "ot"
    train.train(tiny_config(out, hide_fingering=True))
    r = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "rollout", "--song", "twinkle", "--checkpoint", str(out),
                        "--out", str(tmp_path / "rollout")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    written = json.loads((tmp_path / "rollout" / "metrics.json").read_text())
    song = songs_lib.load("twinkle")
    scored = evaluation.evaluate_one(song, out)
    assert written["episode_return"] == scored["episode_return"] and written["note_f1"] == scored["note_f1"]
    ckpt = checkpoints.load_checkpoint(out)
    labels = CantabileEnv(song, TaskConfig(fingering="labels"), seed=0)
    with_labels = rollout.rollout(labels, checkpoints.load_policy(ckpt, labels), seed=0)
    assert with_labels.episode_return != scored["episode_return"]  # the other task would have been told apart


def test_bf16_and_threads_are_decided_per_run(base_run, tmp_path, monkeypatch):
    """bf16 follows the hardware unless forced, also on resume (the saved learner state
    does not depend on it), and the checkpoint records what the learner ran with: every
    core, unless --threads or OMP_NUM_THREADS says otherwise."""
    import shutil

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # the default checked first: every core

    assert train.Trainer(tiny_config(tmp_path / "off", bf16="off", threads=1)).learner.options.bf16 is False
    assert train.Trainer(tiny_config(tmp_path / "on", bf16="on")).learner.options.bf16 is True
    out = tmp_path / "resumed"
    shutil.copytree(base_run, out)
    trainer = train.Trainer(tiny_config(out, method="robopianist", steps=300))
    assert trainer.learner.options.bf16 is hardware.native_bf16(torch.device("cpu"))
    recorded = trainer.checkpoint_config(trainer.steps)
    assert recorded["learner"] == {"bf16": trainer.learner.options.bf16, "compiled": False, "threads": os.cpu_count()}
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert hardware.learner_threads(trainer.config) == 3
    assert hardware.learner_threads(tiny_config(tmp_path / "two", threads=2)) == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "lots")  # not a count: every core
    assert hardware.learner_threads(trainer.config) == os.cpu_count()
    for bad, message in ((dict(bf16="maybe"), "--bf16 must be auto, on or off, got 'maybe'"),
                         (dict(threads=0), "--threads must be at least 1, got 0")):
        with pytest.raises(train.TrainError, match=message):
            tiny_config(tmp_path, **bad)
