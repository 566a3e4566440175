"""The grasp LP's polish: projection onto the active face, the dual certificate, the rescue at a
vertex, and the Lagrangian whose derivative is the margin's."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxstab.solvers import batching as _batching
from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.lp.setup import (
    IterationData,
    bty,
    b_times_z,
    dual_residual,
    normal_matrix,
    row_scales,
    z_norm_bound,
)


class VertexGuess(NamedTuple):
    """Where :func:`crossover_vertex` starts (batch-last): the point ``z`` (``d`` arrays ``(B,)``), its
    margin ``s`` and the multipliers ``lu, ll (p, B)``, ``lc (B,)`` that pick the active rows."""

    z: list
    s: jax.Array
    lu: jax.Array
    ll: jax.Array
    lc: jax.Array


class Multipliers(NamedTuple):
    """The LP's multipliers: ``lu, ll (p, B)`` of the upper and lower limit rows, ``lc (B,)``
    of the cap ``s <= 1``."""

    lu: jax.Array
    ll: jax.Array
    lc: jax.Array


class Polished(NamedTuple):
    """What :func:`polish_point` returns: the point ``z`` (``d`` arrays ``(B,)``), the certificate
    flag ``certified (B,)`` and the multipliers (corrected where that certified them)."""

    z: list
    certified: jax.Array
    multipliers: Multipliers


class DualCertificate(NamedTuple):
    """What :func:`_dual_certificate` returns: whether the bound certifies the point
    (``cert (B,)``), the upper bound ``bound (B,)`` and the corrected multipliers."""

    cert: jax.Array
    bound: jax.Array
    multipliers: Multipliers


class Vertex(NamedTuple):
    """What :func:`crossover_vertex` returns: the vertex ``z`` (``d`` arrays ``(B,)``), its margin ``s``,
    its KKT check ``ok`` and whether it beats the interior point (``better``), each ``(B,)``."""

    z: list
    s: jax.Array
    ok: jax.Array
    better: jax.Array


class _RescueCarry(NamedTuple):
    """The loop state of :func:`_rescue`: the points, the ``(B,)`` flags certified, certified
    by the dual bound, and tried at a vertex."""

    z: list
    certified: jax.Array
    by_bound: jax.Array
    tried: jax.Array


def polish_point(setup, st, tol, conv) -> Polished:
    """The final point's accuracy and certificate, after the interior point.

    1. :func:`_project_to_face`: the interior point is moved onto the face of the rows it
       identifies as active, where its margin is exact (to round-off) rather than within the
       gap, when that set is right (else the point stays).
    2. :func:`_dual_certificate`: the multipliers are corrected and weak duality bounds the
       optimum from above; the problem is certified when that bound is within the tolerance
       of the point's margin.
    3. :func:`_rescue`: the few problems that neither this nor the interior point's own
       certificate ``conv`` covers (a few per thousand) are gathered into a small batch and
       tried at the vertex the largest multipliers identify (:func:`crossover_vertex`, a crossover
       with a KKT check).

    Returns the point ``z`` (every candidate is an exact primal point, so the margin stays a
    lower bound), the certificate flag ``(B,)`` (``conv`` included) and the (corrected where
    certified) multipliers ``(lu, ll, lc)``.
    """
    z, s_best = _project_to_face(setup, st)
    cert, dual_bound, corrected = _dual_certificate(setup, st, s_best, tol)
    z, certified, by_bound = _rescue(setup, st, tol, z, s_best, conv | cert, dual_bound)
    keep = cert | by_bound  # the corrected multipliers gave these problems' certificate
    multipliers = Multipliers(
        *(jnp.where(keep, new, getattr(st, k)) for new, k in zip(corrected, ("lu", "ll", "lc")))
    )
    return Polished(z, certified, multipliers)


def slack_margin(setup, z):
    """``min(1, smallest normalized slack)`` of the point ``w = wp + N z``: the LP's ``s`` at
    ``z``, a value it attains exactly."""
    bz = b_times_z(setup.bcol, z) if z else jnp.zeros_like(setup.hu)
    return jnp.minimum(
        jnp.minimum(jnp.min(setup.hu - bz, axis=0), jnp.min(setup.hl + bz, axis=0)), 1.0
    )


def _project_to_face(setup, st):
    """The interior point moved onto the face of its active rows, where it is better.

    Near the optimum a row is active when its multiplier exceeds its slack (strict
    complementarity: an active row's multiplier is of order one and its slack of order
    ``mu``, an inactive row's the other way round). The least-norm step that makes every
    active row hold with equality solves the normal equations of those rows, regularized
    so that a face of dimension one or more (a dual-degenerate LP, as half of the screen's
    are) is still a well-posed system, and it is small, so the inactive rows keep their
    slack. The projected point is taken where its margin (recomputed from its ``z``, so
    exact) is larger. One ``(d+1)``-square system per problem: no sort, no gather, which a
    vertex crossover needs.

    Returns ``(z, s)``: the better point and its margin.
    """
    bcol, hu, hl = setup.bcol, setup.hu, setup.hl
    d = len(bcol)
    dtype = hu.dtype
    z0, s0 = st.z, st.s  # _ipm's finish returns the margin of its own z
    if not d:
        return z0, s0
    bz0 = b_times_z(bcol, z0)
    gu, gl, gc = hu - bz0 - s0[None], hl + bz0 - s0[None], 1.0 - s0  # the rows' slacks at the point
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    mu = jnp.where(st.lu > gu, one, zero)
    ml = jnp.where(st.ll > gl, one, zero)
    mc = jnp.where(st.lc > gc, one, zero)
    mat, diag_max = normal_matrix(bcol, mu, ml, mc)
    reg = 1e-6 * diag_max + jnp.finfo(dtype).tiny
    for a in range(d + 1):
        mat[a][a] = mat[a][a] + reg
    ru, rl = mu * gu, ml * gl
    rhs = bty(bcol, ru - rl) + [jnp.sum(ru + rl, axis=0) + mc * gc]
    dx = _linalg.cholesky_solve(_linalg.cholesky(mat, reg), rhs)
    zf = [a + b for a, b in zip(z0, dx[:d])]
    sf = slack_margin(setup, zf)
    better = jnp.isfinite(sf) & (sf > s0)
    for x in zf:
        better &= jnp.isfinite(x)
    return [jnp.where(better, a, b) for a, b in zip(zf, z0)], jnp.where(better, sf, s0)


def _dual_certificate(setup, st, s_best, tol) -> DualCertificate:
    """An upper bound of the optimum from the interior point's multipliers, corrected.

    The interior point's multipliers satisfy ``A^T lam = c`` only to ~1e-5 in float32 (its
    normal equations are ill-conditioned near the optimum). They are corrected by the
    weighted least-norm step ``lam_j <- lam_j (1 + a_j . u)`` with
    ``(A^T diag(lam) A) u = c - A^T lam`` (twice): the weights keep the inactive rows'
    multipliers small, and the matrix is well conditioned (``lam``, not ``lam / slack``). Any
    ``lam >= 0`` with ``A^T lam = c`` bounds the optimum by ``h^T lam`` (weak duality); the
    residual left after the correction enters the bound through ``|x|``.

    Returns ``(cert, dual_bound, (lu, ll, lc))``: whether the bound is within
    ``10 * tol * (1 + |s_best|)`` of ``s_best``, the bound, and the corrected multipliers.
    """
    bcol, hu, hl = setup.bcol, setup.hu, setup.hl
    d = len(bcol)
    dtype = hu.dtype
    lu, ll, lc = st.lu, st.ll, st.lc
    for _ in range(2):
        mat, diag_max = normal_matrix(bcol, lu, ll, lc)
        u = _linalg.cholesky_solve(
            _linalg.cholesky(mat, 1e-7 * diag_max + jnp.finfo(dtype).tiny),
            dual_residual(bcol, lu, ll, lc),
        )
        bu = b_times_z(bcol, u[:d]) if d else jnp.zeros_like(hu)
        lu = jnp.maximum(lu * (1.0 + bu + u[d][None]), 0.0)
        ll = jnp.maximum(ll * (1.0 - bu + u[d][None]), 0.0)
        lc = jnp.maximum(lc * (1.0 + u[d]), 0.0)
    rd2 = dual_residual(bcol, lu, ll, lc)
    rz = jnp.sqrt(functools.reduce(jnp.add, [r * r for r in rd2[:d]], jnp.zeros_like(rd2[d])))
    slop = rz * z_norm_bound(hu, hl, setup.zmax, setup.n_box, s_best) + jnp.abs(rd2[d]) * (
        1.0 + jnp.abs(s_best)
    )
    dual_bound = (jnp.sum(lu * hu + ll * hl, axis=0) + lc) + slop
    return DualCertificate(_within(dual_bound, s_best, tol), dual_bound, Multipliers(lu, ll, lc))


def _within(dual_bound, s, tol):
    """Whether the upper bound ``dual_bound`` certifies ``s`` to ``10 * tol * (1 + |s|)``."""
    return jnp.isfinite(dual_bound) & (dual_bound - s <= 10 * tol * (1.0 + jnp.abs(s)))


# A chunk's uncertified problems are tried at a vertex in a batch of this fraction of the
# chunk (at least one problem): measured, a few per thousand need it.
RESCUE_FRACTION = 32


def _rescue(setup, st, tol, z, s_best, certified, dual_bound):
    """The uncertified problems of a chunk, tried at the vertex of their largest multipliers.

    They are gathered, ``B // RESCUE_FRACTION`` at a time (in their order; one round almost
    always suffices), into a small batch where :func:`crossover_vertex` is solved; a vertex that
    passes its KKT check, or whose margin is better than ``s_best`` by more than its
    round-off, replaces the point, and the dual bound is checked again against its margin.
    Every such problem gets its round, and each one's arithmetic is its own (the batch's
    slots do not interact), so its answer does not depend on its chunk-mates. Problems whose
    balance is inconsistent (``INFEASIBLE``) are left out. Returns ``(z, certified,
    by_bound)``, the last flagging the problems certified here by the dual bound.
    """
    bcol = setup.bcol
    nb = setup.hu.shape[-1]
    size = max(1, nb // RESCUE_FRACTION)
    need = ~certified & ~setup.inconsistent

    def one_round(carry):
        z, certified, by_bound, tried = carry
        todo = need & ~tried
        slots = _batching.running_first(todo)[:size]
        take = lambda x: jnp.take(x, slots, axis=-1)
        put = lambda x, new: x.at[slots].set(new, unique_indices=True)
        sub = IterationData(
            bcol=[take(c) for c in bcol],
            hu=take(setup.hu),
            hl=take(setup.hl),
            zmax=take(setup.zmax),
            n_box=setup.n_box,
        )
        sub_st = VertexGuess(
            z=[take(x) for x in z], s=take(s_best), lu=take(st.lu), ll=take(st.ll), lc=take(st.lc)
        )
        zv, sv, ok, better = crossover_vertex(sub, sub_st, tol)
        mine = take(todo)
        use = mine & (ok | better)
        z = [put(x, jnp.where(use, a, take(x))) for x, a in zip(z, zv)]
        bound = mine & ~ok & better & _within(take(dual_bound), sv, tol)
        return _RescueCarry(
            z,
            put(certified, take(certified) | (mine & ok) | bound),
            put(by_bound, take(by_bound) | bound),
            put(tried, take(tried) | mine),
        )

    none = jnp.zeros_like(certified)
    out = jax.lax.while_loop(
        lambda carry: jnp.any(need & ~carry.tried),
        one_round,
        _RescueCarry(z, certified, none, none),
    )
    return out.z, out.certified, out.by_bound


def crossover_vertex(setup, st, tol) -> Vertex:
    """Crossover to the vertex that the interior point identifies, with a KKT check.

    The ``d + 1`` rows with the largest multipliers are taken as the active set; the vertex
    where they hold with equality is solved exactly (a ``(d+1)``-square system), and its
    multipliers from the transposed system. The vertex passes (``ok``) when it is primal
    feasible (its ``s`` equals its smallest normalized slack, to round-off) and its
    multipliers are non-negative: then it satisfies the KKT conditions and is optimal,
    whatever the accuracy the interior point reached. Returns ``(z_v, s_v, ok, better)``:
    the vertex, its margin, the check, and whether its margin beats ``st.s`` by more than
    its own round-off (both are exact primal points).
    """
    bcol, hu, hl = setup.bcol, setup.hu, setup.hl
    d = len(bcol)
    p, nb = hu.shape
    dtype = hu.dtype
    # The LP's rows [B_i, 1] (upper limits), [-B_i, 1] (lower limits), [0, 1] (the cap), as a
    # list of d + 1 columns of shape (2p + 1, B), and their right-hand sides.
    ones = jnp.ones((1, nb), dtype)
    cols = [jnp.concatenate([c, -c, jnp.zeros((1, nb), dtype)], axis=0) for c in bcol]
    cols.append(jnp.ones((2 * p + 1, nb), dtype))
    rhs = jnp.concatenate([hu, hl, ones], axis=0)  # (2p+1, B)
    lam = jnp.concatenate([st.lu, st.ll, st.lc[None]], axis=0)
    _, idx = jax.lax.top_k(lam.T, d + 1)  # (B, d+1): the rows of the largest multipliers
    idx = idx.T  # (d+1, B)
    pick = lambda x: jnp.take_along_axis(x, idx, axis=0)  # (2p+1, B) -> (d+1, B)
    act_cols = [pick(c) for c in cols]  # act[i][j] = act_cols[j][i]
    act = [[act_cols[j][i] for j in range(d + 1)] for i in range(d + 1)]
    act_t = [[act_cols[i][j] for j in range(d + 1)] for i in range(d + 1)]
    h_act = pick(rhs)
    h_rows = [h_act[i] for i in range(d + 1)]
    c = [jnp.zeros((nb,), dtype)] * d + [jnp.ones((nb,), dtype)]
    # One LU factorization (partial pivoting) per problem serves both systems. It is the
    # library's batched LU (LAPACK on a CPU) rather than an elimination written out in
    # selects: this runs on the few problems of a rescue round, where its speed does not
    # matter, and written-out (d+1)-square eliminations made up most of the solver's
    # compiled program and its compile time.
    # A zero pivot gives a non-finite x, which the checks below reject.
    a_mat = jnp.stack([jnp.stack(row, axis=-1) for row in act], axis=-2)  # (B, d+1, d+1)
    lu, piv = jax.scipy.linalg.lu_factor(a_mat)
    x_mat = jax.scipy.linalg.lu_solve((lu, piv), h_act.T[..., None])[..., 0]  # (B, d+1)
    lam_mat = jax.scipy.linalg.lu_solve((lu, piv), jnp.stack(c, axis=-1)[..., None], trans=1)
    x = [x_mat[:, i] for i in range(d + 1)]
    lam_act = [lam_mat[:, i, 0] for i in range(d + 1)]
    zv = x[:d]
    s_v = slack_margin(setup, zv)
    s_ipm = st.s
    scale = 1.0 + jnp.abs(s_v)

    def max_abs(vals):
        return functools.reduce(jnp.maximum, [jnp.abs(v) for v in vals])

    def dot(row, vec):
        return functools.reduce(jnp.add, [a * v for a, v in zip(row, vec)])

    resid_p = max_abs([dot(act[i], x) - h_rows[i] for i in range(d + 1)])
    resid_d = max_abs([dot(act_t[i], lam_act) - c[i] for i in range(d + 1)])
    all_finite = lambda vals: functools.reduce(jnp.logical_and, [jnp.isfinite(v) for v in vals])
    finite = all_finite(x) & all_finite(lam_act) & jnp.isfinite(s_v)
    # The vertex's own margin is computed in the working precision from B z: where the vertex
    # is far out (a nearly singular active set gives a huge z), cancellation leaves it only
    # accurate to round_v, and it must beat the interior point's by more than that to be
    # taken (otherwise round-off alone decides, and the answer would jump by ulps of |B z|).
    eps = jnp.finfo(dtype).eps
    bz_mag = (
        functools.reduce(jnp.add, [jnp.abs(c) * jnp.abs(za)[None] for c, za in zip(bcol, zv)])
        if d
        else jnp.zeros_like(hu)
    )
    # (a max-reduction over the leading axis is a slow kernel on XLA's CPU backend, but this
    # runs on a rescue round's few problems, and written out over the rows it compiles slowly)
    row_max = lambda x: jnp.max(x, axis=0)
    round_v = 4 * (d + 1) * eps * (row_max(jnp.maximum(jnp.abs(hu), jnp.abs(hl))) + row_max(bz_mag))
    # KKT at the vertex, with the multipliers' round-off accounted for: for any feasible point,
    # s - s_v = -sum_j lam_j slack_j, so a negative multiplier can lose at most |lam_j| times
    # the largest slack its row can have at a point with s >= s_v (upper and lower slacks of
    # one limit add up to hu + hl - 2 s; the cap's slack is 1 - s).
    reach = jnp.maximum(hu + hl - 2.0 * s_v[None], 0.0)
    reach_act = pick(jnp.concatenate([reach, reach, jnp.maximum(1.0 - s_v, 0.0)[None]], axis=0))
    loss = functools.reduce(
        jnp.add, [jnp.maximum(-lam_act[i], 0.0) * reach_act[i] for i in range(d + 1)]
    )
    ok = finite & (jnp.abs(s_v - x[d]) <= 10 * tol * scale) & (s_v >= s_ipm - tol * scale)
    ok &= (loss <= 10 * tol * scale) & (resid_p <= 10 * tol * scale)
    ok &= resid_d <= 10 * tol
    better = finite & (s_v - round_v >= s_ipm)
    return Vertex(zv, s_v, ok, better)


def equality_multipliers(setup, G, JT, pu, pl):
    """Equality multipliers ``y`` from stationarity in ``w``: ``G^T y = -d/dw sum pi g``.

    Solved through the normalized balance: ``G^T = sigma_w^{-1} G_n^T row_scale`` with
    ``G_n^T = q1 R``, so ``y = -row_scale^{-1} R^{-1} q1^T (sigma_w * d/dw ...)``.
    """
    sigma = setup.sigma
    n = JT.shape[0]
    c = (pl - pu) / sigma  # d g / d v for each row, summed over both sides, (p, B)
    gw = (jnp.sum(JT * c[:n, None, :], axis=0) + c[n:]) * sigma[n:]  # (m, B), u units
    qtg = jnp.sum(setup.q1 * gw[:, None, :], axis=0)  # (6, B)
    return -_linalg.solve_upper(setup.R, qtg, setup.rank_tol) / setup.row_scale


def lagrangian(data, w, pu, pl, y):
    """The data-dependent part of the Lagrangian at fixed primal and dual values.

    ``data`` holds batch-last arrays ``G, JT, lo, hi, wext, toff``; the optimal value's
    derivative with respect to the data equals this function's (envelope theorem).
    """
    G, JT, lo, hi, wext, toff = data
    n = JT.shape[0]
    sigma = row_scales(lo, hi, n)
    v = jnp.concatenate([jnp.sum(JT * w[None], axis=1) + toff, w], axis=0)
    value = jnp.sum(pu * (hi - v) / sigma + pl * (v - lo) / sigma, axis=0)
    return value + jnp.sum(y * (jnp.sum(G * w[None], axis=1) + wext), axis=0)
