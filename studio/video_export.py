"""The studio's "Export video": the current performance as an MP4 with sound, made in the background.

The live performance is deterministic (seed 0, one thread), so the export replays it in
a child process: the same song and policy, the intensity command c the live session
had at each of its steps so far, rendered and muxed by `cantabile_core.video`. A child
process, so neither the server's event loop nor the live performance waits on it (the
renderer and the encoder would hold the GIL for minutes). One export runs at a time; its
progress is polled by the page; the file is published by rename only when whole.
"""

import multiprocessing
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional

from cantabile_core import evaluation, rollout, songs, video


def _export(song_arg: str, policy_source, schedule: List[float], steps: int, fps: int, out: str, conn) -> None:
    """In the child: replay, render, write; progress and the result go back through `conn`."""
    try:
        env, policy = rollout.build_policy(policy_source, songs.load(song_arg), schedule[0] if schedule else 1.0)
        with evaluation._one_thread():
            written = video.performance_video(env, policy, Path(out), fps, intensity_schedule=schedule, steps=steps,
                                              on_frame=lambda done, total: conn.send(("progress", done, total)))
        conn.send(("done", written))
    except Exception as error:  # reported on the page
        conn.send(("failed", f"{type(error).__name__}: {error}"))


class VideoExport:
    def __init__(self, directory: Path):
        self.directory = Path(directory)
        self.lock = threading.Lock()
        self.state: Dict = {"status": "idle"}
        self._proc = None

    def start(self, song_arg: str, policy_source, schedule: List[float], steps: int, fps: int, name: str) -> Dict:
        with self.lock:
            if self.state["status"] == "running":
                raise RuntimeError("a video export is already running; wait for it")
            if steps < 1:
                raise ValueError("the performance has not started yet: play it, then export")
            self.directory.mkdir(parents=True, exist_ok=True)
            out = self.directory / "performance.mp4"
            ctx = multiprocessing.get_context("spawn")
            receive, send = ctx.Pipe(duplex=False)
            self._proc = ctx.Process(target=_export, args=(song_arg, policy_source, schedule, steps, fps, str(out), send),
                                     daemon=True)
            self._proc.start()
            send.close()
            self.state = {"status": "running", "done": 0, "total": None, "name": name, "started": time.time(),
                          "steps": steps, "fps": fps}
            threading.Thread(target=self._follow, args=(receive, out), daemon=True).start()
            return dict(self.state)

    def _follow(self, receive, out: Path) -> None:
        while True:
            try:
                message = receive.recv()
            except EOFError:
                message = ("failed", "the export process stopped without an answer")
            with self.lock:
                if message[0] == "progress":
                    self.state.update(done=message[1], total=message[2])
                    continue
                if message[0] == "done":
                    self.state.update(status="done", path=str(out), seconds=round(time.time() - self.state["started"], 1),
                                      video_s=message[1]["video_s"])
                else:
                    self.state.update(status="failed", error=message[1])
            break
        receive.close()
        if self._proc is not None:
            self._proc.join(timeout=10)

    def status(self) -> Dict:
        with self.lock:
            return {k: v for k, v in self.state.items() if k != "path"}

    def file(self) -> Optional[Path]:
        with self.lock:
            if self.state["status"] == "done" and Path(self.state["path"]).is_file():
                return Path(self.state["path"])
            return None

    def close(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
