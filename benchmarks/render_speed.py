"""Offscreen rendering speed of the video's frames, against the env's own step rate in the same run.

    python benchmarks/render_speed.py [--song twinkle] [--frames 40] [--size 640x360]

Measures, on the CPU (MUJOCO_GL=egl: Mesa's llvmpipe with no GPU): frames/s at the
video's settings (shadows and reflections off), frames/s with both on (what the model's
defaults would give), and control steps/s of the zero policy, the baseline, so the
ratios carry across machines.
"""

import argparse
import time

import numpy as np

from cantabile_core import rollout, songs, video


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="twinkle")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--size", type=video.parse_size, default=video.DEFAULT_SIZE)
    args = parser.parse_args()
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    env, policy = rollout.build_policy("zero", songs.load(args.song))
    obs = env.reset()
    t0 = time.perf_counter()
    for _ in range(args.frames):
        obs = env.step(policy(obs)).observation
    steps_per_s = args.frames / (time.perf_counter() - t0)
    renderer = video.FrameRenderer(env.physics, args.size)
    import mujoco

    results = {}
    for label, on in (("video settings (shadows, reflections off)", False), ("shadows and reflections on", True)):
        renderer.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = on
        renderer.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = on
        renderer.render(env.physics)  # warm-up
        t0 = time.perf_counter()
        for _ in range(args.frames):
            frame = renderer.render(env.physics)
        results[label] = args.frames / (time.perf_counter() - t0)
    renderer.close()
    print(f"CPU {cpu}; {args.song}, {args.size[0]}x{args.size[1]}, {args.frames} frames each")
    print(f"baseline: env step (zero policy) {steps_per_s:.1f} steps/s")
    for label, fps in results.items():
        print(f"{label}: {fps:.1f} frames/s ({fps / steps_per_s:.2f}x the env's step rate; "
              f"{1000 / fps:.0f} ms per frame)")
    assert np.asarray(frame).shape == (args.size[1], args.size[0], 3)


if __name__ == "__main__":
    main()
