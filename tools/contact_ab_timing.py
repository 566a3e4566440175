"""Same-run A/B timing of the JAX contact solver of two source trees (two persistent processes).

    python tools/contact_ab_timing.py OLD_TREE NEW_TREE [--n 10000] [--rounds 7] [--dtype float32]
                                      [--family 8c2g] [--cone exact]

Each tree runs in its own long-lived worker process (``PYTHONPATH=TREE``) that builds the
family's problems (``tools/contact_statuses.py``, seed 0), times its first call (trace,
compile and one solve), then answers timing requests; the rounds alternate the order of the
two workers. Prints the per-round seconds, the medians [min-max], the per-round ratios
new/old and the 1-minute load before and after, as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

WORKER = r"""
import sys, time, json
import numpy as np
sys.path.insert(0, sys.argv[1])
import jax
if sys.argv[3] == "float64":
    jax.config.update("jax_enable_x64", True)
import jaxstab
from contact_statuses import family
d = family(sys.argv[2], 0, int(sys.argv[4]))
p = jaxstab.ContactProblem(**{k: np.asarray(v, sys.argv[3]) for k, v in d.items()})
opts = jaxstab.SolverOptions(backend="jax")
def call():
    t = time.perf_counter()
    jax.block_until_ready(jaxstab.solve_contact_margin(p, cone=sys.argv[5], options=opts))
    return time.perf_counter() - t
print(json.dumps({"first": call(), "file": jaxstab.__file__}), flush=True)
for line in sys.stdin:
    print(json.dumps({"t": call()}), flush=True)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--family", default="8c2g")
    ap.add_argument("--cone", default="exact")
    args = ap.parse_args()
    tools = os.path.dirname(os.path.abspath(__file__))
    procs = {}
    load0 = os.getloadavg()[0]
    first = {}
    for name, tree in (("old", args.old), ("new", args.new)):
        env = dict(os.environ, PYTHONPATH=os.path.abspath(tree))
        cmd = [sys.executable, "-c", WORKER, tools, args.family, args.dtype, str(args.n), args.cone]
        procs[name] = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        first[name] = json.loads(procs[name].stdout.readline())  # one at a time: compiles apart
    times = {"old": [], "new": []}
    for r in range(args.rounds):
        order = ("old", "new") if r % 2 == 0 else ("new", "old")
        for name in order:
            procs[name].stdin.write("go\n")
            procs[name].stdin.flush()
            times[name].append(json.loads(procs[name].stdout.readline())["t"])
    for p in procs.values():
        p.stdin.close()
        p.wait()
    med = lambda v: sorted(v)[len(v) // 2]
    ratios = [b / a for a, b in zip(times["old"], times["new"])]
    out = dict(
        family=args.family,
        dtype=args.dtype,
        cone=args.cone,
        n=args.n,
        first_call_s={k: round(v["first"], 2) for k, v in first.items()},
        rounds=times,
        median_s={k: round(med(v), 4) for k, v in times.items()},
        range_s={k: [round(min(v), 4), round(max(v), 4)] for k, v in times.items()},
        ratio_new_over_old=dict(
            median=round(med(ratios), 3), min=round(min(ratios), 3), max=round(max(ratios), 3)
        ),
        load_1min=[load0, os.getloadavg()[0]],
    )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
