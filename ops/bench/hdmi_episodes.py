#!/usr/bin/env python3
"""Where an evaluation row loses its score, from the per-episode records of a job.

    ops/bench/hdmi_episodes.py runs/jobs/NNNN-NAME [--map maze2d-umaze] [--row hdmi]

For each evaluation protocol of one row of the job (`--row`: the task names' slug, `hdmi` by
default; `hdmi-fresh`, `flat`, `diffuser`, `diffuser-waypoint`, ...) it counts: episodes whose
first plan crosses a wall (the straight legs between consecutive planned positions, HDMI's
subgoals or a flat model's states, sampled at 21 points, a point in a wall cell counting); the
share of the first plans' positions that lie in a wall cell or beyond the outer wall, and the
median distance between consecutive planned positions (a flat model's plan should keep to free
cells and to the data's own step, a median of about 0.035 in the Maze2D datasets; for HDMI's
subgoal plans, whose tail repeats the goal, the step says little); episodes that reach the goal;
how many of the wall-free plans reach it; and, by start cell, the episodes that reach the goal
and their mean score. The layouts are D4RL's (row 0 at the top; a position (x, y) lies in cell
(round(x), round(y))); the tiled maps' are the walls of `hdmi env xml NAME`. Standard library
only.
"""
import argparse
import glob
import json
import math
import os

LAYOUTS = {
    "maze2d-umaze": ["#####", "#GOO#", "###O#", "#OOO#", "#####"],
    "maze2d-medium": ["########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#",
                      "#OOO#OG#", "########"],
    "maze2d-large": ["############", "#OOOO#OOOOO#", "#O##O#O#O#O#", "#OOOOOO#OOO#",
                     "#O####O###O#", "#OO#O#OOOOO#", "##O#O#O#O###", "#OO#OOO#OGO#",
                     "############"],
    "maze2d-umaze-3": ["#############", "#OOOOOOOOGOO#", "###OOO#####O#", "#OOOOOOOOOOO#",
                       "#############"],
    "maze2d-medium-2": ["###############", "#OO##OOOOO##OO#", "#OO#OOOOOOO#OO#", "##OOO#####OOO##",
                        "#OO#OOOOOOO#OO#", "#O#OO#OOO#OO#O#", "#OOO#OOOGO#OOO#", "###############"],
    "maze2d-large-2": ["#######################", "#OOOO#OOOOOOOOOOO#OOOO#",
                       "#O##O#O#O#OOO#O#O#O##O#", "#OOOOOO#OOOOOOO#OOOOOO#",
                       "#O####O###OOO###O####O#", "#OO#O#OOOOOOOOOOO#O#OO#",
                       "##O#O#O#O#####O#O#O#O##", "#OO#OOO#OOOOOGO#OOO#OO#",
                       "#######################"],
}


def in_wall(grid, x, y):
    r, c = int(round(x)), int(round(y))
    if r < 0 or c < 0 or r >= len(grid) or c >= len(grid[0]):
        return True
    return grid[r][c] == "#"


def crosses(grid, plan):
    for (a, b), (c, d) in zip(plan, plan[1:]):
        for k in range(21):
            t = k / 20
            if in_wall(grid, a + (c - a) * t, b + (d - b) * t):
                return True
    return False


def median(values):
    values = sorted(values)
    return values[len(values) // 2] if values else None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("job", help="a job's run folder (runs/jobs/NNNN-NAME)")
    ap.add_argument("--map", default="maze2d-umaze", choices=sorted(LAYOUTS))
    ap.add_argument("--row", default="hdmi", help="the row's slug in its task names (evaluate-ROW-single-0)")
    args = ap.parse_args()
    grid = LAYOUTS[args.map]
    for protocol in ["single", "multi2d"]:
        files = sorted(glob.glob(os.path.join(args.job, "tasks", f"evaluate-{args.row}-{protocol}-*", "episodes.jsonl")))
        rows = [json.loads(line) for f in files for line in open(f)]
        if not rows:
            continue
        crossing = [crosses(grid, r["first_plan"]) for r in rows]
        positions = [p for r in rows for p in r["first_plan"]]
        in_walls = sum(in_wall(grid, x, y) for x, y in positions)
        steps = [math.dist(a, b) for r in rows for a, b in zip(r["first_plan"], r["first_plan"][1:])]
        reached = [r["steps_to_goal"] is not None for r in rows]
        free = [g for c, g in zip(crossing, reached) if not c]
        cells = {}
        for r, g in zip(rows, reached):
            cell = "%d,%d" % (round(r["start"][0]), round(r["start"][1]))
            cells.setdefault(cell, []).append((g, r["score"]))
        by_cell = {
            c: {"reached": sum(g for g, _ in v), "episodes": len(v),
                "mean_score": round(sum(s for _, s in v) / len(v), 1)}
            for c, v in sorted(cells.items())
        }
        print(json.dumps({
            "row": args.row,
            "protocol": protocol,
            "episodes": len(rows),
            "first_plan_crosses_a_wall": sum(crossing),
            "planned_positions_in_walls_percent": round(100 * in_walls / max(len(positions), 1), 1),
            "median_planned_step": round(median(steps), 3) if steps else None,
            "goal_reached": sum(reached),
            "wall_free_plans_reaching_the_goal": [sum(free), len(free)],
            "mean_subgoals_used": sum(r["subgoals_used"] for r in rows) / len(rows),
            "mean_score": sum(r["score"] for r in rows) / len(rows),
            "by_start_cell": by_cell,
        }))


if __name__ == "__main__":
    main()
