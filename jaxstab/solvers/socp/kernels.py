"""One interior-point iteration of the contact problem: the reduced Newton system, its
factorization and solve, the step, and the certificate's candidate points."""

from __future__ import annotations

import functools
from typing import NamedTuple
import math

import jax
import jax.numpy as jnp

from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.socp.certificate import (
    balanced_point,
    certified,
    cone_deficits,
    multipliers_of,
    repaired_dual_bound,
    room_weights,
    weighted_factor,
)
from jaxstab.solvers.socp.cones import (
    _bwd,
    _bwd3,
    _chol3,
    _fwd,
    _fwd3,
    _jordan,
    _jordan_div,
    _lp_max_step,
    _Maps,
    _nt,
    _soc_max_step,
    _soc_scaled_step,
    _soc_W,
    _sum_all,
)
from jaxstab.solvers.socp.normalize import _add, _sum0

# Iterations without progress of the certificate after which a problem stops.
STALE_ITERATIONS = 8

# In float32 a step keeps every cone's point at least this many units of round-off inside the
# cone: ``x_0 - |x_bar| >= INTERIOR_ULPS * eps * x_0``. A point closer to the boundary has
# lost its distance to it to round-off (``x_0 - |x_bar|`` is computed with an error of about
# ``eps * x_0``), its Nesterov-Todd scaling is meaningless and can overflow (a scaling entry
# of 2e10, whose fourth power is beyond float32, in the 16-contact problems). Measured on
# 10,000 problems with 16 contacts and with friction to 1.5 (tools/contact_statuses.py):
# 10 ulps left 0 and 3 NUMERICAL_ERROR, 30 left 0 and 1, 100 left 1 and 2 with 12 fewer
# CONVERGED with friction to 1.5, 1000 stopped 5-11% short of the tolerance.
INTERIOR_ULPS = 30.0


Array = jax.Array


class State(NamedTuple):
    """The contact interior point's state for a batch of ``B`` problems (batch-last). The
    primal ``x``, slacks ``z`` and multipliers ``lam`` are dicts whose keys are the problem's
    blocks (contact forces, grip wrenches, torque rows, ``max_normal_force`` rows, cones).

    Attributes:
      x, z, lam: the iterate (dicts of arrays ``(..., B)``); y: ``(6, B)`` balance multipliers.
      done, bad: ``(B,)`` bool: stopped; a non-finite step was refused. iters, stale:
        ``(B,)`` int32: iterations, and iterations in a row without progress of the
        certificate near the end.
      inconsistent: ``(B,)`` bool: no forces balance the load. L0: the Cholesky factor (6x6
        list of ``(B,)``) of ``A_b A_b'`` that balances forces exactly.
      lo, hi: ``(B,)``: the certificate's best lower bound (attained by ``best_x``) and upper
        bound (proved by the dual point ``y_hi``, ``(6, B)``); conv: ``(B,)`` bool: they meet
        within the tolerance.
    """

    x: dict
    y: Array
    z: dict
    lam: dict
    done: Array
    bad: Array
    iters: Array
    inconsistent: Array
    L0: list
    stale: Array
    lo: Array
    hi: Array
    y_hi: Array
    best_x: dict
    conv: Array
    lift: Array


def _precision_settings(dtype):
    """``(step_fraction, near_gap, refinements)`` of the iteration in ``dtype``.

    Near the end the Newton directions lose accuracy as the cone scalings grow
    ill-conditioned, from a relative duality gap of about the square root of the dtype's
    epsilon on (2e-4 in float32, 1e-8 in float64). Once the gap is below ``near_gap`` (100
    times that), each step goes ``step_fraction`` = 0.8 of the way to the cones' boundaries
    (0.99 before), which keeps the iterates centred enough for the last digits. One round of
    iterative refinement per Newton solve (a second one certifies 0.2% more float32 problems
    for about 10% more time). Measured on the 10,000 problems of ``benchmarks/contacts.py``
    (benchmarks/RESULTS.md, Contacts).
    """
    near_gap = 100.0 * math.sqrt(float(jnp.finfo(dtype).eps))
    return 0.8, near_gap, 1


def _tree_where(cond, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(_linalg.lead(cond, u), u, v), a, b)


def _config(mp, h):
    """Static settings of the iteration for the maps ``mp`` and their ``h``."""
    dtype = mp.b.dtype
    B = mp.b.shape[1]
    c = mp.Ac[0][0].shape[0]
    tiny = jnp.finfo(dtype).tiny * 1e6
    floor_rel = 1e-13 if dtype == jnp.float64 else 1e-7
    lp_keys = [k for k in h if k != "soc"]
    has_soc = "soc" in h
    nu = (c if has_soc else 0) + sum(int(h[k].size // B) for k in lp_keys)  # degree of the cone
    return dtype, tiny, floor_rel, lp_keys, has_soc, nu


def _kernels(nd, cone, sides, max_iterations, tol, refine=None):
    """The iteration's functions on the batch ``nd`` (a chunk or a gathered part of one):
    ``(residuals, step)``."""
    mp = _Maps(nd, cone, sides)
    b = nd["b"]
    B = b.shape[1]
    h = mp.h()
    dtype, tiny, floor_rel, lp_keys, has_soc, nu = _config(mp, h)
    grips = mp.grips
    barrier = jax.lax.optimization_barrier
    cvec_s = -1.0
    frac_near, near_gap, default_refine = _precision_settings(dtype)
    refine = default_refine if refine is None else refine

    def residuals(x, y, z, lam):
        rx = jax.tree_util.tree_map(jnp.add, mp.AT(y), mp.GT(lam))
        rx["s"] = rx["s"] + cvec_s
        ry = mp.A(x) - b
        gx = mp.G(x)
        rz = jax.tree_util.tree_map(lambda g, zz, hh: g + zz - hh, gx, z, h)
        return rx, ry, rz

    def gap_of(z, lam):
        g = jnp.zeros((B,), dtype)
        for k in lp_keys:
            g = g + _sum_all(z[k] * lam[k])
        if has_soc:
            g = g + _sum0(
                z["soc"][0] * lam["soc"][0]
                + z["soc"][1] * lam["soc"][1]
                + z["soc"][2] * lam["soc"][2]
            )
        return g

    def step(st):
        x, y, z, lam = st.x, st.y, st.z, st.lam
        rx, ry, rz = residuals(x, y, z, lam)
        # scalings
        Dlp = {k: lam[k] / z[k] for k in lp_keys}
        Wlp = {k: jnp.sqrt(z[k] / lam[k]) for k in lp_keys}
        vlp = {k: jnp.sqrt(z[k] * lam[k]) for k in lp_keys}
        if has_soc:
            sc = _nt(z["soc"], lam["soc"], tiny)
            vsoc = _soc_W(sc, lam["soc"])
        else:
            sc = vsoc = None
        fac = _factor(mp, Dlp, sc, grips, floor_rel, tiny, st.lift)

        def wmul(vals):  # W x per group
            out = {k: Wlp[k] * vals[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _soc_W(sc, vals["soc"])
            return out

        def winvmul(vals):
            out = {k: vals[k] / Wlp[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _soc_W(sc, vals["soc"], inverse=True)
            return out

        def minv2(vals):  # W^-2 x
            out = {k: Dlp[k] * vals[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _soc_W(sc, _soc_W(sc, vals["soc"], inverse=True), inverse=True)
            return out

        def vdiv(rc):
            out = {k: rc[k] / vlp[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _jordan_div(vsoc, rc["soc"], tiny)
            return out

        def newton(rc):
            wvr = wmul(vdiv(rc))
            q = jax.tree_util.tree_map(jnp.add, rz, wvr)
            gtq = mp.GT(minv2(q))
            rhs = jax.tree_util.tree_map(lambda a, g: -a - g, rx, gtq)
            dx, dy = _solve(mp, fac, rhs, -ry, grips)
            for _ in range(refine):  # iterative refinement on the reduced KKT system
                hdx = jax.tree_util.tree_map(jnp.add, mp.GT(minv2(mp.G(dx))), mp.AT(dy))
                r1 = jax.tree_util.tree_map(jnp.subtract, rhs, hdx)
                r2 = -ry - mp.A(dx)
                ddx, ddy = _solve(mp, fac, r1, r2, grips)
                dx = jax.tree_util.tree_map(jnp.add, dx, ddx)
                dy = dy + ddy
            gdx = mp.G(dx)
            dl = minv2(jax.tree_util.tree_map(jnp.add, gdx, q))
            dz = jax.tree_util.tree_map(lambda r, g: -r - g, rz, gdx)
            return dx, dy, dz, dl

        def max_step(v, dv, primal):
            a = jnp.full((B,), jnp.inf, dtype)
            for k in lp_keys:
                a = jnp.minimum(a, _lp_max_step(v[k], dv[k]))
            if has_soc:  # in the scaled space, where the point is v (well centered)
                d = _soc_W(sc, dv["soc"], inverse=True) if primal else _soc_W(sc, dv["soc"])
                a = jnp.minimum(a, jnp.min(_soc_scaled_step(vsoc, d, tiny), axis=0))
                if dtype == jnp.float32:
                    # and in the unscaled one: with an ill-conditioned scaling in float32 the
                    # scaled step can overshoot the boundary of the cone itself (in float64
                    # this only shortens steps: 0.2% fewer CONVERGED with friction to 1.5),
                    # here the cone narrowed by INTERIOR_ULPS units of round-off
                    shrink = 1.0 - INTERIOR_ULPS * float(jnp.finfo(dtype).eps)
                    vs = [shrink * v["soc"][0], v["soc"][1], v["soc"][2]]
                    ds_ = [shrink * dv["soc"][0], dv["soc"][1], dv["soc"][2]]
                    a = jnp.minimum(a, jnp.min(_soc_max_step(vs, ds_, tiny), axis=0))
            return a

        def vv(a, bb):
            out = {k: a[k] * bb[k] for k in lp_keys}
            if has_soc:
                out["soc"] = _jordan(a["soc"], bb["soc"])
            return out

        g = gap_of(z, lam)
        mu = g / nu
        vlist = dict(vlp)
        if has_soc:
            vlist["soc"] = vsoc
        vsq = vv(vlist, vlist)
        rc_aff = jax.tree_util.tree_map(jnp.negative, vsq)
        dx_a, dy_a, dz_a, dl_a = newton(rc_aff)
        aa = jnp.minimum(1.0, jnp.minimum(max_step(z, dz_a, True), max_step(lam, dl_a, False)))
        step_by = lambda t: lambda u, du: u + _linalg.lead(t, u) * du
        z_a = jax.tree_util.tree_map(step_by(aa), z, dz_a)
        l_a = jax.tree_util.tree_map(step_by(aa), lam, dl_a)
        sigma = barrier(jnp.clip(gap_of(z_a, l_a) / jnp.maximum(g, tiny), 0.0, 1.0) ** 3)
        cross = vv(winvmul(dz_a), wmul(dl_a))
        smu = sigma * mu
        rc = {k: -vsq[k] - cross[k] + _linalg.lead(smu, vsq[k]) for k in lp_keys}
        if has_soc:
            rc["soc"] = [
                -vsq["soc"][0] - cross["soc"][0] + smu[None],
                -vsq["soc"][1] - cross["soc"][1],
                -vsq["soc"][2] - cross["soc"][2],
            ]
        dx, dy, dz, dl = newton(rc)
        near = g <= near_gap * (1.0 + jnp.abs(x["s"]))
        frac = jnp.where(near, frac_near, 0.99)
        alpha = jnp.minimum(
            1.0, frac * jnp.minimum(max_step(z, dz, True), max_step(lam, dl, False))
        )
        alpha = barrier(alpha)
        new = dict(
            x=jax.tree_util.tree_map(step_by(alpha), x, dx),
            y=y + alpha[None] * dy,
            z=jax.tree_util.tree_map(step_by(alpha), z, dz),
            lam=jax.tree_util.tree_map(step_by(alpha), lam, dl),
        )
        finite = jnp.isfinite(new["x"]["s"]) & jnp.isfinite(gap_of(new["z"], new["lam"]))
        finite &= jnp.all(jnp.isfinite(new["y"]), axis=0)
        stopped = st.done
        keep = stopped | ~finite
        moved = _tree_where(keep, {k: getattr(st, k) for k in new}, new)
        # a non-finite step is retried once with the Schur complement's lost pivots lifted
        # (:func:`_factor`); a second one stops the problem
        retry = ~stopped & ~finite & (st.lift == 0)
        bad = st.bad | (~stopped & ~finite & ~retry)
        lift = jnp.maximum(st.lift, retry.astype(dtype))
        iters = st.iters + (~stopped & (finite | retry)).astype(jnp.int32)

        # the certificate at the new iterate (problems that stopped keep theirs)
        def candidates(_):
            # points for every live problem: for the lower
            # bound the new iterate and the full Newton steps of the predictor and the
            # corrector (any forces attain their margin); for the upper bound (any y gives
            # one) the new multipliers, those that fit its cone multipliers best, and the
            # full steps, each pulled back where it has no completion towards the dual point
            # that proved the bound so far (:func:`repaired_dual_bound`; no pull without one)
            # each corrected twice: least-norm, and weighted by the room of each contact and
            # grip variable (:func:`room_weights`), which keeps the rows that set the margin
            wts = room_weights(mp, h, moved["x"], has_soc, lp_keys)
            Lw = weighted_factor(mp, wts, floor_rel, tiny)
            xb_, lo_ = balanced_point(mp, h, st.L0, moved["x"], has_soc, lp_keys)
            for xc, L, wv in (
                (moved["x"], Lw, wts),
                (jax.tree_util.tree_map(jnp.add, x, dx_a), st.L0, None),
                (jax.tree_util.tree_map(jnp.add, x, dx_a), Lw, wts),
                (jax.tree_util.tree_map(jnp.add, x, dx), st.L0, None),
                (jax.tree_util.tree_map(jnp.add, x, dx), Lw, wts),
            ):
                xc_b, lo_c = balanced_point(mp, h, L, xc, has_soc, lp_keys, wv)
                better = lo_c > lo_
                xb_ = _tree_where(better, xc_b, xb_)
                lo_ = jnp.where(better, lo_c, lo_)
            cands = [moved["y"], multipliers_of(mp, st.L0, moved["lam"]), y + dy_a, y + dy]
            hi_, y_hi_ = jnp.full((B,), jnp.inf, dtype), st.y_hi
            d_ok = cone_deficits(mp, st.y_hi)
            for yc in cands:
                u, yu = repaired_dual_bound(mp, yc, moved["lam"], st.y_hi, d_ok)
                better = u < hi_
                hi_ = jnp.where(better, u, hi_)
                y_hi_ = jnp.where(better[None], yu, y_hi_)
            return xb_, lo_, hi_, y_hi_

        near = ~keep & (g <= near_gap * (1.0 + jnp.abs(x["s"])))
        xb, lo, hi, y_hi = candidates(None)
        # every live problem takes them (each bound holds at any point; far from the end they
        # seldom improve, but a problem whose iterates drift before the gap is small keeps
        # what they proved: 0.1% more float64 problems certified); stalling is counted near
        # the end only
        xb = _tree_where(~keep, xb, st.best_x)
        lo = jnp.where(~keep, lo, st.lo)
        hi = jnp.where(~keep, hi, jnp.inf)
        y_hi = jnp.where(~keep, y_hi, st.y_hi)
        hi = jnp.where(keep, jnp.inf, hi)
        live = ~keep
        up = live & (lo > st.lo)
        down = live & (hi < st.hi)
        best_x = _tree_where(up, xb, st.best_x)
        new_lo = jnp.where(up, lo, st.lo)
        new_hi = jnp.where(down, hi, st.hi)
        new_y_hi = jnp.where(down, y_hi, st.y_hi)
        conv = certified(new_lo, new_hi, tol) & ~st.inconsistent
        # no progress of the certificate for a while: the iterates have lost their accuracy
        gain = (st.hi - st.lo) - (new_hi - new_lo)
        progress = gain > 0.1 * tol * (1.0 + jnp.abs(new_lo))
        # (counted only where the certificate's points are tried: near the end)
        stale_count = jnp.where(progress | keep | ~near, 0, st.stale + 1)
        stale = stale_count >= STALE_ITERATIONS
        stall = (alpha < 1e-3) & (
            gap_of(moved["z"], moved["lam"]) <= 1e3 * tol * (1.0 + jnp.abs(moved["x"]["s"]))
        )
        done = st.done | (~finite & ~retry) | conv | stall | stale | (iters >= max_iterations)
        return State(
            x=moved["x"],
            y=moved["y"],
            z=moved["z"],
            lam=moved["lam"],
            done=done,
            bad=bad,
            iters=iters,
            inconsistent=st.inconsistent,
            L0=st.L0,
            stale=stale_count,
            lo=new_lo,
            hi=new_hi,
            y_hi=new_y_hi,
            best_x=best_x,
            conv=conv,
            lift=lift,
        )

    return residuals, step


def _schur_plain(mp, grips):
    """``A_b A_b'`` (6x6 list): the balance rows without the ``s`` column, identity weights."""
    Ac = mp.Ac
    S = [[None] * 6 for _ in range(6)]
    for r in range(6):
        for q in range(r, 6):
            acc = _sum0(Ac[r][0] * Ac[q][0] + Ac[r][1] * Ac[q][1] + Ac[r][2] * Ac[q][2])
            if grips:
                acc = acc + _sum0(mp.nd["Aw"][r] * mp.nd["Aw"][q])
            S[r][q] = S[q][r] = acc
    return S


def _factor(mp, Dlp, sc, grips, floor_rel, tiny, lift=None):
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
    """
    nd = mp.nd
    Ac = mp.Ac
    fac = {}
    has_f = "fmax" in Dlp
    df = Dlp["fmax"] if has_f else None
    if sc is not None:
        if has_f:
            g = _soc_W(
                sc, [jnp.ones_like(sc["a"]), jnp.zeros_like(sc["a"]), jnp.zeros_like(sc["a"])]
            )
            gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
            beta = (1.0 - jax.lax.rsqrt(1.0 + df * gg)) / jnp.maximum(gg, tiny)

            def F(r):
                wr = _soc_W(sc, r)
                k = beta * (g[0] * wr[0] + g[1] * wr[1] + g[2] * wr[2])
                return [wr[j] - k * g[j] for j in range(3)]

            def FT(r):
                k = beta * (g[0] * r[0] + g[1] * r[1] + g[2] * r[2])
                return _soc_W(sc, [r[j] - k * g[j] for j in range(3)])

            eh = [2.0 * df * gj * (1.0 - beta * gg) for gj in g]
            a_c = _sum0(4.0 * df / (1.0 + df * gg))
        else:
            F = lambda r: _soc_W(sc, r)
            FT = F
            eh = None
            a_c = 0.0
    else:
        dp = Dlp["pyr"]
        cp, cj, sj = mp.cp, mp.cj, mp.sj
        sd = _sum0(dp)
        sdc = _sum0(dp * cj)
        sds = _sum0(dp * sj)
        D = [
            [cp * cp * sd, -cp * sdc, -cp * sds],
            [None, _sum0(dp * cj * cj), _sum0(dp * cj * sj)],
            [None, None, _sum0(dp * sj * sj)],
        ]
        D[1][0], D[2][0], D[2][1] = D[0][1], D[0][2], D[1][2]
        if has_f:
            D[0][0] = D[0][0] + df
        dmax = jnp.maximum(jnp.maximum(D[0][0], D[1][1]), D[2][2])
        Lc = _chol3(D, floor_rel * dmax + tiny)
        F = lambda r: _fwd3(Lc, r)
        FT = lambda r: _bwd3(Lc, r)
        if has_f:
            eh = F([2.0 * df, jnp.zeros_like(df), jnp.zeros_like(df)])
            a_c = _sum0(4.0 * df - (eh[0] * eh[0] + eh[1] * eh[1] + eh[2] * eh[2]))
        else:
            eh = None
            a_c = 0.0
    Y = [F(Ac[r]) for r in range(6)]
    if eh is not None:
        v = [_sum0(Y[r][0] * eh[0] + Y[r][1] * eh[1] + Y[r][2] * eh[2]) for r in range(6)]
    else:
        v = [jnp.zeros_like(mp.a_s[0]) for _ in range(6)]
    a = Dlp["cap"] + a_c
    fac.update(F=F, FT=FT, Y=Y, eh=eh)
    if grips:
        sig = nd["sig_w"]
        dbu, dbl = Dlp["bu"], Dlp["bl"]
        dbox = (dbu + dbl) / (sig * sig)  # (m, B)
        ew = (dbu - dbl) / sig
        Aw = nd["Aw"]
        m = Aw.shape[1]
        if "K" in nd:
            K = nd["K"]
            dt = Dlp["tu"] + Dlp["tl"]
            ew = ew + _sum0(K * (Dlp["tu"] - Dlp["tl"])[:, None, :])
            Kd = K * dt[:, None, :]
            Dw = [[None] * m for _ in range(m)]
            for i in range(m):
                for j in range(i, m):
                    val = _sum0(Kd[:, i] * K[:, j])
                    if i == j:
                        val = val + dbox[i]
                    Dw[i][j] = Dw[j][i] = val
            dwmax = functools.reduce(jnp.maximum, [Dw[i][i] for i in range(m)])
            Lw = _linalg.cholesky(Dw, floor_rel * dwmax + tiny)
            Yw = [jnp.stack(_fwd(Lw, [Aw[r, i] for i in range(m)])) for r in range(6)]
            ehw = jnp.stack(_fwd(Lw, [ew[i] for i in range(m)]))
            a = a + _sum0(dbu + dbl) + _sum0(dt) - _sum0(ehw * ehw)
            fac["Lw"] = Lw
        else:
            sq = jnp.sqrt(jnp.maximum(dbox, tiny))
            Yw = [Aw[r] / sq for r in range(6)]
            ehw = ew / sq
            a = a + _sum0(4.0 * dbu * dbl / jnp.maximum(dbu + dbl, tiny))  # no cancellation
            fac["sqw"] = sq
        for r in range(6):
            v[r] = v[r] + _sum0(Yw[r] * ehw)
        fac.update(Yw=Yw, ehw=ehw)
    gvec = [mp.a_s[r] - v[r] for r in range(6)]
    # S = C' C, C's columns the whitened balance rows (each a list of (k, B) arrays: the
    # contacts' three coordinates, the grip variables); factored from C itself in float32
    if mp.b.dtype == jnp.float32:
        cols = [Y[r] + [Yw[r]] if grips else Y[r] for r in range(6)]
        dot = lambda u, w: _add([_sum0(a * b) for a, b in zip(u, w)])
        smax = functools.reduce(jnp.maximum, [dot(cl, cl) for cl in cols])
        LS = _linalg.gram_factor(cols, dot, floor_rel * smax + tiny, lift=lift)
    else:
        S = [[None] * 6 for _ in range(6)]
        for r in range(6):
            for q in range(r, 6):
                acc = _sum0(Y[r][0] * Y[q][0] + Y[r][1] * Y[q][1] + Y[r][2] * Y[q][2])
                if grips:
                    acc = acc + _sum0(Yw[r] * Yw[q])
                S[r][q] = S[q][r] = acc
        smax = functools.reduce(jnp.maximum, [S[i][i] for i in range(6)])
        LS = _linalg.cholesky(S, floor_rel * smax + tiny, lift=lift)
    Sg = _bwd(LS, _fwd(LS, gvec))
    denom = a + _add([gi * si for gi, si in zip(gvec, Sg)])
    denom = jnp.maximum(denom, tiny)
    fac.update(LS=LS, g=gvec, Sg=Sg, denom=denom)
    return fac


def _solve(mp, fac, rhs, ry, grips):
    """Solves ``[H A'; A 0] (dx, dy) = (rhs, ry)`` with the factors of :func:`_factor`.

    With ``dx_b = D^-1 (r_b - e ds - A_b' dy)``, ``g = a_s - A_b D^-1 e`` and
    ``a = h_ss - e' D^-1 e``: ``a ds + g' dy = rho_s``, ``g ds - S dy = rho_y``.
    """
    F, FT, Y, eh = fac["F"], fac["FT"], fac["Y"], fac["eh"]
    t = F([rhs["n"], rhs["u1"], rhs["u2"]])
    rho_y = [ry[r] - _sum0(Y[r][0] * t[0] + Y[r][1] * t[1] + Y[r][2] * t[2]) for r in range(6)]
    rho_s = rhs["s"]
    if eh is not None:
        rho_s = rho_s - _sum0(eh[0] * t[0] + eh[1] * t[1] + eh[2] * t[2])
    if grips:
        Yw, ehw = fac["Yw"], fac["ehw"]
        if "Lw" in fac:
            tw = jnp.stack(_fwd(fac["Lw"], [rhs["w"][i] for i in range(rhs["w"].shape[0])]))
        else:
            tw = rhs["w"] / fac["sqw"]
        rho_y = [rho_y[r] - _sum0(Yw[r] * tw) for r in range(6)]
        rho_s = rho_s - _sum0(ehw * tw)
    LS, g, Sg, denom = fac["LS"], fac["g"], fac["Sg"], fac["denom"]
    Sr = _bwd(LS, _fwd(LS, rho_y))
    ds = (rho_s + _add([gi * si for gi, si in zip(g, Sr)])) / denom
    dy = [sgi * ds - sr for sr, sgi in zip(Sr, Sg)]
    wt = [t[j] - _add([Y[r][j] * dy[r][None] for r in range(6)]) for j in range(3)]
    if eh is not None:
        wt = [wt[j] - eh[j] * ds[None] for j in range(3)]
    dxc = FT(wt)
    dx = dict(n=dxc[0], u1=dxc[1], u2=dxc[2], s=ds)
    if grips:
        wtw = tw - ehw * ds[None] - _add([Yw[r] * dy[r][None] for r in range(6)])
        if "Lw" in fac:
            dx["w"] = jnp.stack(_bwd(fac["Lw"], [wtw[i] for i in range(wtw.shape[0])]))
        else:
            dx["w"] = wtw / fac["sqw"]
    return dx, jnp.stack(dy)


def lagrangian(nd, cone, sides, x, y, lam):
    """``y'(A x - b) + lam'(G x - h)``: the data-dependent part of the Lagrangian (batch-last).

    The margin's derivative with respect to the data is minus this function's (envelope
    theorem for ``min -s``), evaluated at the fixed optimal primal-dual point.
    """
    mp = _Maps(nd, cone, sides)
    val = _sum0(y * (mp.A(x) - mp.b))
    gx = mp.G(x)
    h = mp.h()
    for k in gx:
        if k == "soc":
            val = val + _sum0(_add([l * (g - hh) for l, g, hh in zip(lam[k], gx[k], h[k])]))
        else:
            val = val + _sum_all(lam[k] * (gx[k] - h[k]))
    return val
