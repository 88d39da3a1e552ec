#!/bin/sh
# Build web/mc/wasm/mc.wasm from mc_index.c and mc.c (with mc.h), linked with LTO: wasm32, freestanding (no libc, no emscripten), SIMD128 and
# bulk memory (memory.copy / memory.fill), which Chromium, Firefox, Safari and node 20 all run.
# Needs clang and lld with the WebAssembly backend (Debian: apt-get install clang lld).
# usage: web/mc/wasm/build.sh [OUT]   (default: web/mc/wasm/mc.wasm beside this script)
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-"$here/mc.wasm"}
CLANG=${CLANG:-clang}
# 65535 pages: the most a wasm32 memory holds while every byte address still fits 32 bits.
"$CLANG" --target=wasm32 -O3 -flto -std=c11 -Wall -Wextra -Werror -nostdlib -ffreestanding \
  -msimd128 -mbulk-memory \
  -Wl,--no-entry -Wl,--export-dynamic -Wl,--strip-all -Wl,--max-memory=4294901760 \
  -o "$out" "$here/mc_index.c" "$here/mc.c"
