#!/usr/bin/env python3
"""What the goal diffuser learns from on a Maze2D map: the legs of a hierarchical dataset.

    ops/bench/hierarchy_legs.py runs/jobs/NNNN-NAME/tasks/assemble/hierarchy.safetensors --map maze2d-large

The goal diffuser's examples are the shared subgoal sequences and each trajectory's own
sequence: its first state, the subgoals its segments end at, its last state (hdmi-workers,
`train::hierarchical::goal_examples`). For those trajectory sequences this counts, by the same
test as `hdmi_episodes.py` applies to planned sequences (the straight leg between consecutive
positions, sampled at 21 points, a point in a wall cell counting): how many cross a wall, and
which legs do (the first, from the trajectory's own start; the middle ones, subgoal to subgoal;
the last, to its own last state). Per leg it gives the env steps the segment spans and the
segment's last jump: the distance from its second-to-last state (the trajectory's own, resampled)
to its last (the subgoal that replaced the trajectory's closest state), against the step before
it. A jump well over the step means the trajectory never came near that subgoal. Standard library
only; reads the safetensors file directly.
"""
import argparse
import json
import math
import struct

from hdmi_episodes import LAYOUTS, crosses


def read_arrays(path):
    f = open(path, "rb")
    n = struct.unpack("<Q", f.read(8))[0]
    header = json.loads(f.read(n))
    base = 8 + n

    def raw(key):
        v = header[key]
        s, e = v["data_offsets"]
        f.seek(base + s)
        return f.read(e - s), v["shape"]

    return raw


def ints(raw, key):
    b, _ = raw(key)
    return struct.unpack(f"<{len(b) // 8}q", b)


def quantiles(values):
    v = sorted(values)
    if not v:
        return "none"
    return f"median {v[len(v) // 2]:.3g}, 90th percentile {v[int(0.9 * len(v))]:.3g}, max {v[-1]:.3g}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("hierarchy", help="an assemble task's hierarchy.safetensors")
    ap.add_argument("--map", default="maze2d-umaze", choices=sorted(LAYOUTS))
    args = ap.parse_args()
    grid = LAYOUTS[args.map]
    raw = read_arrays(args.hierarchy)
    goal, index, steps = ints(raw, "segment_goal"), ints(raw, "segment_index"), ints(raw, "segment_steps")
    segs, (count, m, dim) = raw("segments")

    def position(p, k):
        return struct.unpack_from("<2f", segs, ((p * m + k) * dim) * 4)

    sequences, legs = [], {"first": [], "middle": [], "last": []}
    for p in range(count):
        new = p == 0 or goal[p] != goal[p - 1] or index[p] <= index[p - 1]
        ends = p == count - 1 or goal[p + 1] != goal[p] or index[p + 1] <= index[p]
        if new:
            sequences.append([position(p, 0)])
        sequences[-1].append(position(p, m - 1))
        where = "first" if new else ("last" if ends else "middle")
        jump = math.dist(position(p, m - 2), position(p, m - 1))
        step = math.dist(position(p, m - 3), position(p, m - 2))
        leg = crosses(grid, [position(p, 0), position(p, m - 1)])
        legs[where].append((steps[p], jump, step, leg))
    crossing = sum(crosses(grid, s) for s in sequences)
    print(f"{args.map}: {len(sequences)} trajectory sequences, {count} segments; "
          f"sequences crossing a wall: {crossing} ({100 * crossing / max(len(sequences), 1):.1f} %)")
    for where, rows in legs.items():
        if not rows:
            continue
        n = len(rows)
        print(f"  {where} legs: {n}; crossing a wall {100 * sum(r[3] for r in rows) / n:.1f} %; "
              f"jumps over 0.5 units {100 * sum(r[1] > 0.5 for r in rows) / n:.1f} %")
        print(f"    env steps: {quantiles([r[0] for r in rows])}")
        print(f"    last jump: {quantiles([r[1] for r in rows])}; the step before it: {quantiles([r[2] for r in rows])}")


if __name__ == "__main__":
    main()
