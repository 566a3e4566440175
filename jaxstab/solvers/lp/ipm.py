"""The grasp LP's interior-point iterations (Mehrotra predictor-corrector, batch-last)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxstab.solvers import batching as _batching
from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.lp.setup import (
    _bty,
    _bz,
    _dual_residual,
    _normal_matrix,
    _row_sum,
    _z_norm_bound,
)
from jaxstab.solvers.options import SolverOptions


Array = jax.Array


class State(NamedTuple):
    """The interior point's state for a batch of ``B`` problems (batch-last): ``d`` null-space
    coordinates, ``p`` limit rows.

    Attributes:
      z: ``d`` arrays ``(B,)``: the null-space coordinates of the wrenches.
      s: ``(B,)``: the margin variable.
      su, sl: ``(p, B)``: the slacks of the upper and lower limit rows; sc: ``(B,)``: of ``s <= 1``.
      lu, ll: ``(p, B)``: their multipliers; lc: ``(B,)``: the cap's.
      done: ``(B,)`` bool: stopped (converged or non-finite); bad: ``(B,)`` bool: a non-finite
        step was refused; iters: ``(B,)`` int32: iterations taken.
    """

    z: list
    s: Array
    su: Array
    sl: Array
    sc: Array
    lu: Array
    ll: Array
    lc: Array
    done: Array
    bad: Array
    iters: Array


# The fields of a State that an iteration moves (the rest is its bookkeeping).
ITERATE = ("z", "s", "su", "sl", "sc", "lu", "ll", "lc")


def _ipm(setup, opts: SolverOptions, tol):
    """Mehrotra predictor-corrector on ``max s  s.t.  B z + s <= hu, -B z + s <= hl, s <= 1``.

    The start is primal feasible (``z = 0``, ``s`` 0.3 below the smallest slack) and dual
    feasible (all multipliers ``1 / (2p + 1)``), and every step keeps both in exact
    arithmetic, so the loop runs until the complementarity (the duality gap) is within the
    tolerance. Round-off is handled on both sides: the primal residual of the carried slacks
    is fed back into each step, the dual residual is accounted for in the final certificate.
    Returns the final state and the certificate flag ``(B,)``. :func:`_ipm_parts` gives its
    pieces.
    """
    state0, make_step, running, finish = _ipm_parts(setup, opts, tol)
    # The chunk iterates as a whole for `compact_after` iterations; then the problems still
    # running are gathered into a smaller batch once they fit in it (_batching).
    st = _batching.iterate_shrinking(
        make_step, running, _iteration_data(setup), state0, first=opts.compact_after
    )
    return finish(st)


def _iteration_data(setup):
    """What one interior-point iteration reads: the LP columns and right-hand sides."""
    return (setup.bcol, setup.hu, setup.hl)


def _ipm_parts(setup, opts: SolverOptions, tol):
    """The interior point of :func:`_ipm` in pieces: ``(state0, make_step, running, finish)``.

    ``state0`` is the start for the chunk ``setup``; ``make_step(data)`` the iteration
    ``state -> state`` for any batch ``data`` of :func:`_iteration_data` (the chunk's, or
    rows gathered from several chunks); ``running(state)`` the problems still iterating;
    ``finish(state)`` the final point's margin and certificate for the chunk ``setup``.
    """
    bcol, hu, hl = setup.bcol, setup.hu, setup.hl
    d = len(bcol)
    p, nb = hu.shape
    dtype = hu.dtype
    n_rows = 2 * p + 1
    barrier = jax.lax.optimization_barrier
    floor_rel = 1e-13 if dtype == jnp.float64 else 1e-7

    s0 = jnp.minimum(jnp.minimum(jnp.min(hu, axis=0), jnp.min(hl, axis=0)), 1.0) - 0.3
    lam0 = jnp.full((nb,), 1.0 / n_rows, dtype)
    state0 = State(
        z=[jnp.zeros((nb,), dtype) for _ in range(d)],
        s=s0,
        su=hu - s0[None],
        sl=hl - s0[None],
        sc=1.0 - s0,
        lu=jnp.broadcast_to(lam0, (p, nb)),
        ll=jnp.broadcast_to(lam0, (p, nb)),
        lc=lam0,
        done=jnp.zeros((nb,), bool),
        bad=jnp.zeros((nb,), bool),
        iters=jnp.zeros((nb,), jnp.int32),
    )
    max_it = opts.max_iterations

    def gap(st):
        return jnp.sum(st.su * st.lu + st.sl * st.ll, axis=0) + st.sc * st.lc

    n_box = setup.n_box
    zmax = setup.zmax

    # The start is exactly dual feasible and the Newton steps keep it so in exact arithmetic;
    # round-off in late, ill-conditioned steps leaves a dual residual r_d. In float64 it is
    # fed back into each step (the normal equations are accurate enough for that to cancel
    # it). In float32 it is not: there the feedback chases round-off and can throw a nearly
    # optimal iterate far off; the residual only enters the certificate (dual_slop), and
    # _polish corrects the multipliers where that certificate fails.
    dual_feedback = dtype == jnp.float64

    def dual_slop(st):
        """How much the dual residual can add to the gap's bound on the error of ``s``.

        For any primal point ``x``, ``c'x <= h'lambda + r_d'x``, so the gap plus
        ``|r_d| |x*|`` (``|z*|`` bounded by :func:`_z_norm_bound`) bounds the distance of ``s``
        to the optimum.
        """
        *rdz, rds = _dual_residual(bcol, st.lu, st.ll, st.lc)
        rz = jnp.sqrt(functools.reduce(jnp.add, [r * r for r in rdz], jnp.zeros_like(rds)))
        return rz * _z_norm_bound(hu, hl, zmax, n_box, st.s) + jnp.abs(rds) * (1.0 + jnp.abs(st.s))

    def small_gap(st):
        return gap(st) <= tol * (1.0 + jnp.abs(st.s))

    def max_step(x, dx):
        ratio = jnp.where(dx < 0, -x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio, axis=0))

    def step(bcol, hu, hl, st):
        su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
        # The loop runs only while some problem is running, so `live` is true here; it lets
        # the per-problem step quantities be computed once (see _linalg.computed_once).
        live = jnp.any(running(st))
        once = _linalg.computed_once
        # Primal residuals of the carried slacks: zero in exact arithmetic, but in float32 a
        # long step along a badly conditioned direction leaves the slacks out of step with
        # z. Feeding them back makes each step remove a fraction ``ap`` of the drift instead
        # of letting it accumulate (without it, z could end far from the slacks' point).
        bz = _bz(bcol, st.z) if d else jnp.zeros_like(su)
        rpu = hu - bz - st.s[None] - su
        rpl = hl + bz - st.s[None] - sl
        rpc = 1.0 - st.s - sc
        mat, diag_max = _normal_matrix(bcol, lu / su, ll / sl, lc / sc)
        L = barrier(_linalg.cholesky(mat, floor_rel * diag_max + jnp.finfo(dtype).tiny))
        if dual_feedback:
            *rdz, rds = _dual_residual(bcol, lu, ll, lc)
        else:
            rdz, rds = [0.0] * d, 0.0

        def direction(rcu, rcl, rcc):
            qu, ql, qc = (rcu - lu * rpu) / su, (rcl - ll * rpl) / sl, (rcc - lc * rpc) / sc
            rhs = [r - g for r, g in zip(rdz, _bty(bcol, qu - ql))]
            rhs.append(rds - (jnp.sum(qu + ql, axis=0) + qc))
            dx = barrier(_linalg.cholesky_solve(L, rhs))
            dz, ds = dx[:d], dx[d]
            bdz = once(live, _bz(bcol, dz), jnp.zeros_like(su)) if d else jnp.zeros_like(su)
            dsu = rpu - bdz - ds[None]
            dsl = rpl + bdz - ds[None]
            dsc = rpc - ds
            return (
                dz,
                ds,
                dsu,
                dsl,
                dsc,
                (rcu - lu * dsu) / su,
                (rcl - ll * dsl) / sl,
                (rcc - lc * dsc) / sc,
            )

        def steps(dsu, dsl, dsc, dlu, dll, dlc):
            ap = jnp.minimum(
                jnp.minimum(max_step(su, dsu), max_step(sl, dsl)), max_step(sc[None], dsc[None])
            )
            ad = jnp.minimum(
                jnp.minimum(max_step(lu, dlu), max_step(ll, dll)), max_step(lc[None], dlc[None])
            )
            return ap, ad

        # Predictor (affine scaling).
        _, _, dsu, dsl, dsc, dlu, dll, dlc = direction(-su * lu, -sl * ll, -sc * lc)
        ap, ad = steps(dsu, dsl, dsc, dlu, dll, dlc)
        mu = gap(st) / n_rows
        gap_aff = _row_sum(
            (su + ap[None] * dsu) * (lu + ad[None] * dlu)
            + (sl + ap[None] * dsl) * (ll + ad[None] * dll)
        ) + (sc + ap * dsc) * (lc + ad * dlc)
        target = once(
            live, barrier(jnp.clip(gap_aff / (n_rows * mu), 0.0, 1.0) ** 3 * mu), jnp.zeros_like(mu)
        )
        # Corrector.
        dz, ds, dsu2, dsl2, dsc2, dlu2, dll2, dlc2 = direction(
            target[None] - su * lu - dsu * dlu,
            target[None] - sl * ll - dsl * dll,
            target - sc * lc - dsc * dlc,
        )
        ap, ad = steps(dsu2, dsl2, dsc2, dlu2, dll2, dlc2)
        ap, ad = once(
            live, barrier((0.99 * ap, 0.99 * ad)), (jnp.zeros_like(ap), jnp.zeros_like(ad))
        )
        new = st._replace(
            z=[zi + ap * dzi for zi, dzi in zip(st.z, dz)],
            s=st.s + ap * ds,
            su=su + ap[None] * dsu2,
            sl=sl + ap[None] * dsl2,
            sc=sc + ap * dsc2,
            lu=lu + ad[None] * dlu2,
            ll=ll + ad[None] * dll2,
            lc=lc + ad * dlc2,
        )
        finite = jnp.isfinite(new.s) & jnp.isfinite(gap(new))
        for zi in new.z:
            finite &= jnp.isfinite(zi)
        stopped = st.done | (st.iters >= max_it)
        keep = once(live, stopped | ~finite, jnp.ones_like(stopped))
        out = st._replace(
            **{
                k: jax.tree_util.tree_map(
                    lambda old, nw: jnp.where(keep, old, nw), getattr(st, k), getattr(new, k)
                )
                for k in ITERATE
            }
        )
        out = out._replace(
            bad=st.bad | (~stopped & ~finite), iters=st.iters + (~keep).astype(jnp.int32)
        )
        # Stop once the complementarity is within the tolerance: whether the dual residual
        # lets that bound the error is decided at the end (dual_slop), and if not, the
        # polish certifies the point with corrected multipliers (or at a vertex).
        out = out._replace(done=st.done | ~finite | small_gap(out))
        return out

    def running(st):
        return ~st.done & (st.iters < max_it)

    state0 = state0._replace(done=small_gap(state0))

    def finish(st):
        # The margin of the final point itself: min(1, smallest normalized slack of
        # w = wp + N z), a value the LP attains exactly, so never above the optimum (up to
        # round-off). The certificate is checked again with the slacks recomputed from z (the
        # carried slacks can drift in float32 on ill-conditioned problems).
        bz = _bz(bcol, st.z) if d else jnp.zeros_like(hu)
        s_primal = jnp.minimum(jnp.minimum(jnp.min(hu - bz, axis=0), jnp.min(hl + bz, axis=0)), 1.0)
        s_ipm = st.s
        true_gap = (
            jnp.sum(
                jnp.abs(hu - bz - s_ipm[None]) * st.lu + jnp.abs(hl + bz - s_ipm[None]) * st.ll,
                axis=0,
            )
            + jnp.abs(1.0 - s_ipm) * st.lc
        )
        scale = 1.0 + jnp.abs(s_primal)
        slop = dual_slop(st)
        conv = small_gap(st) & (gap(st) + slop <= tol * (1.0 + jnp.abs(s_ipm)))
        honest = (true_gap + slop <= 10 * tol * scale) & (
            jnp.abs(s_ipm - s_primal) <= 10 * tol * scale
        )
        return st._replace(s=s_primal), conv & honest & ~st.bad

    return state0, lambda data: functools.partial(step, *data), running, finish
