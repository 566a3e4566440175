#!/bin/bash
# Builds tools/contact_harness.cc against a tree's kernel (csrc/ of TREE, default this one)
# with the flags of setup.py's AVX2 build (PORTABLE=1: the portable build's; EXTRA: more).
#   tools/contact_bench.sh OUT_BINARY [TREE]
set -e
here="$(cd "$(dirname "$0")/.." && pwd)"
tree="${2:-$here}"
flags="-std=c++17 -O3 -g -Wall -Wextra -fno-math-errno -fno-trapping-math -fassociative-math -fno-signed-zeros"
[ -z "$PORTABLE" ] && flags="$flags -mavx2 -mfma"
g++ $flags $EXTRA -I"$tree/csrc" "$tree/csrc/contact_socp.cc" "$here/tools/contact_harness.cc" \
  -pthread -o "$1"
