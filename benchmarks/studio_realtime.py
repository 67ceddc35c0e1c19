"""Studio real-time factor with 1 and 4 connected viewers, and slider-to-step latency.

Starts a real studio (simulation + policy + viser scene) in this process and connects
N real viser websocket clients (the protocol the page's 3D viewer speaks; each drains
every message the server sends). Measures, for N = 1 and 4:

  capacity RTF  simulated seconds per wall second with pacing off (how much headroom)
  paced RTF     the same at playback speed 1.0 (1.0 = keeps real time)

and, at speed 1.0, the delay from an intensity change to the first control step that
uses it (in steps and milliseconds).

    python benchmarks/studio_realtime.py [--song clair_de_lune] [--seconds 10]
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


class Viewers:
    """N websocket clients of the viser server, each reading everything it is sent."""

    def __init__(self, port: int, n: int):
        import msgspec
        import viser
        import websockets

        self.received = [0] * n
        self._stop = threading.Event()
        self._loop = asyncio.new_event_loop()

        async def client(i: int):
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
                # A browser viewer announces its camera first; the server then treats it as a client.
                await ws.send(msgspec.msgpack.encode({
                    "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.55, 0.0, 0.75],
                    "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
                    "look_at": [0.0, 0.0, 0.05], "up_direction": [0.0, 0.0, 1.0],
                }))
                async for message in ws:
                    self.received[i] += len(message)
                    if self._stop.is_set():
                        break

        async def main():
            await asyncio.gather(*(client(i) for i in range(n)))

        self._thread = threading.Thread(target=lambda: self._loop.run_until_complete(main()), daemon=True)
        self._thread.start()
        time.sleep(2.0)  # connect and receive the initial scene

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)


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
    args = parser.parse_args()
    studio = Studio(args.song, Path(tempfile.mkdtemp()))
    print(f"song {args.song}, policy {studio.session.policy_entry.label}")
    try:
        for n in (1, 4):
            viewers = Viewers(studio.viser.get_port(), n)
            capacity = measure(studio, MAX_SPEED, args.seconds)
            paced = measure(studio, 1.0, args.seconds)
            print(f"{n} viewer(s): capacity RTF {capacity:5.2f}x, paced RTF {paced:4.2f}x "
                  f"({min(viewers.received) / 1e6:.1f} MB to the slowest viewer)")
            viewers.close()
        lag_steps, lag_ms = slider_latency(studio)
        print(f"intensity change -> first control step using it: {max(lag_steps)} step(s) at most "
              f"(median {np.median(lag_steps):.0f}), {np.median(lag_ms):.0f} ms median, {max(lag_ms):.0f} ms max "
              f"(one control step is 50 ms)")
    finally:
        studio.close()


if __name__ == "__main__":
    main()
