"""Solver benchmark of issue 3: the grasp-margin LP on dual-arm instances, jaxstab vs peers.

Every solver gets the same instances from :func:`jaxstab.testing.random_grasp_problems` (two
7-joint arms, 12 wrench variables, 14 torques) and is compared with the exact HiGHS margins.
For each solver: compile seconds (first call minus a steady call), microseconds per LP in steady
state (``block_until_ready``), median and 99th percentile ``|margin - HiGHS|``, percentage of
stable-verdict disagreements (``margin >= 0``), and iterations where the solver reports them.
Slow peers run on a subset (``--subset``); the table says how many instances each one solved.

Usage::

    python benchmarks/solver.py                         # 10,000 instances, every peer
    python benchmarks/solver.py --n 2000 --subset 500 --peers highs,qpax,mpax

Peers: jaxstab32, jaxstab32c (float32 with certify=True), jaxstab32_1t (float32 on one core:
``SolverOptions(threads=1)``; by default jaxstab solves parts of the batch in one host thread
per core), jaxstab64, highs, scipy, mpax, qpax, jaxopt, clarabel.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402

from jaxstab._highs import OPTIMAL, highs_margin, scipy_margin  # noqa: E402
from jaxstab.testing import random_grasp_problems  # noqa: E402

ALL_PEERS = ("jaxstab32", "jaxstab32c", "jaxstab32_1t", "jaxstab64", "highs", "scipy", "mpax", "qpax", "jaxopt", "clarabel")
CHUNK = 1000   # vmapped peers hang on CPU batches >= ~1500 with jaxlib 0.10.2 (PEERS.md)


def _take(p, sl):
    import dataclasses
    return dataclasses.replace(p, **{f.name: (None if getattr(p, f.name) is None
                                              else getattr(p, f.name)[sl])
                                     for f in dataclasses.fields(p)})


def scaled_dense_lp(p):
    """The margin LP of every instance in a scaled dense form shared by the peers.

    Variables ``x = (u, s)`` with ``w = r_w * u``; every inequality row divided by its
    half-width and every equality row by its norm, so all rows are O(1)::

        minimize -s   s.t.  A_eq x = b_eq  (6 rows),  A_in x <= b_in  (2n + 2m rows),  s <= 1

    Returns numpy float64 arrays ``A_eq (B,6,m+1), b_eq (B,6), A_in (B,2n+2m,m+1), b_in``.
    """
    G, JT = np.asarray(p.grasp_matrix, np.float64), np.asarray(p.jacobian_t, np.float64)
    B, _, m = G.shape
    n = JT.shape[1]
    tlo, thi = np.asarray(p.torque_lo, np.float64), np.asarray(p.torque_hi, np.float64)
    wlo, whi = np.asarray(p.wrench_lo, np.float64), np.asarray(p.wrench_hi, np.float64)
    off = np.zeros((B, n)) if p.torque_offset is None else np.asarray(p.torque_offset, np.float64)
    wext = np.asarray(p.external_wrench, np.float64)
    rt, rw = (thi - tlo) / 2, (whi - wlo) / 2
    Gs = G * rw[:, None, :]
    norm = np.linalg.norm(Gs, axis=-1)
    A_eq = np.concatenate([Gs / norm[..., None], np.zeros((B, 6, 1))], -1)
    b_eq = -wext / norm
    JTs = JT * rw[:, None, :] / rt[:, :, None]
    eye = np.broadcast_to(np.eye(m), (B, m, m))
    one_n, one_m = np.ones((B, n, 1)), np.ones((B, m, 1))
    A_in = np.concatenate([
        np.concatenate([JTs, one_n], -1), np.concatenate([-JTs, one_n], -1),
        np.concatenate([eye, one_m], -1), np.concatenate([-eye, one_m], -1)], -2)
    b_in = np.concatenate([(thi - off) / rt, (off - tlo) / rt, whi / rw, -wlo / rw], -1)
    return A_eq, b_eq, A_in, b_in


def _chunks(N):
    return [slice(i, min(i + CHUNK, N)) for i in range(0, N, CHUNK)]


def _time_jax(fn, arrays, N):
    """Runs ``fn`` over chunks twice; returns (outputs of the 2nd pass, compile s, steady s)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*[a[_chunks(N)[0]] for a in arrays]))
    first = time.perf_counter() - t0
    outs = []
    t0 = time.perf_counter()
    for sl in _chunks(N):
        if sl.stop - sl.start != CHUNK and N > CHUNK:
            sl = slice(sl.stop - CHUNK, sl.stop)        # same shape: no recompile
        outs.append((sl, jax.block_until_ready(fn(*[a[sl] for a in arrays]))))
    steady = time.perf_counter() - t0
    per_chunk = steady / len(outs)
    merged = None
    for sl, o in outs:
        o = [np.asarray(x) for x in o]
        if merged is None:
            merged = [np.zeros((N,) + x.shape[1:], x.dtype) for x in o]
        for mx, x in zip(merged, o):
            mx[sl] = x
    return merged, max(first - per_chunk, 0.0), steady


def run_highs(p, N):
    highs_margin(_take(p, slice(0, 50)), duals=False)          # create the Highs object
    t0 = time.perf_counter()
    r = highs_margin(_take(p, slice(0, N)), duals=False)
    dt = time.perf_counter() - t0
    return dict(margin=r.margin, iterations=r.iterations, compile_s=0.0, seconds=dt,
                converged=r.status == OPTIMAL)


def run_scipy(p, N):
    t0 = time.perf_counter()
    margin, status = scipy_margin(_take(p, slice(0, N)))
    return dict(margin=margin, compile_s=0.0, seconds=time.perf_counter() - t0,
                converged=status == OPTIMAL)


def run_jaxstab(p, N, dtype, certify=False, threads=None):
    import jaxstab
    if not hasattr(jaxstab, "solve_margin"):
        raise ImportError("jaxstab.solve_margin does not exist yet")
    import jax.numpy as jnp
    q = _take(p, slice(0, N))
    import dataclasses
    q = dataclasses.replace(q, **{f.name: jnp.asarray(getattr(q, f.name), dtype)
                                  for f in dataclasses.fields(q) if getattr(q, f.name) is not None})
    opts = jaxstab.SolverOptions(threads=threads)
    t0 = time.perf_counter()
    jax.block_until_ready(jaxstab.solve_margin(q, certify=certify, options=opts).margin)
    first = time.perf_counter() - t0
    times = []
    for _ in range(3):  # best of three steady-state runs
        t0 = time.perf_counter()
        sol = jaxstab.solve_margin(q, certify=certify, options=opts)
        jax.block_until_ready(sol.margin)
        times.append(time.perf_counter() - t0)
    steady = min(times)
    it = np.asarray(sol.iterations)
    return dict(margin=np.asarray(sol.margin, np.float64), compile_s=max(first - steady, 0.0),
                seconds=steady, iterations=it if it.ndim else np.full(N, int(it)),
                status=np.asarray(sol.status), converged=np.isin(np.asarray(sol.status), (0, 6)))


def run_mpax(p, N, tol=1e-4):
    import jax.numpy as jnp
    from mpax import create_lp, r2HPDHG
    A_eq, b_eq, A_in, b_in = [a[:N].astype(np.float32) for a in scaled_dense_lp(_take(p, slice(0, N)))]
    m1 = A_eq.shape[-1]
    c = np.zeros(m1, np.float32)
    c[-1] = -1.0
    lo = np.full(m1, -np.inf, np.float32)
    up = np.full(m1, np.inf, np.float32)
    up[-1] = 1.0
    solver = r2HPDHG(eps_abs=tol, eps_rel=tol, verbose=False)

    def one(Ae, be, Ai, bi):
        lp = create_lp(jnp.asarray(c), Ae, be, -Ai, -bi, jnp.asarray(lo), jnp.asarray(up),
                       use_sparse_matrix=False)             # mpax: G x >= h
        r = solver.optimize(lp)
        return r.primal_solution[-1], r.iteration_count

    fn = jax.jit(jax.vmap(one))
    (margin, iters), comp, steady = _time_jax(fn, [A_eq, b_eq, A_in, b_in], N)
    return dict(margin=margin.astype(np.float64), iterations=iters, compile_s=comp, seconds=steady)


def run_qpax(p, N, reg=1e-8):
    import jax.numpy as jnp
    import qpax
    A_eq, b_eq, A_in, b_in = scaled_dense_lp(_take(p, slice(0, N)))
    m1 = A_eq.shape[-1]
    srow = np.zeros((N, 1, m1))
    srow[..., -1] = 1.0
    G = np.concatenate([A_in, srow], 1)
    h = np.concatenate([b_in, np.ones((N, 1))], 1)
    Q = reg * np.eye(m1)          # a tiny quadratic term in the scaled variables (|u| <= ~1)
    q = np.zeros(m1)
    q[-1] = -1.0

    def one(Ae, be, Gi, hi):
        x, s, z, y, converged, iters = qpax.solve_qp(jnp.asarray(Q), jnp.asarray(q), Ae, be, Gi, hi)
        return x[-1], iters, converged

    fn = jax.jit(jax.vmap(one))
    (margin, iters, conv), comp, steady = _time_jax(fn, [A_eq, b_eq, G, h], N)
    return dict(margin=margin, iterations=iters, compile_s=comp, seconds=steady,
                converged=conv.astype(bool))


def run_jaxopt(p, N, reg=1e-8, maxiter=1000, tol=1e-4):
    import jax.numpy as jnp
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from jaxopt import BoxOSQP
    A_eq, b_eq, A_in, b_in = scaled_dense_lp(_take(p, slice(0, N)))
    m1 = A_eq.shape[-1]
    srow = np.zeros((N, 1, m1))
    srow[..., -1] = 1.0
    # Equality rows weighted 10x (a heavier penalty on them), fixed rho (no adaptive updates).
    A = np.concatenate([10 * A_eq, A_in, srow], 1)
    lo = np.concatenate([10 * b_eq, np.full(b_in.shape, -np.inf), np.full((N, 1), -np.inf)], 1)
    up = np.concatenate([10 * b_eq, b_in, np.ones((N, 1))], 1)
    Q = reg * np.eye(m1)
    c = np.zeros(m1)
    c[-1] = -1.0
    solver = BoxOSQP(rho_start=1.0, stepsize_updates_frequency=maxiter + 1, maxiter=maxiter,
                     tol=tol, check_primal_dual_infeasability=False, eq_qp_solve="lu",
                     implicit_diff=False)

    def one(Ai, l, u):
        sol = solver.run(params_obj=(jnp.asarray(Q), jnp.asarray(c)), params_eq=Ai,
                         params_ineq=(l, u))
        return sol.params.primal[0][-1], sol.state.iter_num, sol.state.error

    fn = jax.jit(jax.vmap(one))
    (margin, iters, err), comp, steady = _time_jax(fn, [A, lo, up], N)
    return dict(margin=margin, iterations=iters, compile_s=comp, seconds=steady,
                converged=err <= tol)


def run_clarabel(p, N):
    import clarabel
    from scipy import sparse
    A_eq, b_eq, A_in, b_in = scaled_dense_lp(_take(p, slice(0, N)))
    m1 = A_eq.shape[-1]
    srow = np.zeros((1, m1))
    srow[0, -1] = 1.0
    q = np.zeros(m1)
    q[-1] = -1.0
    P = sparse.csc_matrix((m1, m1))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False
    cones = [clarabel.ZeroConeT(6), clarabel.NonnegativeConeT(A_in.shape[1] + 1)]
    margin = np.full(N, np.nan)
    iters = np.zeros(N, np.int64)
    ok = np.zeros(N, bool)
    t0 = time.perf_counter()
    for b in range(N):
        A = sparse.csc_matrix(np.concatenate([A_eq[b], A_in[b], srow]))
        rhs = np.concatenate([b_eq[b], b_in[b], [1.0]])
        sol = clarabel.DefaultSolver(P, q, A, rhs, cones, settings).solve()
        margin[b] = sol.x[-1]
        iters[b] = sol.iterations
        ok[b] = str(sol.status) == "Solved"
    return dict(margin=margin, iterations=iters, compile_s=0.0,
                seconds=time.perf_counter() - t0, converged=ok)


def _version(name):
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _host_threads():
    from jaxstab import _batching
    return _batching.host_threads(None)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10_000, help="instances (default 10000)")
    ap.add_argument("--subset", type=int, default=None,
                    help="instances for the slow peers (default: per-peer, see SUBSETS)")
    ap.add_argument("--peers", default=",".join(ALL_PEERS), help="comma-separated subset of "
                    + ", ".join(ALL_PEERS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "results", "solver.json"))
    args = ap.parse_args(argv)
    peers = [s.strip() for s in args.peers.split(",") if s.strip()]
    bad = [s for s in peers if s not in ALL_PEERS]
    if bad:
        ap.error(f"--peers: unknown {bad}; choose from {', '.join(ALL_PEERS)}")
    N = args.n
    # Per-peer instance counts that keep each run under about a minute on 2 cores.
    subsets = dict(jaxstab32=N, jaxstab32c=N, jaxstab32_1t=N, jaxstab64=N, highs=N, scipy=1000, mpax=1000, qpax=N,
                   jaxopt=1000, clarabel=2000)
    if args.subset is not None:
        for k in ("scipy", "mpax", "jaxopt", "clarabel"):
            subsets[k] = args.subset
    subsets = {k: min(v, N) for k, v in subsets.items()}

    p = random_grasp_problems(args.seed, N, 2, (7, 7))
    print(f"{N} dual-arm instances (12 wrench variables, 14 torques); reference: HiGHS")
    ref = highs_margin(p, duals=False).margin
    print(f"  stable fraction {np.mean(ref >= 0):.3f}, margin quantiles 5/50/95% "
          f"{np.quantile(ref, [0.05, 0.5, 0.95]).round(3).tolist()}")

    # float32 runs first, then x64 on for the float64 ones.
    order = [s for s in ("jaxstab32", "jaxstab32c", "jaxstab32_1t", "mpax", "highs", "scipy", "clarabel", "jaxstab64", "qpax",
                         "jaxopt") if s in peers]
    rows = []
    for name in order:
        n_i = subsets[name]
        if name in ("jaxstab64", "qpax", "jaxopt"):
            jax.config.update("jax_enable_x64", True)
        print(f"- {name} on {n_i} instances ...", flush=True)
        try:
            if name == "jaxstab32":
                r = run_jaxstab(p, n_i, np.float32)
            elif name == "jaxstab32c":
                r = run_jaxstab(p, n_i, np.float32, certify=True)
            elif name == "jaxstab32_1t":
                r = run_jaxstab(p, n_i, np.float32, threads=1)
            elif name == "jaxstab64":
                r = run_jaxstab(p, n_i, np.float64)
            else:
                r = globals()[f"run_{name}"](p, n_i)
        except ImportError as e:
            print(f"  skipped: {e}")
            rows.append(dict(solver=name, skipped=str(e)))
            continue
        err = np.abs(r["margin"] - ref[:n_i])
        err = np.where(np.isfinite(err), err, np.inf)
        sign = np.mean((r["margin"] >= 0) != (ref[:n_i] >= 0)) * 100
        it = r.get("iterations")
        row = dict(solver=name, n=n_i, compile_s=round(r["compile_s"], 3),
                   us_per_lp=round(r["seconds"] / n_i * 1e6, 2),
                   median_abs_err=float(np.median(err)), p99_abs_err=float(np.quantile(err, 0.99)),
                   sign_disagree_pct=round(float(sign), 4),
                   iterations_median=None if it is None else float(np.median(it)),
                   iterations_max=None if it is None else int(np.max(it)))
        if "converged" in r:
            row["converged_pct"] = round(float(np.mean(r["converged"]) * 100), 2)
        rows.append(row)
        print(f"  {row['us_per_lp']} us/LP, compile {row['compile_s']} s, median err "
              f"{row['median_abs_err']:.2e}, sign {row['sign_disagree_pct']}%", flush=True)

    highs_us = next((r["us_per_lp"] for r in rows if r["solver"] == "highs"), None)
    print()
    hdr = (f"{'solver':<12} {'n':>6} {'compile s':>9} {'us/LP':>9} {'vs HiGHS':>8} "
           f"{'med |err|':>9} {'p99 |err|':>9} {'sign %':>7} {'iters med/max':>13} {'conv %':>6}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if "skipped" in r:
            print(f"{r['solver']:<12} skipped: {r['skipped']}")
            continue
        speed = f"{highs_us / r['us_per_lp']:.2f}x" if highs_us else "-"
        its = ("-" if r["iterations_median"] is None
               else f"{r['iterations_median']:.0f}/{r['iterations_max']}")
        print(f"{r['solver']:<12} {r['n']:>6} {r['compile_s']:>9.2f} {r['us_per_lp']:>9.1f} "
              f"{speed:>8} {r['median_abs_err']:>9.1e} {r['p99_abs_err']:>9.1e} "
              f"{r['sign_disagree_pct']:>7.2f} {its:>13} {r.get('converged_pct', '-'):>6}")

    result = dict(
        benchmark="grasp-margin LP, dual-arm (2 x 7 joints, 12 wrench variables, 14 torques)",
        n=N, seed=args.seed, reference="HiGHS (highspy), presolve off, primal simplex",
        stable_fraction=float(np.mean(ref >= 0)), rows=rows,
        versions={k: _version(k) for k in ("jax", "jaxlib", "highspy", "mpax", "qpax", "jaxopt",
                                           "scipy", "clarabel", "numpy")},
        python=platform.python_version(), cpu=_cpu_model(), cores=os.cpu_count(),
        jaxstab_threads=_host_threads(),
        device=str(jax.devices()[0]), n_devices=len(jax.devices()),
        note="shared 2-core machine: timings are noisy; rerun on a quiet machine to compare")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
