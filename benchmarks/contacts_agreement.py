"""Agreement of the contact solver with the independent Clarabel formulation (tests/_refs.py) on
thousands of problems per family: statuses, the largest margin difference on CONVERGED
problems and overall, verdict disagreements, and how far above the reference a margin lies
(a margin is the value of exactly balanced forces, so above the reference means the
reference missed the optimum).

    python benchmarks/contacts_agreement.py [--backend native] [--scale 1.0]

One JSON line per family (8 contacts and 2 grips, float64 and float32 input; 16 contacts and
1 grip; friction 0.05-1.5; 1 grip with 4 torque rows and max_normal_force; every other contact
frictionless; the pyramid of 8 sides on two of them), seed 777 (held out from the tests).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxstab  # noqa: E402
from jaxstab.testing import random_contact_problems  # noqa: E402

from _refs import clarabel_contact_margin  # noqa: E402


def family(name, seed, B):
    rng = np.random.default_rng(seed)
    if name == "8c2g":
        return random_contact_problems(rng, B, c=8, grips=2)
    if name == "16c1g":
        return random_contact_problems(rng, B, c=16, grips=1)
    if name == "friction_to_1.5":
        d = random_contact_problems(rng, B, c=8, grips=2)
        d["friction"] = rng.uniform(0.05, 1.5, d["friction"].shape)
        return d
    if name == "torques_fmax":
        return random_contact_problems(rng, B, c=8, grips=1, fmax=True, torque_rows=4)
    if name == "friction_0":
        d = random_contact_problems(rng, B, c=8, grips=1)
        d["friction"][:, ::2] = 0.0
        return d
    raise KeyError(name)


RUNS = [
    ("8c2g", "exact", "float64", 5000),
    ("8c2g", "exact", "float32", 3000),
    ("16c1g", "exact", "float64", 3000),
    ("friction_to_1.5", "exact", "float64", 3000),
    ("torques_fmax", "exact", "float64", 3000),
    ("friction_0", "exact", "float64", 3000),
    ("8c2g", "pyramid", "float64", 3000),
    ("torques_fmax", "pyramid", "float64", 2000),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backend", default="native", choices=("native", "jax"))
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of each family's size")
    args = ap.parse_args()
    opts = jaxstab.SolverOptions(backend=args.backend)
    for name, cone, dtype, B in RUNS:
        B = max(1, int(B * args.scale))
        d = family(name, 777, B)
        d = {k: np.asarray(v, dtype) for k, v in d.items()}
        p = jaxstab.ContactProblem(**d)
        sol = jaxstab.solve_contact_margin(p, cone=cone, options=opts)
        m, st = np.asarray(sol.margin, np.float64), np.asarray(sol.status)
        ref, _ = clarabel_contact_margin(p, cone=cone)
        ok = np.isfinite(ref)
        conv = (st == 0) & ok
        diff = np.abs(m - ref)
        print(
            json.dumps(
                dict(
                    family=name,
                    cone=cone,
                    dtype=dtype,
                    backend=args.backend,
                    n=B,
                    statuses=np.bincount(st, minlength=7).tolist(),
                    reference_unsolved=int((~ok).sum()),
                    max_abs_diff_converged=float(diff[conv].max()) if conv.any() else None,
                    max_abs_diff_all=float(np.nanmax(diff[ok])),
                    verdict_mismatches_converged=int(((m >= 0) != (ref >= 0))[conv].sum()),
                    verdict_mismatches_all=int(((m >= 0) != (ref >= 0))[ok].sum()),
                    max_above_reference=float(np.max((m - ref)[ok])),
                    mean_iterations=float(np.mean(np.asarray(sol.iterations))),
                )
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
