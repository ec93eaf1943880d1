#!/usr/bin/env bash
# Graph-search benchmark of issue 4: Floyd–Warshall at 1000 nodes, ours against petgraph and scipy
# on the same matrix, in one run. scipy goes into $HDMI_DEPS/bench-venv (benchmark only).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"
venv="$HDMI_DEPS/bench-venv"
if ! "$venv/bin/python" -c 'import scipy' 2>/dev/null; then
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/pip" install -q scipy numpy
fi
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
rust_json=$(HDMI_BENCH_OUT="$out" cargo bench -q -p hdmi-workers --bench floyd_warshall 2>/dev/null | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')
py_json=$("$venv/bin/python" ops/bench/scipy_floyd.py "$out" | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')
python3 - "$rust_json" "$py_json" <<'PY'
import json, sys
r, p = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print()
print(f"Floyd–Warshall, 1000 nodes: hdmi {r['ours']:.3f} s (target <= 0.5 s)")
print(f"  vs scipy:    {p['scipy'] / r['ours']:.1f}x  (target >= 3x)")
print(f"  vs petgraph: {r['petgraph'] / r['ours']:.1f}x")
PY
