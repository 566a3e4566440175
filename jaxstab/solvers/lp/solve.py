"""The batched grasp-margin solver: a primal-dual interior-point method written for tiny LPs.

The margin LP of :class:`~jaxstab.GraspProblem` is solved in four steps.

1. **Normalize.** Every limit row ``lo_i <= v_i <= hi_i`` (``v = J^T w + tau_offset`` for a
   torque, ``v = w`` for a grip-wrench component) is divided by its half-width
   ``sigma_i = max(r_i, delta_i)``, so that both of its constraints read
   ``g_i(w) >= s`` with ``g_i`` the normalized slack: ``(hi_i - v_i) / sigma_i`` and
   ``(v_i - lo_i) / sigma_i``. The margin is then ``max_w min(1, min_i g_i(w))`` subject to the
   balance ``G w + w_ext = 0``, and every number the solver sees is of order one.
2. **Eliminate the balance.** With the wrench variables in units of their box half-widths and
   each balance row scaled to unit norm (so that nothing below depends on the units of the
   data), a Householder QR of the normalized ``G^T`` (unrolled, once per problem) gives
   an orthonormal basis ``N`` of the null space of ``G`` and the least-norm particular
   solution ``w_p``; with ``w = w_p + N z`` the LP has ``6k - 5`` free variables ``(z, s)``
   and only inequalities. The identity rows of the wrench box become the rows of ``N``: the
   box is never materialized as a matrix.
3. **Solve.** Mehrotra's predictor-corrector interior-point method, started from a point that
   is strictly primal feasible (``z = 0`` and ``s`` below every slack) and exactly dual
   feasible (equal multipliers), so both residuals stay at round-off (the primal one is fed
   back into the steps, the dual one enters the certificate) and the duality gap, which is in
   margin units, bounds the error of the returned margin. Each variable ``z_a`` is scaled by
   a power of two so that its column has unit norm. Each iteration forms
   the ``(6k-5)``-square normal matrix and factors it with an unrolled Cholesky, vectorized
   over the batch (batch-last layout, see :mod:`jaxstab.solvers.linalg`), so no LAPACK call is made
   per problem. The batch is processed in chunks; converged problems are frozen, and a few
   slow problems do not keep a chunk iterating: they finish in a smaller batch, or, on small
   (CPU) chunks, packed with the slow problems of the other chunks
   (:func:`jaxstab.solvers.driver.run_packed`).
4. **Polish.** The final point is projected onto the face of the rows it identifies as
   active (where that set is right, its margin is then exact to round-off; otherwise the
   interior point's own point is kept, within the gap), the multipliers are corrected so that weak
   duality bounds the optimum, and the few problems neither certificate covers are tried at
   the vertex of their largest multipliers (:func:`~jaxstab.solvers.lp.polish.polish_point`).

Gradients come from the envelope theorem (docs/architecture.md): the optimal value's derivative with
respect to any problem data is the derivative of the Lagrangian at the optimal primal and dual
solution, computed by a custom JVP (so forward and reverse mode both work) without
differentiating the iterations.

Conventions on edge cases (documented in :func:`~jaxstab.solve_margin`):

* A limit of zero width (``lo == hi``) has ``r = 0``: it pins its value and does not limit
  ``s``. Such rows are eliminated exactly before a kernel sees the problem (a pinned wrench
  component is substituted, a pinned torque solved for one wrench component;
  :mod:`jaxstab.solvers.pinned`), and the answers mapped back, so both backends answer the
  LP above; pinned rows that contradict each other give ``INFEASIBLE``.
* ``s <= 1`` is a row of the LP, so the margin is at most ``1`` even when every limit has zero
  width.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.problems.grasp import GraspProblem, check_values, validate
from jaxstab.values import is_concrete
from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.certify import certify_grasp_answers
from jaxstab.solvers import driver
from jaxstab.solvers import pinned as _pinned
from jaxstab.solvers import pipeline
from jaxstab.solvers.driver import Kernel
from jaxstab.solvers.lp import native as _native
from jaxstab.solvers.lp.ipm import ipm_parts
from jaxstab.solvers.lp.polish import lagrangian, equality_multipliers, polish_point, slack_margin
from jaxstab.solvers.lp.setup import b_times_z, limit_values, setup_lp
from jaxstab.solvers.lp.smooth import chunk_smooth
from jaxstab.solvers.options import SolverOptions, backend_of, chunk_size_of
from jaxstab.solvers.status import Status, status_codes

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MarginSolution:
    """What :func:`~jaxstab.solve_margin` returns. ``...`` is the problem's batch shape.

    Attributes:
      margin: Shape ``(...)``. The optimal ``s`` of the margin LP (:func:`~jaxstab.solve_margin`): the fraction of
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


def default_tolerance(dtype) -> float:
    """The grasp LP's certificate tolerance when ``SolverOptions.tolerance`` is ``None``."""
    return 1e-10 if dtype == jnp.float64 else 1e-5


# The problem's fields in the order of the kernels' 8 flat arrays (``torque_offset`` last).
_FIELDS = (
    "grasp_matrix",
    "jacobian_t",
    "torque_lo",
    "torque_hi",
    "wrench_lo",
    "wrench_hi",
    "external_wrench",
)


def prepare(problem: GraspProblem, xp=jnp, scan: bool = True):
    """``(batch, m, n, dtype, flat)``: the problem validated (shapes always; values where
    concrete, ``scan=False``: not at all, see :func:`~jaxstab.problems.grasp.check_values`),
    in one floating dtype, broadcast and flattened to the 8 batch-first arrays of the kernels
    ``(G, J^T, tau_lo, tau_hi, w_lo, w_hi, w_ext, tau_offset)``. ``xp``: ``jax.numpy``, or
    ``numpy`` for concrete input (no per-shape XLA program is compiled; no copy where a field
    has its shape already)."""
    batch, m, n = validate(problem, scan)
    host = xp is np
    fields = [getattr(problem, f) for f in _FIELDS]
    if host:
        fields = [np.asarray(f) for f in fields]
    dtype = xp.result_type(*fields)
    if not xp.issubdtype(dtype, xp.floating):
        dtype = jnp.result_type(float)
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(dtype))
    toff = problem.torque_offset
    fields.append(xp.zeros((n,), dtype) if toff is None else toff)
    trailing = ((6, m), (n, m), (n,), (n,), (m,), (m,), (6,), (n,))
    total = int(np.prod(batch)) if batch else 1

    def flat(x, t):
        a = np.asarray(x).astype(dtype, copy=False) if host else jnp.asarray(x, dtype)
        if a.shape != batch + t:
            a = xp.broadcast_to(a, batch + t)
        return a.reshape((total,) + t)

    return batch, m, n, dtype, tuple(flat(f, t) for f, t in zip(fields, trailing))


def prepare_jax(problem: GraspProblem):
    """:func:`prepare` in JAX."""
    return prepare(problem, jnp)


def prepare_host(problem: GraspProblem, scan: bool = True):
    """:func:`prepare` in NumPy, for concrete input."""
    return prepare(problem, np, scan)


def sanitize(G, JT, tlo, thi, wlo, whi, wext, toff):
    """Flags invalid problems (NaN/inf, lo > hi) and replaces their data by a harmless one.

    Batch-first (flat batch ``(N, ...)``), applied once to the whole batch before it is cut
    into chunks: inside a chunk, XLA's CPU fusion would repeat the cleaning (a chain of
    selects per element) in every consumer of each array.
    """

    def bad_any(x):
        return jnp.any(~jnp.isfinite(x).reshape(x.shape[0], -1), axis=1)

    invalid = functools.reduce(
        jnp.logical_or, [bad_any(x) for x in (G, JT, tlo, thi, wlo, whi, wext, toff)]
    )
    if tlo.shape[-1]:
        invalid |= jnp.any(tlo > thi, axis=-1)
    invalid |= jnp.any(wlo > whi, axis=-1)
    m = G.shape[-1]
    eye = jnp.tile(jnp.eye(6, dtype=G.dtype), (1, m // 6))

    def fix(x, safe):
        flag = invalid.reshape(invalid.shape + (1,) * (x.ndim - 1))
        return jnp.where(flag, safe, jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0))

    G = fix(G, eye)
    JT = fix(JT, 0.0)
    tlo, thi = fix(tlo, -1.0), fix(thi, 1.0)
    wlo, whi = fix(wlo, -1.0), fix(whi, 1.0)
    return invalid, G, JT, tlo, thi, wlo, whi, fix(wext, 0.0), fix(toff, 0.0)


def chunk_setup(arrays):
    """``(inputs, setup)`` of one chunk (batch-last, data cleaned by :func:`sanitize`)."""
    # The chunk's slice of the batch, copied out once (_linalg.materialized): consumers that
    # read it through the loop's dynamic slice are not vectorized by XLA's CPU backend.
    inputs = _linalg.materialized(arrays)
    invalid, G, JT, tlo, thi, wlo, whi, wext, toff = inputs
    lo = jnp.concatenate([tlo, wlo], axis=0)
    hi = jnp.concatenate([thi, whi], axis=0)
    return inputs, setup_lp(G, JT, lo, hi, wext, toff)


def _chunk_answer(tol, inputs, setup, st, conv):
    """The answers of one chunk from the interior point's final state ``st`` and
    certificate ``conv``: the polish, then margins, wrenches, torques, statuses and the
    multipliers of the JVP rule."""
    invalid, G, JT, tlo, thi, wlo, whi, wext, toff = inputs
    z, conv, (lu, ll, lc) = polish_point(setup, st, tol, conv)
    st = st._replace(lu=lu, ll=ll, lc=lc, s=slack_margin(setup, z))
    torques, w = limit_values(setup, b_times_z(setup.bcol, z) if z else None)
    y = equality_multipliers(setup, G, JT, st.lu, st.ll)
    floor = jnp.finfo(w.dtype).min
    infeasible = setup.inconsistent & ~invalid
    status = status_codes(
        conv,
        st.bad,
        infeasible=infeasible,
        invalid=invalid,
        rank_deficient=setup.rank_deficient,
    )
    unusable = invalid | infeasible
    margin = jnp.where(unusable, floor, st.s)
    zero_p = jnp.zeros_like(st.lu)
    pu = jnp.where(unusable, zero_p, st.lu)
    pl = jnp.where(unusable, zero_p, st.ll)
    y = jnp.where(unusable, 0.0, y)
    return margin, w, torques, status, st.iters, pu, pl, y


def to_batch_last(arrays):
    return tuple(jnp.moveaxis(a, 0, -1) for a in arrays)


def jax_kernel(opts: SolverOptions, tol) -> Kernel:
    """The JAX interior point as a :class:`~jaxstab.solvers.driver.Kernel`. Inputs: a chunk of
    the 9 arrays of :func:`sanitize` (batch-first); outputs: :func:`_chunk_answer`'s."""
    max_it = opts.max_iterations

    def init(inputs):
        _, setup = chunk_setup(to_batch_last(inputs))
        state0 = ipm_parts(setup, opts, tol)[0]
        return setup, setup.iteration_data(), state0

    def step(data):
        make_step = ipm_parts(data, opts, tol)[1]
        return make_step((data.bcol, data.hu, data.hl))

    def running(st):
        return ~st.done & (st.iters < max_it)

    def finish(inputs, setup, st):
        return ipm_parts(setup, opts, tol)[3](st)

    def answer(inputs, setup, result):
        st, conv = result
        # (the chunk's inputs copied out again rather than kept through the iterations)
        outs = _chunk_answer(tol, _linalg.materialized(to_batch_last(inputs)), setup, st, conv)
        return tuple(jnp.moveaxis(o, -1, 0) for o in outs)

    return Kernel(init, step, running, finish, answer)


# The LP on chunks of at most this many problems (the CPU's) packs the slow problems of all
# chunks together (driver.run_packed), a batch of one chunk too (its program then holds one
# copy of the iteration instead of two); larger chunks (accelerators') shrink inside each
# chunk.
PACK_MAX_CHUNK = 2048


def _envelope_tangent(flat_primals, flat_tangents, w, pu, pl, y):
    """``dV`` for tangents of the flat (batch-first) data, at fixed primal-dual solution."""

    def lag(G, JT, tlo, thi, wlo, whi, wext, toff):
        # Invalid problems have zero multipliers; clean their data so that 0 * NaN cannot
        # leak into the tangent.
        G, JT, tlo, thi, wlo, whi, wext, toff = (
            jnp.where(jnp.isfinite(x), x, 0.0) for x in (G, JT, tlo, thi, wlo, whi, wext, toff)
        )
        lo = jnp.concatenate([tlo, wlo], axis=-1)
        hi = jnp.concatenate([thi, whi], axis=-1)
        data = to_batch_last((G, JT, lo, hi, wext, toff))
        return lagrangian(data, *to_batch_last((w, pu, pl, y)))

    consts = [jax.lax.stop_gradient(x) for x in (w, pu, pl, y)]
    w, pu, pl, y = consts
    _, dv = jax.jvp(lag, tuple(flat_primals), tuple(flat_tangents))
    return dv


def _solve(static, flat):
    """The flat batch ``flat`` (the 8 arrays of :func:`prepare`, batch-first) solved with
    ``static = (opts, temperature)`` (``temperature=None``: the LP; else the smooth margin).
    Returns ``(margin, w, torques, status, iterations, pu, pl, y)``, batch-first."""
    opts, temperature = static
    tol = opts.tolerance if opts.tolerance is not None else default_tolerance(flat[0].dtype)
    if backend_of(opts) == "native":
        # One chunk per device: the kernel splits its batch over the host's cores itself.
        kernel = _native.kernel(
            opts.max_steps, tol, opts.threads, temperature, opts.newton_iterations
        )
        run_batch = lambda arrays: driver.run_whole(kernel, arrays)
        return driver.run_sharded(run_batch, tuple(flat)) if opts.shard else run_batch(tuple(flat))
    chunk = chunk_size_of(opts)
    if temperature is None:
        kernel = jax_kernel(opts, tol)
        packs = chunk <= PACK_MAX_CHUNK and opts.compact_after < opts.max_iterations
        pack_from = 1 if packs else np.inf
        run_batch = lambda arrays: driver.run(
            kernel, arrays, chunk, first=opts.compact_after, pack_from=pack_from
        )
    else:
        smooth = functools.partial(chunk_smooth, opts, tol, float(temperature))
        run_batch = lambda arrays: driver.run_chunked(
            lambda ch: tuple(jnp.moveaxis(o, -1, 0) for o in smooth(to_batch_last(ch))),
            arrays,
            chunk,
        )
    arrays = sanitize(*flat)
    return driver.run_sharded(run_batch, arrays) if opts.shard else run_batch(arrays)


def _value_tangent(static, flat, d_flat, outs):
    margin, w, torques, status, iters, pu, pl, y = outs
    return _envelope_tangent(flat, d_flat, w, pu, pl, y)


_solve_flat = driver.envelope_jvp(_solve, _value_tangent)


def may_pin(flat, zero_width_limits: Optional[bool] = None) -> bool:
    """Whether the elimination of zero-width limits must be part of the solve of ``flat``
    (the 8 flat arrays): ``zero_width_limits`` when given; else, where the limits are
    concrete, whether one of them is pinned (read on the host for host data, reduced on the
    device to one flag for an accelerator's); else (traced) ``True``, and the program decides
    per batch (:func:`jaxstab.solvers.pipeline.solve_pinned`)."""
    if zero_width_limits is not None:
        return bool(zero_width_limits)
    lims = tuple(flat[2:6])
    if not all(isinstance(a, np.ndarray) for a in lims):
        if not all(is_concrete(a) for a in lims):
            return True
        if not all(d.platform == "cpu" for a in lims for d in a.devices()):
            return bool(_any_pinned(*lims))
    tlo, thi, wlo, whi = (np.asarray(a) for a in lims)
    return bool(np.any(_pinned.has_pinned(tlo, thi, wlo, whi, np)))


@jax.jit
def _any_pinned(tlo, thi, wlo, whi):
    return jnp.any(_pinned.has_pinned(tlo, thi, wlo, whi, jnp))


def _restore_pinned(flat, answers: list, elim, some, xp) -> list:
    """The wrenches (and torques) of reduced problems mapped back where ``some``."""
    w, torques = answers[1], answers[2]
    w2 = _pinned.restore_wrenches(w, elim, xp)
    t2 = xp.einsum("bnm,bm->bn", flat[1], w2) + flat[7]
    w_out = xp.where(some[:, None], w2, w)
    t_out = xp.where(some[:, None], t2, torques)
    if xp is np:
        w_out, t_out = w_out.astype(w.dtype), t_out.astype(torques.dtype)
    answers[1], answers[2] = w_out, t_out
    return answers


_OUTPUTS = ("margin", "wrenches", "torques", "status", "iterations")


@dataclasses.dataclass(frozen=True)
class GraspKind:
    """The grasp LP as a problem kind of the solve pipeline (:mod:`jaxstab.solvers.pipeline`):
    flat data the 8 arrays of :func:`prepare`, answers ``(margin, w, torques, status,
    iterations)``. ``temperature``: ``None`` for the LP, ``T > 0`` for
    :func:`~jaxstab.smooth_margin`."""

    temperature: Optional[float] = None
    solution = MarginSolution

    def prepare(self, problem, xp, scan: bool = True) -> pipeline.Prepared:
        batch, m, n, dtype, flat = prepare(problem, xp, scan)
        return pipeline.Prepared(batch, dtype, flat, (m, n))

    def tolerance(self, opts: SolverOptions, backend: str, dtype) -> float:
        return opts.tolerance if opts.tolerance is not None else default_tolerance(dtype)

    def chunk_size(self, opts: SolverOptions) -> int:
        return chunk_size_of(opts)

    def may_pin(self, flat, zero_width_limits):
        return may_pin(flat, zero_width_limits)

    def limits(self, flat, xp):
        return tuple(flat)

    def with_limits(self, flat, limits):
        return tuple(limits)

    def restore(self, flat, answers, elim, some, xp):
        return _restore_pinned(flat, answers, elim, some, xp)

    def infeasible_value(self, dtype):
        return np.finfo(dtype).min

    def static(self, opts: SolverOptions, backend: str, dtype):
        if backend == "native":
            threads = pipeline.native_threads(opts)
            return opts.with_execution(threads=threads), threads
        return opts, None

    def solve(self, static, flat):
        return _solve_flat((static[0], self.temperature), flat)

    def solve_host(self, opts: SolverOptions, prep, flat):
        # One ctypes call of the kernel on the host buffers
        # (:func:`jaxstab.solvers.lp.native.margin_lp_host`): nothing compiled, so a batch
        # of any size answers at once.
        tol = self.tolerance(opts, "native", prep.dtype)
        return _native.margin_lp_host(
            *flat, max_steps=opts.max_steps, tol=tol, threads=opts.threads, multipliers=False
        )[:5]

    def check_host(self, problem, answers):
        # The kernel checks every value itself (finite, lo <= hi: INVALID_INPUT), so the
        # host's scan of the values runs only where it found one wrong, for the same
        # ValueError as the other paths; where the input was valid before its cast to the
        # solver's dtype (a float64 1e300 in float32), the status stays, as under jit.
        if np.any(answers[3] == Status.INVALID_INPUT):
            check_values(problem)

    def outputs(self, answers, xp) -> dict:
        return dict(zip(_OUTPUTS, answers))

    def output_shapes(self, prep) -> dict:
        m, n = prep.dims
        return dict(margin=(), wrenches=(m,), torques=(n,), status=(), iterations=())

    def certify(self, problem, prep, outs: dict, opts: SolverOptions) -> dict:
        arrays = tuple(a.reshape(prep.batch + a.shape[1:]) for a in prep.flat)
        margin, w, torques, status = certify_grasp_answers(
            problem,
            arrays,
            jnp.asarray(outs["margin"]),
            jnp.asarray(outs["wrenches"]),
            jnp.asarray(outs["torques"]),
            jnp.asarray(outs["status"]),
            opts,
        )
        return dict(outs, margin=margin, wrenches=w, torques=torques, status=status)


def solve_margin(
    problem: GraspProblem,
    *,
    certify: bool = False,
    options: Optional[SolverOptions] = None,
    zero_width_limits: Optional[bool] = None,
) -> MarginSolution:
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
        is below ``options.certify_tolerance``, and every problem not ``CONVERGED`` whose
        margin is below it, and use HiGHS's answer for those (status ``CERTIFIED``), so that
        every verdict equals the exact LP's. (A margin at or above the tolerance is the value
        of a feasible point whatever the status, so its stable verdict is already exact.)
        Needs concrete (not traced) input; its replaced margins carry no gradient.
      options: :class:`SolverOptions`; ``None`` for the defaults.
      zero_width_limits: whether the batch may hold a limit of zero width (``lo == hi``),
        which the solver eliminates exactly before the kernel sees it. ``None`` (default):
        found out on the host where the limits are concrete CPU data; under ``jit`` (or on
        an accelerator) the compiled program holds the elimination and takes it only for a
        batch that needs it, at some compile time. ``False``: the caller knows there is none
        (``screen`` checks its scene's limits), so the program leaves the elimination out; a
        pinned limit is then solved as if it were not (wrong margins for that problem).
        ``True``: the elimination is always in the program.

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
    ``INFEASIBLE``; a limit of zero width pins its value (``r = 0``: it does not limit ``s``;
    see the module docstring).
    """
    return pipeline.solve(
        GraspKind(), problem, options, certify=certify, zero_width_limits=zero_width_limits
    )


def smooth_margin(
    problem: GraspProblem, temperature: float = 0.01, *, options: Optional[SolverOptions] = None
) -> Array:
    r"""A smooth lower bound of the grasp margin, for gradient ascent.

    With ``g_j(w)`` the normalized slacks of every limit (both sides; see
    :func:`~jaxstab.solve_margin`) and the constant ``1``, the exact margin is
    ``max_w min_j g_j(w)`` over the balanced wrenches ``G w + w_ext = 0``. The smooth margin
    replaces the inner minimum by a soft minimum at temperature ``T``::

        smooth = max_w  -T log sum_j exp(-g_j(w) / T)      s.t.  G w + w_ext = 0

    so ``margin - T log(2 p + 1) <= smooth <= margin`` (``p`` limit rows): it tends to the
    exact margin as ``T -> 0``. Its gradient (envelope theorem, with the soft-min weights in
    place of the LP's multipliers) blends every limit within a few ``T`` of the tightest one,
    so it is informative where the exact margin has a kink.

    Args:
      problem: a :class:`GraspProblem` of any batch shape ``(...)``.
      temperature: ``T > 0``, in margin units (fractions of a half-range).
      options: :class:`SolverOptions`.

    Returns:
      Shape ``(...)``: the smooth margin, differentiable with respect to every field.
    """
    if not (isinstance(temperature, (int, float)) and temperature > 0):
        raise ValueError(f"temperature: expected a positive Python float, got {temperature!r}")
    opts = options if options is not None else SolverOptions()
    kind = GraspKind(float(temperature))
    prep = kind.prepare(problem, jnp)
    if prep.total == 0:
        return jnp.zeros(prep.batch, prep.dtype)
    value = pipeline.solve_flat(kind, opts, prep.flat, may_pin(prep.flat))[0]
    return value.reshape(prep.batch)
