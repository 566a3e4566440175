"""The grasp LP's interior-point iterations (Mehrotra predictor-corrector, batch-last)."""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from jaxstab.solvers import batching as _batching
from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.lp.setup import (
    bty,
    b_times_z,
    dual_residual,
    normal_matrix,
    row_sum,
    z_norm_bound,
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


class Config(NamedTuple):
    """Static settings of the interior point (:func:`config`).

    Fields: ``d`` the null-space dimensions, ``n_rows`` the LP's rows ``2p + 1``, ``dtype`` the
    data's dtype, ``floor_rel`` the relative pivot floor of the normal equations' factor,
    ``max_it`` the iteration limit, ``tol`` the tolerance of the duality gap,
    ``dual_feedback`` whether the dual residual is fed back into each step (float64 only).
    """

    d: int
    n_rows: int
    dtype: Any
    floor_rel: float
    max_it: int
    tol: Any
    dual_feedback: bool


def config(setup, opts: SolverOptions, tol) -> Config:
    """The :class:`Config` of the interior point on ``setup`` (a :class:`~jaxstab.solvers.lp.setup.Setup` or an
    :class:`~jaxstab.solvers.lp.setup.IterationData`)."""
    p = setup.hu.shape[0]
    dtype = setup.hu.dtype
    # The start is exactly dual feasible and the Newton steps keep it so in exact arithmetic;
    # round-off in late, ill-conditioned steps leaves a dual residual r_d. In float64 it is
    # fed back into each step (the normal equations are accurate enough for that to cancel
    # it). In float32 it is not: there the feedback chases round-off and can throw a nearly
    # optimal iterate far off; the residual only enters the certificate (dual_slop), and
    # _polish corrects the multipliers where that certificate fails.
    return Config(
        d=len(setup.bcol),
        n_rows=2 * p + 1,
        dtype=dtype,
        floor_rel=1e-13 if dtype == jnp.float64 else 1e-7,
        max_it=opts.max_iterations,
        tol=tol,
        dual_feedback=dtype == jnp.float64,
    )


class IpmParts(NamedTuple):
    """The interior point of :func:`interior_point` in pieces (:func:`ipm_parts`)."""

    state0: State
    make_step: Callable  # data of _iteration_data -> (State -> State)
    running: Callable  # State -> (B,) bool
    finish: Callable  # State -> (State, (B,) bool)


class Direction(NamedTuple):
    """A Newton direction of the interior point: ``dz`` (``d`` arrays ``(B,)``), ``ds (B,)``,
    the slacks' ``dsu, dsl (p, B)``, ``dsc (B,)`` and the multipliers' ``dlu, dll, dlc``."""

    dz: list
    ds: Array
    dsu: Array
    dsl: Array
    dsc: Array
    dlu: Array
    dll: Array
    dlc: Array


class NewtonSystem(NamedTuple):
    """The factored normal equations of one iteration and the residuals its right-hand sides
    read: ``L`` the Cholesky factor; ``rpu, rpl (p, B)``, ``rpc (B,)`` the primal residuals of
    the carried slacks; ``rdz`` (``d`` entries), ``rds`` the dual residual fed back (zeros
    without the feedback)."""

    L: list
    rpu: Array
    rpl: Array
    rpc: Array
    rdz: list
    rds: Any


_barrier = jax.lax.optimization_barrier


def interior_point(setup, opts: SolverOptions, tol):
    """Mehrotra predictor-corrector on ``max s  s.t.  B z + s <= hu, -B z + s <= hl, s <= 1``.

    The start is primal feasible (``z = 0``, ``s`` 0.3 below the smallest slack) and dual
    feasible (all multipliers ``1 / (2p + 1)``), and every step keeps both in exact
    arithmetic, so the loop runs until the complementarity (the duality gap) is within the
    tolerance. Round-off is handled on both sides: the primal residual of the carried slacks
    is fed back into each step, the dual residual is accounted for in the final certificate.
    Returns the final state and the certificate flag ``(B,)``. :func:`ipm_parts` gives its
    pieces.
    """
    state0, make_step, running, finish = ipm_parts(setup, opts, tol)
    # The chunk iterates as a whole for `compact_after` iterations; then the problems still
    # running are gathered into a smaller batch once they fit in it (_batching).
    st = _batching.iterate_shrinking(
        make_step, running, _iteration_data(setup), state0, first=opts.compact_after
    )
    return finish(st)


def _iteration_data(setup):
    """What one interior-point iteration reads: the LP columns and right-hand sides."""
    return (setup.bcol, setup.hu, setup.hl)


def ipm_parts(setup, opts: SolverOptions, tol) -> IpmParts:
    """The interior point of :func:`interior_point` in pieces: ``(state0, make_step, running, finish)``.

    ``state0`` is the start for the chunk ``setup``; ``make_step(data)`` the iteration
    ``state -> state`` for any batch ``data`` of :func:`_iteration_data` (the chunk's, or
    rows gathered from several chunks); ``running(state)`` the problems still iterating;
    ``finish(state)`` the final point's margin and certificate for the chunk ``setup``.
    """
    cfg = config(setup, opts, tol)
    state0 = _start(setup)
    state0 = state0._replace(done=_small_gap(cfg, state0))
    return IpmParts(
        state0=state0,
        make_step=lambda data: functools.partial(_step, cfg, *data),
        running=functools.partial(_running, cfg),
        finish=functools.partial(_finish, cfg, setup),
    )


def _start(setup) -> State:
    """The start: ``z = 0``, ``s`` 0.3 below the smallest slack, every multiplier
    ``1 / (2p + 1)`` (``done`` still to be set)."""
    hu, hl = setup.hu, setup.hl
    d = len(setup.bcol)
    p, nb = hu.shape
    dtype = hu.dtype
    s0 = jnp.minimum(jnp.minimum(jnp.min(hu, axis=0), jnp.min(hl, axis=0)), 1.0) - 0.3
    lam0 = jnp.full((nb,), 1.0 / (2 * p + 1), dtype)
    return State(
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


def _gap(st):
    return jnp.sum(st.su * st.lu + st.sl * st.ll, axis=0) + st.sc * st.lc


def _small_gap(cfg: Config, st):
    return _gap(st) <= cfg.tol * (1.0 + jnp.abs(st.s))


def _running(cfg: Config, st):
    return ~st.done & (st.iters < cfg.max_it)


def _max_step(x, dx):
    ratio = jnp.where(dx < 0, -x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, axis=0))


def _dual_slop(setup, st):
    """How much the dual residual can add to the gap's bound on the error of ``s``.

    For any primal point ``x``, ``c'x <= h'lambda + r_d'x``, so the gap plus ``|r_d| |x*|``
    (``|z*|`` bounded by :func:`~jaxstab.solvers.lp.setup.z_norm_bound`) bounds the distance
    of ``s`` to the optimum.
    """
    *rdz, rds = dual_residual(setup.bcol, st.lu, st.ll, st.lc)
    rz = jnp.sqrt(functools.reduce(jnp.add, [r * r for r in rdz], jnp.zeros_like(rds)))
    bound = z_norm_bound(setup.hu, setup.hl, setup.zmax, setup.n_box, st.s)
    return rz * bound + jnp.abs(rds) * (1.0 + jnp.abs(st.s))


def _newton_system(cfg: Config, bcol, hu, hl, st) -> NewtonSystem:
    """The normal equations' factor at ``st`` and the residuals of the right-hand sides."""
    d, dtype = cfg.d, cfg.dtype
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    # Primal residuals of the carried slacks: zero in exact arithmetic, but in float32 a
    # long step along a badly conditioned direction leaves the slacks out of step with
    # z. Feeding them back makes each step remove a fraction ``ap`` of the drift instead
    # of letting it accumulate (without it, z could end far from the slacks' point).
    bz = b_times_z(bcol, st.z) if d else jnp.zeros_like(su)
    rpu = hu - bz - st.s[None] - su
    rpl = hl + bz - st.s[None] - sl
    rpc = 1.0 - st.s - sc
    mat, diag_max = normal_matrix(bcol, lu / su, ll / sl, lc / sc)
    L = _barrier(_linalg.cholesky(mat, cfg.floor_rel * diag_max + jnp.finfo(dtype).tiny))
    if cfg.dual_feedback:
        *rdz, rds = dual_residual(bcol, lu, ll, lc)
    else:
        rdz, rds = [0.0] * d, 0.0
    return NewtonSystem(L=L, rpu=rpu, rpl=rpl, rpc=rpc, rdz=rdz, rds=rds)


def _direction(cfg: Config, bcol, st, ns: NewtonSystem, live, rcu, rcl, rcc) -> Direction:
    """The Newton direction for the complementarity targets ``rcu, rcl, rcc``."""
    d = cfg.d
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    rpu, rpl, rpc = ns.rpu, ns.rpl, ns.rpc
    qu, ql, qc = (rcu - lu * rpu) / su, (rcl - ll * rpl) / sl, (rcc - lc * rpc) / sc
    rhs = [r - g for r, g in zip(ns.rdz, bty(bcol, qu - ql))]
    rhs.append(ns.rds - (jnp.sum(qu + ql, axis=0) + qc))
    dx = _barrier(_linalg.cholesky_solve(ns.L, rhs))
    dz, ds = dx[:d], dx[d]
    once = _linalg.computed_once
    bdz = once(live, b_times_z(bcol, dz), jnp.zeros_like(su)) if d else jnp.zeros_like(su)
    dsu = rpu - bdz - ds[None]
    dsl = rpl + bdz - ds[None]
    dsc = rpc - ds
    return Direction(
        dz=dz,
        ds=ds,
        dsu=dsu,
        dsl=dsl,
        dsc=dsc,
        dlu=(rcu - lu * dsu) / su,
        dll=(rcl - ll * dsl) / sl,
        dlc=(rcc - lc * dsc) / sc,
    )


def _step_lengths(st, dr: Direction):
    """``(ap, ad)``: the longest primal and dual steps along ``dr`` that keep the slacks and
    multipliers non-negative (at most one)."""
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    ap = jnp.minimum(
        jnp.minimum(_max_step(su, dr.dsu), _max_step(sl, dr.dsl)),
        _max_step(sc[None], dr.dsc[None]),
    )
    ad = jnp.minimum(
        jnp.minimum(_max_step(lu, dr.dlu), _max_step(ll, dr.dll)),
        _max_step(lc[None], dr.dlc[None]),
    )
    return ap, ad


def _centering_target(cfg: Config, st, aff: Direction, ap, ad, live):
    """Mehrotra's target ``sigma mu``, ``sigma = (gap_aff / gap)^3``, from the predictor."""
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    n_rows = cfg.n_rows
    mu = _gap(st) / n_rows
    gap_aff = row_sum(
        (su + ap[None] * aff.dsu) * (lu + ad[None] * aff.dlu)
        + (sl + ap[None] * aff.dsl) * (ll + ad[None] * aff.dll)
    ) + (sc + ap * aff.dsc) * (lc + ad * aff.dlc)
    return _linalg.computed_once(
        live,
        _barrier(jnp.clip(gap_aff / (n_rows * mu), 0.0, 1.0) ** 3 * mu),
        jnp.zeros_like(mu),
    )


def _step(cfg: Config, bcol, hu, hl, st):
    """One predictor-corrector iteration of the batch ``(bcol, hu, hl)``."""
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    # The loop runs only while some problem is running, so `live` is true here; it lets
    # the per-problem step quantities be computed once (see _linalg.computed_once).
    live = jnp.any(_running(cfg, st))
    once = _linalg.computed_once
    ns = _newton_system(cfg, bcol, hu, hl, st)
    # Predictor (affine scaling).
    aff = _direction(cfg, bcol, st, ns, live, -su * lu, -sl * ll, -sc * lc)
    ap, ad = _step_lengths(st, aff)
    target = _centering_target(cfg, st, aff, ap, ad, live)
    # Corrector.
    dr = _direction(
        cfg,
        bcol,
        st,
        ns,
        live,
        target[None] - su * lu - aff.dsu * aff.dlu,
        target[None] - sl * ll - aff.dsl * aff.dll,
        target - sc * lc - aff.dsc * aff.dlc,
    )
    ap, ad = _step_lengths(st, dr)
    ap, ad = once(live, _barrier((0.99 * ap, 0.99 * ad)), (jnp.zeros_like(ap), jnp.zeros_like(ad)))
    return _update(cfg, st, dr, ap, ad, live)


def _update(cfg: Config, st, dr: Direction, ap, ad, live):
    """The state after the steps ``ap``, ``ad`` along ``dr``; stopped problems and non-finite
    steps keep the old iterate."""
    new = st._replace(
        z=[zi + ap * dzi for zi, dzi in zip(st.z, dr.dz)],
        s=st.s + ap * dr.ds,
        su=st.su + ap[None] * dr.dsu,
        sl=st.sl + ap[None] * dr.dsl,
        sc=st.sc + ap * dr.dsc,
        lu=st.lu + ad[None] * dr.dlu,
        ll=st.ll + ad[None] * dr.dll,
        lc=st.lc + ad * dr.dlc,
    )
    finite = jnp.isfinite(new.s) & jnp.isfinite(_gap(new))
    for zi in new.z:
        finite &= jnp.isfinite(zi)
    stopped = st.done | (st.iters >= cfg.max_it)
    keep = _linalg.computed_once(live, stopped | ~finite, jnp.ones_like(stopped))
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
    return out._replace(done=st.done | ~finite | _small_gap(cfg, out))


def _finish(cfg: Config, setup, st):
    """The final point's margin and certificate: ``(state with s the point's margin, (B,)
    certified)``."""
    # The margin of the final point itself: min(1, smallest normalized slack of
    # w = wp + N z), a value the LP attains exactly, so never above the optimum (up to
    # round-off). The certificate is checked again with the slacks recomputed from z (the
    # carried slacks can drift in float32 on ill-conditioned problems).
    hu, hl, tol = setup.hu, setup.hl, cfg.tol
    bz = b_times_z(setup.bcol, st.z) if cfg.d else jnp.zeros_like(hu)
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
    slop = _dual_slop(setup, st)
    conv = _small_gap(cfg, st) & (_gap(st) + slop <= tol * (1.0 + jnp.abs(s_ipm)))
    honest = (true_gap + slop <= 10 * tol * scale) & (jnp.abs(s_ipm - s_primal) <= 10 * tol * scale)
    return st._replace(s=s_primal), conv & honest & ~st.bad
