#!/usr/bin/env python3
"""Baseline for the locomotion benchmark: gymnasium's v4 envs (Hopper-v4, HalfCheetah-v4,
Walker2d-v4, on the same mujoco==3.17.0 bindings) stepped in Python, one thread, with the same
action stream as sim-actors/benches/locomotion_steps.rs; an env that terminates is reset.

Prints env steps/s per body (median of --repeats runs) and a BENCH_JSON line.
"""
import argparse
import json
import time
import warnings

import gymnasium as gym
import numpy as np

IDS = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}


def rate(env, steps):
    nu = env.action_space.shape[0]
    scale = 0.013 * (1.0 + np.arange(nu))
    offset = np.arange(nu, dtype=np.float64)
    env.reset(seed=0)
    elapsed = 0
    start = time.perf_counter()
    for t in range(steps):
        _, _, terminated, _, _ = env.step(np.sin(t * scale + offset))
        elapsed += 1
        if terminated or elapsed >= 1000:
            env.reset()
            elapsed = 0
    return steps / (time.perf_counter() - start)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    out = {}
    for name, env_id in IDS.items():
        env = gym.make(env_id).unwrapped
        rate(env, args.steps // 10)
        rates = sorted(rate(env, args.steps) for _ in range(args.repeats))
        out[name] = rates[len(rates) // 2]
        print(f"gymnasium {env_id}: {out[name]:.0f} steps/s (median of {args.repeats}; "
              f"min {rates[0]:.0f}, max {rates[-1]:.0f})")
    print("BENCH_JSON " + json.dumps(out))


if __name__ == "__main__":
    main()
