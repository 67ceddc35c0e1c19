"""Training throughput: environment steps per second including updates, and update time.

Runs, in one process and one after the other on the same song:
  naive     the plain learner (fp32, two critic MLPs, one Adam) in a sequential loop
  fast      the fast learner (ensemble critic, fused Adam per network, bf16, ...) with the
            simulation in a worker process, concurrent with the learner
  compiled  the fast learner with its losses under torch.compile and its first layer one
            dense matmul, on one thread
  compiled-Nt  the same on every core (what long runs use: the simulation worker takes
            little of its core)
bf16 autocast is on for fast and compiled only where the CPU has bf16 matmuls (AMX or
AVX512-BF16); elsewhere it is emulated and slower than fp32, and the trainer leaves it off.
and prints each one's steps/s while learning and ms per update, and the ratios against
naive. Update times are measured in interleaved rounds, so a noisy neighbour hits all
variants alike.
The machine is noisy: compare the ratio, not the absolute numbers, across runs.

    python benchmarks/train_throughput.py [--song nocturne] [--steps 1500] [--warmup 300]
"""

import argparse
import json
import os
import tempfile
import time

import numpy as np
import torch

from cantabile_core.rl import hardware, sac, speed, train


def make_update(options: speed.LearnerOptions, obs_dim: int, act_dim: int, sparse, batch: int, threads: int = 1):
    torch.set_num_threads(threads)
    learner = sac.SACLearner(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), options=options, sparse_columns=sparse)
    rng = np.random.default_rng(0)
    obs = np.zeros((batch, obs_dim), np.float32)
    obs[:, sparse] = rng.random((batch, len(sparse))) < 0.04  # the look-ahead's measured density
    dense = np.setdiff1d(np.arange(obs_dim), sparse)
    obs[:, dense] = rng.normal(size=(batch, len(dense)))
    t = torch.as_tensor
    b = sac.Batch(t(obs), t(rng.uniform(-1, 1, (batch, act_dim)).astype(np.float32)), t(rng.normal(size=batch).astype(np.float32)),
                  torch.full((batch,), 0.8), t(obs))
    for _ in range(5):  # includes compiling, for the compiled variant
        learner.update(b)

    def update():
        torch.set_num_threads(threads)
        learner.update(b)

    return update


def update_ms(variants: dict, obs_dim: int, act_dim: int, sparse, batch: int = 256, rounds: int = 4, n: int = 15) -> dict:
    """Median ms per update of each variant over interleaved rounds."""
    updates = {name: make_update(options, obs_dim, act_dim, sparse, batch, threads)
               for name, (options, _, threads) in variants.items()}
    times = {name: [] for name in variants}
    for _ in range(rounds):
        for name, update in updates.items():
            start = time.perf_counter()
            for _ in range(n):
                update()
            times[name].append((time.perf_counter() - start) / n * 1000)
    return {name: float(np.median(t)) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--song", default="nocturne")
    parser.add_argument("--steps", type=int, default=1500, help="learning steps per variant")
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--only", nargs="+", default=None, help="run only these variants (naive stays, as the baseline)")
    args = parser.parse_args()

    from cantabile_core.env import make_env

    env = make_env(args.song)
    sparse = train.Trainer._sparse_columns(env.observation_layout)
    bf16 = hardware.native_bf16(torch.device("cpu"))
    cores = os.cpu_count() or 1
    print(f"bf16 matmuls native: {bf16}; cores: {cores}", flush=True)
    variants = {  # name: (learner options, concurrent simulation, learner threads)
        "naive": (speed.LearnerOptions.plain(), False, 1),
        "fast": (speed.LearnerOptions(bf16=bf16), True, 1),
        "compiled": (speed.LearnerOptions(bf16=bf16, compile=True), True, 1),
    }
    if cores > 1:
        variants[f"compiled-{cores}t"] = (speed.LearnerOptions(bf16=bf16, compile=True), True, cores)
    if args.only:
        variants = {name: v for name, v in variants.items() if name == "naive" or name in args.only}
    update_times = update_ms(variants, env.observation_dim, env.action_dim, sparse)
    results = {}
    for name, (options, concurrent, threads) in variants.items():
        ms = update_times[name]
        with tempfile.TemporaryDirectory() as out:
            config = train.TrainConfig(
                song=args.song, method="e2e", out=out, steps=args.warmup + args.steps, eval_every=10**9,
                checkpoint_every=10**9, concurrent=concurrent, learner=options,
                compile="on" if options.compile else "off", bf16="on" if options.bf16 else "off", threads=threads,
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
        print(f"{name:>12}: {results[name]['sps']:6.1f} env steps/s while learning (utd 1), {ms:5.1f} ms/update", flush=True)
    naive = results["naive"]
    for name in list(variants)[1:]:
        print(f"ratio {name}/naive: {results[name]['sps'] / naive['sps']:.2f}x steps/s, "
              f"{naive['update_ms'] / results[name]['update_ms']:.2f}x faster updates")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
