#!/usr/bin/env bash
# Whole subgoal extraction of issue 4 on the 1M-step maze2d-umaze dataset with the laptop preset
# (configs/subgoals-umaze-laptop.toml): wall time per stage, as `hdmi subgoals extract` prints it.
# A fresh output folder each run, so the critic is trained from scratch.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"
cargo build -q --release -p hdmi
hdmi=target/release/hdmi
[ -f data/maze2d-umaze.hdf5 ] || "$hdmi" dataset generate --env maze2d-umaze --out data/maze2d-umaze.hdf5
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
for extractor in "${@:-sorb}"; do
  sed "s/^extractor = .*/extractor = \"$extractor\"/" configs/subgoals-umaze-laptop.toml > "$out/config.toml"
  /usr/bin/time -f "$extractor: whole command %e s" "$hdmi" subgoals extract --config "$out/config.toml" --out "$out/$extractor" 2>&1 \
    | grep -v '%,' | grep -v ': done in'
done
