#!/bin/bash
# One `hdmi run` of ops/bench/train-beside-sim.toml in a fresh run root, with the hdmi binary
# given (default: target/release/hdmi); prints the trainer's last steps/s. To compare two builds,
# run it with each in turn a few times and compare the median rates (or the whole runs' times).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
hdmi=${1:-$here/../../target/release/hdmi}
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
"$hdmi" run "$here/train-beside-sim.toml" --root "$root" > "$root/run.log" 2>&1 \
    || { cat "$root/run.log" >&2; exit 1; }
grep -ho '"steps_per_s":[0-9.]*' "$root"/artifacts/train-*/metrics.jsonl | tail -1
