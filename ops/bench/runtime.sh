#!/usr/bin/env bash
# Runtime benchmarks of issue 5 (figures for BENCHMARKS.md), between real hdmi processes:
#   checkpoint-sized transfers (iceoryx2, zenoh, gRPC vs memcpy), batched sim steps over
#   iceoryx2 and zenoh vs in-process stepping, 1000 trivial tasks through the scheduler, and
#   sweeps of 1000 trivial and 100 short trials (issue 7's per-trial overhead).
#   ops/bench/runtime.sh [RUNS]     # RUNS whole repetitions (default 3); quote the medians
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"
for i in $(seq "${1:-3}"); do
  echo "--- run $i"
  cargo bench --locked -q --bench runtime 2>/dev/null | grep -E '^(scheduler|sweep|64 MiB|sim step)'
done
