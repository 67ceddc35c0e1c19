"""Studio real-time factor with 0 (the baseline, same run), 1, 4 and 8 viewers, and the
latency of a control request.

Starts a real studio (simulation + policy + viser scene + the FastAPI app under uvicorn)
in this process. Each viewer, in a child process, is what an open page costs: a viser
websocket client draining every scene message, and the page's own feed: the pushed
stream (/api/stream, as the page reads it) or, with `--feed poll`, the polls the page
falls back to (/api/state every 300 ms, /api/roll increments every 250 ms). Measures,
per viewer count:

  paced RTF          simulated seconds per wall second at playback speed 1.0 (1.0 = real time)
  control p95        the 95th percentile of POST /api/intensity round trips, one every 0.5 s

and, at speed 1.0, the delay from an intensity change to the first control step that
uses it (in steps and milliseconds).

    python benchmarks/studio_realtime.py [--song clair_de_lune] [--seconds 10] [--viewers 1 4 8] [--feed stream|poll]
"""

import argparse
import asyncio
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from studio.server import Studio
from studio.session import MAX_SPEED


def _viewer_process(http_port: int, viser_port: int, n: int, seconds: float, feed: str, conn) -> None:
    """In a child process (so the clients do not compete for the studio's GIL): n viewers,
    each a viser websocket client draining every message plus the page's feed (`feed`:
    the pushed stream, or the polls), and one control client changing the intensity every
    0.5 s whose request latencies are sent back."""
    import msgspec
    import httpx
    import viser
    import websockets

    base = f"http://127.0.0.1:{http_port}"
    received = [0] * n
    pushed = [0] * n
    latencies = []

    async def scene(i: int, stop: asyncio.Event):
        async with websockets.connect(f"ws://127.0.0.1:{viser_port}", subprotocols=[f"viser-v{viser.__version__}"],
                                      max_size=None) as ws:
            # A browser viewer announces its camera first; the server then treats it as a client.
            await ws.send(msgspec.msgpack.encode({
                "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.55, 0.0, 0.75],
                "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
                "look_at": [0.0, 0.0, 0.05], "up_direction": [0.0, 0.0, 1.0],
            }))
            while not stop.is_set():
                try:
                    message = await asyncio.wait_for(ws.recv(), 0.5)
                except asyncio.TimeoutError:
                    continue
                received[i] += len(message)

    async def polls(client, stop: asyncio.Event):
        onsets, generation, version = 0, -1, -1

        async def state():
            while not stop.is_set():
                await client.get(f"{base}/api/state")
                await asyncio.sleep(0.3)

        async def roll():
            nonlocal onsets, generation, version
            while not stop.is_set():
                r = (await client.get(f"{base}/api/roll", params={"since": onsets, "generation": generation,
                                                                   "notes_version": version})).json()
                if r["generation"] != generation:
                    onsets = 0
                generation, version = r["generation"], r["notes_version"]
                onsets += len(r["onsets"])
                await asyncio.sleep(0.25)

        await asyncio.gather(state(), roll())

    async def stream(client, i: int, stop: asyncio.Event):
        async with client.stream("GET", f"{base}/api/stream") as response:
            async for chunk in response.aiter_bytes():
                pushed[i] += len(chunk)
                if stop.is_set():
                    break

    async def control(client, stop: asyncio.Event):
        i = 0
        while not stop.is_set():
            t0 = time.perf_counter()
            await client.post(f"{base}/api/intensity", json={"c": round(0.5 + 0.05 * (i % 21), 2)})
            latencies.append(time.perf_counter() - t0)
            i += 1
            await asyncio.sleep(0.5)

    async def main():
        stop = asyncio.Event()
        async with httpx.AsyncClient(timeout=30) as client:
            tasks = [asyncio.create_task(scene(i, stop)) for i in range(n)]
            if feed == "stream":
                tasks += [asyncio.create_task(stream(client, i, stop)) for i in range(n)]
            else:
                tasks += [asyncio.create_task(polls(client, stop)) for _ in range(n)]
            await asyncio.sleep(2.0)  # connect and receive the initial scene
            conn.send("ready")
            tasks.append(asyncio.create_task(control(client, stop)))
            await asyncio.sleep(seconds)
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())
    conn.send({"received": received, "pushed": pushed, "latencies": latencies})


class Viewers:
    """n viewers in a child process (see `_viewer_process`); `result()` after `seconds`."""

    def __init__(self, http_port: int, viser_port: int, n: int, seconds: float, feed: str):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_viewer_process, args=(http_port, viser_port, n, seconds, feed, child), daemon=True)
        self._proc.start()
        assert self._conn.recv() == "ready"

    def result(self) -> dict:
        out = self._conn.recv()
        self._proc.join(timeout=10)
        return out


def serve(studio: Studio) -> int:
    """The studio's FastAPI app under uvicorn in a thread, as `cantabile-studio` runs it."""
    import uvicorn

    from studio.server import create_app, free_port

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(studio, port), host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    return port


def measure(studio: Studio, speed: float, seconds: float) -> float:
    session = studio.session
    session.set_speed(speed)
    session.restart()
    start_steps, start = session.timing.steps, time.perf_counter()
    while time.perf_counter() - start < seconds:
        time.sleep(0.01)
        if session.finished:  # the song is shorter than the measurement: play it again
            session.restart()
    steps = session.timing.steps - start_steps
    return steps * 0.05 / (time.perf_counter() - start)


def slider_latency(studio: Studio, changes: int = 20):
    session = studio.session
    session.set_speed(1.0)
    session.restart()
    rng = np.random.default_rng(0)
    for i in range(changes):
        time.sleep(rng.uniform(0.05, 0.25))
        session.set_intensity(round(0.5 + 0.05 * (i % 21), 2))
    time.sleep(0.3)
    applied = session.timing.intensity_applied[-changes:]
    lag_steps = [a["applied_step"] - a["requested_step"] for a in applied]
    lag_ms = [1000 * a["latency_s"] for a in applied]
    return lag_steps, lag_ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="clair_de_lune")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--viewers", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--feed", choices=("stream", "poll"), default="stream",
                        help="what each page reads: the pushed stream (the page's way) or the fallback polls")
    args = parser.parse_args()
    studio = Studio(args.song, Path(tempfile.mkdtemp()), autoplay=True)
    port = serve(studio)
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    print(f"song {args.song}, policy {studio.session.policy_entry.label}, viewers' feed: {args.feed}; CPU {cpu}")
    try:
        baseline = measure(studio, 1.0, args.seconds)
        print(f"0 viewers (baseline): paced RTF {baseline:4.2f}x, capacity RTF {measure(studio, MAX_SPEED, args.seconds):5.2f}x")
        for n in args.viewers:
            viewers = Viewers(port, studio.viser.get_port(), n, args.seconds, args.feed)
            paced = measure(studio, 1.0, args.seconds)
            out = viewers.result()
            p95 = 1000 * float(np.percentile(out["latencies"], 95)) if out["latencies"] else float("nan")
            print(f"{n} viewer(s): paced RTF {paced:4.2f}x ({paced / baseline:.2f} of the baseline), "
                  f"control request p95 {p95:.0f} ms, {min(out['received']) / 1e6:.1f} MB of scene to the slowest"
                  + (f", {min(out['pushed']) / 1e3:.0f} kB pushed" if args.feed == "stream" else ""))
        lag_steps, lag_ms = slider_latency(studio)
        print(f"intensity change -> first control step using it: {max(lag_steps)} step(s) at most "
              f"(median {np.median(lag_steps):.0f}), {np.median(lag_ms):.0f} ms median, {max(lag_ms):.0f} ms max "
              f"(one control step is 50 ms)")
    finally:
        studio.close()


if __name__ == "__main__":
    main()
