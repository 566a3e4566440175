#!/bin/bash
# The A/B problem families (56,000 problems) written by tools/lp_dump.py into DIR.
#   tools/lp_data.sh DIR     (PYTHONPATH: a tree with jaxstab)
set -e
d="$1"; mkdir -p "$d"
dump() { python "$(dirname "$0")/lp_dump.py" "$d/$1.bin" "${@:2}"; }
dump s0 --seed 0 --n 10000                                   # the benchmark: 2 grips, 7 + 7
dump s1 --seed 11 --n 10000 --dtype float64                  # float64 input
dump asym --seed 12 --n 8000 --asym --no-offset              # asymmetric limits, no offsets
dump g1 --seed 13 --n 8000 --grips 1 --dofs 6 --dtype float64  # m 6, n 6
dump g1d7 --seed 14 --n 4000 --grips 1 --dofs 7              # m 6, n 7
dump d6 --seed 15 --n 6000 --dofs 6 --asym --dtype float64   # m 12, n 12
dump d5 --seed 16 --n 4000 --dofs 5                          # m 12, n 10: the <12, 0> instance
dump g3 --seed 17 --n 3000 --grips 3 --dofs 6                # m 18, n 18
dump g3d7 --seed 18 --n 3000 --grips 3 --dofs 7 --dtype float64  # m 18, n 21
