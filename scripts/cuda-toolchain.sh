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
# any wheel (it comes with the GPU driver), so the script writes a link-time stub, as the
# CUDA toolkit's lib64/stubs does: one empty function per driver entry point that cudarc
# declares, with the soname libcuda.so.1. It is put on LIBRARY_PATH only (the linker), never
# on LD_LIBRARY_PATH: at run time the machine's real driver library is loaded.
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

# The libcuda.so link stub, from the entry points of the cudarc version in Cargo.lock.
stubs="$root/lib/stubs"
if [ ! -e "$stubs/libcuda.so" ]; then
  manifest="$(cargo metadata --format-version 1 --features cuda 2>/dev/null | "$venv/bin/python" -c '
import json, sys
pkgs = json.load(sys.stdin)["packages"]
print(next(p["manifest_path"] for p in pkgs if p["name"] == "cudarc"))')"
  sys_rs="$(dirname "$manifest")/src/driver/sys/mod.rs"
  mkdir -p "$stubs"
  grep -o 'pub unsafe fn cu[A-Za-z0-9_]*' "$sys_rs" | awk '{print "void " $4 "(void) {}"}' \
    | sort -u > "$stubs/libcuda_stub.c"
  cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$stubs/libcuda.so" "$stubs/libcuda_stub.c"
  echo "libcuda.so link stub: $(wc -l < "$stubs/libcuda_stub.c") driver entry points from $sys_rs" >&2
fi

# candle-kernels' build (cudaforge 0.1) compiles its .cu files on half the CPUs unless
# CUDAFORGE_THREADS says otherwise: one nvcc at a time on a 2-core machine, about 8 minutes
# of the CUDA build there. Every CPU instead.
threads="$(nproc 2>/dev/null || echo 2)"

cat <<ENV
export CUDAFORGE_THREADS="${CUDAFORGE_THREADS:-$threads}"
export CUDA_ROOT="$root"
export CUDA_PATH="$root"
export CUDA_HOME="$root"
export CUDA_COMPUTE_CAP="$cap"
export PATH="$root/bin:\$PATH"
export LIBRARY_PATH="$root/lib:$stubs\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
export LD_LIBRARY_PATH="$root/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
ENV
