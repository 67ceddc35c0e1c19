"""Stable-Baselines3's SAC on the dynamics-aware task, through the Gymnasium API.

    python examples/sb3_sac.py [--song twinkle] [--steps 5000] [--learning-starts 1000]

Trains for a few thousand steps (far from the millions a song needs: this shows the
API, not a result), then plays one deterministic episode and prints its return and the
onsets it struck. CI's full tier runs it with a tiny step count.
"""

import argparse

import gymnasium
import numpy as np
from stable_baselines3 import SAC

import cantabile_core.gym  # noqa: F401 - registers Cantabile/<song>-v0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="twinkle")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    env = gymnasium.make(f"Cantabile/{args.song}-v0")
    model = SAC("MlpPolicy", env, learning_starts=min(args.learning_starts, args.steps), seed=args.seed, verbose=0)
    model.learn(total_timesteps=args.steps, progress_bar=False)

    obs, _ = env.reset(seed=args.seed)
    total, struck, done = 0.0, 0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        struck += len(info["onsets"])
        done = terminated or truncated
    print(f"SAC after {args.steps} steps on {args.song}: episode return {total:.1f}, {struck} keys struck")
    env.close()


if __name__ == "__main__":
    main()
