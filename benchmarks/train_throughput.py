"""Training throughput: environment steps per second including updates, and update time.

Runs, in one process and one after the other on the same song:
  naive  the plain learner (fp32, two critic MLPs, one Adam) in a sequential loop
  fast   the fast learner (ensemble critic, fused Adam per network, bf16, ...) with the
         simulation in a worker process, concurrent with the learner
and prints each one's steps/s while learning and ms per update, and fast/naive ratios.
The machine is noisy: compare the ratio, not the absolute numbers, across runs.

    python benchmarks/train_throughput.py [--song nocturne] [--steps 1500] [--warmup 300]
"""

import argparse
import json
import tempfile
import time

import numpy as np
import torch

from cantabile_core import sac, train


def update_ms(options: sac.LearnerOptions, obs_dim: int, act_dim: int, sparse, batch: int, n: int = 30) -> float:
    torch.set_num_threads(1)
    learner = sac.SACLearner(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), options=options, sparse_columns=sparse)
    rng = np.random.default_rng(0)
    obs = np.zeros((batch, obs_dim), np.float32)
    obs[:, sparse] = rng.random((batch, len(sparse))) < 0.04  # the look-ahead's measured density
    dense = np.setdiff1d(np.arange(obs_dim), sparse)
    obs[:, dense] = rng.normal(size=(batch, len(dense)))
    t = torch.as_tensor
    b = sac.Batch(t(obs), t(rng.uniform(-1, 1, (batch, act_dim)).astype(np.float32)), t(rng.normal(size=batch).astype(np.float32)),
                  torch.full((batch,), 0.8), t(obs))
    for _ in range(5):
        learner.update(b)
    start = time.perf_counter()
    for _ in range(n):
        learner.update(b)
    return (time.perf_counter() - start) / n * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="nocturne")
    parser.add_argument("--steps", type=int, default=1500, help="learning steps per variant")
    parser.add_argument("--warmup", type=int, default=300)
    args = parser.parse_args()

    from cantabile_core.env import make_env

    env = make_env(args.song)
    sparse = train.Trainer._sparse_columns(env.observation_layout)
    results = {}
    for name, options, concurrent in (
        ("naive", sac.LearnerOptions.plain(), False),
        ("fast", sac.LearnerOptions(), True),
    ):
        ms = update_ms(options, env.observation_dim, env.action_dim, sparse, 256)
        start = time.perf_counter()
        with tempfile.TemporaryDirectory() as out:
            config = train.TrainConfig(
                song=args.song, method="e2e", out=out, steps=args.warmup + args.steps, eval_every=10**9,
                checkpoint_every=10**9, concurrent=concurrent, learner=options,
                sac=sac.SACConfig(warmup_steps=args.warmup), progress=False,
            )
            trainer = train.Trainer(config)
            trainer.evaluate = lambda: {}
            marks = {}
            original = trainer._learn

            def timed_learn():
                # From the first learning step to the last one: start-up, the final save and
                # the worker's shutdown are not part of the steady-state rate.
                if trainer.steps == args.warmup and "start" not in marks:
                    marks["start"] = time.perf_counter()
                original()
                if trainer.steps == args.warmup + args.steps:
                    marks["end"] = time.perf_counter()

            trainer._learn = timed_learn
            trainer.run()
            elapsed = marks["end"] - marks["start"]
        results[name] = {"update_ms": ms, "sps": args.steps / elapsed}
        print(f"{name:>6}: {results[name]['sps']:6.1f} env steps/s while learning (utd 1), {ms:5.1f} ms/update", flush=True)
    print(f"ratio fast/naive: {results['fast']['sps'] / results['naive']['sps']:.2f}x steps/s, "
          f"{results['naive']['update_ms'] / results['fast']['update_ms']:.2f}x faster updates")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
