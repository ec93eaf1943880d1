#!/usr/bin/env bash
# Installs every native dependency of the hdmi workspace, idempotently, into project-local folders.
#
#   ops/setup.sh            # installs what is missing; a second run does nothing and takes ~1 s
#
# What it installs (all from package registries, by package name):
#   - Debian packages: libhdf5-dev (HDF5 datasets), protobuf-compiler (gRPC codegen), pkg-config,
#     chromium (the dashboard test's headless browser); for the test command (HDMI_SETUP_TESTS=1)
#     also slurm-wlm and munge (the Slurm launcher's test).
#   - A Python venv at $HDMI_DEPS/venv with:
#       mujoco==3.17.0  -> its wheel ships libmujoco.so.3.17.0, linked by mujoco-rs, and the Python
#                          bindings used by the independent reference tests;
#       h5py, numpy     -> the reference checks that our HDF5 files read like D4RL's;
#       gymnasium==1.4.0 + imageio (which its MuJoCo envs import) -> its wheel ships the locomotion model files (hopper.xml, half_cheetah.xml,
#                          walker2d.xml), and its v4 envs are the independent reference for ours;
#       tensorboard     -> its event reader checks the coordinator's TensorBoard files;
#       torch==2.13.0 + nvidia-cuda-runtime + nvidia-cuda-cupti, all --no-deps -> libtorch for tch
#                          (CPU recipe: the wheel's libtorch_cpu.so needs only those two CUDA libraries).
#   - $HDMI_DEPS/mjcf -> gymnasium's envs/mujoco/assets (the locomotion envs load their models there);
#   - $HDMI_DEPS/lib: symlinks libmujoco.so -> the wheel's libmujoco.so.3.17.0;
#     $HDMI_DEPS/libtorch -> the wheel's torch folder (include/ and lib/, what tch's LIBTORCH wants).
#   - $HDMI_DEPS/env.sh: the environment cargo needs (sourced by ops/run-tests and ops/run-main; the
#     crates that link native libraries add an rpath, so built binaries run without it).
#
# HDMI_DEPS defaults to <repo>/.deps (git-ignored). CI points it at a cache outside the clone.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
deps="${HDMI_DEPS:-$repo/.deps}"
mkdir -p "$deps"
deps="$(cd "$deps" && pwd)"

log() { printf '[setup] %s\n' "$*" >&2; }

# --- Debian packages -------------------------------------------------------------------------
need_apt=()
dpkg -s libhdf5-dev >/dev/null 2>&1 || need_apt+=(libhdf5-dev)
command -v protoc >/dev/null 2>&1 || need_apt+=(protobuf-compiler)
command -v pkg-config >/dev/null 2>&1 || need_apt+=(pkg-config)
# The dashboard test renders the coordinator's page in real headless Chromium.
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
# The TLS tests check certificates with openssl and fetch the HTTPS dashboard with curl.
command -v openssl >/dev/null 2>&1 || need_apt+=(openssl)
command -v curl >/dev/null 2>&1 || need_apt+=(curl)
# The test command only (ops/run-tests sets HDMI_SETUP_TESTS=1): a single-node Slurm for the
# `hdmi launch slurm --submit` test (ops/slurm/single-node.sh starts it).
if [ "${HDMI_SETUP_TESTS:-0}" = 1 ]; then
  command -v slurmctld >/dev/null 2>&1 || need_apt+=(slurm-wlm)
  command -v munged >/dev/null 2>&1 || need_apt+=(munge)
fi
if [ ${#need_apt[@]} -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  log "installing Debian packages: ${need_apt[*]}"
  $sudo apt-get update -q >&2
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q "${need_apt[@]}" >&2
fi

# --- Python venv with MuJoCo, h5py, numpy, libtorch --------------------------------------------
venv="$deps/venv"
py="$venv/bin/python"
if [ ! -x "$py" ]; then
  log "creating venv $venv"
  python3 -m venv "$venv"
fi
site="$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"

pip_install() { "$py" -m pip install -q --disable-pip-version-check "$@" >&2; }

if ! "$py" -c 'import mujoco, h5py, numpy; assert mujoco.__version__ == "3.17.0"' 2>/dev/null; then
  log "installing mujoco==3.17.0, h5py, numpy"
  pip_install mujoco==3.17.0 h5py numpy
fi
if ! "$py" -c 'import gymnasium.envs.mujoco.hopper_v4; assert gymnasium.__version__ == "1.4.0"' 2>/dev/null; then
  log "installing gymnasium==1.4.0 and imageio (the locomotion model files and reference envs)"
  pip_install gymnasium==1.4.0 imageio
fi
if ! "$py" -c 'import tensorboard.backend.event_processing.event_accumulator' 2>/dev/null; then
  log "installing tensorboard (its event reader checks our event files)"
  pip_install tensorboard
fi
if [ ! -f "$site/torch/lib/libtorch_cpu.so" ] \
  || ! grep -qx '2.13.0' <("$py" -m pip show torch 2>/dev/null | sed -n 's/^Version: //p'); then
  log "installing torch==2.13.0 (libtorch for tch; ~1.3 GB, --no-deps)"
  pip_install --no-deps torch==2.13.0 nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85
fi

# --- libmujoco.so symlink for mujoco-rs ----------------------------------------------------------
mujoco_so="$site/mujoco/libmujoco.so.3.17.0"
[ -f "$mujoco_so" ] || { log "missing $mujoco_so after install"; exit 1; }
mkdir -p "$deps/lib"
ln -sfn "$mujoco_so" "$deps/lib/libmujoco.so"
ln -sfn "$mujoco_so" "$deps/lib/libmujoco.so.3.17.0"
ln -sfn "$site/torch" "$deps/libtorch"
mjcf="$site/gymnasium/envs/mujoco/assets"
[ -f "$mjcf/hopper.xml" ] || { log "missing $mjcf/hopper.xml after installing gymnasium"; exit 1; }
ln -sfn "$mjcf" "$deps/mjcf"

# --- environment for cargo -----------------------------------------------------------------------
cat >"$deps/env.sh.tmp" <<ENV
# Generated by ops/setup.sh; source it before cargo.
export HDMI_DEPS="$deps"
export MUJOCO_DYNAMIC_LINK_DIR="$deps/lib"
export LIBTORCH="$deps/libtorch"
export HDMI_PYTHON="$py"
export HDMI_MJCF_DIR="$deps/mjcf"
# 2-core laptops: libtorch and rayon use the cores that exist, not more.
export OMP_NUM_THREADS="\${OMP_NUM_THREADS:-$(nproc)}"
ENV
mv "$deps/env.sh.tmp" "$deps/env.sh"
log "ready: $deps"
