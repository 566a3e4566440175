"""The batched contact solve: sanitizing, chunks and packed rounds, the envelope-theorem JVP,
the contact problem as a kind of the solve pipeline (:class:`ContactKind`,
:mod:`jaxstab.solvers.pipeline`) and :func:`~jaxstab.solve_contact_margin`."""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.defaults import CONTACT_CHUNK
from jaxstab.problems.contact import Array, ContactProblem, flat_arrays, flat_host_arrays
from jaxstab.solvers.certify import certify_contact_answers
from jaxstab.solvers import driver
from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers import pinned as _pinned
from jaxstab.solvers import pipeline
from jaxstab.solvers.driver import Kernel
from jaxstab.solvers.options import SolverOptions, chunk_size_of
from jaxstab.solvers.socp import native as _native
from jaxstab.solvers.socp.ipm import ipm_result, ipm_start
from jaxstab.solvers.socp.kernels import iteration_kernels as iteration
from jaxstab.solvers.socp.kernels import lagrangian
from jaxstab.solvers.socp.normalize import INF_MARGIN, ITERATION_DATA, normalize, with_balance_of_s
from jaxstab.solvers.status import status_codes

CONES = ("exact", "pyramid")  # the friction-cone models


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactSolution:
    """What :func:`~jaxstab.solve_contact_margin` returns; ``...`` is the batch shape.

    Attributes:
      margin: Shape ``(...)``. The contact margin in ``(-1, 1]`` (module docstring);
        ``>= 0`` exactly when the object is held. Differentiable.
      stable: Shape ``(...)``, bool. ``margin >= 0`` with a usable status.
      forces: Shape ``(..., c, 3)``. Optimal contact forces on the object, world frame (N).
      wrenches: Shape ``(..., 6k)``. Optimal grip wrenches (grip frames); ``(..., 0)`` without
        grips.
      status: Shape ``(...)``, int32: a :class:`~jaxstab.Status` code (``CONVERGED``,
        ``MAX_ITERATIONS`` (margin is that of the last primal-feasible iterate: a lower bound
        up to round-off), ``INFEASIBLE`` (no balancing forces exist even with unbounded
        adhesion: the contacts cannot span the wrench; margin ``-1``), ``INVALID_INPUT``,
        ``NUMERICAL_ERROR``, ``CERTIFIED``).
      iterations: Shape ``(...)``, int32. Interior-point iterations used.
      raw_margin: Shape ``(...)``. ``s*`` itself (``-1e30`` where infeasible).
    """

    margin: Array
    stable: Array
    forces: Array
    wrenches: Array
    status: Array
    iterations: Array
    raw_margin: Array


def _raw_batch_last(a):
    """Flat batch-first arrays of one chunk -> the raw dict of :mod:`~jaxstab.solvers.socp.normalize`."""
    T = lambda x: jnp.moveaxis(x, 0, -1)
    pts, nrm = T(a["points"]), T(a["normals"])  # (c, 3, B)
    N = [nrm[:, k] for k in range(3)]
    inv = jax.lax.rsqrt(jnp.maximum(N[0] ** 2 + N[1] ** 2 + N[2] ** 2, jnp.finfo(pts.dtype).tiny))
    raw = dict(
        P=[pts[:, k] for k in range(3)],
        N=[v * inv for v in N],
        mu=T(a["friction"]),
        wext=T(a["external_wrench"]),
        ref=T(a["reference_point"]),
        fmax=None if a["max_normal_force"] is None else T(a["max_normal_force"]),
    )
    if a["grasp_matrix"] is not None:
        raw.update(Gg=T(a["grasp_matrix"]), wlo=T(a["wrench_lo"]), whi=T(a["wrench_hi"]))
        if a["jacobian_t"] is not None:
            raw.update(
                JT=T(a["jacobian_t"]),
                tlo=T(a["torque_lo"]),
                thi=T(a["torque_hi"]),
                toff=T(a["torque_offset"]),
            )
    return raw


def _sanitize(a):
    """Flags invalid problems (non-finite, negative friction or limits, lo > hi, zero normal)
    and replaces them by a harmless problem (batch-first flat arrays)."""
    B = a["points"].shape[0]
    bad = jnp.zeros((B,), bool)
    for v in a.values():
        if v is not None:
            bad |= ~jnp.all(jnp.isfinite(v.reshape(B, -1)), axis=1)
    bad |= jnp.any(a["friction"] < 0, axis=1)
    bad |= jnp.any(jnp.sum(a["normals"] ** 2, axis=-1) < 1e-12, axis=1)
    if a["max_normal_force"] is not None:
        bad |= jnp.any(a["max_normal_force"] < 0, axis=1)
    for lo, hi in (("wrench_lo", "wrench_hi"), ("torque_lo", "torque_hi")):
        if a[lo] is not None and a[lo].shape[1]:
            bad |= jnp.any(a[lo] > a[hi], axis=1)
    c = a["points"].shape[1]
    dtype = a["points"].dtype
    ang = 2 * np.pi * np.arange(c) / c
    safe = dict(
        points=np.stack([np.cos(ang), np.sin(ang), np.zeros(c)], -1),
        normals=np.tile([0.0, 0.0, 1.0], (c, 1)),
        friction=np.full(c, 0.5),
        external_wrench=np.array([0, 0, -1.0, 0, 0, 0]),
        reference_point=np.zeros(3),
        max_normal_force=np.full(c, 10.0),
    )
    out = {}
    for k, v in a.items():
        if v is None:
            out[k] = None
            continue
        if k in safe:
            sv = jnp.asarray(safe[k], dtype)
        elif k in ("wrench_lo", "torque_lo"):
            sv = jnp.full(v.shape[1:], -1.0, dtype)
        elif k in ("wrench_hi", "torque_hi"):
            sv = jnp.full(v.shape[1:], 1.0, dtype)
        elif k == "grasp_matrix":
            sv = jnp.tile(jnp.eye(6, dtype=dtype), (1, v.shape[-1] // 6))
        else:
            sv = jnp.zeros(v.shape[1:], dtype)
        mask = bad.reshape((B,) + (1,) * (v.ndim - 1))
        out[k] = jnp.where(mask, sv, jnp.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0))
    return bad, out


def default_tolerance(dtype, backend: str = "jax") -> float:
    """The contact solver's certificate tolerance when ``SolverOptions.tolerance`` is
    ``None``: the native kernel computes in float64 for either input dtype."""
    if backend == "native":
        return _native.DEFAULT_TOLERANCE
    return 1e-8 if dtype == jnp.float64 else 1e-4


def chunk_data(a):
    """``(invalid, raw, nd)`` of one chunk's flat batch-first arrays."""
    invalid, a = _sanitize(a)
    raw = _raw_batch_last(a)
    return invalid, raw, normalize(raw)


def _chunk_outputs(invalid, raw, nd, result):
    x, y, lam, s, conv, bad, iters, inconsistent = result
    infeasible = inconsistent & ~invalid
    unusable = invalid | infeasible
    status = status_codes(conv, bad, infeasible=infeasible, invalid=invalid)
    s = jnp.where(unusable, INF_MARGIN, s)
    W = nd["W"]
    # forces f = W (x_n n + mu (u1 t1 + u2 t2)), world frame, (c, 3, B)
    N, T1, T2, mu = raw["N"], nd["T1"], nd["T2"], raw["mu"]
    xn = x.n + x.s[None]  # the solver's x.n is xi = x_n - s
    f = jnp.stack(
        [W[None] * (xn * N[k] + mu * (x.u1 * T1[k] + x.u2 * T2[k])) for k in range(3)],
        axis=1,
    )
    zero = lambda t: jnp.where(_linalg.lead(unusable, t), 0.0, t)
    y = zero(y)
    lam = jax.tree_util.tree_map(zero, lam)
    xw = jax.tree_util.tree_map(zero, x)
    wr = W[None] * x.w if x.w is not None else jnp.zeros((0, W.shape[0]), W.dtype)
    T = lambda t: jnp.moveaxis(t, -1, 0)
    return (
        T(s),
        T(f),
        T(wr),
        T(status),
        T(iters),
        jax.tree_util.tree_map(T, xw),
        T(y),
        jax.tree_util.tree_map(T, lam),
    )


def contact_kernel(cone, sides, max_it, tol) -> Kernel:
    """The contact interior point as a :class:`~jaxstab.solvers.driver.Kernel`. Inputs: a
    chunk of the flat batch-first arrays of :func:`~jaxstab.problems.contact.flat_arrays`
    (``None`` where absent); outputs: :func:`_chunk_outputs`'s."""

    def init(a):
        _, _, nd = chunk_data(a)
        nd = {k: v for k, v in with_balance_of_s(nd).items() if k in ITERATION_DATA}
        return None, nd, ipm_start(nd, cone, sides, max_it, tol)

    def step(nd):
        return iteration(nd, cone, sides, max_it, tol)[1]

    def running(st):
        return ~st.done

    def finish(a, aux, st):
        invalid, raw, nd = chunk_data(a)
        return invalid, raw, nd, ipm_result(nd, cone, sides, tol, st)

    def answer(a, aux, result):
        return _chunk_outputs(*result)

    return Kernel(init, step, running, finish, answer)


# A small chunk's iteration has a fixed cost that hardly shrinks with the number of problems
# still running in it, so gathering a chunk's slow problems into a smaller batch gains little
# there. With several small chunks the batch is solved in rounds instead
# (:func:`jaxstab.solvers.driver.run_packed`): the running problems of the whole batch are
# packed into full chunks, and each chunk iterates until at most half of its problems still
# run. Large chunks (accelerators) keep the gathering inside each chunk. The whole batch's
# data and state then stay in memory between rounds, which is faster on few cores. A batch of
# a single small chunk is solved in rounds too: then every compiled program holds one copy of
# the iteration (the gathering holds two, one per batch size), so it compiles faster
# (`tools/contact_hlo_size.py` counts the optimized HLO).
GATHER_MAX_CHUNK = 1024


def _solve(static, arrays):
    """The flat batch ``arrays`` solved; ``static = (cone, sides, max_it, compact, tol, chunk,
    shard, gather)``. Returns ``(s, f, wr, status, iters, x, y, lam)``, batch-first."""
    cone, sides, max_it, compact, tol, chunk, shard, gather = static
    kernel = contact_kernel(cone, sides, max_it, tol)
    pack_from = 1 if gather else np.inf
    run_batch = lambda a: driver.run(
        kernel, a, chunk, first=min(compact, max_it), pack_from=pack_from
    )
    return driver.run_sharded(run_batch, arrays) if shard else run_batch(arrays)


def _value_tangent(static, arrays, darrays, outs):
    cone, sides = static[:2]
    s, f, wr, status, iters, x, y, lam = outs
    consts = jax.tree_util.tree_map(jax.lax.stop_gradient, (x, y, lam))
    T = lambda t: jnp.moveaxis(t, 0, -1)
    xb, yb, lamb = jax.tree_util.tree_map(T, consts)

    def lag(a):
        nd = normalize(_raw_batch_last(a))
        return lagrangian(nd, cone, sides, xb, yb, lamb)

    # arrays that are None have no tangent; drop them from the jvp
    keys = [k for k, v in arrays.items() if v is not None]
    prim = {k: arrays[k] for k in keys}
    tan = {k: darrays[k] for k in keys}

    def lag_dict(p):
        full = dict(arrays)
        full.update(p)
        return lag(full)

    _, dl = jax.jvp(lag_dict, (prim,), (tan,))
    return jnp.where(s <= INF_MARGIN, 0.0, -dl)


_solve_flat = driver.envelope_jvp(_solve, _value_tangent)


def jax_static(cone: str, sides: int, opts: SolverOptions, dtype) -> tuple:
    """The static arguments of the JAX kernel's jitted solve (:func:`solve_flat_jit`) for a
    call of :func:`~jaxstab.solve_contact_margin` on ``dtype`` data (``sides`` 0 for the exact cone):
    ``(cone, sides, max_it, compact, tol, chunk, shard, gather)``. (tools/contact_hlo_size.py
    lowers the kernel with them.)"""
    tol = opts.tolerance if opts.tolerance is not None else default_tolerance(dtype)
    chunk = chunk_size_of(opts, cpu=CPU_CHUNK, accelerator=ACCELERATOR_CHUNK)
    return (
        cone,
        int(sides),
        int(opts.max_iterations),
        int(opts.compact_after),
        float(tol),
        chunk,
        bool(opts.shard),
        chunk <= GATHER_MAX_CHUNK,
    )


_LIMITS = (
    "grasp_matrix",
    "jacobian_t",
    "torque_lo",
    "torque_hi",
    "wrench_lo",
    "wrench_hi",
    "external_wrench",
    "torque_offset",
)


def _limit_arrays(a, xp):
    """The grip rows of the flat arrays ``a`` as :func:`jaxstab.solvers.pinned.reduce_pinned`
    takes them (no torque rows: ``n = 0``)."""
    G = a["grasp_matrix"]
    B, m = G.shape[0], G.shape[-1]
    empty = xp.zeros((B, 0), G.dtype)
    JT = a["jacobian_t"] if a["jacobian_t"] is not None else xp.zeros((B, 0, m), G.dtype)
    tlo = a["torque_lo"] if a["jacobian_t"] is not None else empty
    thi = a["torque_hi"] if a["jacobian_t"] is not None else empty
    toff = a["torque_offset"] if a["jacobian_t"] is not None else empty
    if toff is None:
        toff = xp.zeros(tlo.shape, G.dtype)
    return (G, JT, tlo, thi, a["wrench_lo"], a["wrench_hi"], a["external_wrench"], toff)


def _with_limits(a, limits):
    """``a`` with the grip rows ``limits`` (the 8 arrays of :func:`_limit_arrays`) put back."""
    out = dict(a)
    for k, v in zip(_LIMITS, limits):
        if k in ("jacobian_t", "torque_lo", "torque_hi", "torque_offset"):
            if a["jacobian_t"] is None:
                continue
        out[k] = v
    return out


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5, 6, 7))
def solve_flat_jit(cone, sides, max_it, compact, tol, chunk, shard, gather, arrays):
    """The jitted JAX solve of :func:`~jaxstab.solve_contact_margin` for the static arguments
    of :func:`jax_static` (what :func:`jaxstab.solvers.pipeline.solve_flat` runs; the tools
    lower it)."""
    static = (cone, sides, max_it, compact, tol, chunk, shard, gather)
    kind = ContactKind(cone, sides if cone == "pyramid" else 8)
    return pipeline.solve_pinned(kind, lambda a: _solve_flat(static, a), arrays)


def _solve_native(static, arrays):
    """The flat batch ``arrays`` solved by the native kernel (one foreign call per device; the
    kernel splits the batch over the host's cores); ``static = (cone, sides, max_it, tol,
    threads, shard)``. Returns :func:`_solve`'s outputs."""
    cone, sides, max_it, tol, threads, shard = static
    run_batch = lambda a: driver.run_whole(_native.kernel(sides, max_it, tol, threads), a)
    return driver.run_sharded(run_batch, arrays) if shard else run_batch(arrays)


_solve_flat_native = driver.envelope_jvp(_solve_native, _value_tangent)


# The contact solver's default chunk sizes (their home and measurement: jaxstab.defaults).
CPU_CHUNK, ACCELERATOR_CHUNK = CONTACT_CHUNK


_OUTPUTS = ("raw_margin", "forces", "wrenches", "status", "iterations")


@dataclasses.dataclass(frozen=True)
class ContactKind:
    """The contact problem as a problem kind of the solve pipeline
    (:mod:`jaxstab.solvers.pipeline`): flat data the dict of
    :func:`~jaxstab.problems.contact.flat_arrays`, answers ``(s, forces, wrenches, status,
    iterations)``; ``cone`` and ``pyramid_sides`` as :func:`~jaxstab.solve_contact_margin`'s."""

    cone: str = "exact"
    pyramid_sides: int = 8
    solution = ContactSolution

    @property
    def sides(self) -> int:
        """The kernels' ``sides``: ``0`` for the exact cones."""
        return int(self.pyramid_sides) if self.cone == "pyramid" else 0

    def prepare(self, problem, xp, scan: bool = True) -> pipeline.Prepared:
        prepare = flat_host_arrays if xp is np else flat_arrays
        batch, total, c, m, n, dtype, arrays = prepare(problem)
        return pipeline.Prepared(batch, np.dtype(dtype), arrays, (c, m, n))

    def tolerance(self, opts: SolverOptions, backend: str, dtype) -> float:
        return opts.tolerance if opts.tolerance is not None else default_tolerance(dtype, backend)

    def chunk_size(self, opts: SolverOptions) -> int:
        return chunk_size_of(opts, cpu=CPU_CHUNK, accelerator=ACCELERATOR_CHUNK)

    def may_pin(self, flat, zero_width_limits):
        return True

    def limits(self, flat, xp):
        # (no-op without grips)
        return None if flat["grasp_matrix"] is None else _limit_arrays(flat, xp)

    def with_limits(self, flat, limits):
        return _with_limits(flat, limits)

    def restore(self, flat, answers, elim, some, xp):
        # The pinned grip wrenches act as known loads on the object and count in the load
        # scale ``W``; the grip wrenches are mapped back.
        wr = answers[2]
        out = xp.where(some[:, None], _pinned.restore_wrenches(wr, elim, xp), wr)
        answers[2] = out.astype(wr.dtype) if xp is np else out
        return answers

    def infeasible_value(self, dtype):
        return INF_MARGIN

    def static(self, opts: SolverOptions, backend: str, dtype):
        if backend == "jax":
            return backend, jax_static(self.cone, self.sides, opts, dtype)
        tol = float(self.tolerance(opts, "native", dtype))
        threads = pipeline.native_threads(opts)
        max_it = int(opts.max_iterations)
        return backend, (self.cone, self.sides, max_it, tol, threads, bool(opts.shard))

    def solve(self, static, flat):
        backend, static = static
        return (_solve_flat if backend == "jax" else _solve_flat_native)(static, flat)

    def solve_host(self, opts: SolverOptions, prep, flat):
        # one compiled call per bucket of batch sizes (:func:`native_bucket`)
        c, m, _ = prep.dims
        tol = self.tolerance(opts, "native", prep.dtype)
        threads = pipeline.native_threads(opts)
        max_it = int(opts.max_iterations)
        return _native.eager_calls(
            flat, prep.total, c, m, prep.dtype, self.sides, max_it, tol, threads
        )

    def check_host(self, problem, answers):
        pass  # (the preparation checked every value)

    def outputs(self, answers, xp) -> dict:
        s = answers[0]
        margin = xp.where(s <= INF_MARGIN, -1.0, _phi(s, xp))
        margin = margin.astype(s.dtype) if xp is np else margin
        return dict(zip(_OUTPUTS, answers), margin=margin)

    def output_shapes(self, prep) -> dict:
        c, m, _ = prep.dims
        shapes = dict(raw_margin=(), forces=(c, 3), wrenches=(m,), status=(), iterations=())
        return dict(shapes, margin=())

    def certify(self, problem, prep, outs: dict, opts: SolverOptions) -> dict:
        margin, s, f, wr, status = certify_contact_answers(
            problem,
            self.cone,
            int(self.pyramid_sides),
            outs["margin"],
            outs["raw_margin"],
            outs["forces"],
            outs["wrenches"],
            outs["status"],
            opts,
        )
        return dict(outs, margin=margin, raw_margin=s, forces=f, wrenches=wr, status=status)


def _phi(s, xp=jnp):
    """The raw margin ``s*`` mapped into ``(-1, 1]`` (module docstring of
    :mod:`jaxstab.problems.contact`); ``xp`` is ``jax.numpy`` or ``numpy``."""
    neg = xp.minimum(s, 0.0)
    return xp.where(s >= 0, s, neg / (1.0 - neg))


def solve_contact_margin(
    problem: ContactProblem,
    *,
    cone: str = "exact",
    pyramid_sides: int = 8,
    certify: bool = False,
    options: Optional[SolverOptions] = None,
) -> ContactSolution:
    r"""Solves a batch of contact-margin problems (module docstring: the definition).

    Args:
      problem: a :class:`ContactProblem` of any batch shape ``(...)``.
      cone: ``"exact"`` (second-order cones, solved natively) or ``"pyramid"`` (inscribed
        pyramids with ``pyramid_sides`` faces: an LP; conservative, ``margin_pyramid <=
        margin_exact``).
      pyramid_sides: faces of each pyramid, ``>= 3``; the pyramid keeps ``cos(pi / p)`` of
        the cone's friction in its worst direction.
      certify: re-solve on the host, in float64, every problem whose ``|margin|`` is below
        ``options.certify_tolerance`` or whose status is not ``CONVERGED``, with Clarabel
        (exact) or HiGHS (pyramid), and use that answer (status ``CERTIFIED``). Needs
        concrete input; replaced margins carry no gradient.
      options: :class:`~jaxstab.SolverOptions` (``backend``, ``max_iterations``,
        ``tolerance``, ``chunk_size``, ``compact_after``, ``certify_tolerance``, ``shard``,
        ``threads``). ``backend="native"`` (the default on a CPU where the library is built)
        solves in float64 whatever the input dtype, its ``tolerance`` defaulting to ``1e-8``,
        the batch split over ``threads`` host threads (``chunk_size`` and ``compact_after``
        do not apply); ``backend="jax"`` (the default on accelerators) solves in the input
        dtype, ``tolerance`` defaulting to ``1e-4`` in float32 and ``1e-8`` in float64.

    Returns:
      A :class:`ContactSolution`. ``jax.grad`` / ``jax.jvp`` of ``margin`` give the
      envelope-theorem derivative at the optimal primal-dual solution.

    What a status guarantees, in either dtype and on either backend: ``margin`` is always the
    margin that the returned ``forces`` and ``wrenches`` attain (they are corrected to balance
    the load exactly, up to round-off), so it is a lower bound of the exact margin up to
    round-off. (The JAX kernel uses no point whose corrected forces leave more than ``1e-3``
    of the load unbalanced, as float32 forces that have grown to many times the load can:
    where a problem has no other point, its ``margin`` is ``-1``.) ``CONVERGED`` adds a
    weak-duality upper bound within ``tolerance * (1 + |raw_margin|)`` of it, from a dual
    point that satisfies the dual equations exactly (up to round-off): the margin is then
    within that tolerance below the exact one. Any other status gives the lower bound only.

    In float32 (``backend="jax"``, the accelerators' default) this reads: a ``CONVERGED``
    ``raw_margin`` lies within ``1e-4 * (1 + |raw_margin|)`` below the exact margin of the
    float32 data and never above it by more than the round-off of the balance (about
    ``1e-6`` of the load); so ``stable`` is the exact verdict whenever ``raw_margin`` is not in
    ``[-1e-4 (1 + |raw_margin|), 0)``, and in that band a stable verdict can only be missed,
    never granted wrongly (up to round-off). Any other status: ``margin`` is still a lower
    bound (a ``stable`` verdict still holds), but a problem reported unstable may be stable;
    ``certify=True`` re-solves those in float64. With default tolerances nearly every
    problem of the benchmark families ends ``CONVERGED`` (the rest ``MAX_ITERATIONS``, no
    ``NUMERICAL_ERROR``; the rates per family, dtype and backend are in
    ``benchmarks/RESULTS.md``, counted by ``tools/contact_statuses.py``), and converged verdicts
    agree with Clarabel's on every problem compared. The Newton directions lose
    accuracy below a duality gap of about the square root of the dtype's epsilon, so a
    ``tolerance`` much below ``1e-4`` in float32 (``1e-8`` in float64) leaves more problems
    uncertified (``certify=True`` re-solves them).

    Raises:
      ValueError: called eagerly on wrong shapes, non-finite values, non-unit normals,
        negative friction or ``max_normal_force``, ``lo > hi``, an unknown ``cone`` (the
        message names the argument). Inside ``jit`` bad values give ``INVALID_INPUT``.
    """
    if cone not in CONES:
        raise ValueError(f"cone: expected one of {CONES}, got {cone!r}")
    if not (isinstance(pyramid_sides, (int, np.integer)) and pyramid_sides >= 3):
        raise ValueError(f"pyramid_sides: expected an int >= 3, got {pyramid_sides!r}")
    kind = ContactKind(cone, int(pyramid_sides))
    return pipeline.solve(kind, problem, options, certify=certify)
