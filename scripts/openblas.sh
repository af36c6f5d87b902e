#!/usr/bin/env bash
# Installs OpenBLAS for `--features openblas` (src/model/blas.rs) without root: the
# self-contained `scipy-openblas32` wheel from PyPI (OpenBLAS built for every x86-64 kernel
# generation, AVX-512 included, needing only libc), unpacked into DIR.
#
#   scripts/openblas.sh [DIR]      (default DIR: ~/.local/share/vla-attc/openblas)
#   cargo build --release --features openblas
#
# The server finds the library there by itself; with another DIR, or a system OpenBLAS
# (Debian's libopenblas0-pthread), set VLA_ATTC_OPENBLAS to the library's path. Nothing is
# linked at build time, so the build itself needs none of this. Prints the library's path.
set -euo pipefail

dir="${1:-$HOME/.local/share/vla-attc/openblas}"
# Pinned: the version docs/MODEL.md measured.
wheel="scipy-openblas32==0.3.34.481.6"
lib="$dir/libscipy_openblas.so"
if [ ! -f "$lib" ]; then
  mkdir -p "$dir"
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  if ! python3 -m pip --version >/dev/null 2>&1; then
    python3 -m venv "$tmp/venv" >&2
    pip=("$tmp/venv/bin/python" -m pip)
  else
    pip=(python3 -m pip)
  fi
  "${pip[@]}" download -q --disable-pip-version-check --no-deps --only-binary=:all: \
    --platform manylinux_2_28_x86_64 -d "$tmp" "$wheel" >&2
  python3 -m zipfile -e "$tmp"/scipy_openblas32-*.whl "$tmp/wheel"
  cp "$tmp/wheel/scipy_openblas32/lib/libscipy_openblas.so" "$lib.part"
  mv "$lib.part" "$lib"
fi
echo "$lib"
