#!/usr/bin/env python3
"""Baseline for the sim benchmark: gymnasium-robotics PointMaze_UMaze-v3 steps/s in Python.

Random actions, reset on termination or truncation, one process (one core). Prints the median of
`--repeats` runs of `--steps` steps, and a BENCH_JSON line for ops/bench/sim.sh.
"""
import argparse
import json
import statistics
import time

import gymnasium as gym
import gymnasium_robotics
import numpy as np

gym.register_envs(gymnasium_robotics)


def run(env, steps, rng):
    env.reset(seed=int(rng.integers(1 << 31)))
    actions = rng.uniform(-1.0, 1.0, size=(steps, 2)).astype(np.float64)
    t = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    env = gym.make("PointMaze_UMaze-v3")
    rng = np.random.default_rng(0)
    run(env, args.steps // 10, rng)
    rates = [run(env, args.steps, rng) for _ in range(args.repeats)]
    med = statistics.median(rates)
    print(f"gymnasium-robotics PointMaze_UMaze-v3: {med:.0f} steps/s (median of {args.repeats}; min {min(rates):.0f}, max {max(rates):.0f})")
    print("BENCH_JSON " + json.dumps({"python": round(med)}))


if __name__ == "__main__":
    main()
