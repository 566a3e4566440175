"""Solver benchmark: the grasp-margin LP on dual-arm instances, jaxstab vs peers.

Every solver gets the same instances from :func:`jaxstab.testing.random_grasp_problems` (two
7-joint arms, 12 wrench variables, 14 torques) and is compared with the exact HiGHS margins
(computed once, untimed). Timing follows ``benchmarks/_timing.py``: every entry's first call
alone (compile, for JAX programs), then ``--rounds`` interleaved rounds; per entry the median,
min, max and IQR of microseconds per LP; ratios ``peer / jaxstab`` of medians with the spread
of the per-round ratios.

Entries:

* ``jaxstab32``: float32, default :class:`jaxstab.SolverOptions` (host threads over every core).
* ``jaxstab32_jax``: float32, ``SolverOptions(backend="jax")`` (the JAX kernel on the CPU).
* ``jaxstab32_1t``: float32 on one core, ``SolverOptions(threads=1)``.
* ``jaxstab64``: float64 (``jax_enable_x64`` on during its calls).
* ``jaxstab32c``: float32 with ``certify=True``.
* Loop peers, single-threaded Python loops, each twice: over a pool of ``os.cpu_count()``
  processes (``NAME``, the same cores as jaxstab) and on one core (``NAME_1core``); every
  process builds its solver object once and holds a contiguous part of the instances:
  ``highs`` (highspy, jaxstab.solvers.reference.highs' settings: presolve off, primal simplex, one reused
  ``Highs``, array ``passModel``), ``daqp`` (dual active set, ``daqp.solve`` with ``H = 0``,
  equality rows ``sense = 5``), ``scipy`` (``linprog(method="highs")``), ``clarabel`` (one
  solver per process, ``update`` of the matrix values and right-hand side per LP).
* Batched JAX peers, in this process as their libraries run them: ``mpax`` (r2HPDHG,
  float32, tolerance 1e-4), ``qpax`` (float64), ``jaxopt`` (BoxOSQP, float64).

Every peer's model building (its own arrays from the problem data) is timed apart from its
solving: columns ``build`` and ``solve``; ratios are given for the total and for solving alone.
jaxstab takes the :class:`~jaxstab.GraspProblem` itself (converted to device arrays of its dtype
once, untimed).

Accuracy: median and 99th percentile ``|margin - HiGHS|``, the fraction beyond
``--accuracy-tol`` (1e-6) and sign (``margin >= 0``) disagreements. A peer whose answers are
beyond ``--accuracy-tol`` on more than ``--accuracy-frac`` (0.1%) of its instances is refused:
no time or ratio is reported for it (its raw times stay in the JSON, marked refused).

Usage::

    python benchmarks/solver.py                              # 10,000 instances, every entry
    python benchmarks/solver.py --n 2000 --subset 500 --peers jaxstab32,jaxstab32_1t,highs,daqp
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import warnings

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402
from jaxstab.problems.grasp import GraspProblem

JAXSTAB = ("jaxstab32", "jaxstab32_jax", "jaxstab32_1t", "jaxstab64", "jaxstab32c")
LOOP_PEERS = ("highs", "daqp", "scipy", "clarabel")
JAX_PEERS = ("mpax", "qpax", "jaxopt")
ALL = JAXSTAB + LOOP_PEERS + JAX_PEERS
CHUNK = 1000  # vmapped peers hang on CPU batches >= ~1500 with jaxlib 0.10.2 (seen on this machine)
FIELDS = [f.name for f in dataclasses.fields(GraspProblem)]


def problem_dict(p, sl=slice(None)):
    """The problem's fields as float64 numpy arrays (rows ``sl``); ``None`` stays ``None``."""
    return {
        k: (None if getattr(p, k) is None else np.asarray(getattr(p, k), np.float64)[sl])
        for k in FIELDS
    }


def dense_fields(d):
    """Dense float64 arrays of a problem dict with the offset filled in."""
    G, JT = d["grasp_matrix"], d["jacobian_t"]
    off = d["torque_offset"]
    off = np.zeros(JT.shape[:2]) if off is None else off
    return (
        G,
        JT,
        d["torque_lo"],
        d["torque_hi"],
        d["wrench_lo"],
        d["wrench_hi"],
        d["external_wrench"],
        off,
    )


# ---------------------------------------------------------------------------------------------
# Loop peers: cls(part) builds the solver object once; build() the model arrays; solve().


class HighsLoop:
    """HiGHS with jaxstab.solvers.reference.highs' settings: one reused ``Highs`` object, array ``passModel``.

    build: the column-wise sparsity pattern and every LP's values and row bounds
    (``jaxstab.solvers.reference.highs.to_standard_form``); solve: ``passModel`` + ``run`` per LP."""

    def __init__(self, part):
        from jaxstab.solvers.reference import highs as shared_highs
        import highspy

        self.part = part
        self.h = shared_highs.shared_highs()  # this process's own Highs object, made once
        self.k_opt = highspy.HighsModelStatus.kOptimal
        self.k_inf = (
            highspy.HighsModelStatus.kInfeasible,
            highspy.HighsModelStatus.kUnboundedOrInfeasible,
        )
        self.consts = (highspy.MatrixFormat.kColwise.value, highspy.ObjSense.kMaximize.value)

    def build(self):
        from jaxstab.solvers.reference.highs import to_standard_form

        self.model = to_standard_form(GraspProblem(**self.part))

    def solve(self):
        pat, val, lo, hi, idx, _ = self.model
        colwise, maximize = self.consts
        args = (
            pat.num_col,
            pat.num_row,
            pat.nnz,
            colwise,
            maximize,
            0.0,
            pat.col_cost,
            pat.col_lower,
            pat.col_upper,
        )
        h = self.h
        margin = np.full(len(idx), np.nan)
        for r in range(len(idx)):
            h.passModel(*args, lo[r], hi[r], pat.start, pat.index, val[r], pat.integrality)
            h.run()
            st = h.getModelStatus()
            if st == self.k_opt:
                margin[r] = h.getSolution().col_value[-1]
            elif st in self.k_inf:
                margin[r] = -np.inf
        return margin


def daqp_arrays(d):
    """The margin LP (jaxstab.problems.grasp) in DAQP's form, variables ``x = (w, s)``, minimize ``-s``::

        rows 0-5:   G w = -w_ext                                  (sense 5: equality)
        then        J^T w + r_tau s <= tau_hi - tau_offset        (n rows)
                   -J^T w + r_tau s <= tau_offset - tau_lo        (n rows)
                    w + r_w s <= w_hi,   -w + r_w s <= -w_lo      (2m rows)
                    s <= 1
        blower = -1e30 on the one-sided rows (DAQP's "no bound").

    Returns ``H (m+1, m+1)`` zeros, ``f (m+1,)``, ``A (B, R, m+1)``, ``bupper``, ``blower``
    ``(B, R)`` and ``sense (R,)`` int32 (``R = 6 + 2n + 2m + 1``)."""
    G, JT, tlo, thi, wlo, whi, wext, off = dense_fields(d)
    B, _, m = G.shape
    n = JT.shape[1]
    rt, rw = (thi - tlo) / 2, (whi - wlo) / 2
    R = 6 + 2 * n + 2 * m + 1
    A = np.zeros((B, R, m + 1))
    bu = np.empty((B, R))
    bl = np.full((B, R), -1e30)
    A[:, :6, :m] = G
    bu[:, :6] = bl[:, :6] = -wext
    o = 6
    A[:, o : o + n, :m], A[:, o : o + n, m], bu[:, o : o + n] = JT, rt, thi - off
    o += n
    A[:, o : o + n, :m], A[:, o : o + n, m], bu[:, o : o + n] = -JT, rt, off - tlo
    o += n
    eye = np.eye(m)
    A[:, o : o + m, :m], A[:, o : o + m, m], bu[:, o : o + m] = eye, rw, whi
    o += m
    A[:, o : o + m, :m], A[:, o : o + m, m], bu[:, o : o + m] = -eye, rw, -wlo
    o += m
    A[:, o, m], bu[:, o] = 1.0, 1.0
    sense = np.zeros(R, np.intc)
    sense[:6] = 5
    f = np.zeros(m + 1)
    f[-1] = -1.0
    return np.zeros((m + 1, m + 1)), f, A, bu, bl, sense


class DaqpLoop:
    """DAQP (``daqp.solve``), prebuilt arrays; build: :func:`daqp_arrays`."""

    def __init__(self, part):
        import daqp

        self.solve_one = daqp.solve
        self.part = part

    def build(self):
        self.model = daqp_arrays(self.part)

    def solve(self):
        H, f, A, bu, bl, sense = self.model
        solve_one = self.solve_one
        margin = np.full(A.shape[0], np.nan)
        for b in range(A.shape[0]):
            x, _, flag, _ = solve_one(H, f, A[b], bu[b], bl[b], sense)
            if flag == 1:
                margin[b] = x[-1]
            elif flag == -1:
                margin[b] = -np.inf
        return margin


class ScipyLoop:
    """``scipy.optimize.linprog(method="highs")``; build: the dense ``A_ub, b_ub, A_eq, b_eq``
    of every LP (linprog's own conversion of them is part of its solve)."""

    def __init__(self, part):
        from scipy.optimize import linprog

        self.linprog = linprog
        self.part = part

    def build(self):
        G, JT, tlo, thi, wlo, whi, wext, off = dense_fields(self.part)
        B, _, m = G.shape
        rt, rw = (thi - tlo) / 2, (whi - wlo) / 2
        eye = np.broadcast_to(np.eye(m), (B, m, m))
        self.A_ub = np.concatenate(
            [
                np.concatenate([JT, rt[..., None]], -1),
                np.concatenate([-JT, rt[..., None]], -1),
                np.concatenate([eye, rw[..., None]], -1),
                np.concatenate([-eye, rw[..., None]], -1),
            ],
            1,
        )
        self.b_ub = np.concatenate([thi - off, off - tlo, whi, -wlo], -1)
        self.A_eq = np.concatenate([G, np.zeros((B, 6, 1))], -1)
        self.b_eq = -wext
        self.c = np.zeros(m + 1)
        self.c[-1] = -1.0
        self.bounds = [(None, None)] * m + [(None, 1.0)]

    def solve(self):
        margin = np.full(self.A_ub.shape[0], np.nan)
        for b in range(len(margin)):
            res = self.linprog(
                self.c,
                A_ub=self.A_ub[b],
                b_ub=self.b_ub[b],
                A_eq=self.A_eq[b],
                b_eq=self.b_eq[b],
                bounds=self.bounds,
                method="highs",
            )
            if res.status == 0:
                margin[b] = -res.fun
            elif res.status == 2:
                margin[b] = -np.inf
        return margin


def scaled_dense_lp(d):
    """The margin LP of every instance in a scaled dense form shared by several peers.

    Variables ``x = (u, s)`` with ``w = r_w * u``; every inequality row divided by its
    half-width and every equality row by its norm, so all rows are O(1)::

        minimize -s   s.t.  A_eq x = b_eq  (6 rows),  A_in x <= b_in  (2n + 2m rows),  s <= 1

    Returns numpy float64 arrays ``A_eq (B,6,m+1), b_eq (B,6), A_in (B,2n+2m,m+1), b_in``.
    """
    G, JT, tlo, thi, wlo, whi, wext, off = dense_fields(d)
    B, _, m = G.shape
    n = JT.shape[1]
    rt, rw = (thi - tlo) / 2, (whi - wlo) / 2
    Gs = G * rw[:, None, :]
    norm = np.linalg.norm(Gs, axis=-1)
    A_eq = np.concatenate([Gs / norm[..., None], np.zeros((B, 6, 1))], -1)
    b_eq = -wext / norm
    JTs = JT * rw[:, None, :] / rt[:, :, None]
    eye = np.broadcast_to(np.eye(m), (B, m, m))
    one_n, one_m = np.ones((B, n, 1)), np.ones((B, m, 1))
    A_in = np.concatenate(
        [
            np.concatenate([JTs, one_n], -1),
            np.concatenate([-JTs, one_n], -1),
            np.concatenate([eye, one_m], -1),
            np.concatenate([-eye, one_m], -1),
        ],
        -2,
    )
    b_in = np.concatenate([(thi - off) / rt, (off - tlo) / rt, whi / rw, -wlo / rw], -1)
    return A_eq, b_eq, A_in, b_in


class ClarabelLoop:
    """Clarabel on :func:`scaled_dense_lp`, presolve off, one solver per process whose matrix
    values and right-hand side are replaced (``update``) for every LP. build: the scaled dense
    rows gathered into the fixed CSC pattern (every entry of the dense block; the equality
    rows' zeros stay stored so that all LPs share one pattern)."""

    def __init__(self, part):
        import clarabel
        from scipy import sparse

        self.part = part
        A_eq, b_eq, A_in, b_in = scaled_dense_lp(take_first(part))
        m1 = A_eq.shape[-1]
        self.rows = 6 + A_in.shape[1] + 1
        # CSC pattern of the full dense (rows, m1) block: column j holds rows 0..rows-1
        self.indptr = np.arange(0, self.rows * m1 + 1, self.rows, dtype=np.int64)
        self.indices = np.tile(np.arange(self.rows, dtype=np.int64), m1)
        A0, b0 = self._stack(A_eq, b_eq, A_in, b_in)
        q = np.zeros(m1)
        q[-1] = -1.0
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        cones = [clarabel.ZeroConeT(6), clarabel.NonnegativeConeT(self.rows - 6)]
        mat = sparse.csc_matrix(
            (A0[0].T.reshape(-1), self.indices, self.indptr), shape=(self.rows, m1)
        )
        self.solver = clarabel.DefaultSolver(
            sparse.csc_matrix((m1, m1)), q, mat, b0[0], cones, settings
        )

    @staticmethod
    def _stack(A_eq, b_eq, A_in, b_in):
        B, _, m1 = A_eq.shape
        srow = np.zeros((B, 1, m1))
        srow[..., -1] = 1.0
        A = np.concatenate([A_eq, A_in, srow], 1)
        b = np.concatenate([b_eq, b_in, np.ones((B, 1))], 1)
        return A, b

    def build(self):
        A, self.b = self._stack(*scaled_dense_lp(self.part))
        # CSC values column by column: the transpose's rows, contiguous per LP
        self.values = np.ascontiguousarray(np.swapaxes(A, 1, 2)).reshape(A.shape[0], -1)

    def solve(self):
        margin = np.full(self.values.shape[0], np.nan)
        s = self.solver
        for b in range(len(margin)):
            s.update(A=self.values[b], b=self.b[b])
            sol = s.solve()
            st = str(sol.status)
            if st in ("Solved", "AlmostSolved"):
                margin[b] = sol.x[-1]
            elif "Infeasible" in st:
                margin[b] = -np.inf
        return margin


def take_first(d):
    return {k: (None if v is None else v[:1]) for k, v in d.items()}


LOOP_CLASSES = dict(highs=HighsLoop, daqp=DaqpLoop, scipy=ScipyLoop, clarabel=ClarabelLoop)


# ---------------------------------------------------------------------------------------------
# Batched JAX peers (in this process): build() the arrays, solve() over chunks of CHUNK.


def _chunked(fn, arrays, N):
    """Runs jitted ``fn`` over chunks of CHUNK (the last one shifted back to the same shape)."""
    import jax

    merged = None
    for i in range(0, N, CHUNK):
        sl = slice(i, min(i + CHUNK, N))
        if sl.stop - sl.start != CHUNK and N > CHUNK:
            sl = slice(N - CHUNK, N)
        o = [np.asarray(x) for x in jax.block_until_ready(fn(*[a[sl] for a in arrays]))]
        if merged is None:
            merged = [np.zeros((N,) + x.shape[1:], x.dtype) for x in o]
        for mx, x in zip(merged, o):
            mx[sl] = x
    return merged


class JaxPeer:
    def converged(self, flag):
        return np.asarray(flag).astype(bool)

    def __init__(self, part):
        self.part = part
        self.N = part["grasp_matrix"].shape[0]
        self.fn = self.make()

    def solve(self):
        out = _chunked(self.fn, self.arrays, self.N)
        res = dict(margin=out[0].astype(np.float64), iterations=out[1])
        if len(out) > 2:
            res["converged"] = self.converged(out[2])
        return res


class MpaxPeer(JaxPeer):
    """mpax r2HPDHG, float32, eps 1e-4, on :func:`scaled_dense_lp` (``G x >= h`` form)."""

    def make(self, tol=1e-4):
        import jax
        import jax.numpy as jnp
        from mpax import create_lp, r2HPDHG

        m1 = self.part["grasp_matrix"].shape[-1] + 1
        c = np.zeros(m1, np.float32)
        c[-1] = -1.0
        lo = np.full(m1, -np.inf, np.float32)
        up = np.full(m1, np.inf, np.float32)
        up[-1] = 1.0
        solver = r2HPDHG(eps_abs=tol, eps_rel=tol, verbose=False)

        def one(Ae, be, Ai, bi):
            lp = create_lp(
                jnp.asarray(c),
                Ae,
                be,
                -Ai,
                -bi,
                jnp.asarray(lo),
                jnp.asarray(up),
                use_sparse_matrix=False,
            )
            r = solver.optimize(lp)
            return r.primal_solution[-1], r.iteration_count

        return jax.jit(jax.vmap(one))

    def build(self):
        import jax.numpy as jnp

        self.arrays = [jnp.asarray(a, jnp.float32) for a in scaled_dense_lp(self.part)]


class QpaxPeer(JaxPeer):
    """qpax ``solve_qp``, float64, quadratic term 1e-8 I in the scaled variables."""

    def make(self, reg=1e-8):
        import jax
        import jax.numpy as jnp
        import qpax

        m1 = self.part["grasp_matrix"].shape[-1] + 1
        Q = reg * np.eye(m1)
        q = np.zeros(m1)
        q[-1] = -1.0

        def one(Ae, be, Gi, hi):
            x, s, z, y, converged, iters = qpax.solve_qp(
                jnp.asarray(Q), jnp.asarray(q), Ae, be, Gi, hi
            )
            return x[-1], iters, converged

        return jax.jit(jax.vmap(one))

    def build(self):
        import jax.numpy as jnp

        A_eq, b_eq, A_in, b_in = scaled_dense_lp(self.part)
        N, _, m1 = A_eq.shape
        srow = np.zeros((N, 1, m1))
        srow[..., -1] = 1.0
        G = np.concatenate([A_in, srow], 1)
        h = np.concatenate([b_in, np.ones((N, 1))], 1)
        self.arrays = [jnp.asarray(a, jnp.float64) for a in (A_eq, b_eq, G, h)]


class JaxoptPeer(JaxPeer):
    """jaxopt BoxOSQP tuned by hand (seen on this machine): equality rows weighted 10x, fixed rho,
    1000 iterations, tolerance 1e-4, float64."""

    tol = 1e-4

    def converged(self, error):
        return np.asarray(error) <= self.tol

    def make(self, reg=1e-8, maxiter=1000, tol=tol):
        import jax
        import jax.numpy as jnp

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from jaxopt import BoxOSQP
        m1 = self.part["grasp_matrix"].shape[-1] + 1
        Q = reg * np.eye(m1)
        c = np.zeros(m1)
        c[-1] = -1.0
        solver = BoxOSQP(
            rho_start=1.0,
            stepsize_updates_frequency=maxiter + 1,
            maxiter=maxiter,
            tol=tol,
            check_primal_dual_infeasability=False,
            eq_qp_solve="lu",
            implicit_diff=False,
        )

        def one(Ai, l, u):
            sol = solver.run(
                params_obj=(jnp.asarray(Q), jnp.asarray(c)), params_eq=Ai, params_ineq=(l, u)
            )
            return sol.params.primal[0][-1], sol.state.iter_num, sol.state.error

        return jax.jit(jax.vmap(one))

    def build(self):
        import jax.numpy as jnp

        A_eq, b_eq, A_in, b_in = scaled_dense_lp(self.part)
        N, _, m1 = A_eq.shape
        srow = np.zeros((N, 1, m1))
        srow[..., -1] = 1.0
        A = np.concatenate([10 * A_eq, A_in, srow], 1)
        lo = np.concatenate([10 * b_eq, np.full(b_in.shape, -np.inf), np.full((N, 1), -np.inf)], 1)
        up = np.concatenate([10 * b_eq, b_in, np.ones((N, 1))], 1)
        self.arrays = [jnp.asarray(a, jnp.float64) for a in (A, lo, up)]


JAX_CLASSES = dict(mpax=(MpaxPeer, False), qpax=(QpaxPeer, True), jaxopt=(JaxoptPeer, True))


def in_process(obj):
    """An entry function: ``obj.build()`` and ``obj.solve()`` timed apart."""
    import time

    def fn():
        t0 = time.perf_counter()
        obj.build()
        t1 = time.perf_counter()
        out = obj.solve()
        return _timing.Timed(out, dict(build=t1 - t0, solve=time.perf_counter() - t1))

    return fn


# ---------------------------------------------------------------------------------------------


def has_backend_option():
    import jaxstab

    return "backend" in {f.name for f in dataclasses.fields(jaxstab.SolverOptions)}


def jaxstab_entry(bench, name, p, N):
    import jax
    import jax.numpy as jnp

    import jaxstab
    from jaxstab.solvers import batching as _batching

    x64 = name == "jaxstab64"
    kw = {}
    if name == "jaxstab32_1t":
        kw["threads"] = 1
    if name == "jaxstab32_jax":
        kw["backend"] = "jax"
    opts = jaxstab.SolverOptions(**kw)
    certify = name == "jaxstab32c"
    dtype = jnp.float64 if x64 else jnp.float32
    with _timing._x64(x64):
        q = GraspProblem(
            **{
                k: (None if v is None else jnp.asarray(v, dtype))
                for k, v in problem_dict(p, slice(0, N)).items()
            }
        )
        q = jax.block_until_ready(q)
    threads = _batching.host_threads(opts.threads)

    def fn():
        return jaxstab.solve_margin(q, certify=certify, options=opts)

    bench.add(
        name,
        fn,
        n=N,
        kind="jaxstab",
        x64=x64,
        cores=f"{threads} thread{'s' if threads > 1 else ''}",
        options=repr(opts),
        certify=certify,
        dtype=str(np.dtype(dtype)),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10_000, help="instances (default 10000)")
    ap.add_argument(
        "--subset",
        type=int,
        default=None,
        help="instances for the slow peers scipy, clarabel, mpax, jaxopt (default: "
        "1000, 2000, 1000, 1000)",
    )
    ap.add_argument(
        "--peers",
        default=",".join(ALL),
        help="comma-separated entries (default: all): " + ", ".join(ALL),
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--processes",
        type=int,
        default=None,
        help="processes of the loop peers' pools (default os.cpu_count())",
    )
    ap.add_argument(
        "--accuracy-tol",
        type=float,
        default=1e-6,
        help="|margin - HiGHS| a peer may have (default 1e-6)",
    )
    ap.add_argument(
        "--accuracy-frac",
        type=float,
        default=1e-3,
        help="fraction of instances a peer may have beyond --accuracy-tol before "
        "it is refused (default 0.001)",
    )
    _timing.add_common_args(ap, _timing.results_path("solver_margin_lp.json"))
    args = ap.parse_args(argv)
    names = [s.strip() for s in args.peers.split(",") if s.strip()]
    bad = [s for s in names if s not in ALL]
    if bad:
        ap.error(f"--peers: unknown {bad}; choose from {', '.join(ALL)}")
    if "jaxstab32_jax" in names and not has_backend_option():
        ap.error(
            "--peers: jaxstab32_jax needs SolverOptions(backend=...), which this jaxstab "
            "does not have yet; leave jaxstab32_jax out of --peers"
        )
    for n_ in ("daqp", "clarabel", "mpax", "qpax", "jaxopt", "scipy"):
        if n_ in names and _timing.version(n_) is None:
            ap.error(f"--peers: {n_} is not installed (pip install {n_}), or leave it out")
    N = args.n
    subsets = dict(scipy=1000, mpax=1000, jaxopt=1000, clarabel=2000)
    if args.subset is not None:
        subsets = {k: args.subset for k in subsets}
    size = lambda name: min(subsets.get(name, N), N)

    from jaxstab.solvers.reference.highs import highs_margin
    from jaxstab.testing import random_grasp_problems

    p = random_grasp_problems(args.seed, N, 2, (7, 7))
    print(f"{N} dual-arm instances (12 wrench variables, 14 torques); reference: HiGHS")
    ref = highs_margin(p, duals=False).margin
    print(
        f"  stable fraction {np.mean(ref >= 0):.3f}, margin quantiles 5/50/95% "
        f"{np.quantile(ref, [0.05, 0.5, 0.95]).round(3).tolist()}",
        flush=True,
    )

    bench = _timing.Bench(
        "grasp-margin LP, dual-arm (2 x 7 joints)",
        unit="LP",
        rounds=args.rounds,
        extra_dists=("scipy", "clarabel", "mpax", "qpax", "jaxopt"),
    )
    try:
        for name in names:
            if name in JAXSTAB:
                jaxstab_entry(bench, name, p, N)
            elif name in LOOP_CLASSES:
                n_i = size(name)
                bench.add_loop_peer(
                    name,
                    LOOP_CLASSES[name],
                    problem_dict(p, slice(0, n_i)),
                    n=n_i,
                    processes=args.processes,
                )
            else:
                cls, x64 = JAX_CLASSES[name]
                n_i = size(name)
                obj = cls(problem_dict(p, slice(0, n_i)))
                bench.add(
                    name,
                    in_process(obj),
                    n=n_i,
                    kind="peer",
                    x64=x64,
                    cores="XLA CPU (as is)",
                    note="vmapped over chunks of %d" % CHUNK,
                )
        bench.run()
    finally:
        bench.close()

    # Accuracy of every entry against HiGHS; refuse peers beyond the rule.
    for e in bench.entries:
        out = e.output
        if e.kind == "jaxstab":
            margin = np.asarray(out.margin, np.float64)
            status = np.asarray(out.status)
            e.info["status_counts"] = {
                int(k): int(v) for k, v in zip(*np.unique(status, return_counts=True))
            }
            it = np.asarray(out.iterations)
            e.info["iterations_median"], e.info["iterations_max"] = (
                float(np.median(it)),
                int(it.max()),
            )
        elif isinstance(out, dict):  # batched JAX peers
            margin = out["margin"]
            it = np.asarray(out["iterations"])
            e.info["iterations_median"], e.info["iterations_max"] = (
                float(np.median(it)),
                int(it.max()),
            )
            if "converged" in out:
                e.info["converged_fraction"] = float(np.mean(out["converged"]))
        else:
            margin = np.asarray(out, np.float64)
        acc = _timing.error_stats(margin, ref[: e.n], tol=args.accuracy_tol)
        e.info["accuracy_vs_highs"] = acc
        print(
            f"  {e.name}: median |err| {acc['median_abs_err']:.2e}, p99 {acc['p99_abs_err']:.2e},"
            f" beyond {args.accuracy_tol:g}: {acc['beyond_tol']}/{acc['n']}, sign disagreements "
            f"{acc['sign_disagree']}"
        )
        if e.kind == "peer" and acc["beyond_tol_fraction"] > args.accuracy_frac:
            bench.refuse(
                e.name,
                f"{100 * acc['beyond_tol_fraction']:.2f}% of answers beyond "
                f"{args.accuracy_tol:g} of HiGHS (> {100 * args.accuracy_frac:g}%)",
            )

    ref_name = next((n_ for n_ in ("jaxstab32", "jaxstab32_jax", "jaxstab64") if n_ in names), None)
    bench.report(
        reference=ref_name, one_core_reference="jaxstab32_1t" if "jaxstab32_1t" in names else None
    )
    from jaxstab.solvers import batching as _batching

    bench.write(
        args.json,
        extra=dict(
            benchmark="grasp-margin LP, dual-arm (2 x 7 joints, 12 wrench variables, 14 torques)",
            n=N,
            seed=args.seed,
            reference="HiGHS (highspy), presolve off, primal simplex",
            accuracy_rule=dict(
                tol=args.accuracy_tol,
                max_fraction=args.accuracy_frac,
                applies_to="every peer (not jaxstab entries)",
            ),
            stable_fraction=float(np.mean(ref >= 0)),
            jaxstab_threads=_batching.host_threads(None),
            jaxstab_backend_option=has_backend_option(),
        ),
    )


if __name__ == "__main__":
    main()
