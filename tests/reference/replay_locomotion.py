#!/usr/bin/env python3
"""Independent reference for hdmi's locomotion envs: gymnasium's own v4 classes (Hopper-v4,
Walker2d-v4, HalfCheetah-v4, on the PyPI mujoco==3.17.0 bindings) play episodes, and this script
records what they did for hdmi's envs to replay.

Episodes start from gymnasium's reset (seeded), some then pushed to a wider spread of states with
`set_state` (uniform noise of `--spread`), and are played with a mix of action streams: uniform in
[-1, 1], small noise around zero (long, upright episodes), a slow sine gait, and uniform in [-2, 2]
(out of the actuators' range: MuJoCo clamps the control while gym's cost uses the action as given).
Each episode runs until gymnasium's env terminates or the 1000-step time limit (gym's `TimeLimit`)
truncates it, or until `--max-steps` steps.

Output (little-endian f64, one record per episode, back to back):
    n_steps, qpos (nq), qvel (nv)                  # the state the episode starts from
    then per step: action (nu), observation (obs), reward, terminated, truncated

Usage: replay_locomotion.py --env hopper|walker2d|halfcheetah --episodes N --max-steps T
                            --seed S --out FILE
"""
import argparse
import sys
import warnings

import gymnasium as gym
import numpy as np

IDS = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}
TIME_LIMIT = 1000


def actions(kind, rng, nu, t, phase):
    if kind == 0:
        return rng.uniform(-1.0, 1.0, nu)
    if kind == 1:
        return rng.normal(0.0, 0.05, nu)
    if kind == 2:
        return np.sin(0.15 * t + phase + np.arange(nu))
    return rng.uniform(-2.0, 2.0, nu)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", required=True, choices=sorted(IDS))
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spread", type=float, default=0.1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    warnings.filterwarnings("ignore")  # v4 is deprecated in favour of v5; v4 is what D4RL matches
    env = gym.make(IDS[args.env]).unwrapped
    rng = np.random.default_rng(args.seed)
    model = env.model
    records = []
    total = 0
    for episode in range(args.episodes):
        env.reset(seed=args.seed * 1000 + episode)
        if episode % 3 == 1:
            qpos = env.data.qpos + rng.uniform(-args.spread, args.spread, model.nq)
            qvel = env.data.qvel + rng.uniform(-args.spread, args.spread, model.nv)
            env.set_state(qpos, qvel)
        start = np.concatenate([env.data.qpos, env.data.qvel])
        kind, phase = episode % 4, rng.uniform(0, 2 * np.pi)
        # One HalfCheetah episode runs to the time limit, to check the truncation.
        limit = TIME_LIMIT if (args.env == "halfcheetah" and episode == 0) else args.max_steps
        rows = []
        for t in range(limit):
            a = actions(kind, rng, model.nu, t, phase)
            obs, reward, terminated, _, _ = env.step(a)
            truncated = (not terminated) and t + 1 >= TIME_LIMIT
            rows.append(np.concatenate([a, obs, [reward, float(terminated), float(truncated)]]))
            if terminated or truncated:
                break
        total += len(rows)
        records.append(np.concatenate([[len(rows)], start, np.concatenate(rows)]))
    np.concatenate(records).astype("<f8").tofile(args.out)
    print(f"{args.env}: {args.episodes} episodes, {total} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
