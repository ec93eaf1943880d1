#!/usr/bin/env bash
# Sim benchmarks of issue 2, in one run on this machine (figures for BENCHMARKS.md):
#   1. env steps/s vs raw mj_step on the same model, same process (cargo bench);
#   2. vector env on 2 threads vs gymnasium-robotics PointMaze_UMaze-v3 in Python;
#   3. wall time of `hdmi dataset generate` for the 1M-step maze2d-umaze dataset (median of 5).
# Python's gymnasium-robotics goes into $HDMI_DEPS/bench-venv (benchmark only, never in CI).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"

bench_venv="$HDMI_DEPS/bench-venv"
# The same MuJoCo as ours (3.17.0), so the comparison is of the env layers, not MuJoCo versions.
if ! "$bench_venv/bin/python" -c 'import gymnasium_robotics, mujoco; assert mujoco.__version__ == "3.17.0"' 2>/dev/null; then
  python3 -m venv "$bench_venv"
  "$bench_venv/bin/pip" install -q gymnasium-robotics mujoco==3.17.0
fi

cargo build --release -q
rust_json=$(cargo bench -q -p hdmi-sim --bench env_steps 2>/dev/null | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')
py_json=$("$bench_venv/bin/python" ops/bench/gymnasium_pointmaze.py | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')

out=$(mktemp -d)
times=()
for i in 1 2 3 4 5; do
  start=$(date +%s.%N)
  ./target/release/hdmi dataset generate --env maze2d-umaze --steps 1000000 --seed "$i" --out "$out/umaze.hdf5" >/dev/null 2>&1
  end=$(date +%s.%N)
  times+=("$(echo "$end - $start" | bc -l)")
done
rm -rf "$out"
gen_median=$(printf '%s\n' "${times[@]}" | sort -g | sed -n 3p)

python3 - "$rust_json" "$py_json" "$gen_median" <<'PY'
import json, sys
r, p, gen = json.loads(sys.argv[1]), json.loads(sys.argv[2]), float(sys.argv[3])
print()
print(f"Maze2dEnv::step / raw mj_step (1 thread):           {r['env'] / r['raw']:.2f}   (target >= 0.7)")
print(f"VecEnv 64 envs, 2 threads / gymnasium-robotics:     {r['vec2'] / p['python']:.1f}x  (target >= 15x)")
print(f"VecEnv 256 envs, 2 threads / gymnasium-robotics:    {r['vec2_256'] / p['python']:.1f}x")
print(f"VecEnv 64 envs, 2 threads / two lone threads:       {r['vec2'] / r['two_alone']:.2f}   (the machine's 2-core ceiling)")
print(f"1M-step maze2d-umaze dataset, whole command:        {gen:.2f} s (median of 5; target <= 10 s)")
PY
