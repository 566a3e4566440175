"""Per-iteration trace of the JAX contact interior point on chosen problems (issue 25).

    python tools/contact_trace.py FAMILY IDX[,IDX...] [--n 10000] [--dtype float32]
                                  [--batch 48] [--mates own|copies|first] [--show IDX]

Rebuilds ``family(FAMILY, seed, n)`` of tools/contact_statuses.py, puts the problems ``IDX``
in one batch of ``--batch`` problems (the solver's CPU chunk: its iterations always run in
a batch of that size) filled with ``own`` their original chunk-mates (the chunk of 48 that
holds the first of them), ``copies`` copies of them, or ``first`` the family's first
problems, and runs the kernel's start and step one iteration at a time. Prints each
problem's final status and, for ``--show`` (default: the first IDX), one line per
iteration: s, duality gap, balance residual |A x - b|_inf, dual residual |rx|_inf, step
length, the certificate's lo and hi, lift, bad.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import jaxstab  # noqa: E402
from contacts_agreement import family  # noqa: E402
from jaxstab.problems.contact import flat_arrays  # noqa: E402
from jaxstab.solvers.socp import solve as S  # noqa: E402
from jaxstab.solvers.socp.kernels import iteration_kernels  # noqa: E402


def batch_of(base, ids, B, mates, seed_n):
    n = next(iter(base.values())).shape[0]
    if mates == "copies":
        rows = [ids[k % len(ids)] for k in range(B)]
    elif mates == "first":
        rest = [i for i in range(n) if i not in ids][: B - len(ids)]
        rows = list(ids) + rest
    else:  # own chunk
        start = (ids[0] // B) * B
        rows = list(range(start, min(start + B, n)))
        rows = [r for r in rows if r not in ids]
        rows = list(ids) + rows[: B - len(ids)]
    return rows, {k: v[rows] for k, v in base.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("family")
    ap.add_argument("ids")
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--batch", type=int, default=48)
    ap.add_argument("--mates", default="own", choices=("own", "copies", "first"))
    ap.add_argument("--show", default=None)
    ap.add_argument("--max-it", type=int, default=None)
    args = ap.parse_args()
    ids = [int(i) for i in args.ids.split(",")]
    base = family(args.family, args.seed, args.n)
    rows, sub = batch_of(base, ids, args.batch, args.mates, args.n)
    p = jaxstab.ContactProblem(**{k: np.asarray(v, args.dtype) for k, v in sub.items()})
    opts = jaxstab.SolverOptions(backend="jax")
    static = S.jax_static("exact", 0, opts, jnp.dtype(args.dtype))
    cone, sides, max_it, compact, tol = static[:5]
    max_it = args.max_it or max_it
    _, _, _, _, _, _, arrays = flat_arrays(p)
    kernel = S.contact_kernel(cone, sides, max_it, tol)
    _, data, st = jax.jit(kernel.init)(arrays)
    step = jax.jit(kernel.step(data))
    resid = jax.jit(
        lambda st: iteration_kernels(data, cone, sides, max_it, tol).residuals(
            st.x, st.y, st.z, st.lam
        )
    )
    show = [int(i) for i in args.show.split(",")] if args.show else ids[:1]
    slots = [rows.index(i) for i in show]
    trace = {i: [] for i in show}

    def record(st, alpha):
        rx, ry, rz = resid(st)
        gap = sum(
            np.sum(
                np.asarray(st.z[k]) * np.asarray(st.lam[k]), axis=tuple(range(np.ndim(st.z[k]) - 1))
            )
            for k in st.z
            if k != "soc"
        )
        if "soc" in st.z:
            gap = gap + sum(
                np.sum(np.asarray(a) * np.asarray(b), axis=0)
                for a, b in zip(st.z["soc"], st.lam["soc"])
            )
        ryn = np.max(np.abs(np.asarray(ry)), axis=0)
        rxn = np.max(
            np.stack(
                [
                    np.max(np.abs(np.asarray(v)).reshape(-1, np.asarray(v).shape[-1]), axis=0)
                    for v in jax.tree_util.tree_leaves(rx)
                ]
            ),
            axis=0,
        )
        for i, sl in zip(show, slots):
            trace[i].append(
                (
                    int(st.iters[sl]),
                    float(st.x.s[sl]),
                    float(gap[sl]),
                    float(ryn[sl]),
                    float(rxn[sl]),
                    float(alpha[sl]),
                    float(st.lo[sl]),
                    float(st.hi[sl]),
                    float(st.lift[sl]),
                    bool(st.bad[sl]),
                    bool(st.done[sl]),
                )
            )

    record(st, np.zeros(args.batch))
    for _ in range(max_it + 2):
        if not np.any(~np.asarray(st.done)):
            break
        s_old = np.asarray(st.x.s)
        st2 = step(st)
        # the step length from s's move is not available; report |ds| instead
        alpha = np.abs(np.asarray(st2.x.s) - s_old)
        st = st2
        record(st, alpha)
    conv = np.asarray(st.conv)
    bad = np.asarray(st.bad) & ~conv
    status = np.where(conv, "CONV", np.where(bad, "NUMERR", "MAXIT"))
    print("batch statuses:", {s: int(np.sum(status == s)) for s in set(status)})
    for i in ids:
        sl = rows.index(i)
        print(
            f"problem {i}: {status[sl]} iters {int(st.iters[sl])} lo {float(st.lo[sl]):.6g} hi {float(st.hi[sl]):.6g}"
        )
    for i in show:
        print(f"--- problem {i}")
        print(
            " it        s          gap       |ry|      |rx|      |ds|        lo          hi   lift bad done"
        )
        for t in trace[i]:
            print(
                f"{t[0]:3d} {t[1]:11.7f} {t[2]:9.2e} {t[3]:9.2e} {t[4]:9.2e} {t[5]:9.2e} "
                f"{t[6]:11.7f} {t[7]:11.7f} {t[8]:4.0f} {int(t[9])} {int(t[10])}"
            )


if __name__ == "__main__":
    main()
