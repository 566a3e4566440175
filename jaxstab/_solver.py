"""The batched grasp-margin solver: a primal-dual interior-point method written for tiny LPs.

The margin LP of :class:`~jaxstab.GraspProblem` is solved in three steps.

1. **Normalize.** Every limit row ``lo_i <= v_i <= hi_i`` (``v = J^T w + tau_offset`` for a
   torque, ``v = w`` for a grip-wrench component) is divided by its half-width
   ``sigma_i = max(r_i, delta_i)``, so that both of its constraints read
   ``g_i(w) >= s`` with ``g_i`` the normalized slack: ``(hi_i - v_i) / sigma_i`` and
   ``(v_i - lo_i) / sigma_i``. The margin is then ``max_w min(1, min_i g_i(w))`` subject to the
   balance ``G w + w_ext = 0``, and every number the solver sees is of order one.
2. **Eliminate the balance.** A Householder QR of ``G^T`` (unrolled, once per problem) gives
   an orthonormal basis ``N`` of the null space of ``G`` and the least-norm particular
   solution ``w_p``; with ``w = w_p + N z`` the LP has ``6k - 5`` free variables ``(z, s)``
   and only inequalities. The identity rows of the wrench box become the rows of ``N``: the
   box is never materialized as a matrix.
3. **Solve.** Mehrotra's predictor-corrector interior-point method, started from a point that
   is strictly primal feasible (``z = 0`` and ``s`` below every slack) and exactly dual
   feasible (equal multipliers), so both residuals stay at round-off and the duality gap,
   which is in margin units, bounds the error of the returned margin. Each iteration forms
   the ``(6k-5)``-square normal matrix and factors it with an unrolled Cholesky, vectorized
   over the batch (batch-last layout, see :mod:`jaxstab._linalg`), so no LAPACK call is made
   per problem. The batch is processed in chunks; each chunk iterates until all of its
   problems have converged (converged problems are frozen), then the next chunk starts.

Gradients come from the envelope theorem (DESIGN.md): the optimal value's derivative with
respect to any problem data is the derivative of the Lagrangian at the optimal primal and dual
solution, computed by a custom JVP (so forward and reverse mode both work) without
differentiating the iterations.

Conventions on edge cases (documented in :func:`solve_margin`):

* A limit of zero width (``lo == hi``) has no range to spare: it is normalized by a tiny
  ``delta_i`` (``1e-6`` of its magnitude or of its group's largest half-width), so the margin
  is at most ``0`` when such a limit is present, and still ``>= 0`` exactly when the LP is
  feasible.
* ``s <= 1`` is a row of the LP, so the margin is at most ``1`` even when every limit has zero
  width.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab import _linalg
from jaxstab._problem import GraspProblem, validate

Array = jax.Array


class Status(enum.IntEnum):
    """Status codes of :class:`MarginSolution` (``sol.status``), one per problem.

    Attributes:
      CONVERGED: the duality gap fell below the tolerance; ``margin`` is within the tolerance
        of the exact margin (and never above it by more than round-off).
      MAX_ITERATIONS: the iteration limit was reached first; ``margin`` is the last primal
        feasible iterate, a lower bound of the exact margin.
      RANK_DEFICIENT: the grasp matrix has rank < 6 but the balance is consistent; the solver
        optimized over the null space of the rank-6 part it found, so ``margin`` is a lower
        bound. ``certify=True`` re-solves these exactly.
      INFEASIBLE: no wrench distribution balances the external wrench (rank-deficient and
        inconsistent ``G``). ``margin`` is the most negative finite number of the dtype.
      INVALID_INPUT: the problem held NaN or infinite values, or ``lo > hi`` (only reachable
        inside ``jit``; called eagerly, such input raises ``ValueError``). ``margin`` as for
        ``INFEASIBLE``.
      NUMERICAL_ERROR: a non-finite value appeared during the iterations; the last finite
        iterate is returned and ``margin`` is a lower bound.
      CERTIFIED: ``certify=True`` replaced this problem's answer with HiGHS's exact one.
    """

    CONVERGED = 0
    MAX_ITERATIONS = 1
    RANK_DEFICIENT = 2
    INFEASIBLE = 3
    INVALID_INPUT = 4
    NUMERICAL_ERROR = 5
    CERTIFIED = 6


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Options of :func:`solve_margin` and :func:`smooth_margin` (static: hashable).

    Attributes:
      max_iterations: interior-point iterations at most per chunk.
      tolerance: duality-gap tolerance in margin units, relative to ``1 + |margin|``;
        ``None`` picks ``2e-6`` in float32 and ``1e-10`` in float64.
      chunk_size: problems solved together; each chunk stops as soon as all of its problems
        have converged. The default suits a CPU's cache; on a GPU use a large value.
      certify_tolerance: with ``certify=True``, every problem with ``|margin|`` below this is
        re-solved exactly.
      newton_iterations: Newton iterations at most for :func:`smooth_margin`.
    """

    max_iterations: int = 40
    tolerance: Optional[float] = None
    chunk_size: int = 1024
    certify_tolerance: float = 1e-3
    newton_iterations: int = 30

    def __post_init__(self):
        if int(self.max_iterations) < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if int(self.chunk_size) < 1:
            raise ValueError(f"chunk_size: expected >= 1, got {self.chunk_size}")
        if self.tolerance is not None and not (0 < self.tolerance < 1):
            raise ValueError(f"tolerance: expected in (0, 1), got {self.tolerance}")
        if not self.certify_tolerance >= 0:
            raise ValueError(f"certify_tolerance: expected >= 0, got {self.certify_tolerance}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MarginSolution:
    """What :func:`solve_margin` returns. ``...`` is the problem's batch shape.

    Attributes:
      margin: Shape ``(...)``. The optimal ``s`` of the margin LP (DESIGN.md): the fraction of
        every limit's half-range still unused at the tightest limit after the best load
        sharing; ``<= 1``, and ``>= 0`` exactly when the grasp holds. Differentiable.
      stable: Shape ``(...)``, bool. ``margin >= 0`` (and a usable status).
      wrenches: Shape ``(..., 6k)``. An optimal load distribution: the grip-frame wrenches the
        grippers apply on the object.
      torques: Shape ``(..., n)``. The joint torques ``J^T w + tau_offset`` of that
        distribution.
      status: Shape ``(...)``, int32. A :class:`Status` code.
      iterations: Shape ``(...)``, int32. Interior-point iterations each problem used.
    """

    margin: Array
    stable: Array
    wrenches: Array
    torques: Array
    status: Array
    iterations: Array


# ---------------------------------------------------------------------------------------------
# Setup shared by the LP and the smooth margin: normalized rows, null space, particular solution.


def _row_scales(lo, hi, n):
    """``sigma = max(r, delta)`` for each row; ``delta`` guards limits of zero width.

    ``lo``, ``hi``: shape ``(p, B)`` with the ``n`` torque rows first, then the wrench rows.
    """
    r = 0.5 * (hi - lo)
    mag = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    groups = []
    for sl in (slice(0, n), slice(n, None)):
        rg = r[sl]
        gmax = jnp.max(rg, axis=0, keepdims=True) if rg.shape[0] else jnp.zeros((1, r.shape[1]), r.dtype)
        groups.append(jnp.broadcast_to(gmax, rg.shape))
    gmax = jnp.concatenate(groups, axis=0)
    tiny = 1e3 * jnp.finfo(r.dtype).tiny
    delta = 1e-6 * jnp.maximum(mag, gmax) + tiny
    return jnp.maximum(r, delta)


def _setup(G, JT, lo, hi, wext, toff):
    """Normalized LP data in batch-last layout.

    Args (batch-last): ``G (6, m, B)``, ``JT (n, m, B)``, ``lo, hi (p, B)`` with ``p = n + m``,
      ``wext (6, B)``, ``toff (n, B)``.

    Returns:
      A dict with the null-space basis ``N (m, d, B)``, the particular solution ``wp (m, B)``,
      ``Q1 (m, 6, B)``, ``R (6, 6, B)``, the rank tolerance, the normalized rows
      ``Brow (p, d, B)`` and right-hand sides ``hu, hl (p, B)`` (the normalized slacks of the
      upper and lower limits at ``z = 0``), ``sigma (p, B)``, and flags ``rank_deficient``,
      ``inconsistent`` of shape ``(B,)``.
    """
    n = JT.shape[0]
    m = G.shape[1]
    dtype = G.dtype
    eps = jnp.finfo(dtype).eps
    q, R = _linalg.householder_qr(jnp.transpose(G, (1, 0, 2)))
    rdiag = jnp.abs(jnp.diagonal(R, axis1=0, axis2=1)).T  # (6, B)
    gscale = jnp.max(rdiag, axis=0)
    rank_tol = 64 * eps * m * gscale + jnp.finfo(dtype).tiny
    rank_deficient = jnp.any(rdiag <= rank_tol[None, :], axis=0)
    q1 = q[:, :6]
    N = q[:, 6:]
    u = _linalg.solve_upper_t(R, -wext, rank_tol)
    wp = jnp.sum(q1 * u[None], axis=1)  # (m, B)
    resid = jnp.sum(G * wp[None], axis=1) + wext  # (6, B)
    wscale = jnp.sqrt(jnp.sum(wext * wext, axis=0)) + gscale * jnp.sqrt(jnp.sum(wp * wp, axis=0))
    inconsistent = jnp.sqrt(jnp.sum(resid * resid, axis=0)) > 1e3 * eps * (wscale + jnp.finfo(dtype).tiny)
    sigma = _row_scales(lo, hi, n)
    jtn = jnp.sum(JT[:, :, None, :] * N[None, :, :, :], axis=1)  # (n, d, B)
    brow = jnp.concatenate([jtn, N], axis=0) / sigma[:, None, :]
    v0 = jnp.concatenate([jnp.sum(JT * wp[None], axis=1) + toff, wp], axis=0)  # (p, B)
    hu = (hi - v0) / sigma
    hl = (v0 - lo) / sigma
    return dict(N=N, wp=wp, q1=q1, R=R, rank_tol=rank_tol, brow=brow, hu=hu, hl=hl,
                sigma=sigma, rank_deficient=rank_deficient, inconsistent=inconsistent)


def _matvec(brow, z):
    """``B z`` for ``brow (p, d, B)``, ``z (d, B)`` -> ``(p, B)``."""
    return jnp.sum(brow * z[None], axis=1)


def _rmatvec(brow, y):
    """``B^T y`` for ``brow (p, d, B)``, ``y (p, B)`` -> ``(d, B)``."""
    return jnp.sum(brow * y[:, None, :], axis=0)


def _gram(brow, weight):
    """``B^T diag(weight) B`` -> ``(d, d, B)``."""
    return jnp.sum(brow[:, :, None, :] * brow[:, None, :, :] * weight[:, None, None, :], axis=0)


# ---------------------------------------------------------------------------------------------
# The interior-point method on one chunk.


def _ipm(setup, opts: SolverOptions, tol):
    brow, hu, hl = setup["brow"], setup["hu"], setup["hl"]
    p, d, nb = brow.shape
    dtype = hu.dtype
    n_rows = 2 * p + 1
    one = jnp.ones((nb,), dtype)

    s0 = jnp.minimum(jnp.minimum(jnp.min(hu, axis=0), jnp.min(hl, axis=0)), 1.0) - 1.0
    z0 = jnp.zeros((d, nb), dtype)
    lam0 = jnp.full((nb,), 1.0 / n_rows, dtype)
    state0 = dict(
        z=z0, s=s0,
        su=hu - s0, sl=hl - s0, sc=1.0 - s0,
        lu=jnp.broadcast_to(lam0, (p, nb)), ll=jnp.broadcast_to(lam0, (p, nb)), lc=lam0,
        done=jnp.zeros((nb,), bool), bad=jnp.zeros((nb,), bool),
        iters=jnp.zeros((nb,), jnp.int32), it=jnp.array(0, jnp.int32),
    )

    def residuals(st):
        bz = _matvec(brow, st["z"])
        rpu = hu - bz - st["s"] - st["su"]
        rpl = hl + bz - st["s"] - st["sl"]
        rpc = 1.0 - st["s"] - st["sc"]
        rdz = -_rmatvec(brow, st["lu"] - st["ll"])
        rds = 1.0 - jnp.sum(st["lu"] + st["ll"], axis=0) - st["lc"]
        return rpu, rpl, rpc, rdz, rds

    def gap(st):
        return jnp.sum(st["su"] * st["lu"] + st["sl"] * st["ll"], axis=0) + st["sc"] * st["lc"]

    def converged(st):
        rpu, rpl, rpc, rdz, rds = residuals(st)
        scale = 1.0 + jnp.abs(st["s"])
        pres = jnp.maximum(jnp.max(jnp.abs(rpu), axis=0), jnp.max(jnp.abs(rpl), axis=0))
        pres = jnp.maximum(pres, jnp.abs(rpc))
        dres = jnp.abs(rds)
        if d:
            dres = jnp.maximum(dres, jnp.max(jnp.abs(rdz), axis=0))
        return (gap(st) <= tol * scale) & (pres <= 10 * tol * scale) & (dres <= 10 * tol)

    def max_step(x, dx):
        ratio = jnp.where(dx < 0, -x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio, axis=0))

    def step(st):
        rpu, rpl, rpc, rdz, rds = residuals(st)
        su, sl, sc, lu, ll, lc = st["su"], st["sl"], st["sc"], st["lu"], st["ll"], st["lc"]
        du, dl, dc = lu / su, ll / sl, lc / sc
        mss = jnp.sum(du + dl, axis=0) + dc
        if d:
            mzz = _gram(brow, du + dl)
            mzs = _rmatvec(brow, du - dl)
            top = jnp.concatenate([mzz, mzs[:, None, :]], axis=1)
            bottom = jnp.concatenate([mzs, mss[None]], axis=0)[None]
            mat = jnp.concatenate([top, bottom], axis=0)
        else:
            mat = mss[None, None]
        chol = _linalg.cholesky(mat, 1e-12 if dtype == jnp.float64 else 1e-7)

        def direction(rcu, rcl, rcc):
            qu = (rcu - lu * rpu) / su
            ql = (rcl - ll * rpl) / sl
            qc = (rcc - lc * rpc) / sc
            rhs_s = rds - (jnp.sum(qu + ql, axis=0) + qc)
            if d:
                rhs = jnp.concatenate([rdz - _rmatvec(brow, qu - ql), rhs_s[None]], axis=0)
            else:
                rhs = rhs_s[None]
            dx = _linalg.cholesky_solve(chol, rhs)
            dz, ds = dx[:d], dx[d]
            bdz = _matvec(brow, dz) if d else jnp.zeros_like(su)
            dsu = rpu - (bdz + ds)
            dsl = rpl - (-bdz + ds)
            dsc = rpc - ds
            dlu = (rcu - lu * dsu) / su
            dll = (rcl - ll * dsl) / sl
            dlc = (rcc - lc * dsc) / sc
            return dz, ds, dsu, dsl, dsc, dlu, dll, dlc

        def steps(dsu, dsl, dsc, dlu, dll, dlc):
            ap = jnp.minimum(jnp.minimum(max_step(su, dsu), max_step(sl, dsl)),
                             max_step(sc[None], dsc[None]))
            ad = jnp.minimum(jnp.minimum(max_step(lu, dlu), max_step(ll, dll)),
                             max_step(lc[None], dlc[None]))
            return ap, ad

        # Predictor (affine scaling).
        aff = direction(-su * lu, -sl * ll, -sc * lc)
        _, _, dsu, dsl, dsc, dlu, dll, dlc = aff
        ap, ad = steps(dsu, dsl, dsc, dlu, dll, dlc)
        mu = gap(st) / n_rows
        gap_aff = (jnp.sum((su + ap * dsu) * (lu + ad * dlu) + (sl + ap * dsl) * (ll + ad * dll), axis=0)
                   + (sc + ap * dsc) * (lc + ad * dlc))
        sigma_c = jnp.clip(gap_aff / (n_rows * mu), 0.0, 1.0) ** 3
        target = sigma_c * mu
        # Corrector.
        dz, ds, dsu2, dsl2, dsc2, dlu2, dll2, dlc2 = direction(
            target - su * lu - dsu * dlu, target - sl * ll - dsl * dll, target - sc * lc - dsc * dlc)
        ap, ad = steps(dsu2, dsl2, dsc2, dlu2, dll2, dlc2)
        ap, ad = 0.99 * ap, 0.99 * ad
        new = dict(
            z=st["z"] + ap * dz, s=st["s"] + ap * ds,
            su=su + ap * dsu2, sl=sl + ap * dsl2, sc=sc + ap * dsc2,
            lu=lu + ad * dlu2, ll=ll + ad * dll2, lc=lc + ad * dlc2,
        )
        finite = jnp.isfinite(new["s"]) & jnp.isfinite(gap(new))
        if d:
            finite &= jnp.all(jnp.isfinite(new["z"]), axis=0)
        keep = st["done"] | ~finite
        out = {}
        for key, val in new.items():
            out[key] = jnp.where(keep, st[key], val)
        out["bad"] = st["bad"] | (~st["done"] & ~finite)
        out["iters"] = st["iters"] + (~keep).astype(jnp.int32)
        out["it"] = st["it"] + 1
        out["done"] = st["done"] | ~finite | converged(out)
        return out

    def cond(st):
        return (st["it"] < opts.max_iterations) & ~jnp.all(st["done"])

    state0["done"] = converged(state0)
    st = jax.lax.while_loop(cond, step, state0)
    return st, converged(st)


def _multipliers(setup, G, JT, pu, pl):
    """Equality multipliers ``y`` from stationarity in ``w``: ``G^T y = -d/dw sum pi g``."""
    sigma = setup["sigma"]
    n = JT.shape[0]
    c = (pl - pu) / sigma  # d g / d v for each row, summed over both sides, (p, B)
    gw = jnp.sum(JT * c[:n, None, :], axis=0) + c[n:]  # (m, B)
    qtg = jnp.sum(setup["q1"] * gw[:, None, :], axis=0)  # (6, B)
    return -_linalg.solve_upper(setup["R"], qtg, setup["rank_tol"])


def _lagrangian(data, w, pu, pl, y):
    """The data-dependent part of the Lagrangian at fixed primal and dual values.

    ``data`` holds batch-last arrays ``G, JT, lo, hi, wext, toff``; the optimal value's
    derivative with respect to the data equals this function's (envelope theorem).
    """
    G, JT, lo, hi, wext, toff = data
    n = JT.shape[0]
    sigma = _row_scales(lo, hi, n)
    v = jnp.concatenate([jnp.sum(JT * w[None], axis=1) + toff, w], axis=0)
    value = jnp.sum(pu * (hi - v) / sigma + pl * (v - lo) / sigma, axis=0)
    return value + jnp.sum(y * (jnp.sum(G * w[None], axis=1) + wext), axis=0)


# ---------------------------------------------------------------------------------------------
# Batch plumbing: broadcast, flatten, chunk, transpose to batch-last and back.


def _default_tol(dtype):
    return 1e-10 if dtype == jnp.float64 else 2e-6


def _prepare(problem: GraspProblem):
    batch, m, n = validate(problem)
    dtype = jnp.result_type(*[getattr(problem, f) for f in
                              ("grasp_matrix", "jacobian_t", "torque_lo", "torque_hi",
                               "wrench_lo", "wrench_hi", "external_wrench")])
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    dtype = jax.dtypes.canonicalize_dtype(dtype)

    def bc(x, trailing):
        return jnp.broadcast_to(jnp.asarray(x, dtype), batch + trailing)

    toff = problem.torque_offset
    arrays = (
        bc(problem.grasp_matrix, (6, m)),
        bc(problem.jacobian_t, (n, m)),
        bc(problem.torque_lo, (n,)), bc(problem.torque_hi, (n,)),
        bc(problem.wrench_lo, (m,)), bc(problem.wrench_hi, (m,)),
        bc(problem.external_wrench, (6,)),
        bc(jnp.zeros((n,), dtype) if toff is None else toff, (n,)),
    )
    return batch, m, n, dtype, arrays


def _to_chunks(x, n_chunks, chunk):
    """``(N, ...)`` -> ``(n_chunks, ..., chunk)`` (batch-last inside each chunk), padded."""
    total = n_chunks * chunk
    pad = total - x.shape[0]
    if pad:
        x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])], axis=0)
    x = x.reshape((n_chunks, chunk) + x.shape[1:])
    return jnp.moveaxis(x, 1, -1)


def _from_chunks(x, total):
    """``(n_chunks, ..., chunk)`` -> ``(total, ...)``."""
    x = jnp.moveaxis(x, -1, 1)
    x = x.reshape((-1,) + x.shape[2:])
    return x[:total]


def _sanitize(G, JT, tlo, thi, wlo, whi, wext, toff):
    """Flags invalid problems (NaN/inf, lo > hi) and replaces their data by a harmless one."""
    def finite_all(x, axes):
        return jnp.all(jnp.isfinite(x), axis=axes)
    invalid = ~(finite_all(G, (0, 1)) & finite_all(JT, (0, 1)) & finite_all(tlo, 0) & finite_all(thi, 0)
                & finite_all(wlo, 0) & finite_all(whi, 0) & finite_all(wext, 0) & finite_all(toff, 0))
    if tlo.shape[0]:
        invalid |= jnp.any(tlo > thi, axis=0)
    invalid |= jnp.any(wlo > whi, axis=0)
    m = G.shape[1]
    eye = jnp.tile(jnp.eye(6, dtype=G.dtype), (1, m // 6))[:, :, None]

    def fix(x, safe):
        return jnp.where(invalid, safe, jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0))
    G = fix(G, eye)
    JT = fix(JT, 0.0)
    tlo, thi = fix(tlo, -1.0), fix(thi, 1.0)
    wlo, whi = fix(wlo, -1.0), fix(whi, 1.0)
    return invalid, G, JT, tlo, thi, wlo, whi, fix(wext, 0.0), fix(toff, 0.0)


def _chunk_solve(opts, tol, arrays):
    """The LP on one chunk (batch-last). Returns the primal-dual solution and status."""
    invalid, G, JT, tlo, thi, wlo, whi, wext, toff = _sanitize(*arrays)
    lo = jnp.concatenate([tlo, wlo], axis=0)
    hi = jnp.concatenate([thi, whi], axis=0)
    setup = _setup(G, JT, lo, hi, wext, toff)
    st, conv = _ipm(setup, opts, tol)
    w = setup["wp"] + jnp.sum(setup["N"] * st["z"][None], axis=1)
    y = _multipliers(setup, G, JT, st["lu"], st["ll"])
    floor = jnp.finfo(w.dtype).min
    infeasible = setup["inconsistent"] & ~invalid
    status = jnp.where(conv, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(st["bad"], Status.NUMERICAL_ERROR, status)
    status = jnp.where(setup["rank_deficient"], Status.RANK_DEFICIENT, status)
    status = jnp.where(infeasible, Status.INFEASIBLE, status)
    status = jnp.where(invalid, Status.INVALID_INPUT, status).astype(jnp.int32)
    unusable = invalid | infeasible
    margin = jnp.where(unusable, floor, st["s"])
    torques = jnp.sum(JT * w[None], axis=1) + toff
    zero_p = jnp.zeros_like(st["lu"])
    pu = jnp.where(unusable, zero_p, st["lu"])
    pl = jnp.where(unusable, zero_p, st["ll"])
    y = jnp.where(unusable, 0.0, y)
    return margin, w, torques, status, st["iters"], pu, pl, y


def _run_chunked(fn, arrays, chunk_size):
    """Applies ``fn`` (batch-last chunk -> tuple of batch-last outputs) over a flat batch."""
    total = arrays[0].shape[0]
    chunk = max(1, min(int(chunk_size), total))
    n_chunks = -(-total // chunk)
    chunked = tuple(_to_chunks(a, n_chunks, chunk) for a in arrays)
    if n_chunks == 1:
        outs = fn(tuple(a[0] for a in chunked))
        outs = tuple(o[None] for o in outs)
    else:
        outs = jax.lax.map(fn, chunked)
    return tuple(_from_chunks(o, total) for o in outs)


def _to_batch_last(arrays):
    return tuple(jnp.moveaxis(a, 0, -1) for a in arrays)


def _envelope_tangent(flat_primals, flat_tangents, w, pu, pl, y):
    """``dV`` for tangents of the flat (batch-first) data, at fixed primal-dual solution."""
    def lag(G, JT, tlo, thi, wlo, whi, wext, toff):
        lo = jnp.concatenate([tlo, wlo], axis=-1)
        hi = jnp.concatenate([thi, whi], axis=-1)
        data = _to_batch_last((G, JT, lo, hi, wext, toff))
        return _lagrangian(data, *_to_batch_last((w, pu, pl, y)))
    consts = [jax.lax.stop_gradient(x) for x in (w, pu, pl, y)]
    w, pu, pl, y = consts
    _, dv = jax.jvp(lag, tuple(flat_primals), tuple(flat_tangents))
    return dv


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _solve_flat(opts: SolverOptions, G, JT, tlo, thi, wlo, whi, wext, toff):
    tol = opts.tolerance if opts.tolerance is not None else _default_tol(G.dtype)
    fn = functools.partial(_chunk_solve, opts, tol)
    margin, w, torques, status, iters, pu, pl, y = _run_chunked(
        fn, (G, JT, tlo, thi, wlo, whi, wext, toff), opts.chunk_size)
    return margin, w, torques, status, iters, pu, pl, y


def _zero_tangent(x):
    if jnp.issubdtype(x.dtype, jnp.integer):
        return np.zeros(x.shape, dtype=jax.dtypes.float0)
    return jnp.zeros_like(x)


@_solve_flat.defjvp
def _solve_flat_jvp(opts, primals, tangents):
    outs = _solve_flat(opts, *primals)
    margin, w, torques, status, iters, pu, pl, y = outs
    dmargin = _envelope_tangent(primals, tangents, w, pu, pl, y)
    tangent_out = (dmargin,) + tuple(_zero_tangent(o) for o in outs[1:])
    return outs, tangent_out


def solve_margin(problem: GraspProblem, *, certify: bool = False,
                 options: Optional[SolverOptions] = None) -> MarginSolution:
    r"""Solves a batch of grasp-margin LPs.

    For every problem of the batch, with ``r = (hi - lo) / 2`` for each limit::

        margin = max s  over (w, s)
                 s.t.   G w + w_ext = 0
                        tau_lo + s r_tau <= J^T w + tau_offset <= tau_hi - s r_tau
                        w_lo   + s r_w   <= w                  <= w_hi   - s r_w
                        s <= 1

    Args:
      problem: a :class:`GraspProblem` of any batch shape ``(...)``.
      certify: re-solve with HiGHS (exact simplex, float64) every problem whose ``|margin|``
        is below ``options.certify_tolerance`` or whose status is not ``CONVERGED``, and use
        HiGHS's answer for those (status ``CERTIFIED``), so that every verdict equals the
        exact LP's. Needs concrete (not traced) input; its replaced margins carry no gradient.
      options: :class:`SolverOptions`; ``None`` for the defaults.

    Returns:
      A :class:`MarginSolution`. ``jax.grad`` of ``margin`` with respect to the problem's
      fields gives the envelope-theorem gradient ``dL/d data`` at the optimal primal and dual
      solution (a subgradient where the optimum is not unique); ``wrenches`` and ``torques``
      carry no gradient.

    Raises:
      ValueError: called eagerly on a problem with wrong shapes, NaN or infinite values, or
        ``lo > hi`` (the message names the field). Inside ``jit`` the same input gives status
        ``INVALID_INPUT`` and finite outputs.

    Edge cases: a zero external wrench is an ordinary problem; a single grip (``k = 1``)
    determines ``w`` from the balance, so the margin is the tightest normalized slack of that
    ``w``; a rank-deficient grasp matrix gives ``RANK_DEFICIENT`` (a lower bound) or
    ``INFEASIBLE``; a limit of zero width caps the margin at ``0`` (see module docstring).
    """
    opts = options if options is not None else SolverOptions()
    batch, m, n, dtype, arrays = _prepare(problem)
    total = int(np.prod(batch)) if batch else 1
    flat = tuple(a.reshape((total,) + a.shape[len(batch):]) for a in arrays)
    if total == 0:
        z = jnp.zeros(batch, dtype)
        zi = jnp.zeros(batch, jnp.int32)
        return MarginSolution(z, z.astype(bool), jnp.zeros(batch + (m,), dtype),
                              jnp.zeros(batch + (n,), dtype), zi, zi)
    margin, w, torques, status, iters, _, _, _ = _solve_flat(opts, *flat)
    margin, w, torques, status, iters = (
        margin.reshape(batch), w.reshape(batch + (m,)), torques.reshape(batch + (n,)),
        status.reshape(batch), iters.reshape(batch))
    if certify:
        margin, w, torques, status = _certify(problem, arrays, margin, w, torques, status, opts)
    stable = (margin >= 0) & (status != Status.INVALID_INPUT) & (status != Status.INFEASIBLE)
    return MarginSolution(margin=margin, stable=stable, wrenches=w, torques=torques,
                          status=status, iterations=iters)


def _certify(problem, arrays, margin, w, torques, status, opts):
    """Replaces borderline or unconverged answers with HiGHS's exact ones (host side)."""
    from jaxstab._highs import highs_margin  # local import: the solver needs HiGHS only here

    for x in (margin, status):
        if isinstance(x, jax.core.Tracer):
            raise ValueError("certify=True needs concrete input: call solve_margin outside jit")
    m_np = np.asarray(margin)
    s_np = np.asarray(status)
    mask = (np.abs(m_np) < opts.certify_tolerance) | (s_np != Status.CONVERGED)
    if not mask.any():
        return margin, w, torques, status
    full = GraspProblem(*[np.asarray(a, np.float64) for a in arrays])
    res = highs_margin(full, mask=mask)
    hm = np.asarray(res.margin, np.float64)
    hw = np.asarray(res.wrenches, np.float64)
    ok = mask & np.isfinite(hm)
    floor = np.finfo(np.asarray(m_np).dtype).min
    infeasible = mask & (np.asarray(res.status) == 1)  # HiGHS: primal infeasible
    new_m = np.where(ok, hm, m_np)
    new_m = np.where(infeasible, floor, new_m)
    new_w = np.where(ok[..., None], hw, np.asarray(w))
    jt = np.asarray(arrays[1], np.float64)
    toff = np.asarray(arrays[7], np.float64)
    hq = np.einsum("...ij,...j->...i", jt, np.where(ok[..., None], hw, 0.0)) + toff
    new_t = np.where(ok[..., None], hq, np.asarray(torques))
    new_s = np.where(ok, Status.CERTIFIED, s_np)
    new_s = np.where(infeasible, Status.INFEASIBLE, new_s)
    dtype = margin.dtype
    return (jnp.asarray(new_m, dtype), jnp.asarray(new_w, dtype), jnp.asarray(new_t, dtype),
            jnp.asarray(new_s, jnp.int32))
