#!/bin/bash
# A/B of two contact harness binaries (tools/contact_bench.sh) on the families of
# tools/contact_dump.py written into DIR (made on first use): statuses, margins, verdicts.
#   tools/contact_ab.sh OLD_BINARY NEW_BINARY DIR     (PYTHONPATH: a tree with jaxstab)
set -e
here="$(dirname "$0")"
old="$1"; new="$2"; d="$3"; mkdir -p "$d"
dump() { [ -f "$d/$1.bin" ] || python "$here/contact_dump.py" "$d/$1.bin" "${@:2}"; }
dump bench --seed 0 --n 10000                                  # the benchmark: 8 contacts, 2 grips
dump f64 --seed 1 --n 4000 --dtype float64
dump c16 --seed 2 --n 3000 --contacts 16 --grips 1 --dtype float64
dump mu15 --seed 3 --n 3000 --mu-max 1.5 --dtype float64
dump trq --seed 4 --n 3000 --grips 1 --torque-rows 4 --fmax --dtype float64
dump fric0 --seed 5 --n 3000 --frictionless-every 2 --dtype float64
dump pyr --seed 6 --n 3000 --sides 8 --dtype float64
dump pyrtrq --seed 7 --n 2000 --sides 8 --grips 1 --torque-rows 4 --fmax --dtype float64
dump nogrip --seed 8 --n 3000 --grips 0 --contacts 6 --dtype float64
for f in bench f64 c16 mu15 trq fric0 pyr pyrtrq nogrip; do
  "$old" "$d/$f.bin" 1 2 "$d/$f.old" > /dev/null
  "$new" "$d/$f.bin" 1 2 "$d/$f.new" > /dev/null
  echo "== $f"
  python "$here/contact_compare.py" "$d/$f.bin" "$d/$f.old" "$d/$f.new"
done
