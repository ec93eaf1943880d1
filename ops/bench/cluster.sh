#!/usr/bin/env bash
# Clustering benchmark of issue 4: our mini-batch k-means against scikit-learn's MiniBatchKMeans on
# the same 100k x 8 points (inertia within a few percent; time ratio). scikit-learn goes into
# $HDMI_DEPS/bench-venv (benchmark only).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"
venv="$HDMI_DEPS/bench-venv"
if ! "$venv/bin/python" -c 'import sklearn' 2>/dev/null; then
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/pip" install -q scikit-learn numpy
fi
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
rust_json=$(HDMI_BENCH_OUT="$out" cargo bench -q -p hdmi-workers --bench kmeans 2>/dev/null | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')
py_json=$(OMP_NUM_THREADS=2 "$venv/bin/python" ops/bench/sklearn_kmeans.py "$out" | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')
python3 - "$rust_json" "$py_json" <<'PY'
import json, sys
r, p = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print()
print(f"inertia hdmi / scikit-learn: {r['inertia'] / p['inertia']:.3f}  (target: within a few percent)")
print(f"time scikit-learn / hdmi:    {p['secs'] / r['secs']:.2f}x")
PY
