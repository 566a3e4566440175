"""Statuses of the JAX contact solver in float32 and float64 (issue 25's table).

    python tools/contact_statuses.py [--n 10000] [--ref 300] [--families 8c2g,16c1g,friction_to_1.5]
                                     [--dtypes float32,float64] [--backend jax] [--seed 0]

For each family (``jaxstab.testing.random_contact_problems``, seed 0 by default) and dtype:
the counts of CONVERGED / MAX_ITERATIONS / NUMERICAL_ERROR (and any other status) of
``solve_contact_margin(..., options=SolverOptions(backend=...))`` at the default tolerances,
and, on the first ``--ref`` problems, how many CONVERGED verdicts differ from those of the
independent Clarabel formulation of ``tests/_refs.py`` and the largest |margin - Clarabel| on
them. One JSON line per row, then a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxstab  # noqa: E402
from contacts_agreement import family  # noqa: E402  (the same families, one construction)

FAMILIES = {
    "8c2g": "8 contacts, 2 grips",
    "16c1g": "16 contacts, 1 grip",
    "friction_to_1.5": "8 contacts, 2 grips, friction 0.05-1.5",
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--ref", type=int, default=300, help="problems compared with Clarabel")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--backend", default="jax", choices=("jax", "native"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", default=None, help="write margins and statuses to this .npz")
    args = ap.parse_args()
    opts = jaxstab.SolverOptions(backend=args.backend)
    rows, saved = [], {}
    for name in args.families.split(","):
        base = family(name, args.seed, args.n)
        ref_m = None
        for dt in args.dtypes.split(","):
            p = jaxstab.ContactProblem(**{k: np.asarray(v, dt) for k, v in base.items()})
            t0 = time.perf_counter()
            sol = jaxstab.solve_contact_margin(p, options=opts)
            st = np.asarray(sol.status)
            wall = time.perf_counter() - t0
            m = np.asarray(sol.margin, np.float64)
            counts = {s.name: int(np.sum(st == s)) for s in jaxstab.Status if np.any(st == s)}
            row = dict(
                family=name,
                dtype=dt,
                n=args.n,
                backend=args.backend,
                counts=counts,
                iterations_mean=float(np.mean(np.asarray(sol.iterations))),
                wall_s=round(wall, 2),
            )
            k = min(args.ref, args.n)
            if k:
                if ref_m is None:
                    sub = jaxstab.ContactProblem(**{kk: v[:k] for kk, v in base.items()})
                    from _refs import clarabel_contact_margin

                    ref_m, _ = clarabel_contact_margin(sub)
                conv = (st[:k] == jaxstab.Status.CONVERGED) & np.isfinite(ref_m)
                differ = conv & ((m[:k] >= 0) != (ref_m >= 0))
                dm = np.abs(m[:k] - ref_m)[conv]
                row.update(
                    ref_compared=int(conv.sum()),
                    verdicts_differ=int(differ.sum()),
                    max_abs_diff=float(dm.max()) if dm.size else None,
                    max_above=float(np.max((m[:k] - ref_m)[conv])) if dm.size else None,
                )
            print(json.dumps(row), flush=True)
            rows.append(row)
            saved[f"{name}_{dt}_status"] = st
            saved[f"{name}_{dt}_margin"] = m
    if args.save:
        np.savez(args.save, **saved)
    print()
    print("| family | dtype | CONVERGED / MAX_IT / NUM_ERR | verdicts vs Clarabel (converged) |")
    print("|---|---|---|---|")
    for r in rows:
        c = r["counts"]
        cell = f"{c.get('CONVERGED', 0):,} / {c.get('MAX_ITERATIONS', 0):,} / {c.get('NUMERICAL_ERROR', 0):,}"
        other = {
            k: v
            for k, v in c.items()
            if k not in ("CONVERGED", "MAX_ITERATIONS", "NUMERICAL_ERROR")
        }
        if other:
            cell += f" ({other})"
        ref = f"{r['verdicts_differ']} of {r['ref_compared']} differ" if "ref_compared" in r else ""
        print(f"| {FAMILIES[r['family']]} | {r['dtype']} | {cell} | {ref} |")


if __name__ == "__main__":
    main()
