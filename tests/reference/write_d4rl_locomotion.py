#!/usr/bin/env python3
"""Writes a file in D4RL's v2 locomotion layout with h5py, as D4RL's own files are laid out
(`observations`, `actions`, `next_observations`, `rewards`, `terminals`, `timeouts`,
`infos/action_log_probs`, `infos/qpos`, `infos/qvel`, `metadata/*` with strings, integers and the
policy's weights), and prints, as one JSON line, the episode-return statistics numpy computes for
it: the independent reference for `hdmi dataset info --env BODY`.

Episodes have random lengths; most end at a terminal, some at the 1000-step... (here: a short
time limit of `--limit` rows, flagged in `timeouts`); the last one is left unfinished.

Faults, for the error tests: `foreign` (Walker2d-sized observations), `both-flags` (one row set in
`terminals` and `timeouts`), `no-next` (no `next_observations`), `truncated` (the file cut short).

Usage: write_d4rl_locomotion.py --body hopper --rows N --out FILE [--fault F] [--seed S]
"""
import argparse
import json
import os

import h5py
import numpy as np

DIMS = {"hopper": (11, 3, 6, 6), "walker2d": (17, 6, 9, 9), "halfcheetah": (17, 6, 9, 9)}
REF = {"hopper": (-20.272305, 3234.3), "walker2d": (1.629008, 4592.3),
       "halfcheetah": (-280.178953, 12135.0)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--body", required=True, choices=sorted(DIMS))
    ap.add_argument("--rows", type=int, default=5000)
    ap.add_argument("--limit", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fault", default="none",
                    choices=["none", "foreign", "both-flags", "no-next", "truncated"])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    obs_dim, act_dim, nq, nv = DIMS[args.body]
    if args.fault == "foreign":
        obs_dim = 17 if obs_dim == 11 else 11
    n = args.rows

    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    t, ends = 0, []
    while True:
        length = int(rng.integers(20, args.limit + 1))
        if t + length > n:
            break
        end = t + length - 1
        if length == args.limit:
            timeouts[end] = True
        else:
            terminals[end] = True
        ends.append((t, end + 1))
        t = end + 1
    if args.fault == "both-flags":
        timeouts[ends[0][1] - 1] = True

    observations = rng.normal(size=(n, obs_dim)).astype(np.float32)
    next_observations = np.roll(observations, -1, axis=0)
    rewards = rng.uniform(-1.0, 4.0, size=n).astype(np.float32)
    with h5py.File(args.out, "w") as f:
        f.create_dataset("observations", data=observations, compression="gzip")
        f.create_dataset("actions", data=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32))
        if args.fault != "no-next":
            f.create_dataset("next_observations", data=next_observations)
        f.create_dataset("rewards", data=rewards)
        f.create_dataset("terminals", data=terminals)
        f.create_dataset("timeouts", data=timeouts)
        f.create_dataset("infos/action_log_probs", data=rng.normal(size=n).astype(np.float32))
        f.create_dataset("infos/qpos", data=rng.normal(size=(n, nq)).astype(np.float32))
        f.create_dataset("infos/qvel", data=rng.normal(size=(n, nv)).astype(np.float32))
        f.create_dataset("metadata/algorithm", data=np.bytes_("SAC"))
        f.create_dataset("metadata/iteration", data=np.int64(1500))
        f.create_dataset("metadata/policy/fc0/weight", data=np.zeros((256, obs_dim), np.float32))
        f.create_dataset("metadata/policy/nonlinearity", data=np.bytes_("relu"))
    if args.fault == "truncated":
        size = os.path.getsize(args.out)
        with open(args.out, "r+b") as f:
            f.truncate(size // 2)

    returns = np.array([rewards[a:b].astype(np.float64).sum() for a, b in ends])
    lo, hi = REF[args.body]
    norm = 100.0 * (returns - lo) / (hi - lo)
    stats = lambda v: {"mean": float(v.mean()), "std": float(v.std(ddof=1)), "min": float(v.min()),
                       "p25": float(np.percentile(v, 25)), "median": float(np.median(v)),
                       "p75": float(np.percentile(v, 75)), "max": float(v.max())}
    flag_ends = {"terminal": int(terminals.sum()), "timeout": int(timeouts.sum()),
                 "end_of_data": int(t < n)}
    print(json.dumps({"episodes": len(ends), "raw": stats(returns), "normalized": stats(norm),
                      "ends": flag_ends}))


if __name__ == "__main__":
    main()
