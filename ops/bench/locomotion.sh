#!/usr/bin/env bash
# Locomotion env benchmarks of issue 24, in one run on this machine (figures for BENCHMARKS.md):
#   1. LocomotionEnv::step vs raw mj_step on the same model, same process (target >= 0.8x);
#   2. LocomotionEnv::step, 1 thread, vs gymnasium's v4 env in Python (target >= 10x);
#   3. the vector env on 2 cores.
# gymnasium is in the deps venv already (ops/setup.sh: its wheel ships the model files).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"

rust_out=$(cargo bench -q --locked --workspace --bench locomotion_steps 2>/dev/null)
printf '%s\n' "$rust_out"
py_out=$("$HDMI_PYTHON" ops/bench/gymnasium_locomotion.py 2>/dev/null)
printf '%s\n' "$py_out"
rust_json=$(printf '%s\n' "$rust_out" | sed -n 's/^BENCH_JSON //p')
py_json=$(printf '%s\n' "$py_out" | sed -n 's/^BENCH_JSON //p')

python3 - "$rust_json" "$py_json" <<'PY'
import json, sys
r, p = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print()
print(f"{'body':<12} {'env / raw mj_step':>18} {'env / gymnasium v4':>19} {'VecEnv 2 threads / 1':>21} {'VecEnv 2 thr / ceiling':>23}")
for body, x in r.items():
    print(f"{body:<12} {x['env'] / x['raw']:>18.2f} {x['env'] / p[body]:>18.1f}x {x['vec2'] / x['vec1']:>21.2f} {x['vec2'] / x['two_alone']:>23.2f}")
print("targets: env / raw mj_step >= 0.8; env / gymnasium v4 >= 10x")
PY
