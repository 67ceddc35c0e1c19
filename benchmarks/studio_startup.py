"""How long `cantabile-studio` takes from launch to a page a person can open.

Launches the real command (a fresh process each round, as a user does) and polls its
port until the page (GET /) and the performance state (GET /api/state) both answer 200.
The baseline, in the same run, is a bare Python process importing what the studio
imports (torch, MuJoCo, the package, the server): the part of start-up that is loading
libraries rather than building the song, the pianist and the scene.

    python benchmarks/studio_startup.py [--song clair_de_lune] [--rounds 3]
"""

import argparse
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

IMPORTS = "import torch, mujoco, cantabile_core.rollout, studio.server"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1) as response:
            return response.status == 200
    except OSError:
        return False


def studio_startup(song: str, timeout: float = 180.0) -> float:
    port = free_port()
    studio = Path(sys.executable).with_name("cantabile-studio")
    with tempfile.TemporaryDirectory() as data:
        started = time.perf_counter()
        process = subprocess.Popen([str(studio), "--song", song, "--port", str(port), "--no-token", "--data-dir", data],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            while not (answers(f"http://127.0.0.1:{port}/") and answers(f"http://127.0.0.1:{port}/api/state")):
                if process.poll() is not None:
                    raise RuntimeError(f"cantabile-studio exited with {process.returncode} before answering")
                if time.perf_counter() - started > timeout:
                    raise RuntimeError(f"cantabile-studio did not answer within {timeout:.0f} s")
                time.sleep(0.1)
            return time.perf_counter() - started
        finally:
            process.terminate()
            process.wait(timeout=30)


def imports_only() -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", IMPORTS], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - started


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="clair_de_lune")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    baseline, startup = [], []
    for _ in range(args.rounds):  # interleaved, so both see the same machine
        baseline.append(imports_only())
        startup.append(studio_startup(args.song))
    b, s = statistics.median(baseline), statistics.median(startup)
    print(f"{cpu_model()}, song {args.song}, {args.rounds} rounds (medians)")
    print(f"  imports only (baseline)        {b:6.2f} s")
    print(f"  cantabile-studio to its page   {s:6.2f} s   ({s / b:.2f}x the imports; the issue's budget is 8 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
