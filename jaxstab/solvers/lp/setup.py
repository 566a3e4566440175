"""The grasp LP's setup, shared by the interior point, the polish and the smooth margin: normalized
rows, the null space of the balance, the particular solution (batch-last arrays)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxstab.solvers import linalg as _linalg

Array = jax.Array


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["bcol", "hu", "hl", "zmax"],
    meta_fields=["n_box"],
)
@dataclasses.dataclass(frozen=True)
class IterationData:
    """What an interior-point iteration of the grasp LP reads, for a batch of ``B`` problems
    (a chunk, or rows gathered from several chunks). ``d`` null-space dimensions, ``p`` limit
    rows (torques, then wrench components).

    Attributes:
      bcol: ``d`` arrays ``(p, B)``: the normalized LP rows, column by column.
      hu, hl: ``(p, B)``: the normalized slacks of the upper and lower limits at ``z = 0``.
      zmax: ``(B,)``: the largest power-of-two scale of a null-space column (the certificate's
        bound of ``|z|``).
      n_box: the number of wrench variables ``m`` (static).
    """

    bcol: list
    hu: Array
    hl: Array
    zmax: Array
    n_box: int


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "v0",
        "q1",
        "R",
        "row_scale",
        "rank_tol",
        "bcol",
        "hu",
        "hl",
        "sigma",
        "zmax",
        "rank_deficient",
        "inconsistent",
    ],
    meta_fields=["n_box"],
)
@dataclasses.dataclass(frozen=True)
class Setup:
    """The normalized LP of a chunk of ``B`` problems (:func:`setup_lp` says how it is formed).

    Attributes:
      v0: ``(p, B)``: torques and wrenches of the least-norm balanced ``wp``.
      q1: ``(m, 6, B)``, R: ``(6, 6, B)``: the QR of the normalized balance, ``G_n^T = q1 R``.
      row_scale: ``(6, B)``: the norms the balance rows were divided by.
      rank_tol: ``(B,)``: the rank tolerance of the QR.
      bcol, hu, hl, zmax: as in :class:`IterationData`.
      sigma: ``(p, B)``: the half-widths every limit row was divided by.
      rank_deficient, inconsistent: ``(B,)`` bool: ``G`` of rank < 6; a balance no wrench meets.
      n_box: the number of wrench variables ``m`` (static).
    """

    v0: Array
    q1: Array
    R: Array
    row_scale: Array
    rank_tol: Array
    bcol: list
    hu: Array
    hl: Array
    sigma: Array
    zmax: Array
    rank_deficient: Array
    inconsistent: Array
    n_box: int

    def iteration_data(self) -> IterationData:
        return IterationData(
            bcol=self.bcol, hu=self.hu, hl=self.hl, zmax=self.zmax, n_box=self.n_box
        )


class ChunkInputs(NamedTuple):
    """The cleaned data of one chunk of ``B`` grasp LPs, batch-last (``n`` torque rows, ``m``
    wrench variables): ``invalid (B,)`` bool, ``G (6, m, B)``, ``JT (n, m, B)``, ``tlo, thi (n,
    B)``, ``wlo, whi (m, B)``, ``wext (6, B)``, ``toff (n, B)``."""

    invalid: Array
    G: Array
    JT: Array
    tlo: Array
    thi: Array
    wlo: Array
    whi: Array
    wext: Array
    toff: Array


class ChunkAnswer(NamedTuple):
    """The answers of one chunk, batch-last: ``margin (B,)``, wrenches ``w (m, B)``,
    ``torques (n, B)``, ``status``, ``iterations (B,)`` int32, and the multipliers of the
    JVP rule: ``pu, pl (p, B)`` of the upper and lower limit rows, ``y (6, B)`` of the
    balance."""

    margin: Array
    w: Array
    torques: Array
    status: Array
    iterations: Array
    pu: Array
    pl: Array
    y: Array


def row_scales(lo, hi, n):
    """``sigma = max(r, delta)`` for each row; ``delta`` guards limits of zero width.

    ``lo``, ``hi``: shape ``(p, B)`` with the ``n`` torque rows first, then the wrench rows.
    """
    r = 0.5 * (hi - lo)
    mag = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    groups = []
    for sl in (slice(0, n), slice(n, None)):
        rg = r[sl]
        gmax = (
            jnp.max(rg, axis=0, keepdims=True)
            if rg.shape[0]
            else jnp.zeros((1, r.shape[1]), r.dtype)
        )
        groups.append(jnp.broadcast_to(gmax, rg.shape))
    gmax = jnp.concatenate(groups, axis=0)
    tiny = 1e3 * jnp.finfo(r.dtype).tiny
    delta = 1e-6 * jnp.maximum(mag, gmax) + tiny
    return jnp.maximum(r, delta)


def setup_lp(G, JT, lo, hi, wext, toff):
    """Normalized LP data in batch-last layout, written as unrolled loops over the small axes.

    The wrench variables are first expressed in units of their box half-widths,
    ``w = sigma_w * u``, and each row of the balance ``G w + w_ext = 0`` is divided by its norm
    in those units. Changing the units of the data (forces in kN, lengths in mm) rescales
    ``w`` and the rows of ``G`` but leaves ``u`` and the normalized balance unchanged, so the
    QR, the null-space basis and every iteration after it see the same numbers.

    Args (batch-last): ``G (6, m, B)``, ``JT (n, m, B)``, ``lo, hi (p, B)`` with ``p = n + m``,
      ``wext (6, B)``, ``toff (n, B)``.

    Returns:
      A :class:`Setup` with ``v0 (p, B)``, the torques and wrenches of the least-norm balanced ``wp``,
      such that ``v = v0 + sigma * (B z)`` are those of ``w = wp + N z`` (the balanced
      wrenches; ``N = sigma_w * U / zscale`` with ``U`` an orthonormal basis of the null
      space in ``u`` units, each column divided by the power of two ``zscale_a`` that brings
      its normalized LP column's norm into ``[1, 2)``; ``zmax (B,)`` is the largest divisor;
      ``N`` itself is never formed, ``n_box = m`` is its row count), ``q1 (m, 6, B)``,
      ``R (6, 6, B)``, ``row_scale (6, B)``, ``sigma (p, B)`` (the
      normalized balance's ``G_n^T = q1 R``, ``G_n = G sigma_w / row_scale``), the rank
      tolerance, the normalized LP rows as a list of ``d`` columns ``bcol[a] (p, B)``, the
      right-hand sides ``hu, hl (p, B)`` (normalized slacks of the upper and lower limits at
      ``z = 0``), and flags ``rank_deficient``, ``inconsistent`` of shape ``(B,)``.
    """
    n = JT.shape[0]
    m = G.shape[1]
    dtype = G.dtype
    eps = jnp.finfo(dtype).eps
    tiny = jnp.finfo(dtype).tiny
    sigma = row_scales(lo, hi, n)
    sw = sigma[n:]  # (m, B): w = sw * u
    # Rows of the balance in u units, each scaled to unit norm (a zero row stays zero).
    gu = [G[j] * sw for j in range(6)]
    rnorm = [jnp.sqrt(jnp.sum(g * g, axis=0)) for g in gu]
    row_scale = jnp.stack([jnp.where(r > tiny, r, 1.0) for r in rnorm])  # (6, B)
    gn = [g / row_scale[j][None] for j, g in enumerate(gu)]  # rows of G_n = columns of G_n^T
    en = wext / row_scale
    qr = _householder_qr(gn, tiny)
    gscale = jnp.maximum(functools.reduce(jnp.maximum, qr.rdiag), tiny)
    rank_tol = 64 * eps * m * gscale
    rank_deficient = functools.reduce(jnp.logical_or, [r <= rank_tol for r in qr.rdiag])
    eye = jnp.eye(m, dtype=dtype)

    def q_column(c):  # Q e_c
        return _q_times(qr, jnp.broadcast_to(eye[:, c : c + 1], (m, G.shape[2])))

    q1 = [q_column(c) for c in range(6)]  # (only the JVP rule's multipliers read these)
    ucols = [q_column(c) for c in range(6, m)]  # orthonormal null-space basis, u units
    Rm = jnp.stack([jnp.stack(r) for r in qr.R])  # (6, 6, B)
    coef = _linalg.solve_upper_t(Rm, -en, rank_tol)
    # the least-norm particular solution Q [coef; 0], without forming the first columns of Q
    up = _q_times(qr, jnp.concatenate([coef, jnp.zeros((m - 6,) + coef.shape[1:], dtype)], axis=0))
    wp = sw * up
    # Consistency of the normalized balance (every row has unit norm or is zero).
    resid = en + jnp.stack([jnp.sum(g * up, axis=0) for g in gn])
    escale = jnp.sqrt(jnp.sum(en * en, axis=0)) + jnp.sqrt(jnp.sum(up * up, axis=0))
    inconsistent = jnp.sqrt(jnp.sum(resid * resid, axis=0)) > 1e3 * eps * (escale + tiny)
    bcol, zscale, t0 = _lp_columns(JT, sigma, ucols, wp, toff, tiny, dtype)
    zmax = functools.reduce(jnp.maximum, zscale) if zscale else jnp.ones_like(gscale)
    v0 = jnp.concatenate([t0, wp], axis=0)  # (p, B)
    hu = (hi - v0) / sigma
    hl = (v0 - lo) / sigma
    return Setup(
        v0=v0,
        n_box=m,
        q1=jnp.stack(q1, axis=1),
        R=Rm,
        row_scale=row_scale,
        rank_tol=rank_tol,
        bcol=bcol,
        hu=hu,
        hl=hl,
        sigma=sigma,
        zmax=zmax,
        rank_deficient=rank_deficient,
        inconsistent=inconsistent,
    )


class HouseholderQR(NamedTuple):
    """The Householder QR of the six columns of ``G_n^T`` (:func:`_householder_qr`):
    ``Q = H_0 ... H_5`` with ``H_j = I - scales[j] v_j v_j'`` (``vs[j] (m, B)``), ``R`` as a
    6x6 nested list of ``(B,)`` arrays and ``rdiag`` its diagonal's magnitudes."""

    vs: list
    scales: list
    R: list
    rdiag: list


def _householder_qr(gn, tiny) -> HouseholderQR:
    """The Householder QR of the columns ``gn`` (6 arrays ``(m, B)``), column by column."""
    m = gn[0].shape[0]
    dtype = gn[0].dtype
    rows = jnp.arange(m)[:, None]
    cols = list(gn)  # overwritten by the QR
    vs, scales, rdiag = [], [], []
    R: list[list[Any]] = [[None] * 6 for _ in range(6)]
    for j in range(6):
        x = jnp.where(rows >= j, cols[j], 0.0)
        alpha = jnp.sqrt(jnp.sum(x * x, axis=0))
        sign = jnp.where(x[j] >= 0, 1.0, -1.0).astype(dtype)
        v = x.at[j].add(sign * alpha)
        vn2 = jnp.sum(v * v, axis=0)
        scale = jnp.where(vn2 > tiny, 2.0 / jnp.maximum(vn2, tiny), 0.0)
        R[j][j] = -sign * alpha
        for k in range(j + 1, 6):
            cols[k] = cols[k] - scale[None] * v * jnp.sum(v * cols[k], axis=0, keepdims=True)
            R[j][k] = cols[k][j]
        for k in range(j):
            R[j][k] = jnp.zeros_like(alpha)
        vs.append(v)
        scales.append(scale)
        rdiag.append(jnp.abs(R[j][j]))
    return HouseholderQR(vs=vs, scales=scales, R=R, rdiag=rdiag)


def _q_times(qr: HouseholderQR, x):
    """``Q x = H_0 ... H_5 x`` for ``x (m, B)``."""
    for i in reversed(range(6)):
        x = x - qr.scales[i][None] * qr.vs[i] * jnp.sum(qr.vs[i] * x, axis=0, keepdims=True)
    return x


def _lp_columns(JT, sigma, ucols, wp, toff, tiny, dtype):
    """``(bcol, zscale, t0)``: the normalized LP columns of the null-space basis ``ucols``,
    each divided by the power of two ``zscale[a]`` that brings its norm into ``[1, 2)``, and
    the torques ``t0 (n, B)`` of the particular solution ``wp``."""
    n, m = JT.shape[0], JT.shape[1]
    sw = sigma[n:]

    def jt_times(x):  # J^T x for x (m, B) -> (n, B)
        return functools.reduce(jnp.add, [JT[:, k] * x[k][None] for k in range(m)])

    # LP columns: torque rows J^T (sw U_a) / sigma_t; box rows (sw U_a) / sigma_w = U_a.
    # (the torque rows are computed into memory first, see _linalg.materialized)
    *trows, t0 = _linalg.materialized(
        [jt_times(sw * uc) / sigma[:n] for uc in ucols] + [jt_times(wp) + toff]
    )
    bcol = [jnp.concatenate([t, uc], axis=0) for t, uc in zip(trows, ucols)]
    # Scale each variable so that its column has a 2-norm in [1, 2): the normal matrix then has
    # entries of one magnitude (powers of two keep the scaling exact).
    zscale = []
    for a, c in enumerate(bcol):
        cn = jnp.sqrt(jnp.sum(c * c, axis=0))
        e = jnp.where(cn > tiny, jnp.floor(jnp.log2(jnp.where(cn > tiny, cn, 1.0))), 0.0)
        sc = jnp.exp2(e).astype(dtype)
        bcol[a] = c / sc[None]
        zscale.append(sc)
    return bcol, zscale, t0


def limit_values(setup, bz):
    """The torques and wrenches ``v = v0 + sigma * (B z)`` of the point ``w = wp + N z``
    (``bz = B z``; the rows of ``B`` are the limits' rows in normalized units), as
    ``(torques (n, B), wrenches (m, B))``. Read off the LP's own rows, so that no ``J^T w``
    product is formed again."""
    v = setup.v0 if bz is None else setup.v0 + setup.sigma * bz
    n = v.shape[0] - setup.n_box
    return v[:n], v[n:]


def z_norm_bound(hu, hl, zmax, n_box, s_low):
    """An upper bound of ``|z|_2`` at any point of the LP whose ``s >= s_low``.

    The box rows of the LP are the rows of ``U D^{-1}`` with ``U`` orthonormal and ``D`` the
    column divisors (at most ``zmax``), so ``|D^{-1} z| = |U D^{-1} z|``, and every box row
    keeps ``(B z)_i`` within ``[-(hl_i - s), hu_i - s]``. This bounds the optimum's ``|z|``
    once a feasible ``s_low`` is known, which turns an inexact dual (``A^T lam = c`` up to a
    residual ``r``) into a rigorous bound: ``optimum <= h^T lam + |r_z| |z*| + ...``.
    """
    hu, hl = hu[-n_box:], hl[-n_box:]
    reach = jnp.maximum(jnp.maximum(hu, hl) - s_low[None], 0.0)
    return zmax * jnp.sqrt(jnp.sum(reach * reach, axis=0))


def normal_matrix(bcol, w_up, w_lo, w_cap):
    """``A^T diag(w) A`` for the LP rows ``[B_i, 1]`` (upper), ``[-B_i, 1]`` (lower) and
    ``[0, 1]`` (the cap), as nested lists of ``(B,)`` arrays, with its largest diagonal entry."""
    d = len(bcol)
    wsum, wdif = w_up + w_lo, w_up - w_lo
    mat = [[None] * (d + 1) for _ in range(d + 1)]
    for a in range(d):
        wa = bcol[a] * wsum
        for b in range(a, d):
            mat[a][b] = mat[b][a] = jnp.sum(wa * bcol[b], axis=0)
        mat[a][d] = mat[d][a] = jnp.sum(bcol[a] * wdif, axis=0)
    mat[d][d] = jnp.sum(wsum, axis=0) + w_cap
    return mat, functools.reduce(jnp.maximum, [mat[i][i] for i in range(d + 1)])


def row_sum(x):
    """``jnp.sum(x, axis=0)`` for a few rows, written out as elementwise additions.

    Used for the interior point's predicted gap, a sum of a product of eight ``(p, B)``
    operands: as a reduction, XLA's CPU backend ran it as a library kernel that took a
    fifth of the iteration's kernel time in a profile; written out it is one loop (the whole
    solve 2-3% faster). The sums of two or three operands (the normal matrix, ``B^T y``)
    are faster as reductions (measured: 20-45% slower written out)."""
    return functools.reduce(jnp.add, [x[i] for i in range(x.shape[0])])


def b_times_z(bcol, z):
    """``B z`` for the column list ``bcol`` (each ``(p, B)``) and ``z`` a list of ``(B,)``."""
    if not bcol:
        return None
    return functools.reduce(jnp.add, [c * zi[None] for c, zi in zip(bcol, z)])


def bty(bcol, y):
    """``B^T y`` as a list of ``(B,)`` arrays, for ``y (p, B)``."""
    return [jnp.sum(c * y, axis=0) for c in bcol]


def dual_residual(bcol, lu, ll, lc):
    """``c - A^T lam`` of the LP, as ``d`` components for ``z`` then the one for ``s``."""
    return [-g for g in bty(bcol, lu - ll)] + [1.0 - jnp.sum(lu + ll, axis=0) - lc]
