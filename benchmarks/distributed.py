"""``jaxstab screen`` over several processes on this machine against one process on one core.

Each measurement is a fresh command, timed from the outside (wall clock, process start and
``import jax`` included: what a user waits for), all with one warm compilation cache (a
temporary folder, filled by one unmeasured call of every entry first):

* ``one_1core``: ``jaxstab screen SCENE --n N --processes 1`` pinned to the first core of this
  process's affinity (the native kernels then use one thread);
* ``pK``: ``--processes K`` (the command pins its processes to its share of the cores; with
  more processes than cores, round robin, one thread each), for each K of ``--processes``.

The entries run in ``--rounds`` interleaved rounds (the order rotated by one every round), so
a slow spell of a shared machine hits every entry of a round; medians, the per-round ratios
``one_1core / pK`` and the 1-minute load average after every round are reported, with the
per-candidate costs (drawing + IK, screening) that each command's JSON summary gives.

    python benchmarks/distributed.py [--n 100000] [--block 4096] [--processes 2,4,8]
        [--rounds 5] [--json PATH]

Timings taken while other work runs on the machine are not valid figures: the report prints
the load, and says so when it is above 0.5 per core.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join("jaxstab", "assets", "dual_arm_board.toml")


def run_entry(name: str, n: int, block: int, k: int, folder: str, env: dict) -> dict:
    """One ``jaxstab screen`` command: wall seconds and the summary's per-process costs."""
    out = os.path.join(folder, f"{name}.npz")
    cmd = [sys.executable, "-m", "jaxstab", "screen", SCENE, "--n", str(n), "--block", str(block)]
    cmd += ["--processes", str(k), "--out", out, "--quiet", "--timeout", "1200"]
    pre = None
    if name == "one_1core":
        core = sorted(os.sched_getaffinity(0))[0]
        pre = lambda: os.sched_setaffinity(0, {core})  # noqa: E731
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, preexec_fn=pre)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{name}: exit {p.returncode}\n{p.stderr[-3000:]}")
    with open(os.path.splitext(out)[0] + ".json") as f:
        s = json.load(f)
    kept = s["candidates"]["kept"]
    d = s["distributed"]
    return dict(
        wall=wall,
        kept=kept,
        stable=s["stable"],
        screen_seconds=d["screen_seconds"],
        sample_seconds=d["sample_seconds"],
        load=os.getloadavg()[0],
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--block", type=int, default=4096)
    ap.add_argument("--processes", default="2,4,8")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", default=None)
    ap.add_argument("--cache", default=None, help="compilation cache folder to (re)use")
    args = ap.parse_args(argv)
    ks = [int(x) for x in args.processes.split(",") if x.strip()]
    entries = [("one_1core", 1)] + [(f"p{k}", k) for k in ks]
    cores = len(os.sched_getaffinity(0))
    load0 = os.getloadavg()
    folder = tempfile.mkdtemp(prefix="jaxstab-dist-bench-")
    env = dict(os.environ)
    env.pop("JAXSTAB_NO_CACHE", None)
    env["JAX_COMPILATION_CACHE_DIR"] = args.cache or os.path.join(folder, "cache")
    print(f"load average at start {load0[0]:.2f} ({cores} cores)", flush=True)
    first = {}
    for name, k in entries:  # warm-up: compiles every program once, into the shared cache
        first[name] = run_entry(name, args.n, args.block, k, folder, env)
        print(f"first call {name}: {first[name]['wall']:.1f} s", flush=True)
    rounds: dict = {name: [] for name, _ in entries}
    loads = []
    for r in range(args.rounds):
        order = entries[r % len(entries) :] + entries[: r % len(entries)]
        for name, k in order:
            rounds[name].append(run_entry(name, args.n, args.block, k, folder, env))
        loads.append(os.getloadavg()[0])
        print(
            f"round {r + 1}: "
            + ", ".join(f"{name} {rounds[name][-1]['wall']:.2f} s" for name, _ in entries)
            + f"; load {loads[-1]:.2f}",
            flush=True,
        )
    base = [x["wall"] for x in rounds["one_1core"]]
    report = {}
    for name, k in entries:
        walls = [x["wall"] for x in rounds[name]]
        ratios = [b / w for b, w in zip(base, walls)]
        kept = rounds[name][0]["kept"]
        screen_s = [sum(x["screen_seconds"]) for x in rounds[name]]
        sample_s = [sum(x["sample_seconds"]) for x in rounds[name]]
        report[name] = dict(
            processes=k,
            wall_median=statistics.median(walls),
            walls=walls,
            speedup_vs_one_1core_median=statistics.median(ratios),
            speedup_per_round=ratios,
            kept=kept,
            screen_us_per_candidate_cpu=1e6 * statistics.median(screen_s) / kept,
            sample_us_per_candidate_cpu=1e6 * statistics.median(sample_s) / kept,
        )
    loaded = max([load0[0]] + loads) > 0.5 * cores
    print()
    print(
        f"jaxstab screen of {args.n} draws ({report['one_1core']['kept']} kept), block {args.block}"
    )
    print(
        f"{'entry':<10} {'median s':>9} {'speedup':>8}  {'screen us/cand':>14} {'IK us/cand':>10}"
    )
    for name, _ in entries:
        e = report[name]
        print(
            f"{name:<10} {e['wall_median']:9.2f} {e['speedup_vs_one_1core_median']:8.2f}  "
            f"{e['screen_us_per_candidate_cpu']:14.1f} {e['sample_us_per_candidate_cpu']:10.1f}"
        )
    print("(us/cand: the processes' seconds summed, per candidate: CPU time spent, not wall)")
    print(f"load average: start {load0[0]:.2f}, after rounds {[round(x, 2) for x in loads]}")
    if loaded:
        print(
            "WARNING: the machine was loaded (above 0.5 per core): these figures are not "
            "valid measurements"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                dict(
                    n=args.n,
                    block=args.block,
                    rounds=args.rounds,
                    cores=cores,
                    load_start=load0,
                    load_after_rounds=loads,
                    loaded=loaded,
                    first_call={k: v["wall"] for k, v in first.items()},
                    entries=report,
                    raw=rounds,
                    python=platform.python_version(),
                    cpu=platform.processor(),
                ),
                f,
                indent=2,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
