#!/bin/bash
# Builds tools/lp_harness.cc against a tree's kernel (csrc/ of TREE, default this one) with
# the flags of setup.py's AVX2 build (PORTABLE=1: the portable build's; EXTRA: more flags).
#   tools/lp_bench.sh OUT_BINARY [TREE]
set -e
here="$(cd "$(dirname "$0")/.." && pwd)"
tree="${2:-$here}"
flags="-std=c++17 -O3 -g -fwrapv -Wall -Wextra -fno-math-errno -fno-trapping-math -fassociative-math -fno-signed-zeros"
[ -z "$PORTABLE" ] && flags="$flags -mavx2 -mfma"
# the LP kernel's sources: margin_lp.cc and, since the kernel was split by algorithm, lp_*.cc
sources=("$tree/csrc/margin_lp.cc")
for f in "$tree"/csrc/lp_*.cc; do [ -e "$f" ] && sources+=("$f"); done
g++ $flags $EXTRA -I"$tree/csrc" "${sources[@]}" "$here/tools/lp_harness.cc" -pthread -o "$1"
