"""`cantabile-studio`: the page, its API and the 3D scene, from one command.

    cantabile-studio --song clair_de_lune [--checkpoint DIR] [--host 127.0.0.1] [--port 8080]

A FastAPI app under uvicorn serves the page (web_assets/) and its API on --port; a viser
server streams the 3D scene on the next free port; the page embeds it. Binds to
127.0.0.1 unless told otherwise.
"""

import argparse
import asyncio
import json
import os
import secrets
import shutil
import socket
import sys
import threading
from pathlib import Path
from typing import Optional, Union

from fastapi import FastAPI, File, HTTPException, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from pydantic import BaseModel

from cantabile_core import audio, checkpoints, constants as C, performance as perf_io, songs
from cantabile_core.cli.args import positive_int
from cantabile_core.env import CantabileEnv

from studio.guard import Guard, allowed_hosts, host_name
from studio.jobs import JOB_METHODS, JobConflict, JobError, JobManager, UnknownJob
from studio.library import KINEMATIC, MAX_UPLOAD_BYTES, Library, LibraryError, TooLarge, UnknownName
from studio.session import SPEEDS, LiveSession
from studio.video_export import VideoExport

import web_assets

WEB_ASSETS = Path(web_assets.__file__).resolve().parent
ASSET_SUFFIXES = (".html", ".js", ".css")
DEFAULT_DATA_DIR = Path.home() / ".cantabile" / "studio"
STREAM_PERIOD_S = 0.1  # how often /api/stream looks for news: two control steps at 1x
STREAM_RETRY_MS = 1000  # how soon a browser reconnects a dropped stream


class Studio:
    """The studio's state: one live session (shared by every tab), the library, the jobs."""

    def __init__(self, song: Union[str, songs.Song], data_dir: Path, checkpoint: Optional[Path] = None,
                 viser_port: Optional[int] = None, host: str = "127.0.0.1", max_jobs: int = 1,
                 policy_id: Optional[str] = None, autoplay: bool = False, library: Optional[Library] = None):
        """`song` is a name, or the song `library` (a Library on `data_dir`) already loaded.
        With `autoplay` off (the command's way) the performance waits at step 0 until a
        page presses Play (the page does so once its 3D view has loaded)."""
        import viser

        self.host = host
        self.autoplay = autoplay
        self.library = library if library is not None else Library(data_dir, checkpoint)
        shutil.rmtree(self.library.data_dir / "renders", ignore_errors=True)  # caches; a killed render left half of one
        self.jobs = JobManager(self.library.jobs_dir, max_jobs)
        self.viser = viser.ViserServer(host=host, port=viser_port or free_port(host), verbose=False)
        self.viser.gui.configure_theme(show_logo=False, show_share_button=False)
        self.viser.gui.main_panel.minimize()  # the page has its own controls; keep the scene clear
        self.lock = threading.RLock()
        self.render_lock = threading.Lock()
        self.video = VideoExport(self.library.data_dir / "video")
        self.session: Optional[LiveSession] = None
        self.renders = {}
        song_obj = self.library.load_song(song) if isinstance(song, str) else song
        name = song_obj.name
        policy = self.library.policy(name, policy_id) if policy_id else self.library.default_policy(name)
        self._start(song_obj, policy, 1.0)

    def _start(self, song, policy, intensity: float) -> None:
        with self.lock:
            speed = self.session.speed if self.session else 1.0
            if self.session is not None:
                self.session.close()
            self.viser.scene.reset()
            self.session = LiveSession(song, policy, self.viser, intensity, speed, playing=self.autoplay)
            self.autoplay = True  # a song or policy chosen from the page plays at once

    def switch(self, song_name: Optional[str] = None, policy_id: Optional[str] = None) -> None:
        """Validates first, so a bad request leaves the running performance untouched."""
        name = song_name or self.session.song.name
        song = self.library.load_song(name) if song_name else self.session.song
        if policy_id is None:
            policy = self.library.default_policy(name) if song_name else self.session.policy_entry
        else:
            policy = self.library.policy(name, policy_id)
        if policy.path is not None:  # the task the policy trained in must exist on this song
            config = checkpoints.read_config(policy.path)
            try:
                env = CantabileEnv(song, checkpoints.task_config(config))
            except ValueError as error:
                raise checkpoints.CheckpointError(f"{policy.label} cannot play {song.name}: {error}") from None
            checkpoints.check_compatible(config, env)
        self._start(song, policy, self.session.intensity)

    def render(self, reuse: bool = True) -> dict:
        """Renders the current performance and its reference to files under the data dir.

        With `reuse`, the last render is served while the performance has not moved on.
        Renders are numbered and written whole before they are published, so a page that
        is playing one keeps it (and can seek in it) while a newer one is made.
        """
        with self.render_lock:
            s = self.session
            key = (s.generation, len(s.key_states), s.song.name, s.policy_entry.id)
            if reuse and self.renders.get("key") == key:
                return self.renders
            files = s.performance_files()
            number = self.renders.get("number", 0) + 1
            directory = self.library.data_dir / "renders" / str(number)
            partial = directory.with_name(f".{number}.partial")  # published whole, by one rename
            shutil.rmtree(partial, ignore_errors=True)
            perf_io.write_midi(files["performance_midi"], partial / "performance.mid")
            perf_io.write_midi(files["reference_midi"], partial / "reference.mid")
            audio.write_wav(audio.render(files["performance_midi"]), partial / "performance.wav")
            audio.write_wav(audio.render(files["reference_midi"]), partial / "reference.wav")
            shutil.rmtree(directory, ignore_errors=True)
            os.replace(partial, directory)
            old = self.library.data_dir / "renders" / str(number - 2)
            if old.is_dir():
                shutil.rmtree(old, ignore_errors=True)
            self.renders = {"key": key, "number": number, "dir": directory, "steps": files["steps"],
                            "intensity": intensity_label(s.env.task.performance.intensity or [s.intensity])}
            return self.renders

    def export_name(self, suffix: str, intensity: Optional[str] = None) -> str:
        """song_policy_cINTENSITY (the c actually played; a range if it changed)."""
        s = self.session
        safe = lambda text: "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in text)
        return f"{safe(s.song.name)}_{safe(s.policy_entry.id)}_{intensity or self.renders['intensity']}.{suffix}"

    def start_video(self, fps: int) -> dict:
        """Exports the performance so far (its song, policy and c at every step) as an MP4."""
        s = self.session
        with s.lock:
            steps = len(s.key_states)
            schedule = list(s.env.task.performance.intensity[:steps])
        name = self.export_name("mp4", intensity_label(schedule or [s.intensity]))
        return self.video.start(self.library.train_argument(s.song.name), s.policy_entry.rollout_source, schedule,
                                steps, fps, name)

    def close(self) -> None:
        self.video.close()
        if self.session is not None:
            self.session.close()
        self.jobs.close()
        self.viser.stop()


def intensity_label(played) -> str:
    """c0.80, or c0.60-1.20 when c changed during the performance."""
    played = sorted(set(played))
    return f"c{played[0]:.2f}" + (f"-{played[-1]:.2f}" if len(played) > 1 else "")


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class IntensityBody(BaseModel):
    c: float


class ControlBody(BaseModel):
    action: str
    speed: Optional[float] = None


class SelectBody(BaseModel):
    song: Optional[str] = None
    policy: Optional[str] = None


VIDEO_FPS = (5, 10, 20)


class VideoBody(BaseModel):
    fps: int = 20


class JobBody(BaseModel):
    song: str  # the studio's name of the song to train (sent, not taken from what plays now)
    method: str  # a training method, or rehearse
    steps: int = 0  # a training job's budget
    seed: int = 0
    intensity_randomization: bool = False
    base: Optional[str] = None  # a policy id of that song
    iterations: Optional[int] = None  # a rehearsal's performances per intensity (its default when None)


# Status codes by exception type (most specific first); anything else in these families is 400.
STATUS = ((UnknownName, 404), (UnknownJob, 404), (TooLarge, 413), (JobConflict, 409), (JobError, 422),
          (checkpoints.CheckpointError, 400), (songs.SongError, 400), (LibraryError, 400), (ValueError, 422))


def status_of(error: Exception) -> int:
    return next(code for kind, code in STATUS if isinstance(error, kind))


def create_app(studio: Studio, port: int = 8080, allow_hosts=(), token: Optional[str] = None) -> FastAPI:
    """The page and its API. Only Host headers naming this studio are served, changes only
    from its own page, and with a `token` only to whoever has it (studio/guard.py); every
    error is `{"error": "..."}`."""
    app = FastAPI(title="Cantabile Studio")
    app.add_middleware(Guard, hosts=allowed_hosts(studio.host, port, allow_hosts), token=token)

    def bad(error, code: Optional[int] = None):
        raise HTTPException(status_code=code or status_of(error), detail=str(error))

    @app.exception_handler(HTTPException)
    async def _http_error(request: Request, exc: HTTPException):
        return JSONResponse({"error": exc.detail}, status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        problems = []
        for e in exc.errors():
            where = ".".join(str(part) for part in e.get("loc", ()) if part != "body") or "body"
            problems.append(f"{where}: {e.get('msg', 'invalid')}")
        return JSONResponse({"error": "; ".join(problems)}, status_code=422)

    @app.get("/")
    def index():
        return FileResponse(WEB_ASSETS / "index.html")

    @app.get("/assets/{name}")
    def asset(name: str):
        allowed = {p.name: p for p in WEB_ASSETS.iterdir() if p.is_file() and p.suffix in ASSET_SUFFIXES}
        if name not in allowed:
            bad(f"no asset {name!r}", 404)
        return FileResponse(allowed[name])

    def live_state() -> dict:
        """What changes as the song plays: step, flags, c, running totals."""
        s = studio.session
        return {**s.state(), "totals": s.totals()}

    def catalog() -> dict:
        """What changes only when the library or the song does: songs, policies, choices."""
        return {"viser_port": studio.viser.get_port(), "speeds": SPEEDS, "methods": JOB_METHODS,
                "intensity_range": [C.INTENSITY_MIN, C.INTENSITY_MAX],
                "songs": studio.library.song_names(), "policies": studio.library.as_dicts(studio.session.song.name)}

    def roll_increment(since: int, generation: int, notes_version: int, window: int = -1) -> dict:
        """The onsets after `since`, and the score notes of the roll's window
        (`LiveSession.roll_window`) only when their targets changed since `notes_version`
        or the window moved on from the one starting at step `window`: a long song's notes
        are sent a minute at a time, and only when they change."""
        s = studio.session
        if generation != s.generation:
            since, notes_version = 0, -1
        start, end = s.roll_window()
        notes = s.window_notes(start, end)  # (cached) before the version is read, so the two agree
        version = s.notes_version
        changed = notes_version != version or window != start
        return {"generation": s.generation, "step": s.step, "steps": s.env.steps_per_episode, "intensity": s.intensity,
                "window": [start, end], "notes_version": version, "notes": notes if changed else None,
                "onsets": s.onsets_since(max(since, 0)), "since": max(since, 0)}

    @app.get("/api/state")
    def state():
        return {**live_state(), **catalog()}

    @app.get("/api/roll")
    def roll(since: int = 0, generation: int = -1, notes_version: int = -1, window: int = -1):
        return roll_increment(since, generation, notes_version, window)

    @app.get("/api/stream")
    async def stream(request: Request):
        """Server-Sent Events: the page's view of the performance, pushed. Every
        STREAM_PERIOD_S it sends what changed since its last message: `state` (step,
        totals), `catalog` (songs, policies) and `roll` (new onsets, and the score notes when
        their targets changed). Each viewer reads the session's cached figures from a worker
        thread; the simulation thread never waits for a viewer, and a slow viewer only
        receives fewer, larger increments."""

        def increments(sent: dict) -> list:
            events = []
            for name, payload in (("catalog", catalog()), ("state", live_state())):
                text = json.dumps(payload)
                if text != sent.get(name):
                    sent[name] = text
                    events.append((name, text))
            r = roll_increment(sent["since"], sent["generation"], sent["notes_version"], sent["window"])
            if r["generation"] != sent["generation"] or r["onsets"] or r["notes"] is not None:
                sent["since"] = r["since"] + len(r["onsets"])
                sent["generation"], sent["notes_version"], sent["window"] = r["generation"], r["notes_version"], r["window"][0]
                events.append(("roll", json.dumps(r)))
            return events

        async def events():
            sent = {"since": 0, "generation": -1, "notes_version": -1, "window": -1}
            yield f"retry: {STREAM_RETRY_MS}\n\n"
            while not await request.is_disconnected():
                for name, text in await run_in_threadpool(increments, sent):
                    yield f"event: {name}\ndata: {text}\n\n"
                await asyncio.sleep(STREAM_PERIOD_S)

        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    @app.post("/api/intensity")
    def intensity(body: IntensityBody):
        try:
            studio.session.set_intensity(body.c)
        except ValueError as error:
            bad(error, 422)
        return {"intensity": body.c, "applies_at_step": studio.session.step}

    @app.post("/api/control")
    def control(body: ControlBody):
        s = studio.session
        if body.action == "play":
            if s.finished:  # Play on a finished song plays it again
                s.restart()
            else:
                s.set_playing(True)
        elif body.action == "pause":
            s.set_playing(False)
        elif body.action == "restart":
            s.restart()
        elif body.action == "speed":
            if body.speed not in SPEEDS:  # the unpaced mode is for benchmarks, not the page
                bad(f"speed must be one of {', '.join(map(str, SPEEDS))}, got {body.speed}", 422)
            s.set_speed(float(body.speed))
        else:
            bad(f"unknown action {body.action!r}; valid: play, pause, restart, speed", 422)
        return s.state()

    @app.post("/api/select")
    def select(body: SelectBody):
        try:
            studio.switch(body.song, body.policy)
        except (LibraryError, checkpoints.CheckpointError, songs.SongError) as error:
            bad(error)
        return studio.session.state()

    @app.post("/api/render")
    def render():
        r = studio.render(reuse=False)
        return {"steps": r["steps"], "render": r["number"]}

    @app.get("/api/audio/{which}")
    def audio_file(which: str, render: Optional[int] = None):
        """A render's audio (the latest, or ?render=N while it is kept); seekable (Range)."""
        if which not in ("performance.wav", "reference.wav"):
            bad(f"no audio {which!r}; valid: performance.wav, reference.wav", 404)
        r = studio.renders if studio.renders else studio.render()
        directory = r["dir"] if render is None else studio.library.data_dir / "renders" / str(int(render))
        if not (directory / which).is_file():
            bad(f"render {render} is no longer kept; render again", 404)
        return FileResponse(directory / which, media_type="audio/wav")

    @app.get("/api/export/{kind}")
    def export(kind: str):
        files = {"midi": ("performance.mid", "audio/midi", "mid"), "wav": ("performance.wav", "audio/wav", "wav")}
        if kind not in files:
            bad(f"no export {kind!r}; valid: midi, wav", 404)
        key, media, suffix = files[kind]
        r = studio.render()  # the performance as it stands (reused if it has not moved on)
        return FileResponse(r["dir"] / key, media_type=media, filename=studio.export_name(suffix))

    @app.post("/api/video")
    def video_start(body: VideoBody):
        if body.fps not in VIDEO_FPS:
            bad(f"fps must be one of {', '.join(map(str, VIDEO_FPS))}, got {body.fps}", 422)
        try:
            return studio.start_video(body.fps)
        except RuntimeError as error:
            bad(error, 409)
        except ValueError as error:
            bad(error, 409)

    @app.get("/api/video")
    def video_status():
        return studio.video.status()

    @app.get("/api/video/file")
    def video_file():
        path = studio.video.file()
        if path is None:
            bad("no finished video export; start one with POST /api/video", 404)
        return FileResponse(path, media_type="video/mp4", filename=studio.video.status()["name"])

    @app.post("/api/upload")
    async def upload(file: UploadFile = File(...)):
        data = await file.read(MAX_UPLOAD_BYTES + 1)
        try:  # read in a child process, waited for off the event loop
            name, info = await run_in_threadpool(studio.library.store_upload, file.filename or "upload.mid", data,
                                                 studio.session.song.name)
        except LibraryError as error:
            bad(error)
        return {"song": name, "info": info}

    @app.get("/api/jobs")
    def jobs():
        return {"jobs": studio.jobs.list(), "max_running": studio.jobs.max_running}

    @app.get("/api/jobs/{job_id}")
    def job(job_id: str):
        try:
            return studio.jobs.get(job_id)
        except JobError as error:
            bad(error)

    @app.post("/api/jobs")
    def submit(body: JobBody):
        song = body.song
        try:
            if song not in studio.library.song_names():
                raise UnknownName(f"unknown song {song!r}; known songs: {', '.join(studio.library.song_names())}")
            base = None
            if body.base:
                entry = studio.library.policy(song, body.base)
                base = "kinematic" if entry.id == KINEMATIC.id else entry.path
                if base is None:
                    raise JobError(f"{entry.label} cannot be a base: choose the kinematic pianist or a trained policy")
            return studio.jobs.submit(song, body.method, body.steps, body.seed, body.intensity_randomization, base,
                                      body.base, song_arg=studio.library.train_argument(song), iterations=body.iterations)
        except (JobError, LibraryError) as error:
            bad(error)

    @app.post("/api/jobs/{job_id}/cancel")
    def cancel(job_id: str):
        try:
            return studio.jobs.cancel(job_id)
        except JobError as error:
            bad(error)

    return app


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cantabile-studio", description="Watch, hear and steer a robot piano performance.")
    p.add_argument("--song", default="clair_de_lune", help="a bundled song name (see `cantabile songs`)")
    p.add_argument("--checkpoint", type=Path, default=None, help="a checkpoint directory to play")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="also answer requests whose Host is NAME (when serving the studio under that name on purpose)")
    p.add_argument("--no-token", action="store_true",
                   help="serve without the per-launch token (only on a machine no one else uses)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--viser-port", type=int, default=None, help="port of the 3D scene (default: a free one)")
    p.add_argument("--data-dir", type=Path, default=DEFAULT_DATA_DIR, help="uploads and training jobs")
    p.add_argument("--max-jobs", type=positive_int, default=1, help="training jobs that may run at once")
    return p


def main(argv=None) -> int:
    import uvicorn

    args = build_parser().parse_args(argv)
    library = Library(args.data_dir, args.checkpoint)
    try:
        song = library.load_song(args.song)
    except LibraryError as error:
        print(f"cantabile-studio: error: {error}", file=sys.stderr)
        return 2
    if args.checkpoint is not None:
        try:
            config = checkpoints.read_config(args.checkpoint)  # the weights are read once, by the session
        except checkpoints.CheckpointError as error:
            print(f"cantabile-studio: error: {error}", file=sys.stderr)
            return 2
        if config["song"] != Library.checkpoint_song_name(args.song):
            print(f"cantabile-studio: error: {args.checkpoint} was trained on {config['song']!r}, not {args.song!r}", file=sys.stderr)
            return 2
    studio = Studio(song, args.data_dir, args.checkpoint, args.viser_port, args.host, args.max_jobs,
                    "cli" if args.checkpoint else None, library=library)
    # Bind before announcing the URL, so whoever waits for it can connect at once.
    sock = socket.socket(socket.AF_INET6 if ":" in args.host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host, args.port))
    except OSError as error:
        studio.close()
        print(f"cantabile-studio: error: cannot listen on {args.host}:{args.port}: {error}", file=sys.stderr)
        return 2
    sock.listen(128)
    token = None if args.no_token else secrets.token_urlsafe(18)
    app = create_app(studio, args.port, args.allow_host, token)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    query = f"?token={token}" if token else ""
    print(f"Cantabile Studio: open http://{host_name(args.host)}:{args.port}/{query}", flush=True)
    try:
        server.run(sockets=[sock])
    finally:
        studio.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
