#!/bin/bash
# Instructions per LP of a harness binary (tools/lp_bench.sh) on one lp_dump.py file:
# callgrind, one thread, counting only inside the batch loop (the harness's Range or
# RangeOfChunks).
#   tools/lp_count.sh BINARY DATA.bin [callgrind output file]
set -e
out="${3:-/tmp/lp_count.$$.cg}"
valgrind --tool=callgrind --callgrind-out-file="$out" --toggle-collect='*Range*' "$1" "$2" 1 1 \
  2>&1 | grep -o 'Collected : [0-9]*' | awk '{print $3}' > "$out.total"
n=$(python3 -c "import numpy as np,sys; print(np.fromfile(sys.argv[1],np.int64,count=2)[1])" "$2")
echo "$(basename "$2"): $(awk -v n="$n" '{printf "%.0f", $1 / n}' "$out.total") instructions/LP ($n problems)"
