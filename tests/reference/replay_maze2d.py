#!/usr/bin/env python3
"""Independent reference for hdmi's Maze2D sim and dataset files.

Reads a dataset written by `hdmi dataset generate` with h5py (as D4RL-style loaders do), checks its
keys and dtypes, then replays its actions through MuJoCo's own Python bindings (PyPI mujoco==3.17.0)
on the MJCF printed by `hdmi env xml`, with D4RL's exact step sequence:

    set_state(qpos, qvel)            # from infos/qpos, infos/qvel of row t, then mj_forward
    action = clip(action, -1, 1)
    qvel = clip(qvel, -5, 5); set_state(...)   # D4RL's clip_velocity, again with mj_forward
    ctrl = action; mj_step

and requires the result to equal the next state hdmi's own env computes from the same row
(`hdmi dataset replay --out`, little-endian f64) to `--tol` (default 1e-5). It also requires the
result to match row t+1's stored state to `--stored-tol` (default 1e-4: the file holds float32, and
an f32-rounded start state in wall contact moves the next velocity by ~1e-5 through the contact
stiffness), and recomputes the relabelled sparse reward of every row against the fixed goal.

Usage: replay_maze2d.py --hdf5 FILE --xml FILE --rust-replay FILE --goal X Y [--rows N]
Exit status 0 when everything matches; otherwise 1 with the first mismatch printed.
"""
import argparse
import sys

import h5py
import mujoco
import numpy as np

KEYS = {
    "observations": (np.float32, 2),
    "actions": (np.float32, 2),
    "rewards": (np.float32, 1),
    "terminals": (np.bool_, 1),
    "timeouts": (np.bool_, 1),
    "infos/goal": (np.float32, 2),
    "infos/qpos": (np.float32, 2),
    "infos/qvel": (np.float32, 2),
}


def set_state(model, data, qpos, qvel):
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    mujoco.mj_forward(model, data)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--hdf5", required=True)
    ap.add_argument("--xml", required=True)
    ap.add_argument("--goal", type=float, nargs=2, required=True)
    ap.add_argument("--rows", type=int, default=20000)
    ap.add_argument("--rust-replay", required=True)
    ap.add_argument("--tol", type=float, default=1e-5)
    ap.add_argument("--stored-tol", type=float, default=1e-4)
    args = ap.parse_args()

    with h5py.File(args.hdf5, "r") as f:
        arrays = {}
        for key, (dtype, ndim) in KEYS.items():
            if key not in f:
                sys.exit(f"missing key {key}")
            ds = f[key]
            if ds.dtype != dtype or ds.ndim != ndim:
                sys.exit(f"{key}: dtype {ds.dtype} ndim {ds.ndim}, expected {np.dtype(dtype)} ndim {ndim}")
            arrays[key] = ds[: args.rows]
    n = len(arrays["observations"])

    with open(args.xml) as fh:
        model = mujoco.MjModel.from_xml_string(fh.read())
    data = mujoco.MjData(model)
    qpos, qvel, actions = arrays["infos/qpos"], arrays["infos/qvel"], arrays["actions"]

    rust = np.fromfile(args.rust_replay, dtype="<f8").reshape(-1, 4)
    if len(rust) != n - 1:
        sys.exit(f"{args.rust_replay} holds {len(rust)} states, expected {n - 1}")

    worst, worst_stored = 0.0, 0.0
    for t in range(n - 1):
        set_state(model, data, qpos[t].astype(np.float64), qvel[t].astype(np.float64))
        action = np.clip(actions[t].astype(np.float64), -1.0, 1.0)
        set_state(model, data, data.qpos.copy(), np.clip(data.qvel, -5.0, 5.0))
        data.ctrl[:] = action
        mujoco.mj_step(model, data)
        state = np.concatenate([data.qpos, data.qvel])
        err = np.abs(state - rust[t]).max()
        worst = max(worst, err)
        if err > args.tol:
            print(f"row {t}: MuJoCo Python gives {state}, hdmi gives {rust[t]} (error {err:.3g})")
            return 1
        stored = np.concatenate([qpos[t + 1], qvel[t + 1]])
        err_stored = np.abs(state - stored).max()
        worst_stored = max(worst_stored, err_stored)
        if err_stored > args.stored_tol:
            print(f"row {t}: replayed state {state} != stored next state {stored} (error {err_stored:.3g})")
            return 1

    goal = np.array(args.goal, dtype=np.float64)
    dist = np.linalg.norm(arrays["observations"][:, :2].astype(np.float64) - goal, axis=1)
    expected = (dist <= 0.5).astype(np.float32)
    bad = np.nonzero(expected != arrays["rewards"])[0]
    if len(bad):
        print(f"row {bad[0]}: reward {arrays['rewards'][bad[0]]}, expected {expected[bad[0]]} (distance {dist[bad[0]]})")
        return 1

    print(f"replayed {n - 1} transitions: max error {worst:.3g} against hdmi's step (tolerance {args.tol:g}), "
          f"{worst_stored:.3g} against the stored next states (tolerance {args.stored_tol:g}); rewards match on {n} rows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
