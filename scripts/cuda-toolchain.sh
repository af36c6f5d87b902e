#!/usr/bin/env bash
# Installs a CUDA build toolchain (nvcc, the CUDA headers, the runtime, cuBLAS, cuRAND and
# NVRTC) from NVIDIA's PyPI wheels into DIR and prints the environment
# `cargo build --features cuda` needs. No system CUDA, no GPU, no root needed.
#
#   eval "$(scripts/cuda-toolchain.sh [DIR])"      (default DIR: target/cuda-toolchain)
#   cargo build --features cuda --lib
#
# The CUDA 13 wheels install into one prefix, nvidia/cu13 (bin/nvcc, include/, lib/, nvvm/),
# which serves as CUDA_HOME. (The CUDA 12 `nvidia-cuda-nvcc-cu12` wheel has only ptxas.)
# CUDA_COMPUTE_CAP (default 90: H100) is the GPU generation candle's kernels are compiled
# for: without a GPU here nvidia-smi cannot tell. The driver library libcuda.so is not in
# any wheel: it comes with the GPU driver, so binaries link only where a driver (or its
# stub) is installed; the library and its kernels compile anywhere.
set -euo pipefail
cd "$(dirname "$0")/.."

dir="${1:-${CUDA_TOOLCHAIN_DIR:-${CARGO_TARGET_DIR:-target}/cuda-toolchain}}"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"
venv="$dir/venv"
cap="${CUDA_COMPUTE_CAP:-90}"
# cudarc 0.19 (candle 0.11) knows CUDA up to 13.4; 13.0 needs the oldest 13.x driver (580).
# Every wheel is pinned, nvvm (cicc) too: a newer cicc writes PTX the older ptxas refuses.
cuda="13.0.*"

[ -x "$venv/bin/pip" ] || python3 -m venv "$venv" >&2
root="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/nvidia/cu13"
if [ ! -x "$root/bin/nvcc" ]; then
  "$venv/bin/pip" install -q --disable-pip-version-check \
    "nvidia-cuda-nvcc==$cuda" "nvidia-cuda-crt==$cuda" "nvidia-cuda-runtime==$cuda" \
    "nvidia-cuda-cccl==$cuda" "nvidia-cuda-nvrtc==$cuda" "nvidia-cublas==$cuda" \
    "nvidia-nvvm==$cuda" "nvidia-curand" >&2
fi
# Unversioned names for the linker (the wheels ship only libX.so.N).
for f in "$root"/lib/lib*.so.*; do
  [ -e "$f" ] || continue
  base="${f%%.so.*}.so"
  [ -e "$base" ] || ln -s "$(basename "$f")" "$base"
done
[ -e "$root/lib64" ] || ln -s lib "$root/lib64"
"$root/bin/nvcc" --version >&2

cat <<ENV
export CUDA_ROOT="$root"
export CUDA_PATH="$root"
export CUDA_HOME="$root"
export CUDA_COMPUTE_CAP="$cap"
export PATH="$root/bin:\$PATH"
export LIBRARY_PATH="$root/lib\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
export LD_LIBRARY_PATH="$root/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
ENV
