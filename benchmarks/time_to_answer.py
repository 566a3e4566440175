"""Time to the first answer, in fresh processes: what a user waits for, compilation included.

Each measurement starts a new Python process (so nothing is compiled or imported yet) and
times it from the outside, wall clock:

* ``solve_first``: import jaxstab, solve 10,000 dual-arm margin LPs once (float32, default
  backend), print the stable fraction; also the same with ``backend="jax"``.
* ``screen_cold`` / ``screen_warm``: ``jaxstab screen jaxstab/assets/dual_arm_board.toml --n
  10000`` with JAX's persistent compilation cache in an empty folder, then again with the
  folder the cold runs filled.
* ``demo_cold`` / ``demo_warm``: ``jaxstab demo`` likewise (``make demo`` minus the venv).

The runs of each kind alternate (cold, warm, cold, warm, ...) so that a slow spell of the
machine hits both; medians and the spread are reported with the machine's load.

    python benchmarks/time_to_answer.py [--rounds 3] [--demo-rounds 1] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join("jaxstab", "assets", "dual_arm_board.toml")

SOLVE = (
    "import sys, numpy as np, jaxstab\n"
    "from jaxstab.testing import random_grasp_problems\n"
    "p = random_grasp_problems(0, 10000, dtype=np.float32)\n"
    "opts = jaxstab.SolverOptions(backend=sys.argv[1] if sys.argv[1] != 'default' else None)\n"
    "sol = jaxstab.solve_margin(p, options=opts)\n"
    "print(float(np.mean(np.asarray(sol.stable))))\n"
)


def _run(cmd, env, cwd):
    t = time.perf_counter()
    out = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}): {out.stderr[-2000:]}")
    return wall


def _stats(xs):
    return dict(median=statistics.median(xs), min=min(xs), max=max(xs), runs=xs)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="runs of each solve/screen kind")
    ap.add_argument("--demo-rounds", type=int, default=1, help="runs of each demo kind")
    ap.add_argument(
        "--json", default=os.path.join(ROOT, "benchmarks", "results", "time_to_answer.json")
    )
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    if load0[0] > 0.5 * (os.cpu_count() or 1):
        print(f"WARNING: load {load0[0]:.2f} on {os.cpu_count()} cores at start", flush=True)
    py = sys.executable
    base = dict(os.environ)
    base.pop("JAX_COMPILATION_CACHE_DIR", None)
    res = {}
    nocache = dict(base, JAXSTAB_NO_CACHE="1")
    times = {"solve_first_default": [], "solve_first_jax": []}
    for r in range(args.rounds):
        for kind in ("default", "jax"):
            times[f"solve_first_{kind}"].append(_run([py, "-c", SOLVE, kind], nocache, ROOT))
        print(f"solve round {r + 1}: {[round(v[-1], 2) for v in times.values()]}", flush=True)
    for name, (cmd, rounds) in {
        "screen": ([py, "-m", "jaxstab", "screen", SCENE, "--n", "10000", "--quiet"], args.rounds),
        "demo": ([py, "-m", "jaxstab", "demo", "--quiet"], args.demo_rounds),
    }.items():
        times[f"{name}_cold"], times[f"{name}_warm"] = [], []
        for r in range(rounds):
            cache = tempfile.mkdtemp(prefix="jaxstab-cache-")
            out = tempfile.mkdtemp(prefix="jaxstab-out-")
            env = dict(base, XDG_CACHE_HOME=cache, JAXSTAB_NO_CACHE="0")
            try:
                extra = (
                    ["--out", os.path.join(out, "r.npz")] if name == "screen" else ["--out", out]
                )
                times[f"{name}_cold"].append(_run(cmd + extra, env, ROOT))
                times[f"{name}_warm"].append(_run(cmd + extra, env, ROOT))
            finally:
                shutil.rmtree(cache, ignore_errors=True)
                shutil.rmtree(out, ignore_errors=True)
            print(
                f"{name} round {r + 1}: cold {times[f'{name}_cold'][-1]:.1f} s, "
                f"warm {times[f'{name}_warm'][-1]:.1f} s",
                flush=True,
            )
    res = {k: _stats(v) for k, v in times.items() if v}  # (--demo-rounds 0: no demo rows)
    import jax
    import jaxstab

    meta = dict(
        load_start=load0,
        load_end=os.getloadavg(),
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        jax=jax.__version__,
        jaxstab=jaxstab.__version__,
        machine=platform.machine(),
    )
    with open(args.json, "w") as f:
        json.dump(dict(meta=meta, seconds=res), f, indent=1)
    print(
        f"\ntime to answer (wall s, median [min-max] of fresh processes); load "
        f"{load0[0]:.2f} -> {meta['load_end'][0]:.2f} on {os.cpu_count()} cores"
    )
    for k, v in res.items():
        print(f"  {k:22s} {v['median']:7.2f}  [{v['min']:.2f}-{v['max']:.2f}]  n={len(v['runs'])}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
