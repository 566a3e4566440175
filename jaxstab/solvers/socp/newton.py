"""The contact interior point's reduced Newton system: whitening of the cone and grip blocks,
the Schur complement on the balance multipliers and its factor, and the solve."""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.socp.cones import Primal, bwd, bwd3, chol3, fwd, fwd3, soc_W
from jaxstab.solvers.socp.normalize import add_all, sum0

Array = jax.Array


class Whitening(NamedTuple):
    """The whitening of the contacts' blocks (``F' F = D^-1``, see :func:`factor`).

    Attributes:
      F, FT: ``F r`` and ``F' r`` for a contact vector ``r`` (3 arrays ``(c, B)``).
      eh: ``F`` of the ``s`` column's part in the ``max_normal_force`` rows (3 arrays), or
        ``None`` without those rows.
      a_c: that part's contribution to the ``s`` pivot ``a`` (``(B,)``, or ``0.0``).
    """

    F: Callable
    FT: Callable
    eh: Optional[list]
    a_c: object


class GripBlocks(NamedTuple):
    """The grips' whitened block (:func:`factor`, with grips).

    Attributes:
      Yw: 6 arrays ``(m, B)``: the whitened balance rows of the grip variables.
      ehw: ``(m, B)``: the whitened ``s`` column of the grip rows.
      Lw: the Cholesky factor (``m x m`` list) of the grip block with torque rows, else
        ``None``; sqw: ``(m, B)``: the square roots of the diagonal block without, else
        ``None``.
    """

    Yw: list
    ehw: Array
    Lw: Optional[list]
    sqw: Optional[Array]


class Factor(NamedTuple):
    """The factored Newton system of one iteration (:func:`factor`), read by :func:`solve`.

    Attributes:
      F, FT, eh: the contacts' whitening (:class:`Whitening`).
      Y: 6 lists of 3 arrays ``(c, B)``: the whitened balance rows ``F A_r'``.
      grip: the grips' block (:class:`GripBlocks`), or ``None`` without grips.
      LS: the factor (6x6 list of ``(B,)``) of the Schur complement ``S``.
      g, Sg: 6 arrays ``(B,)``: the coupling ``g = a_s - A_b D^-1 e`` and ``S^-1 g``.
      denom: ``(B,)``: the pivot of ``s``, ``a + g' S^-1 g``.
    """

    F: Callable
    FT: Callable
    Y: list
    eh: Optional[list]
    grip: Optional[GripBlocks]
    LS: list
    g: list
    Sg: list
    denom: Array


def schur_plain(mp, grips):
    """``A_b A_b'`` (6x6 list): the balance rows without the ``s`` column, identity weights."""
    Ac = mp.Ac
    S = [[None] * 6 for _ in range(6)]
    for r in range(6):
        for q in range(r, 6):
            acc = sum0(Ac[r][0] * Ac[q][0] + Ac[r][1] * Ac[q][1] + Ac[r][2] * Ac[q][2])
            if grips:
                acc = acc + sum0(mp.data.Aw[r] * mp.data.Aw[q])
            S[r][q] = S[q][r] = acc
    return S


def _soc_whitening(sc, df, tiny):
    """:class:`Whitening` of exact cones with the Nesterov-Todd scaling ``sc``: ``F = W``, or
    with ``max_normal_force`` rows (their ``D``: ``df``) ``F = (I - beta g g') W``."""
    if df is None:
        F = lambda r: soc_W(sc, r)
        return Whitening(F=F, FT=F, eh=None, a_c=0.0)
    g = soc_W(sc, [jnp.ones_like(sc.a), jnp.zeros_like(sc.a), jnp.zeros_like(sc.a)])
    gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
    beta = (1.0 - jax.lax.rsqrt(1.0 + df * gg)) / jnp.maximum(gg, tiny)

    def F(r):
        wr = soc_W(sc, r)
        k = beta * (g[0] * wr[0] + g[1] * wr[1] + g[2] * wr[2])
        return [wr[j] - k * g[j] for j in range(3)]

    def FT(r):
        k = beta * (g[0] * r[0] + g[1] * r[1] + g[2] * r[2])
        return soc_W(sc, [r[j] - k * g[j] for j in range(3)])

    eh = [2.0 * df * gj * (1.0 - beta * gg) for gj in g]
    return Whitening(F=F, FT=FT, eh=eh, a_c=sum0(4.0 * df / (1.0 + df * gg)))


def _pyramid_whitening(mp, dp, df, floor_rel, tiny):
    """:class:`Whitening` of pyramids (faces' ``D``: ``dp``, ``max_normal_force`` rows'
    ``df`` or ``None``): ``F = L^-1`` of each contact's 3x3 block."""
    cp, cj, sj = mp.cp, mp.cj, mp.sj
    sd = sum0(dp)
    sdc = sum0(dp * cj)
    sds = sum0(dp * sj)
    D = [
        [cp * cp * sd, -cp * sdc, -cp * sds],
        [None, sum0(dp * cj * cj), sum0(dp * cj * sj)],
        [None, None, sum0(dp * sj * sj)],
    ]
    D[1][0], D[2][0], D[2][1] = D[0][1], D[0][2], D[1][2]
    if df is not None:
        D[0][0] = D[0][0] + df
    dmax = jnp.maximum(jnp.maximum(D[0][0], D[1][1]), D[2][2])
    Lc = chol3(D, floor_rel * dmax + tiny)
    F = lambda r: fwd3(Lc, r)
    FT = lambda r: bwd3(Lc, r)
    if df is None:
        return Whitening(F=F, FT=FT, eh=None, a_c=0.0)
    eh = F([2.0 * df, jnp.zeros_like(df), jnp.zeros_like(df)])
    a_c = sum0(4.0 * df - (eh[0] * eh[0] + eh[1] * eh[1] + eh[2] * eh[2]))
    return Whitening(F=F, FT=FT, eh=eh, a_c=a_c)


def _grip_blocks(mp, Dlp, a, v, floor_rel, tiny):
    """The grips' :class:`GripBlocks`, with their terms added to the ``s`` pivot ``a`` and to
    the coupling ``v`` (6 arrays, updated in place). Returns ``(blocks, a)``."""
    nd = mp.data
    sig = nd.sig_w
    dbu, dbl = Dlp["bu"], Dlp["bl"]
    dbox = (dbu + dbl) / (sig * sig)  # (m, B)
    ew = (dbu - dbl) / sig
    Aw = nd.Aw
    m = Aw.shape[1]
    Lw = sq = None
    if nd.K is not None:
        K = nd.K
        dt = Dlp["tu"] + Dlp["tl"]
        ew = ew + sum0(K * (Dlp["tu"] - Dlp["tl"])[:, None, :])
        Kd = K * dt[:, None, :]
        Dw = [[None] * m for _ in range(m)]
        for i in range(m):
            for j in range(i, m):
                val = sum0(Kd[:, i] * K[:, j])
                if i == j:
                    val = val + dbox[i]
                Dw[i][j] = Dw[j][i] = val
        dwmax = functools.reduce(jnp.maximum, [Dw[i][i] for i in range(m)])
        Lw = _linalg.cholesky(Dw, floor_rel * dwmax + tiny)
        Yw = [jnp.stack(fwd(Lw, [Aw[r, i] for i in range(m)])) for r in range(6)]
        ehw = jnp.stack(fwd(Lw, [ew[i] for i in range(m)]))
        a = a + sum0(dbu + dbl) + sum0(dt) - sum0(ehw * ehw)
    else:
        sq = jnp.sqrt(jnp.maximum(dbox, tiny))
        Yw = [Aw[r] / sq for r in range(6)]
        ehw = ew / sq
        a = a + sum0(4.0 * dbu * dbl / jnp.maximum(dbu + dbl, tiny))  # no cancellation
    for r in range(6):
        v[r] = v[r] + sum0(Yw[r] * ehw)
    return GripBlocks(Yw=Yw, ehw=ehw, Lw=Lw, sqw=sq), a


def _schur_factor(mp, Y, grip, floor_rel, tiny, lift):
    """The factor of ``S = C' C``, ``C``'s columns the whitened balance rows (each a list of
    ``(k, B)`` arrays: the contacts' three coordinates, the grip variables); factored from
    ``C`` itself in float32 (:func:`factor` says why)."""
    if mp.b.dtype == jnp.float32:
        cols = [Y[r] + [grip.Yw[r]] if grip is not None else Y[r] for r in range(6)]
        dot = lambda u, w: add_all([sum0(a * b) for a, b in zip(u, w)])
        smax = functools.reduce(jnp.maximum, [dot(cl, cl) for cl in cols])
        return _linalg.gram_factor(cols, dot, floor_rel * smax + tiny, lift=lift)
    S = [[None] * 6 for _ in range(6)]
    for r in range(6):
        for q in range(r, 6):
            acc = sum0(Y[r][0] * Y[q][0] + Y[r][1] * Y[q][1] + Y[r][2] * Y[q][2])
            if grip is not None:
                acc = acc + sum0(grip.Yw[r] * grip.Yw[q])
            S[r][q] = S[q][r] = acc
    smax = functools.reduce(jnp.maximum, [S[i][i] for i in range(6)])
    return _linalg.cholesky(S, floor_rel * smax + tiny, lift=lift)


def factor(mp, Dlp, sc, grips, floor_rel, tiny, lift=None) -> Factor:
    """Whitened blocks and the Schur complements of the Newton system.

    The system is ``[H A'; A 0]`` with ``H = G' W^-2 G`` over ``x = (x_b, s)``. Each block of
    ``x_b`` is *whitened* by a factor ``F`` with ``F' F = D^-1``: for an exact cone
    ``F = W`` (no Cholesky of ``W^-2``, which would square its condition number), with a
    ``max_normal_force`` row ``F = (I - beta g g') W``, ``g = W e_0`` (Sherman-Morrison); for a
    pyramid and for the grips ``F = L^-1`` from a Cholesky factor. Then
    ``S = A_b D^-1 A_b' = C' C`` (6x6), ``C``'s columns the whitened rows ``Y_r = F A_r'``,
    and ``s`` is eliminated last. In float32 ``S``'s factor is computed from ``C`` by
    Gram-Schmidt (:func:`jaxstab.solvers.linalg.gram_factor`), not by a Cholesky factorization
    of ``S`` formed first: the cone scalings' spread makes ``cond(S)`` reach 1e7 near the end
    of the iterations, where a Cholesky factor of ``S`` loses every digit of the step and the
    balance residual grows by orders of magnitude in one step (1e-5 to 2e-2, 16 contacts);
    the factor of ``C`` loses ``cond(C) = sqrt(cond(S))`` (tools/contact_trace.py). Float64
    keeps the Cholesky factor of ``S``, which loses about 1e-9 there (Gram-Schmidt in float64:
    9,997 / 9,998 / 9,988 of 10,000 CONVERGED with 8 contacts, 16 contacts, friction to 1.5,
    against 9,994 / 9,997 / 9,991: noise, for more operations).

    ``Dlp``: the LP blocks' ``lam / z``; ``sc``: the exact cones' Nesterov-Todd scaling
    (:class:`~jaxstab.solvers.socp.cones.NTScaling`), ``None`` for pyramids.
    """
    Ac = mp.Ac
    df = Dlp["fmax"] if "fmax" in Dlp else None
    if sc is not None:
        wh = _soc_whitening(sc, df, tiny)
    else:
        wh = _pyramid_whitening(mp, Dlp["pyr"], df, floor_rel, tiny)
    F, eh = wh.F, wh.eh
    Y = [F(Ac[r]) for r in range(6)]
    if eh is not None:
        v = [sum0(Y[r][0] * eh[0] + Y[r][1] * eh[1] + Y[r][2] * eh[2]) for r in range(6)]
    else:
        v = [jnp.zeros_like(mp.a_s[0]) for _ in range(6)]
    a = Dlp["cap"] + wh.a_c
    grip = None
    if grips:
        grip, a = _grip_blocks(mp, Dlp, a, v, floor_rel, tiny)
    gvec = [mp.a_s[r] - v[r] for r in range(6)]
    LS = _schur_factor(mp, Y, grip, floor_rel, tiny, lift)
    Sg = bwd(LS, fwd(LS, gvec))
    denom = a + add_all([gi * si for gi, si in zip(gvec, Sg)])
    denom = jnp.maximum(denom, tiny)
    return Factor(F=F, FT=wh.FT, Y=Y, eh=eh, grip=grip, LS=LS, g=gvec, Sg=Sg, denom=denom)


def solve(mp, fac: Factor, rhs, ry, grips):
    """Solves ``[H A'; A 0] (dx, dy) = (rhs, ry)`` with the factors of :func:`factor`
    (``rhs`` and ``dx`` are :class:`~jaxstab.solvers.socp.cones.Primal`).

    With ``dx_b = D^-1 (r_b - e ds - A_b' dy)``, ``g = a_s - A_b D^-1 e`` and
    ``a = h_ss - e' D^-1 e``: ``a ds + g' dy = rho_s``, ``g ds - S dy = rho_y``.
    """
    F, FT, Y, eh = fac.F, fac.FT, fac.Y, fac.eh
    t = F([rhs.n, rhs.u1, rhs.u2])
    rho_y = [ry[r] - sum0(Y[r][0] * t[0] + Y[r][1] * t[1] + Y[r][2] * t[2]) for r in range(6)]
    rho_s = rhs.s
    if eh is not None:
        rho_s = rho_s - sum0(eh[0] * t[0] + eh[1] * t[1] + eh[2] * t[2])
    grip = fac.grip  # (present exactly with grips)
    if grip is not None:
        Yw, ehw, Lw = grip.Yw, grip.ehw, grip.Lw
        if Lw is not None:
            tw = jnp.stack(fwd(Lw, [rhs.w[i] for i in range(rhs.w.shape[0])]))
        else:
            tw = rhs.w / grip.sqw
        rho_y = [rho_y[r] - sum0(Yw[r] * tw) for r in range(6)]
        rho_s = rho_s - sum0(ehw * tw)
    LS, g, Sg, denom = fac.LS, fac.g, fac.Sg, fac.denom
    Sr = bwd(LS, fwd(LS, rho_y))
    ds = (rho_s + add_all([gi * si for gi, si in zip(g, Sr)])) / denom
    dy = [sgi * ds - sr for sr, sgi in zip(Sr, Sg)]
    wt = [t[j] - add_all([Y[r][j] * dy[r][None] for r in range(6)]) for j in range(3)]
    if eh is not None:
        wt = [wt[j] - eh[j] * ds[None] for j in range(3)]
    dxc = FT(wt)
    dw = None
    if grip is not None:
        wtw = tw - ehw * ds[None] - add_all([Yw[r] * dy[r][None] for r in range(6)])
        if Lw is not None:
            dw = jnp.stack(bwd(Lw, [wtw[i] for i in range(wtw.shape[0])]))
        else:
            dw = wtw / grip.sqw
    return Primal(n=dxc[0], s=ds, u1=dxc[1], u2=dxc[2], w=dw), jnp.stack(dy)
