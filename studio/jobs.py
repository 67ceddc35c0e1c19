"""Training jobs started from the studio: separate processes, queued, persistent. A job
may also rehearse the song (`cantabile rehearse`) instead of training on it.

Each job is a directory under DATA/jobs/<id>/ holding job.json (its record, replaced
atomically), train.log (the trainer's output) and run/ (the checkpoint directory that
`cantabile train` writes and resumes). At most `max_running` jobs run at once; the rest
wait in a queue. Records survive a studio restart: a job whose process is gone when the
studio comes back is marked failed with the tail of its log, and its checkpoints stay
loadable.
"""

import json
import os
import re
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path
from typing import Dict, List, Optional

from cantabile_core import checkpoints, launch
from cantabile_core.files import atomic_write_bytes
from cantabile_core.protocols import MAX_STEPS, METHODS
from cantabile_core.rl.hardware import core_share

TERMINAL = ("done", "failed", "cancelled")
# Besides training: a rehearsal (`cantabile rehearse`), the kinematic pianist correcting its
# strikes' velocities by playing the song over and over. It has no steps, base or seed of
# its own: `iterations` performances at each rehearsed intensity.
REHEARSE = "rehearse"
JOB_METHODS = METHODS + (REHEARSE,)
MAX_ITERATIONS = 50
JOB_ID = re.compile(r"\d{8}-\d{6}-[0-9a-f]{4}")  # what `submit` generates: the only names a request may reach
MAX_SEED = 2**32 - 1  # what numpy's and torch's seeding accept everywhere
MIN_STEPS = 1_000  # a short job warms up on a fifth of its steps (200 here), then updates on every step


class JobError(ValueError):
    """A job request that is not valid (422)."""


class UnknownJob(JobError):
    """No job has this id (404)."""


class JobConflict(JobError):
    """The job is in a state that does not allow this (409)."""


def _alive(pid: Optional[int]) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    try:  # a zombie child counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return True


LOG_TAIL_LINES = 30  # of a job's log, shown on the page when it ends


def tail(path: Path) -> str:
    return launch.tail(path, LOG_TAIL_LINES)


class JobManager:
    def __init__(self, jobs_dir: Path, max_running: int = 1, poll_s: float = 0.5):
        self.dir = Path(jobs_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.max_running = max_running
        self.poll_s = poll_s
        self.lock = threading.RLock()
        self._procs: Dict[str, subprocess.Popen] = {}
        self._recover()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="cantabile-jobs", daemon=True)
        self._thread.start()

    # Records.

    def _path(self, job_id: str) -> Path:
        """A job's record; JobError for an id `submit` could not have made (so '..' never reaches a path)."""
        if not JOB_ID.fullmatch(job_id):
            raise UnknownJob(f"no job {job_id!r}")
        return self.dir / job_id / "job.json"

    def _write(self, job: Dict) -> None:
        atomic_write_bytes(self._path(job["id"]), (json.dumps(job, indent=2) + "\n").encode())

    def _read(self, job_id: str) -> Dict:
        return json.loads(self._path(job_id).read_text())

    def _finished(self, job: Dict) -> bool:
        """Whether a job's checkpoint reached its budget (how an adopted job's end is judged)."""
        return launch.finished(self.dir / job["id"] / "run", job["steps"])

    def _end(self, job: Dict, error: Optional[str] = None, **fields) -> None:
        """Records a job's end: done without an error, failed with it (and its log's tail)."""
        job.update(fields, status="failed" if error else "done", finished=time.time())
        if error:
            job.update(error=error, log_tail=tail(self.dir / job["id"] / "train.log"))
        self._write(job)

    def _recover(self) -> None:
        """Jobs that were running when a previous studio stopped: failed, unless still alive."""
        for record in self.dir.glob("*/job.json"):
            try:
                job = json.loads(record.read_text())
            except json.JSONDecodeError:
                continue
            if job["status"] == "running" and not _alive(job.get("pid")):
                self._end(job, None if self._finished(job) else
                          "the studio stopped while this job ran; its last checkpoint is kept")

    # API.

    def submit(self, song: str, method: str, steps: int = 0, seed: int = 0, intensity_randomization: bool = False,
               base: Optional[Path] = None, base_id: Optional[str] = None, song_arg: Optional[str] = None,
               iterations: Optional[int] = None) -> Dict:
        """Queues a job. `song` is the studio's name for it, `song_arg` what `cantabile train --song` gets."""
        if method not in JOB_METHODS:
            raise JobError(f"unknown method {method!r}; valid: {', '.join(JOB_METHODS)}")
        if method == REHEARSE:
            return self._submit_rehearsal(song, base, intensity_randomization, song_arg, iterations)
        if iterations is not None:
            raise JobError(f"iterations are for a rehearsal, not {method!r}")
        if not isinstance(steps, int) or isinstance(steps, bool) or not MIN_STEPS <= steps <= MAX_STEPS:
            raise JobError(f"steps must be an integer in {MIN_STEPS:,}..{MAX_STEPS:,} (the warm-up plus updates, "
                           f"at most the paper protocol's budget), got {steps!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
            raise JobError(f"seed must be an integer in 0..{MAX_SEED}, got {seed!r}")
        if method == "residual" and base is None:
            raise JobError("a residual job needs a base policy")
        if method != "residual" and base is not None:
            raise JobError(f"a base policy is only for residual jobs, not {method!r}")
        return self._queue({"song": song, "method": method, "steps": steps, "seed": seed,
                            "intensity_randomization": bool(intensity_randomization), "base": str(base) if base else None,
                            "base_id": base_id, "song_arg": song_arg or song})

    def _submit_rehearsal(self, song: str, base, intensity_randomization: bool, song_arg: Optional[str],
                          iterations: Optional[int]) -> Dict:
        if base is not None or intensity_randomization:
            raise JobError("a rehearsal plays the kinematic pianist itself, at the intensities it rehearses: "
                           "it takes no base policy and no intensity randomisation")
        if iterations is not None and (not isinstance(iterations, int) or isinstance(iterations, bool)
                                       or not 1 <= iterations <= MAX_ITERATIONS):
            raise JobError(f"iterations must be an integer in 1..{MAX_ITERATIONS}, got {iterations!r}")
        return self._queue({"song": song, "method": REHEARSE, "steps": 0, "seed": 0, "intensity_randomization": False,
                            "base": None, "base_id": None, "song_arg": song_arg or song, "iterations": iterations})

    def _queue(self, fields: Dict) -> Dict:
        job_id = time.strftime("%Y%m%d-%H%M%S") + "-" + uuid.uuid4().hex[:4]
        job = {"id": job_id, **fields, "status": "queued", "created": time.time(), "pid": None}
        (self.dir / job_id).mkdir(parents=True)
        self._write(job)
        self._schedule()
        return self.get(job_id)

    def list(self) -> List[Dict]:
        jobs = []
        for record in sorted(self.dir.glob("*/job.json"), reverse=True):
            try:
                jobs.append(self._summary(json.loads(record.read_text())))
            except json.JSONDecodeError:
                continue
        return jobs

    def get(self, job_id: str) -> Dict:
        if not self._path(job_id).is_file():
            raise UnknownJob(f"no job {job_id!r}")
        job = self._summary(self._read(job_id))
        rows = checkpoints.read_metrics(self.dir / job_id / "run")
        job["curve"] = [
            {k: r.get(k) for k in ("step", "episode_return", "eval/note_f1", "eval/onset_f1", "eval/velocity_f1")}
            for r in rows
        ]
        job["log_tail"] = tail(self.dir / job_id / "train.log")
        return job

    def cancel(self, job_id: str) -> Dict:
        with self.lock:
            job = self._read(job_id) if self._path(job_id).is_file() else None
            if job is None:
                raise UnknownJob(f"no job {job_id!r}")
            if job["status"] in TERMINAL:
                raise JobConflict(f"job {job_id} already {job['status']}")
            proc = self._procs.pop(job_id, None)
            if proc is not None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            elif job["status"] == "running" and _alive(job.get("pid")):  # adopted from an earlier studio
                try:
                    os.killpg(job["pid"], signal.SIGTERM)
                except ProcessLookupError:
                    pass
                deadline = time.time() + 10
                while _alive(job["pid"]) and time.time() < deadline:
                    time.sleep(0.1)
                if _alive(job["pid"]):
                    os.killpg(job["pid"], signal.SIGKILL)
            job.update(status="cancelled", finished=time.time(), log_tail=tail(self.dir / job_id / "train.log"))
            self._write(job)
        self._schedule()
        return self.get(job_id)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    # Scheduling.

    def _summary(self, job: Dict) -> Dict:
        rows = checkpoints.read_metrics(self.dir / job["id"] / "run")
        episodes = [r for r in rows if "episode_return" in r]
        last = rows[-1] if rows else {}
        job = dict(job)
        job["progress_steps"] = last.get("step", 0)
        job["sps"] = episodes[-1].get("sps") if episodes else None
        job["last_return"] = episodes[-1]["episode_return"] if episodes else None
        job["has_checkpoint"] = checkpoints.is_checkpoint(self.dir / job["id"] / "run")
        return job

    def learner_threads(self) -> int:
        """A job's learner threads: the cores the studio's live performance leaves, shared
        among the jobs that may run at once (at least one each)."""
        return core_share(self.max_running, reserved=1)

    def _command(self, job: Dict) -> List[str]:
        if job["method"] == REHEARSE:
            return launch.rehearse_command(job["song_arg"], self.dir / job["id"] / "run", iterations=job.get("iterations"))
        extra = ["--eval-every", str(max(min(10_000, job["steps"] // 4), 1)),
                 "--checkpoint-every", str(max(min(25_000, job["steps"] // 2), 1))]
        if job["steps"] < 20_000:
            extra += ["--warmup", str(max(job["steps"] // 5, 1))]  # short jobs learn within their budget
        if job["intensity_randomization"]:
            extra.append("--intensity-randomization")
        return launch.train_command(job["song_arg"], job["method"], self.dir / job["id"] / "run", steps=job["steps"],
                                    seed=job["seed"], base=job["base"] or None, threads=self.learner_threads(), extra=extra)

    def _schedule(self) -> None:
        with self.lock:
            running = [j for j in self._all() if j["status"] == "running"]
            queued = sorted((j for j in self._all() if j["status"] == "queued"), key=lambda j: j["created"])
            for job in queued[: max(self.max_running - len(running), 0)]:
                proc = launch.start(self._command(job), self.dir / job["id"] / "train.log", own_session=True)
                self._procs[job["id"]] = proc
                job.update(status="running", started=time.time(), pid=proc.pid)
                self._write(job)

    def _all(self) -> List[Dict]:
        out = []
        for record in self.dir.glob("*/job.json"):
            try:
                out.append(json.loads(record.read_text()))
            except json.JSONDecodeError:
                continue
        return out

    def _loop(self) -> None:
        while not self._stop.is_set():
            with self.lock:
                for job_id, proc in list(self._procs.items()):
                    rc = proc.poll()
                    if rc is None:
                        continue
                    self._procs.pop(job_id)
                    job = self._read(job_id)
                    if job["status"] == "cancelled":
                        continue
                    if rc == 0 and self._finished(job):
                        self._end(job, returncode=rc)
                    elif rc == 0 and job["method"] == REHEARSE:
                        self._end(job, "the rehearsal ended without writing its checkpoint", returncode=rc)
                    elif rc == 0:  # a trainer sent SIGTERM/SIGINT from outside saves and exits 0 short of its budget
                        self._end(job, f"the trainer was stopped before its {job['steps']:,} steps; "
                                       "its last checkpoint is kept", returncode=rc)
                    else:
                        self._end(job, f"the trainer exited with code {rc}", returncode=rc)
                for job in self._all():  # jobs adopted from an earlier studio, once their process ends
                    if job["status"] == "running" and job["id"] not in self._procs and not _alive(job.get("pid")):
                        self._end(job, None if self._finished(job) else "the training process disappeared")
            self._schedule()
            self._stop.wait(self.poll_s)
