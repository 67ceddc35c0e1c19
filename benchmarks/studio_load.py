"""The studio under heavy input: a 100k-note upload while it plays, and a 20k-note song.

Starts a real studio (simulation, kinematic pianist, viser scene, the FastAPI app under
uvicorn) in this process, with one viewer reading the pushed stream and polling
/api/state every 100 ms from a child process (so the clients do not compete for the
studio's GIL). Measures, each against a baseline of the same length in the same run:

  upload      a 100,000-note MIDI (about 600 kB, under the 2 MB cap) is posted while the
              song plays: the upload's answer (refused: over the note cap), the paced
              real-time factor and the /api/state p95 while it is read
  dense song  a 20,000-note upload (the cap) is selected and plays: its paced real-time
              factor and /api/state p95

    python benchmarks/studio_load.py [--song clair_de_lune] [--seconds 10]
"""

import argparse
import io
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pretty_midi

from studio.library import MAX_UPLOAD_NOTES
from studio.server import Studio, create_app, free_port


def midi_with(notes: int, seconds: float) -> bytes:
    """`notes` short notes spread evenly over `seconds`, cycling over two octaves."""
    pm = pretty_midi.PrettyMIDI()
    piano = pretty_midi.Instrument(0)
    gap = seconds / notes
    for i in range(notes):
        start = i * gap
        piano.notes.append(pretty_midi.Note(velocity=40 + (i % 60), pitch=48 + (i % 24), start=start, end=start + gap * 0.9))
    pm.instruments.append(piano)
    buffer = io.BytesIO()
    pm.write(buffer)
    return buffer.getvalue()


def _viewer(port: int, seconds: float, conn) -> None:
    """In a child: one stream reader and a /api/state poll every 100 ms; sends back latencies."""
    import asyncio

    import httpx

    base = f"http://127.0.0.1:{port}"

    async def main():
        latencies = []
        stop = asyncio.Event()

        async def stream(client):
            async with client.stream("GET", f"{base}/api/stream") as response:
                async for _ in response.aiter_bytes():
                    if stop.is_set():
                        break

        async def poll(client):
            while not stop.is_set():
                t0 = time.perf_counter()
                await client.get(f"{base}/api/state")
                latencies.append(time.perf_counter() - t0)
                await asyncio.sleep(0.1)

        async with httpx.AsyncClient(timeout=60) as client:
            tasks = [asyncio.create_task(stream(client)), asyncio.create_task(poll(client))]
            conn.send("ready")
            await asyncio.sleep(seconds)
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)
        return latencies

    conn.send(asyncio.run(main()))


def watch(port: int, seconds: float):
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    mine, theirs = ctx.Pipe()
    proc = ctx.Process(target=_viewer, args=(port, seconds, theirs), daemon=True)
    proc.start()
    assert mine.recv() == "ready"
    return mine, proc


def measure(studio: Studio, port: int, seconds: float, during=None):
    """Paced RTF of the performance and /api/state p95 over `seconds`, while `during`
    (a function, run in a thread) does its work; returns (rtf, p95 ms, during's result)."""
    session = studio.session
    session.set_speed(1.0)
    session.restart()
    conn, proc = watch(port, seconds)
    result = {}
    worker = threading.Thread(target=lambda: result.update(value=during())) if during else None
    steps0, t0 = session.timing.steps, time.perf_counter()
    if worker:
        worker.start()
    while time.perf_counter() - t0 < seconds:
        time.sleep(0.01)
        if session.finished:
            session.restart()
    rtf = (session.timing.steps - steps0) * 0.05 / (time.perf_counter() - t0)
    latencies = conn.recv()
    proc.join(timeout=10)
    if worker:
        worker.join()
    p95 = 1000 * float(np.percentile(latencies, 95)) if latencies else float("nan")
    return rtf, p95, result.get("value")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="clair_de_lune")
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    import httpx
    import uvicorn

    studio = Studio(args.song, Path(tempfile.mkdtemp()), autoplay=True)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(studio, port), host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    print(f"song {args.song}, policy {studio.session.policy_entry.label}; CPU {cpu}")
    base = f"http://127.0.0.1:{port}"
    huge = midi_with(100_000, 600.0)
    dense = midi_with(MAX_UPLOAD_NOTES, 14 * 60.0)

    def upload(data: bytes, name: str):
        t0 = time.perf_counter()
        r = httpx.post(f"{base}/api/upload", files={"file": (name, data, "audio/midi")}, timeout=120)
        return r.status_code, r.json(), time.perf_counter() - t0

    try:
        rtf, p95, _ = measure(studio, port, args.seconds)
        print(f"baseline ({args.song}, 1 viewer): paced RTF {rtf:.2f}x, /api/state p95 {p95:.0f} ms")
        rtf_u, p95_u, (code, body, took) = measure(studio, port, args.seconds, lambda: upload(huge, "huge.mid"))
        print(f"during a 100,000-note upload ({len(huge) / 1e3:.0f} kB; answered {code} in {took:.1f} s: "
              f"{body.get('error', body)}): paced RTF {rtf_u:.2f}x ({rtf_u / rtf:.2f} of the baseline), "
              f"/api/state p95 {p95_u:.0f} ms")
        code, body, took = upload(dense, "dense.mid")
        assert code == 200, body
        studio.switch(body["song"], "kinematic")
        rtf_d, p95_d, _ = measure(studio, port, args.seconds)
        print(f"a {MAX_UPLOAD_NOTES:,}-note song ({len(dense) / 1e3:.0f} kB, accepted in {took:.1f} s), kinematic pianist, "
              f"1 viewer: paced RTF {rtf_d:.2f}x ({rtf_d / rtf:.2f} of the baseline), /api/state p95 {p95_d:.0f} ms")
    finally:
        server.should_exit = True
        studio.close()


if __name__ == "__main__":
    main()
