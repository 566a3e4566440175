"""The contact solver's certificate, which does not trust the iterate: the margin of exactly
balanced forces below, the weak-duality bound of a completed dual point above."""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp

from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.socp.cones import bwd, fwd, min_all
from jaxstab.solvers.socp.normalize import INF_MARGIN, add_all, safe_norm, sum0

#: the largest balance residual of a certificate point's corrected forces, relative to the
#: load, for the point to prove its margin (a lower bound). Measured in float32 on 10,000
#: problems with friction to 1.5 without this check: the returned forces' residual had a
#: median of 2e-7 of the load and a 99th percentile of 1.2e-4 (CONVERGED); two problems
#: whose forces had grown to 1e9 times the load left 24 and 90 times the load unbalanced,
#: and their margins were 0.49 and 0.73 above Clarabel's. With the check (1e-3) every margin
#: of that family that is not CONVERGED lies at most 4e-6 above Clarabel's (1e-2: 6e-4).
BALANCE_TOL = 1e-3


def certified(lo, hi, tol):
    """Whether the bounds ``lo <= margin <= hi`` pin the margin to ``tol * (1 + |lo|)``."""
    return hi - lo <= tol * (1.0 + jnp.abs(lo))


def balanced_point(mp, h, L0, x, has_soc, lp_keys, weights=None):
    """``(x', lo)``: the forces of ``x`` corrected to balance the load exactly (up to
    round-off: the least-norm correction ``A_b' (A_b A_b')^-1 (b - A x)``, ``L0`` the Cholesky
    factor of ``A_b A_b'``), with ``s`` set to the margin ``lo`` that they attain
    (:func:`primal_margin`). ``(x', lo)`` is a feasible point, so ``lo`` is a lower bound of
    the margin whatever the quality of the iterate.

    With ``weights = (wc, ww)`` (:func:`room_weights`) and ``L0`` the factor of
    ``A_b V A_b'`` (:func:`weighted_factor`), the correction is ``V A_b' (A_b V A_b')^-1 (b - A
    x)`` instead: the least correction in the metric ``V^-1``, which leaves the rows that set
    the margin (no room, weight zero) where they are."""
    r = mp.b - mp.A(x)
    d = jnp.stack(bwd(L0, fwd(L0, [r[i] for i in range(6)])))
    dx = mp.AT(d)
    if weights is not None:
        wc, ww = weights
        dx = dx._replace(n=wc * dx.n, u1=wc * dx.u1, u2=wc * dx.u2)
        if mp.grips:
            dx = dx._replace(w=ww * dx.w)
    xn = x.n + x.s[None] + dx.n
    out = x._replace(n=xn, u1=x.u1 + dx.u1, u2=x.u2 + dx.u2)
    if mp.grips:
        out = out._replace(w=x.w + dx.w)
    out = out._replace(s=jnp.zeros_like(x.s))
    lo = primal_margin(mp, h, out, has_soc, lp_keys)
    out = out._replace(n=xn - lo[None], s=lo)
    # The point proves its margin only where its forces do balance the load. Where they have
    # grown far beyond it (float32, contacts that squeeze each other as the margin nears its
    # cap), the correction cannot restore the balance in the dtype's precision: such a point
    # proves no lower bound.
    res = jnp.max(jnp.abs(mp.b - mp.A(out)), axis=0)
    balanced = res <= BALANCE_TOL * (1.0 + jnp.max(jnp.abs(mp.b), axis=0))
    return out, jnp.where(balanced, lo, INF_MARGIN)


def room_weights(mp, h, x, has_soc, lp_keys):
    """``(wc (c, B), ww (m, B) or None)``: how much room each contact and each grip variable
    of ``x`` has above the margin its forces attain (how far its tightest row is from
    setting the margin), as weights of the correction of :func:`balanced_point`. A grip
    variable's weight is its room times its row scale ``sigma`` (a row moves by ``dw /
    sigma``); with torque rows, every grip variable's room is at most theirs."""
    xn = x.n + x.s[None]
    x0 = x._replace(s=jnp.zeros_like(x.s))
    m = primal_margin(mp, h, x, has_soc, lp_keys)
    if has_soc:
        rc = xn - safe_norm(x.u1, x.u2)
    else:
        face = mp.cp * xn[None] - mp.cj * x.u1[None] - mp.sj * x.u2[None]
        rc = jnp.min(face, axis=0) / mp.cp
    if mp.fmax:
        rc = jnp.minimum(rc, mp.data.fmax_hat - xn)
    wc = jnp.maximum(rc - m[None], 0.0)
    ww = None
    if mp.grips:
        gx = mp.G(x0)
        rw = jnp.minimum(h["bu"] - gx["bu"], h["bl"] - gx["bl"])
        if mp.torques:
            rt = min_all(jnp.minimum(h["tu"] - gx["tu"], h["tl"] - gx["tl"]))
            rw = jnp.minimum(rw, rt[None])
        ww = mp.data.sig_w * jnp.maximum(rw - m[None], 0.0)
    return wc, ww


def weighted_factor(mp, weights, floor_rel, tiny):
    """The Cholesky factor (6x6 list) of ``A_b V A_b'``, ``V = diag(weights)`` of
    :func:`room_weights`."""
    wc, ww = weights
    Ac = mp.Ac
    S = [[None] * 6 for _ in range(6)]
    for r in range(6):
        for q in range(r, 6):
            acc = sum0(wc * (Ac[r][0] * Ac[q][0] + Ac[r][1] * Ac[q][1] + Ac[r][2] * Ac[q][2]))
            if mp.grips:
                acc = acc + sum0(ww * mp.data.Aw[r] * mp.data.Aw[q])
            S[r][q] = S[q][r] = acc
    smax = functools.reduce(jnp.maximum, [S[i][i] for i in range(6)])
    return _linalg.cholesky(S, floor_rel * smax + tiny)


def multipliers_of(mp, L0, lam):
    """The balance multipliers that fit the cone multipliers ``lam`` best (least squares)."""
    if mp.cone == "exact":
        t = [lam["soc"][0], lam["soc"][1], lam["soc"][2]]
    else:
        lp = lam["pyr"]
        t = [mp.cp * sum0(lp), -sum0(mp.cj * lp), -sum0(mp.sj * lp)]
    if mp.fmax:
        t[0] = t[0] - lam["fmax"]
    Ac = mp.Ac
    rhs = [sum0(Ac[r][0] * t[0] + Ac[r][1] * t[1] + Ac[r][2] * t[2]) for r in range(6)]
    if mp.grips:
        tw = -(lam["bu"] - lam["bl"]) / mp.data.sig_w
        if mp.torques:
            tw = tw - sum0(mp.data.K * (lam["tu"] - lam["tl"])[:, None, :])
        rhs = [rhs[r] + sum0(mp.data.Aw[r] * tw) for r in range(6)]
    return jnp.stack(bwd(L0, fwd(L0, rhs)))


def dual_bound(mp, y, lam):
    """An upper bound of the margin from the balance multipliers ``y`` alone, ``(B,)``.

    Weak duality: for ``(y, lam)`` with ``A' y + G' lam = e_s`` and ``lam`` in the dual cone,
    every feasible point has ``s <= b' y + h' lam``. Given ``y``, the other multipliers are
    *completed* so that the dual equations hold exactly, each as small as they may be: a
    contact's cone multiplier is ``A_i' y`` (it must lie in the cone, else -- or, with a
    ``max_normal_force`` row, that row's multiplier makes up the difference), a grip row's
    is the part of ``-sigma A_w' y`` of its sign (the torque rows keep the iterate's
    multipliers, clipped at zero), and the ``s <= 1`` row takes the rest of the ``s``
    equation (if the rest is negative, the whole dual point is scaled down instead). The bound
    is ``+inf`` where no completion exists (a contact's ``A_i' y`` outside its cone; ``y = 0``
    with zero torque multipliers proves ``s <= 1``). It holds for any ``y``: the iterate's residuals
    never enter, so the certificate does not degrade with the Newton directions.
    """
    return _dual_bound(mp, y, lam, cone_deficits(mp, y))


def cone_deficits(mp, y):
    """How far each contact's ``A_i' y`` lies outside the dual cone, ``(c, B)`` (``<= 0``:
    inside; positive: no completion without a ``max_normal_force`` row)."""
    Ac = mp.Ac
    a = [
        add_all([Ac[r][j] * y[r][None] for r in range(6)]) for j in range(3)
    ]  # A_i' y, (c, B) each
    if mp.cone == "exact":
        need = safe_norm(a[1], a[2])
    else:
        # the pyramid's dual cone: cos(pi/p) times the gauge of -(a1, a2) in the polygon of
        # the face normals, i.e. the largest projection of -(a1, a2) on the pyramid's edges
        p = mp.cj.shape[0]
        ang = [2 * math.pi * k / p for k in range(p)]
        need = functools.reduce(
            jnp.maximum, [-(math.cos(t) * a[1] + math.sin(t) * a[2]) for t in ang]
        )
    return need - a[0]


def repaired_dual_bound(mp, y, lam, y_ok, d_ok=None):
    """:func:`dual_bound` at the point nearest ``y`` on the segment from ``y_ok`` (a point
    whose completion exists, every deficit ``<= 0``) to ``y`` where every contact's deficit is
    ``<= 0`` (the deficits are convex in ``y``; ``y`` itself where it has a completion).
    ``d_ok``: the deficits of ``y_ok``, if known. Returns ``(bound, that point)``."""
    if mp.fmax:  # every y has a completion (the max_normal_force rows make up deficits)
        return dual_bound(mp, y, lam), y
    d = cone_deficits(mp, y)
    d_ok = cone_deficits(mp, y_ok) if d_ok is None else d_ok
    tiny = jnp.finfo(d.dtype).tiny
    t = jnp.where(d > 0, jnp.clip(-d_ok / jnp.maximum(d - d_ok, tiny), 0.0, 1.0), 1.0)
    t = jnp.min(t, axis=0)
    yt = y_ok + t[None] * (y - y_ok)
    return dual_bound(mp, yt, lam), yt


def _dual_bound(mp, y, lam, deficit):
    nd = mp.data
    num = sum0(nd.b * y)  # b' y + h' lam, accumulated
    used = sum0(mp.a_s * y)  # the s equation's terms other than the cap's multiplier
    if mp.fmax:
        # at least the deficit; the iterate's multiplier where larger (a loaded contact's
        # bound s <= fmax / 2 needs it: the smallest completion can be far from optimal)
        lf = jnp.maximum(deficit, jnp.maximum(lam["fmax"], 0.0))
        num = num + sum0(nd.fmax_hat * lf)
        used = used + 2.0 * sum0(lf)
        feasible = jnp.ones(y.shape[1:], bool)
    else:
        feasible = jnp.all(deficit <= 0.0, axis=0)
    if mp.grips:
        awy = sum0(nd.Aw * y[:, None, :])  # (m, B)
        if mp.torques:
            tu = jnp.maximum(lam["tu"], 0.0)
            tl = jnp.maximum(lam["tl"], 0.0)
            awy = awy + sum0(nd.K * (tu - tl)[:, None, :])
            num = num + sum0(nd.htu * tu + nd.htl * tl)
            used = used + sum0(tu + tl)
        v = -nd.sig_w * awy
        bu, bl = jnp.maximum(v, 0.0), jnp.maximum(-v, 0.0)
        num = num + sum0(nd.hbu * bu + nd.hbl * bl)
        used = used + sum0(bu + bl)
    bound = jnp.where(used > 1.0, num / jnp.maximum(used, 1.0), num + (1.0 - used))
    return jnp.where(feasible, bound, jnp.inf)


def _max_all(x):
    while x.ndim > 1:
        x = jnp.max(x, axis=0)
    return x


def primal_margin(mp, h, x, has_soc, lp_keys):
    """The largest ``s`` that the forces of ``x`` allow (an attained value of the problem).

    With the forces fixed (``x_n = xi + s`` and ``w``), every row bounds ``s``: the cone
    ``x_n - |u| >= s``, the pyramid faces, ``fmax - x_n >= s``, the grip rows and ``s <= 1``.
    """
    xn = x.n + x.s[None]
    s = jnp.ones_like(x.s)
    if has_soc:
        s = jnp.minimum(s, jnp.min(xn - safe_norm(x.u1, x.u2), axis=0))
    else:
        face = mp.cp * xn[None] - mp.cj * x.u1[None] - mp.sj * x.u2[None]
        s = jnp.minimum(s, min_all(face) / mp.cp)
    if mp.fmax:
        s = jnp.minimum(s, jnp.min(mp.data.fmax_hat - xn, axis=0))
    if mp.grips:
        x0 = x._replace(s=jnp.zeros_like(x.s))
        gx = mp.G(x0)
        for k in ("bu", "bl", "tu", "tl"):
            if k in gx:
                s = jnp.minimum(s, min_all(h[k] - gx[k]))
    return s
