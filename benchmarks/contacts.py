"""Contact-margin benchmark: 10,000 problems with 8 environmental contacts and 2 robot grips.

jaxstab ``exact`` (SOCP interior point) and ``pyramid`` (LP, 8 sides) on the whole batch,
against Clarabel (exact cone) and HiGHS (pyramid LP) in Python loops over a subset (they take
hundreds of microseconds per problem; the per-problem time of a loop does not depend on the
batch). Reports compile time and steady-state time separately, microseconds per problem, the
speed-up over the faster exact loop, and verdict/margin agreement on the subset.

    python benchmarks/contacts.py [--n 10000] [--ref 500] [--baseline] [--out PATH]

``--baseline`` also times, in the same run, both cones with the compaction of slow problems
turned off (``compact_after = max_iterations``: every chunk iterates until its slowest problem
is done), on one core (``threads=1``), in the configuration of the fifth session (chunks
of 512, one core), and with the sixth session's compaction inside each chunk instead of the
packing of all chunks' running problems into full chunks (``_per_chunk_compaction``, on two
cores and on one). ``--chunk`` overrides the library's default chunk size (48 on a CPU).
Writes ``benchmarks/results/contacts.json`` unless ``--out`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import jax  # noqa: E402

import jaxstab  # noqa: E402
from jaxstab._contact_ref import build, solve_clarabel, solve_highs, _phi  # noqa: E402
from test_contact import random_problems  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--ref", type=int, default=500, help="problems solved by each reference loop")
    ap.add_argument("--chunk", type=int, default=None,
                    help="chunk size (default: the library's, 48 on a CPU)")
    ap.add_argument("--baseline", action="store_true",
                    help="also time both cones without compaction (compact_after = "
                         "max_iterations), on one thread, in chunks of 512 on one thread, and "
                         "with the sixth session's per-chunk compaction (two threads and one)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "contacts.json"))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    kw = random_problems(rng, args.n, c=8, grips=2)
    prob = jaxstab.ContactProblem(**{k: np.asarray(v, np.float32) for k, v in kw.items()})
    opts = jaxstab.SolverOptions(chunk_size=args.chunk)
    from jaxstab import _batching, _contact
    from jaxstab._solver import chunk_size_of
    out = dict(n=args.n, contacts=8, grips=2, ref_subset=args.ref,
               chunk_size=(args.chunk if args.chunk is not None else
                           chunk_size_of(jaxstab.SolverOptions(), cpu=_contact.CPU_CHUNK,
                                         accelerator=_contact.ACCELERATOR_CHUNK)),
               threads=_batching.host_threads(None),
               versions=dict(jax=jax.__version__, jaxstab=jaxstab.__version__,
                             python=platform.python_version()),
               device=str(jax.devices()[0]), cpu_count=os.cpu_count())
    try:
        import clarabel
        import highspy
        import mujoco
        out["versions"].update(clarabel=clarabel.__version__, highspy=highspy.Highs().version(),
                               mujoco=mujoco.__version__)
    except Exception:  # pragma: no cover
        pass
    res = {}
    variants = [(cone, cone, opts) for cone in ("exact", "pyramid")]
    out["compact_after"] = opts.compact_after
    if args.baseline:
        off = jaxstab.SolverOptions(chunk_size=args.chunk, compact_after=opts.max_iterations)
        one = jaxstab.SolverOptions(chunk_size=args.chunk, threads=1)
        before = jaxstab.SolverOptions(chunk_size=512, threads=1)
        for cone in ("exact", "pyramid"):
            variants += [(cone + "_no_compaction", cone, off), (cone + "_one_thread", cone, one),
                         (cone + "_chunk512_one_thread", cone, before),
                         (cone + "_per_chunk_compaction", cone, opts),
                         (cone + "_per_chunk_compaction_one_thread", cone, one)]
    gather_max = _contact.GATHER_MAX_CHUNK
    for name, cone, opts in variants:
        # the *_per_chunk_compaction rows: each chunk gathers only its own slow problems (the
        # sixth session's solver), instead of packing those of all chunks into full chunks
        _contact.GATHER_MAX_CHUNK = 0 if "per_chunk_compaction" in name else gather_max
        t0 = time.perf_counter()
        sol = jaxstab.solve_contact_margin(prob, cone=cone, options=opts)
        sol.margin.block_until_ready()
        first = time.perf_counter() - t0
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            sol = jaxstab.solve_contact_margin(prob, cone=cone, options=opts)
            sol.margin.block_until_ready()
            times.append(time.perf_counter() - t0)
        steady = min(times)
        _contact.GATHER_MAX_CHUNK = gather_max
        st = np.bincount(np.asarray(sol.status), minlength=7).tolist()
        res[name] = dict(first_call_s=first, steady_s=steady, us_per_problem=1e6 * steady / args.n,
                         status_counts=st, mean_iterations=float(np.mean(np.asarray(sol.iterations))),
                         stable_fraction=float(np.mean(np.asarray(sol.stable))),
                         margin=np.asarray(sol.margin))
        print(f"jaxstab {name}: first call {first:.1f} s, steady {steady:.2f} s = "
              f"{res[name]['us_per_problem']:.1f} us/problem, status {st}, "
              f"mean iterations {res[name]['mean_iterations']:.1f}")
    # reference loops on a subset
    sub = range(min(args.ref, args.n))
    refs = {}
    for name, cone, solve in (("clarabel", "exact", solve_clarabel), ("highs", "pyramid", solve_highs)):
        margins = []
        t_build = t_solve = 0.0
        for b in sub:
            t0 = time.perf_counter()
            d = build({k: v[b] for k, v in kw.items()}, cone, 8)
            t1 = time.perf_counter()
            s, _, _ = solve(d)
            t2 = time.perf_counter()
            t_build += t1 - t0
            t_solve += t2 - t1
            margins.append(_phi(s))
        margins = np.array(margins)
        mine = res[cone]["margin"][:len(margins)]
        err = np.abs(mine - margins)
        refs[name] = dict(cone=cone, problems=len(margins),
                          us_per_problem=1e6 * (t_build + t_solve) / len(margins),
                          us_per_problem_solve_only=1e6 * t_solve / len(margins),
                          verdict_agreement=float(np.mean((mine >= 0) == (margins >= 0))),
                          verdict_mismatches=int(np.sum((mine >= 0) != (margins >= 0))),
                          max_abs_margin_error=float(np.max(err)),
                          p99_abs_margin_error=float(np.percentile(err, 99)))
        print(f"{name} loop ({cone}, {len(margins)} problems): {refs[name]['us_per_problem']:.0f} us/problem "
              f"({refs[name]['us_per_problem_solve_only']:.0f} solve only); verdicts agree "
              f"{refs[name]['verdict_agreement']:.4f}, max |dmargin| {refs[name]['max_abs_margin_error']:.2e}")
    fastest_exact_loop = refs["clarabel"]["us_per_problem"]
    out["jaxstab"] = {k: {kk: vv for kk, vv in v.items() if kk != "margin"} for k, v in res.items()}
    out["references"] = refs
    out["speedup_exact_vs_clarabel_loop"] = fastest_exact_loop / res["exact"]["us_per_problem"]
    out["speedup_exact_vs_clarabel_solve_only"] = (refs["clarabel"]["us_per_problem_solve_only"]
                                                   / res["exact"]["us_per_problem"])
    out["speedup_pyramid_vs_highs_loop"] = refs["highs"]["us_per_problem"] / res["pyramid"]["us_per_problem"]
    out["goal_50x_met"] = bool(out["speedup_exact_vs_clarabel_loop"] >= 50)
    print(f"speed-up exact vs Clarabel loop: {out['speedup_exact_vs_clarabel_loop']:.1f}x "
          f"(solve only: {out['speedup_exact_vs_clarabel_solve_only']:.1f}x); pyramid vs HiGHS loop: "
          f"{out['speedup_pyramid_vs_highs_loop']:.1f}x")
    path = args.out
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(out, fh, indent=2)
    print("wrote", path)


if __name__ == "__main__":
    main()
