#!/usr/bin/env bash
# The device check of the diffusion core, for a machine with an NVIDIA GPU (not part of CI: CI has
# none). Installs the full CUDA torch==2.13.0 wheel with its nvidia dependencies (~4.7 GB) into
# $HDMI_DEPS/torch-cuda-venv, builds against it with HDMI_CUDA=1, and runs
# workers/examples/cuda_parity.rs (CPU/CUDA parity of DiT and U-Net, CUDA training and sampling).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$repo/ops/setup.sh"
source "${HDMI_DEPS:-$repo/.deps}/env.sh"
cd "$repo"
venv="$HDMI_DEPS/torch-cuda-venv"
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import torch; assert torch.__version__.startswith("2.13.0")' 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch==2.13.0
fi
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
export LIBTORCH="$site/torch"
# The nvidia libraries libtorch_cuda.so needs at run time.
LD_LIBRARY_PATH="$(find "$site/nvidia" -name lib -type d | paste -sd:)${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export LD_LIBRARY_PATH HDMI_CUDA=1
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$repo/target/cuda}"
nvidia-smi -L || true
cargo run --release -p hdmi-workers --example cuda_parity
