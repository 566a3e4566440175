"""One interior-point iteration of the contact problem: residuals, scaling, the predictor and
corrector directions (the reduced Newton system: :mod:`~jaxstab.solvers.socp.newton`), the
step, and the certificate's candidate points."""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, NamedTuple, Optional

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
    NTScaling,
    Primal,
    jordan,
    jordan_div,
    lp_max_step,
    Maps,
    nt_scaling,
    soc_max_step,
    soc_scaled_step,
    soc_W,
    sum_all,
    primal_of,
    tree_where,
)
from jaxstab.solvers.socp.newton import factor
from jaxstab.solvers.socp.newton import solve as newton_solve
from jaxstab.solvers.socp.normalize import add_all, sum0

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
_barrier = jax.lax.optimization_barrier


class State(NamedTuple):
    """The contact interior point's state for a batch of ``B`` problems (batch-last). The
    primal ``x`` is a :class:`~jaxstab.solvers.socp.cones.Primal`; the slacks ``z`` and
    multipliers ``lam`` are dicts whose keys are the problem's blocks of rows (``"soc"`` or
    ``"pyr"``: the cones; ``"fmax"``, ``"cap"``, the grips' ``"bu"``, ``"bl"``, the torque
    rows' ``"tu"``, ``"tl"``: the non-negative rows, see ``Maps.h``).

    Attributes:
      x, z, lam: the iterate (arrays ``(..., B)``); y: ``(6, B)`` balance multipliers.
      done, bad: ``(B,)`` bool: stopped; a non-finite step was refused. iters, stale:
        ``(B,)`` int32: iterations, and iterations in a row without progress of the
        certificate near the end.
      inconsistent: ``(B,)`` bool: no forces balance the load. L0: the Cholesky factor (6x6
        list of ``(B,)``) of ``A_b A_b'`` that balances forces exactly.
      lo, hi: ``(B,)``: the certificate's best lower bound (attained by ``best_x``) and upper
        bound (proved by the dual point ``y_hi``, ``(6, B)``); conv: ``(B,)`` bool: they meet
        within the tolerance.
    """

    x: Primal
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
    best_x: Primal
    conv: Array
    lift: Array


class Precision(NamedTuple):
    """How the iteration adapts to its dtype (:func:`_precision_settings`)."""

    step_fraction: float
    near_gap: float
    refinements: int


def _precision_settings(dtype) -> Precision:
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
    return Precision(step_fraction=0.8, near_gap=near_gap, refinements=1)


class Config(NamedTuple):
    """Static settings of the iteration (:func:`iteration_config`).

    Attributes:
      dtype: the data's dtype. tiny: the floor of divisions and square roots (``1e6``
        times the dtype's smallest normal number). floor_rel: the relative pivot floor of
        the factorizations.
      lp_keys: the blocks of non-negative rows (every block of ``h`` but ``"soc"``).
      has_soc: whether the cones are exact (second-order cones) rather than pyramids.
      nu: the degree of the cone (the number of cones and non-negative rows).
      batch: the number of problems ``B``.
    """

    dtype: Any
    tiny: Any
    floor_rel: float
    lp_keys: tuple
    has_soc: bool
    nu: int
    batch: int


def iteration_config(mp, h) -> Config:
    """Static settings of the iteration for the maps ``mp`` and their ``h``."""
    dtype = mp.b.dtype
    B = mp.b.shape[1]
    c = mp.Ac[0][0].shape[0]
    tiny = jnp.finfo(dtype).tiny * 1e6
    floor_rel = 1e-13 if dtype == jnp.float64 else 1e-7
    lp_keys = tuple(k for k in h if k != "soc")
    has_soc = "soc" in h
    nu = (c if has_soc else 0) + sum(int(h[k].size // B) for k in lp_keys)  # degree of the cone
    return Config(dtype, tiny, floor_rel, lp_keys, has_soc, nu, B)


class _Iteration(NamedTuple):
    """Everything one iteration reads besides its state: the maps of the batch, ``h``, the
    static settings and the stopping rules."""

    mp: Maps
    h: dict
    cfg: Config
    max_iterations: int
    tol: float
    refine: int
    step_fraction: float
    near_gap: float


class Parts(NamedTuple):
    """The iteration's functions on one batch (:func:`iteration_kernels`)."""

    residuals: Callable  # (x, y, z, lam) -> Residuals
    step: Callable  # State -> State


class Residuals(NamedTuple):
    """The residuals of the optimality conditions at an iterate: ``rx`` of stationarity
    (``A' y + G' lam + c``, a :class:`~jaxstab.solvers.socp.cones.Primal`), ``ry = A x - b``
    ``(6, B)``, ``rz = G x + z - h`` (a dict like ``z``)."""

    rx: Primal
    ry: Array
    rz: dict


class Scaling(NamedTuple):
    """The scaling of an iterate: ``D = lam / z``, ``W = sqrt(z / lam)``, ``v = sqrt(z lam)``
    (dicts over the LP blocks) and, for exact cones, the Nesterov-Todd scaling ``nt`` and the
    scaled point ``vsoc = W lam`` (else ``None``)."""

    D: dict
    W: dict
    v: dict
    nt: Optional[NTScaling]
    vsoc: Optional[list]


class Direction(NamedTuple):
    """A Newton direction: ``dx`` (a :class:`~jaxstab.solvers.socp.cones.Primal`), ``dy (6, B)``, ``dz``, ``dl`` (dicts
    like ``z`` and ``lam``)."""

    dx: Primal
    dy: Array
    dz: dict
    dl: dict


class Directions(NamedTuple):
    """The predictor's (``affine``) and the corrector's (``combined``) directions, and the
    duality gap ``(B,)`` of the iterate they start from."""

    affine: Direction
    combined: Direction
    gap: Array


class Iterate(NamedTuple):
    """The moving part of a :class:`State`."""

    x: Primal
    y: Array
    z: dict
    lam: dict


class Taken(NamedTuple):
    """A step taken (:func:`_take_step`): the new iterate (the old one where refused), and
    ``(B,)`` flags and counters: the step was finite, refused (``keep``: stopped or not
    finite), to be retried with lifted pivots; the state's new ``bad``, ``lift``, ``iters``."""

    moved: Iterate
    finite: Array
    keep: Array
    retry: Array
    bad: Array
    lift: Array
    iters: Array


class Bounds(NamedTuple):
    """The certificate's candidates of one iteration: the balanced point ``xb`` and its margin
    ``lo`` (a lower bound), the upper bound ``hi`` and the dual point ``y_hi`` proving it."""

    xb: Primal
    lo: Array
    hi: Array
    y_hi: Array


_C_S = -1.0  # the objective's coefficient of s (min -s)


def _residuals(mp, h, x, y, z, lam) -> Residuals:
    rx = jax.tree_util.tree_map(jnp.add, mp.AT(y), mp.GT(lam))
    rx = rx._replace(s=rx.s + _C_S)
    ry = mp.A(x) - mp.b
    gx = mp.G(x)
    rz = jax.tree_util.tree_map(lambda g, zz, hh: g + zz - hh, gx, z, h)
    return Residuals(rx, ry, rz)


def _gap(cfg: Config, z, lam):
    """The duality gap ``z' lam``, ``(B,)``."""
    g = jnp.zeros((cfg.batch,), cfg.dtype)
    for k in cfg.lp_keys:
        g = g + sum_all(z[k] * lam[k])
    if cfg.has_soc:
        g = g + sum0(
            z["soc"][0] * lam["soc"][0] + z["soc"][1] * lam["soc"][1] + z["soc"][2] * lam["soc"][2]
        )
    return g


def _scalings(cfg: Config, z, lam) -> Scaling:
    lp_keys = cfg.lp_keys
    D = {k: lam[k] / z[k] for k in lp_keys}
    W = {k: jnp.sqrt(z[k] / lam[k]) for k in lp_keys}
    v = {k: jnp.sqrt(z[k] * lam[k]) for k in lp_keys}
    if cfg.has_soc:
        nt = nt_scaling(z["soc"], lam["soc"], cfg.tiny)
        vsoc = soc_W(nt, lam["soc"])
    else:
        nt = vsoc = None
    return Scaling(D=D, W=W, v=v, nt=nt, vsoc=vsoc)


def _w_mul(cfg: Config, sc: Scaling, vals):
    """``W x`` per block."""
    out = {k: sc.W[k] * vals[k] for k in cfg.lp_keys}
    if cfg.has_soc:
        out["soc"] = soc_W(sc.nt, vals["soc"])
    return out


def _w_inv_mul(cfg: Config, sc: Scaling, vals):
    """``W^-1 x`` per block."""
    out = {k: vals[k] / sc.W[k] for k in cfg.lp_keys}
    if cfg.has_soc:
        out["soc"] = soc_W(sc.nt, vals["soc"], inverse=True)
    return out


def _w_inv2_mul(cfg: Config, sc: Scaling, vals):
    """``W^-2 x`` per block."""
    out = {k: sc.D[k] * vals[k] for k in cfg.lp_keys}
    if cfg.has_soc:
        out["soc"] = soc_W(sc.nt, soc_W(sc.nt, vals["soc"], inverse=True), inverse=True)
    return out


def _v_div(cfg: Config, sc: Scaling, rc):
    """``v \\ rc`` (Jordan division by the scaled point) per block."""
    out = {k: rc[k] / sc.v[k] for k in cfg.lp_keys}
    if cfg.has_soc:
        out["soc"] = jordan_div(sc.vsoc, rc["soc"], cfg.tiny)
    return out


def _v_mul(cfg: Config, a, b):
    """``a o b`` (Jordan product) per block."""
    out = {k: a[k] * b[k] for k in cfg.lp_keys}
    if cfg.has_soc:
        out["soc"] = jordan(a["soc"], b["soc"])
    return out


def _newton(it: _Iteration, sc: Scaling, fac, res: Residuals, rc) -> Direction:
    """The Newton direction for the complementarity target ``rc``, with ``it.refine`` rounds
    of iterative refinement on the reduced system."""
    mp, cfg = it.mp, it.cfg
    rx, ry, rz = res
    wvr = _w_mul(cfg, sc, _v_div(cfg, sc, rc))
    q = jax.tree_util.tree_map(jnp.add, rz, wvr)
    gtq = mp.GT(_w_inv2_mul(cfg, sc, q))
    rhs = jax.tree_util.tree_map(lambda a, g: -a - g, rx, gtq)
    dx, dy = newton_solve(mp, fac, rhs, -ry, mp.grips)
    for _ in range(it.refine):  # iterative refinement on the reduced KKT system
        hdx = jax.tree_util.tree_map(jnp.add, mp.GT(_w_inv2_mul(cfg, sc, mp.G(dx))), mp.AT(dy))
        r1 = jax.tree_util.tree_map(jnp.subtract, rhs, hdx)
        r2 = -ry - mp.A(dx)
        ddx, ddy = newton_solve(mp, fac, r1, r2, mp.grips)
        dx = jax.tree_util.tree_map(jnp.add, dx, ddx)
        dy = dy + ddy
    gdx = mp.G(dx)
    dl = _w_inv2_mul(cfg, sc, jax.tree_util.tree_map(jnp.add, gdx, q))
    dz = jax.tree_util.tree_map(lambda r, g: -r - g, rz, gdx)
    return Direction(dx, dy, dz, dl)


def _max_step(cfg: Config, sc: Scaling, v, dv, primal):
    """The largest step along ``dv`` from ``v`` (``z`` if ``primal``, else ``lam``) that stays
    in the cones."""
    a = jnp.full((cfg.batch,), jnp.inf, cfg.dtype)
    for k in cfg.lp_keys:
        a = jnp.minimum(a, lp_max_step(v[k], dv[k]))
    if cfg.has_soc:  # in the scaled space, where the point is v (well centered)
        d = soc_W(sc.nt, dv["soc"], inverse=True) if primal else soc_W(sc.nt, dv["soc"])
        a = jnp.minimum(a, jnp.min(soc_scaled_step(sc.vsoc, d, cfg.tiny), axis=0))
        if cfg.dtype == jnp.float32:
            # and in the unscaled one: with an ill-conditioned scaling in float32 the
            # scaled step can overshoot the boundary of the cone itself (in float64
            # this only shortens steps: 0.2% fewer CONVERGED with friction to 1.5),
            # here the cone narrowed by INTERIOR_ULPS units of round-off
            shrink = 1.0 - INTERIOR_ULPS * float(jnp.finfo(cfg.dtype).eps)
            vs = [shrink * v["soc"][0], v["soc"][1], v["soc"][2]]
            ds_ = [shrink * dv["soc"][0], dv["soc"][1], dv["soc"][2]]
            a = jnp.minimum(a, jnp.min(soc_max_step(vs, ds_, cfg.tiny), axis=0))
    return a


def _step_by(t):
    return lambda u, du: u + _linalg.lead(t, u) * du


def _directions(it: _Iteration, st, sc: Scaling, fac, res: Residuals) -> Directions:
    """Mehrotra's predictor (affine scaling) and corrector directions."""
    cfg = it.cfg
    z, lam = st.z, st.lam
    g = _gap(cfg, z, lam)
    mu = g / cfg.nu
    vlist = dict(sc.v)
    if cfg.has_soc:
        vlist["soc"] = sc.vsoc
    vsq = _v_mul(cfg, vlist, vlist)
    rc_aff = jax.tree_util.tree_map(jnp.negative, vsq)
    aff = _newton(it, sc, fac, res, rc_aff)
    aa = jnp.minimum(
        1.0,
        jnp.minimum(_max_step(cfg, sc, z, aff.dz, True), _max_step(cfg, sc, lam, aff.dl, False)),
    )
    z_a = jax.tree_util.tree_map(_step_by(aa), z, aff.dz)
    l_a = jax.tree_util.tree_map(_step_by(aa), lam, aff.dl)
    sigma = _barrier(jnp.clip(_gap(cfg, z_a, l_a) / jnp.maximum(g, cfg.tiny), 0.0, 1.0) ** 3)
    cross = _v_mul(cfg, _w_inv_mul(cfg, sc, aff.dz), _w_mul(cfg, sc, aff.dl))
    smu = sigma * mu
    rc = {k: -vsq[k] - cross[k] + _linalg.lead(smu, vsq[k]) for k in cfg.lp_keys}
    if cfg.has_soc:
        rc["soc"] = [
            -vsq["soc"][0] - cross["soc"][0] + smu[None],
            -vsq["soc"][1] - cross["soc"][1],
            -vsq["soc"][2] - cross["soc"][2],
        ]
    return Directions(affine=aff, combined=_newton(it, sc, fac, res, rc), gap=g)


def _step_length(it: _Iteration, st, sc: Scaling, d: Direction, g):
    """The step along ``d``: a fraction of the way to the cones' boundaries (smaller near the
    end, :func:`_precision_settings`), at most one."""
    cfg = it.cfg
    near = g <= it.near_gap * (1.0 + jnp.abs(st.x.s))
    frac = jnp.where(near, it.step_fraction, 0.99)
    alpha = jnp.minimum(
        1.0,
        frac
        * jnp.minimum(
            _max_step(cfg, sc, st.z, d.dz, True), _max_step(cfg, sc, st.lam, d.dl, False)
        ),
    )
    return _barrier(alpha)


def _take_step(it: _Iteration, st, d: Direction, alpha) -> Taken:
    """The step ``alpha`` along ``d``, refused where the state has stopped or the new point is
    not finite (a non-finite step is retried once with the Schur complement's lost pivots
    lifted, :func:`jaxstab.solvers.socp.newton.factor`; a second one stops the problem)."""
    cfg = it.cfg
    new = Iterate(
        x=jax.tree_util.tree_map(_step_by(alpha), st.x, d.dx),
        y=st.y + alpha[None] * d.dy,
        z=jax.tree_util.tree_map(_step_by(alpha), st.z, d.dz),
        lam=jax.tree_util.tree_map(_step_by(alpha), st.lam, d.dl),
    )
    finite = jnp.isfinite(new.x.s) & jnp.isfinite(_gap(cfg, new.z, new.lam))
    finite &= jnp.all(jnp.isfinite(new.y), axis=0)
    stopped = st.done
    keep = stopped | ~finite
    moved = tree_where(keep, Iterate(x=st.x, y=st.y, z=st.z, lam=st.lam), new)
    retry = ~stopped & ~finite & (st.lift == 0)
    bad = st.bad | (~stopped & ~finite & ~retry)
    lift = jnp.maximum(st.lift, retry.astype(cfg.dtype))
    iters = st.iters + (~stopped & (finite | retry)).astype(jnp.int32)
    return Taken(moved, finite, keep, retry, bad, lift, iters)


def _lower_bound(it: _Iteration, st, moved: Iterate, dirs: Directions):
    """``(xb, lo)``: the best balanced point among the new iterate and the full Newton steps
    of the predictor and the corrector (any forces attain their margin), each corrected twice:
    least-norm, and weighted by the room of each contact and grip variable
    (:func:`~jaxstab.solvers.socp.certificate.room_weights`), which keeps the rows that set the margin."""
    mp, h, cfg = it.mp, it.h, it.cfg
    x = st.x
    wts = room_weights(mp, h, moved.x, cfg.has_soc, cfg.lp_keys)
    Lw = weighted_factor(mp, wts, cfg.floor_rel, cfg.tiny)
    xb_, lo_ = balanced_point(mp, h, st.L0, moved.x, cfg.has_soc, cfg.lp_keys)
    dx_a, dx = dirs.affine.dx, dirs.combined.dx
    for xc, L, wv in (
        (moved.x, Lw, wts),
        (jax.tree_util.tree_map(jnp.add, x, dx_a), st.L0, None),
        (jax.tree_util.tree_map(jnp.add, x, dx_a), Lw, wts),
        (jax.tree_util.tree_map(jnp.add, x, dx), st.L0, None),
        (jax.tree_util.tree_map(jnp.add, x, dx), Lw, wts),
    ):
        xc_b, lo_c = balanced_point(mp, h, L, xc, cfg.has_soc, cfg.lp_keys, wv)
        better = lo_c > lo_
        xb_ = tree_where(better, xc_b, xb_)
        lo_ = jnp.where(better, lo_c, lo_)
    return xb_, lo_


def _upper_bound(it: _Iteration, st, moved: Iterate, dirs: Directions):
    """``(hi, y_hi)``: the best weak-duality bound (any ``y`` gives one) among the new
    multipliers, those that fit its cone multipliers best, and the full steps, each pulled
    back where it has no completion towards the dual point that proved the bound so far
    (:func:`~jaxstab.solvers.socp.certificate.repaired_dual_bound`)."""
    mp, cfg, y = it.mp, it.cfg, st.y
    cands = [
        moved.y,
        multipliers_of(mp, st.L0, moved.lam),
        y + dirs.affine.dy,
        y + dirs.combined.dy,
    ]
    hi_, y_hi_ = jnp.full((cfg.batch,), jnp.inf, cfg.dtype), st.y_hi
    d_ok = cone_deficits(mp, st.y_hi)
    for yc in cands:
        u, yu = repaired_dual_bound(mp, yc, moved.lam, st.y_hi, d_ok)
        better = u < hi_
        hi_ = jnp.where(better, u, hi_)
        y_hi_ = jnp.where(better[None], yu, y_hi_)
    return hi_, y_hi_


def _certified_state(it: _Iteration, st, taken: Taken, near, bounds: Bounds, alpha) -> State:
    """The new state: the step ``taken``, the certificate's best bounds updated with this
    iteration's ``bounds``, and the stopping rules."""
    keep, moved, tol = taken.keep, taken.moved, it.tol
    # every live problem takes them (each bound holds at any point; far from the end they
    # seldom improve, but a problem whose iterates drift before the gap is small keeps
    # what they proved: 0.1% more float64 problems certified); stalling is counted near
    # the end only
    xb = tree_where(~keep, bounds.xb, st.best_x)
    lo = jnp.where(~keep, bounds.lo, st.lo)
    hi = jnp.where(~keep, bounds.hi, jnp.inf)
    y_hi = jnp.where(~keep, bounds.y_hi, st.y_hi)
    hi = jnp.where(keep, jnp.inf, hi)
    live = ~keep
    up = live & (lo > st.lo)
    down = live & (hi < st.hi)
    best_x = tree_where(up, xb, st.best_x)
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
        _gap(it.cfg, moved.z, moved.lam) <= 1e3 * tol * (1.0 + jnp.abs(moved.x.s))
    )
    failed = ~taken.finite & ~taken.retry
    done = st.done | failed | conv | stall | stale | (taken.iters >= it.max_iterations)
    return State(
        x=moved.x,
        y=moved.y,
        z=moved.z,
        lam=moved.lam,
        done=done,
        bad=taken.bad,
        iters=taken.iters,
        inconsistent=st.inconsistent,
        L0=st.L0,
        stale=stale_count,
        lo=new_lo,
        hi=new_hi,
        y_hi=new_y_hi,
        best_x=best_x,
        conv=conv,
        lift=taken.lift,
    )


def _step(it: _Iteration, st: State) -> State:
    """One iteration: residuals, scaling, the factored Newton system, the predictor and
    corrector directions, the step, and the certificate at the new iterate (problems that
    stopped keep theirs)."""
    mp, cfg = it.mp, it.cfg
    res = _residuals(mp, it.h, st.x, st.y, st.z, st.lam)
    sc = _scalings(cfg, st.z, st.lam)
    fac = factor(mp, sc.D, sc.nt, mp.grips, cfg.floor_rel, cfg.tiny, st.lift)
    dirs = _directions(it, st, sc, fac, res)
    alpha = _step_length(it, st, sc, dirs.combined, dirs.gap)
    taken = _take_step(it, st, dirs.combined, alpha)
    near = ~taken.keep & (dirs.gap <= it.near_gap * (1.0 + jnp.abs(st.x.s)))
    xb, lo = _lower_bound(it, st, taken.moved, dirs)
    hi, y_hi = _upper_bound(it, st, taken.moved, dirs)
    return _certified_state(it, st, taken, near, Bounds(xb, lo, hi, y_hi), alpha)


def iteration_kernels(nd, cone, sides, max_iterations, tol, refine=None) -> Parts:
    """The iteration's functions on the batch ``nd`` (a chunk or a gathered part of one):
    ``(residuals, step)``."""
    mp = Maps(nd, cone, sides)
    h = mp.h()
    cfg = iteration_config(mp, h)
    prec = _precision_settings(cfg.dtype)
    it = _Iteration(
        mp=mp,
        h=h,
        cfg=cfg,
        max_iterations=max_iterations,
        tol=tol,
        refine=prec.refinements if refine is None else refine,
        step_fraction=prec.step_fraction,
        near_gap=prec.near_gap,
    )
    residuals = lambda x, y, z, lam: _residuals(mp, h, x, y, z, lam)
    return Parts(residuals=residuals, step=functools.partial(_step, it))


def lagrangian(nd, cone, sides, x, y, lam):
    """``y'(A x - b) + lam'(G x - h)``: the data-dependent part of the Lagrangian (batch-last).

    The margin's derivative with respect to the data is minus this function's (envelope
    theorem for ``min -s``), evaluated at the fixed optimal primal-dual point.
    """
    mp = Maps(nd, cone, sides)
    x = primal_of(x)  # (the native kernel's points come as dicts)
    val = sum0(y * (mp.A(x) - mp.b))
    gx = mp.G(x)
    h = mp.h()
    for k in gx:
        if k == "soc":
            val = val + sum0(add_all([l * (g - hh) for l, g, hh in zip(lam[k], gx[k], h[k])]))
        else:
            val = val + sum_all(lam[k] * (gx[k] - h[k]))
    return val
