#!/usr/bin/env bash
# Workers benchmarks of issue 3, in one run on this machine: DiT training steps/s (paper and laptop
# sizes) and sampling latency (DDPM-100, DDIM-10; batch 1 and 64) in hdmi (tch) and in PyTorch eager
# Python, same model, batch, libtorch version (2.13.0) and thread count.
# The Python side needs the full torch==2.13.0 wheel with its dependencies (about 4.7 GB); it goes
# into $HDMI_DEPS/torch-bench-venv, for this benchmark only (never in CI).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"
export HDMI_BENCH_THREADS="${HDMI_BENCH_THREADS:-2}"

venv="$HDMI_DEPS/torch-bench-venv"
if ! "$venv/bin/python" -c 'import torch; assert torch.__version__.startswith("2.13.0")' 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch==2.13.0 numpy
fi

rust_json=$(cargo bench -q -p hdmi-workers --bench dit 2>/dev/null | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')
py_json=$("$venv/bin/python" ops/bench/dit_torch.py | tee /dev/stderr | sed -n 's/^BENCH_JSON //p')

python3 - "$rust_json" "$py_json" <<'PY'
import json, sys
r, p = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print()
for size in ["paper", "laptop"]:
    k = f"train_{size}"
    print(f"{size:<7} training steps/s: hdmi {r[k]:7.1f}  PyTorch {p[k]:7.1f}  ratio {r[k] / p[k]:.2f} (target >= 1.0)")
for size in ["paper", "laptop"]:
    for m in ["ddpm100", "ddim10"]:
        for b in [1, 64]:
            k = f"{size}_{m}_b{b}_ms"
            print(f"{size:<7} {m:<8} batch {b:>2}: hdmi {r[k]:8.2f} ms  PyTorch {p[k]:8.2f} ms  speed-up {p[k] / r[k]:.2f}")
PY
