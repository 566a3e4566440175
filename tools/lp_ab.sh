#!/bin/bash
# A/B of the answers: the harness built against BASE_TREE's kernel (-DLP_OLD: a kernel from
# before SolveBatch) and this tree's, over every family of tools/lp_data.sh in DATA.
#   tools/lp_ab.sh BASE_TREE DATA WORK [OLD]     (OLD=1: the base kernel predates SolveBatch)
set -e
here="$(cd "$(dirname "$0")/.." && pwd)"
base="$1"; data="$2"; work="$3"; mkdir -p "$work"
EXTRA="${4:+-DLP_OLD} $EXTRA_BASE" "$here/tools/lp_bench.sh" "$work/harness_base" "$base"
"$here/tools/lp_bench.sh" "$work/harness_new"
for f in "$data"/*.bin; do
  name=$(basename "$f" .bin)
  "$work/harness_base" "$f" 1 2 "$work/$name.base.out" &
  "$work/harness_new" "$f" 1 2 "$work/$name.new.out"
  wait
  read -r m n < <(python3 -c "import numpy as np,sys; d=np.fromfile(sys.argv[1],np.int64,count=4); print(d[2], d[3])" "$f")
  echo -n "$name (m $m, n $n): "
  python3 "$here/tools/lp_compare.py" "$work/$name.base.out" "$work/$name.new.out" "$m" "$n"
done
