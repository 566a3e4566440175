r"""Stability with environmental contacts: :class:`ContactProblem`, :func:`solve_contact_margin`.

The object rests on or is braced against rigid structure (a table, a fixture) at ``c`` contact
points, and may also be held by robot grips (a *shared grasp*). Contact ``i`` at point ``p_i``
with unit normal ``n_i`` (pointing into the object) and Coulomb friction ``mu_i`` can apply
any force in its friction cone ``FC_i = {f : |f - (n_i . f) n_i| <= mu_i (n_i . f)}``.

**The contact margin.** Let ``W`` be the load scale of the external wrench (its force and its
torque about the contacts' centroid ``c0``, the torque divided by the contacts' RMS distance
``L`` from ``c0``: ``W = sqrt(|f_ext|^2 + |tau_ext(c0)|^2 / L^2)``, in newtons). The *reserve*
of a contact force is how much normal force it carries beyond what its friction needs,
``n.f - |f_t| / mu`` (for ``mu = 0``: ``n.f``, with ``f_t = 0`` required). The raw margin is::

    s* = max s   over contact forces f_i, grip wrenches w, s
         s.t.    sum_i [f_i; (p_i - r) x f_i] + G w + w_ext = 0       (balance about r)
                 n_i.f_i - |f_i,t| / mu_i >= s W                       (every contact)
                 n_i.f_i + s W <= fmax_i                               (if max_normal_force)
                 w_lo + s r_w <= w <= w_hi - s r_w                     (grip wrench boxes)
                 tau_lo + s r_tau <= J^T w + tau_offset <= tau_hi - s r_tau   (if torque rows)
                 s <= 1

with ``r = (hi - lo) / 2``. In words: ``s* W`` is the normal force by which *every* contact
could be unloaded (pulled off along its normal) at once, with the object still held and
every robot limit keeping the fraction ``s*`` of its half-range unused. The reported margin
maps ``s*`` into ``(-1, 1]``::

    margin = s*                  if s* >= 0
             s* / (1 - s*)       if s* < 0          (-1 when no force distribution balances)

so that:

* ``margin >= 0`` exactly when contact forces in the friction cones (and grip wrenches
  within their limits) exist that balance the external wrench;
* it is continuous in the data wherever ``w_ext != 0`` (``s*`` is the optimal value of a
  convex program whose feasible set moves continuously; the map above is ``C^1``), bounded
  in ``(-1, 1]`` and finite for every input;
* it is unit-invariant: scaling every force (N to kN) or every length leaves it unchanged,
  and it does not depend on the choice of ``reference_point``;
* its gradient with respect to points, normals, friction, wrench and limits is the envelope
  theorem's ``dL/d data`` at the optimal primal-dual solution (custom JVP; forward and
  reverse mode), times ``d margin / d s*``.

With ``w_ext = 0`` there is no load scale; ``W = 1`` (in the problem's force unit) is used.

**Cones.** ``cone="exact"`` solves the second-order cone program natively (a primal-dual
interior point with Nesterov-Todd scaling, :mod:`jaxstab._contact_solver`).
``cone="pyramid"`` replaces each friction cone by the pyramid with ``pyramid_sides`` faces
*inscribed* in it (its edges lie on the cone), an LP. Every pyramid-feasible point is
cone-feasible, so ``margin_pyramid <= margin_exact``: stable under the pyramid implies stable
under the exact cone (conservative). The pyramid's orientation about the normal follows the
tangent basis of :func:`jaxstab._contact_solver.tangent_basis`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab import _batching, _contact_solver as cs
from jaxstab._solver import SolverOptions, Status, _run_sharded, chunk_size_of

Array = jax.Array

_CONES = ("exact", "pyramid")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactProblem:
    """A batch of contact-stability problems (environmental contacts, optional robot grips).

    Every field broadcasts against the others over the leading batch axes ``(...)``. ``c`` is
    the number of contact points, ``k`` the number of grips (``m = 6k``), ``n`` the number of
    joint-torque rows.

    Attributes:
      points: Shape ``(..., c, 3)``. Contact points on the object, world frame (m).
      normals: Shape ``(..., c, 3)``. Unit contact normals, pointing *into* the object (the
        direction of the force the environment can push with).
      friction: Shape ``(..., c)``. Coulomb friction coefficients, ``>= 0``.
      external_wrench: Shape ``(..., 6)``. ``[force, torque]`` on the object about
        ``reference_point`` from everything but the contacts and grips (operation, weight).
      reference_point: Shape ``(..., 3)`` or ``None`` (the origin).
      max_normal_force: Shape ``(..., c)`` or ``None``. Upper bound of each contact's normal
        force (N), e.g. for a robot finger contact; ``None``: unbounded.
      grasp_matrix: Shape ``(..., 6, 6k)`` or ``None``. Robot grips of a shared grasp, as in
        :class:`~jaxstab.GraspProblem`: maps grip-frame wrenches on the object to the wrench
        about ``reference_point``.
      wrench_lo: Shape ``(..., 6k)``. Lower grip wrench-box bounds (with ``grasp_matrix``).
      wrench_hi: Shape ``(..., 6k)``. Upper grip wrench-box bounds.
      jacobian_t: Shape ``(..., n, 6k)`` or ``None``. Optional joint-torque rows ``J^T``.
      torque_lo: Shape ``(..., n)``. Lower joint-torque limits (with ``jacobian_t``).
      torque_hi: Shape ``(..., n)``. Upper joint-torque limits.
      torque_offset: Shape ``(..., n)`` or ``None`` (zero): gravity torques of the arms.
    """

    points: Array
    normals: Array
    friction: Array
    external_wrench: Array
    reference_point: Optional[Array] = None
    max_normal_force: Optional[Array] = None
    grasp_matrix: Optional[Array] = None
    wrench_lo: Optional[Array] = None
    wrench_hi: Optional[Array] = None
    jacobian_t: Optional[Array] = None
    torque_lo: Optional[Array] = None
    torque_hi: Optional[Array] = None
    torque_offset: Optional[Array] = None

    @property
    def n_contacts(self) -> int:
        return int(jnp.shape(self.points)[-2])

    @property
    def n_wrench(self) -> int:
        return 0 if self.grasp_matrix is None else int(jnp.shape(self.grasp_matrix)[-1])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactSolution:
    """What :func:`solve_contact_margin` returns; ``...`` is the batch shape.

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


# ---------------------------------------------------------------------------------------------
# Validation


def _shape(x):
    return tuple(jnp.shape(x))


def _check_problem(problem: ContactProblem):
    if not isinstance(problem, ContactProblem):
        raise ValueError(f"problem: expected a ContactProblem, got {type(problem).__name__}")
    ps = _shape(problem.points)
    if len(ps) < 2 or ps[-1] != 3 or ps[-2] < 1:
        raise ValueError(f"points: expected shape (..., c, 3) with c >= 1, got {ps}")
    c = ps[-2]
    grips = problem.grasp_matrix is not None
    if grips:
        gs = _shape(problem.grasp_matrix)
        if len(gs) < 2 or gs[-2] != 6 or gs[-1] % 6 or gs[-1] == 0:
            raise ValueError(f"grasp_matrix: expected shape (..., 6, 6k) with k >= 1, got {gs}")
        m = gs[-1]
        if problem.wrench_lo is None or problem.wrench_hi is None:
            raise ValueError("wrench_lo, wrench_hi: required with grasp_matrix")
    else:
        m = 0
        for name in ("wrench_lo", "wrench_hi", "jacobian_t", "torque_lo", "torque_hi", "torque_offset"):
            if getattr(problem, name) is not None:
                raise ValueError(f"{name}: given without grasp_matrix (robot grips)")
    n = 0
    if problem.jacobian_t is not None:
        js = _shape(problem.jacobian_t)
        if len(js) < 2 or js[-1] != m:
            raise ValueError(f"jacobian_t: expected shape (..., n, {m}), got {js}")
        n = js[-2]
        if problem.torque_lo is None or problem.torque_hi is None:
            raise ValueError("torque_lo, torque_hi: required with jacobian_t")
    else:
        for name in ("torque_lo", "torque_hi", "torque_offset"):
            if getattr(problem, name) is not None:
                raise ValueError(f"{name}: given without jacobian_t")
    spec = [("points", (c, 3)), ("normals", (c, 3)), ("friction", (c,)),
            ("external_wrench", (6,)), ("reference_point", (3,)), ("max_normal_force", (c,)),
            ("grasp_matrix", (6, m)), ("wrench_lo", (m,)), ("wrench_hi", (m,)),
            ("jacobian_t", (n, m)), ("torque_lo", (n,)), ("torque_hi", (n,)),
            ("torque_offset", (n,))]
    batches = {}
    for name, want in spec:
        v = getattr(problem, name)
        if v is None:
            continue
        s = _shape(v)
        if len(s) < len(want) or s[len(s) - len(want):] != want:
            raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, want))}), got {s}")
        batches[name] = s[:len(s) - len(want)]
    try:
        batch = tuple(np.broadcast_shapes(*batches.values()))
    except ValueError:
        raise ValueError(f"ContactProblem: the leading batch shapes do not broadcast: {batches}") from None
    # values, where concrete
    for name, _ in spec:
        v = getattr(problem, name)
        if v is None or isinstance(v, jax.core.Tracer):
            continue
        a = np.asarray(v)
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"{name}: expected a real floating-point array, got dtype {a.dtype}")
        if a.size and not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: {int(a.size - np.count_nonzero(np.isfinite(a)))} entries are NaN or infinite")
    _concrete = lambda v: v is not None and not isinstance(v, jax.core.Tracer)
    if _concrete(problem.normals):
        nn = np.linalg.norm(np.asarray(problem.normals, np.float64), axis=-1)
        if nn.size and np.max(np.abs(nn - 1.0)) > 1e-3:
            i = np.unravel_index(np.argmax(np.abs(nn - 1.0)), nn.shape)
            raise ValueError(f"normals: expected unit vectors, got norm {nn[i]:.6g} at index {tuple(int(k) for k in i)}")
    for name in ("friction", "max_normal_force"):
        v = getattr(problem, name)
        if _concrete(v) and np.size(v) and np.min(np.asarray(v)) < 0:
            raise ValueError(f"{name}: expected >= 0, got minimum {np.min(np.asarray(v))}")
    for lo_name, hi_name in (("wrench_lo", "wrench_hi"), ("torque_lo", "torque_hi")):
        lo, hi = getattr(problem, lo_name), getattr(problem, hi_name)
        if _concrete(lo) and _concrete(hi):
            la, ha = np.broadcast_arrays(np.asarray(lo), np.asarray(hi))
            if la.size and np.any(la > ha):
                idx = tuple(int(i) for i in np.argwhere(la > ha)[0])
                raise ValueError(f"{lo_name} > {hi_name} at index {idx}: {la[idx]} > {ha[idx]}")
    return batch, c, m, n


_KEYS = ("points", "normals", "friction", "external_wrench", "reference_point", "max_normal_force",
         "grasp_matrix", "wrench_lo", "wrench_hi", "jacobian_t", "torque_lo", "torque_hi",
         "torque_offset")


def _prepare(problem: ContactProblem):
    """Validated, broadcast, flat (batch-first) arrays in one dtype; optional ones may be None."""
    batch, c, m, n = _check_problem(problem)
    present = [getattr(problem, k) for k in _KEYS if getattr(problem, k) is not None]
    dtype = jnp.result_type(*present)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    dtype = jax.dtypes.canonicalize_dtype(dtype)
    total = int(np.prod(batch)) if batch else 1
    trail = dict(points=(c, 3), normals=(c, 3), friction=(c,), external_wrench=(6,),
                 reference_point=(3,), max_normal_force=(c,), grasp_matrix=(6, m),
                 wrench_lo=(m,), wrench_hi=(m,), jacobian_t=(n, m), torque_lo=(n,),
                 torque_hi=(n,), torque_offset=(n,))
    arrays = {}
    for k in _KEYS:
        v = getattr(problem, k)
        if v is None:
            if k == "reference_point":
                v = jnp.zeros((3,), dtype)
            elif k == "torque_offset" and problem.jacobian_t is not None:
                v = jnp.zeros((n,), dtype)
            else:
                arrays[k] = None
                continue
        a = jnp.broadcast_to(jnp.asarray(v, dtype), batch + trail[k])
        arrays[k] = a.reshape((total,) + trail[k])
    return batch, total, c, m, n, dtype, arrays


# ---------------------------------------------------------------------------------------------
# Batch-last raw data, sanitizing


def _raw_batch_last(a):
    """Flat batch-first arrays of one chunk -> the raw dict of :func:`cs.normalize`."""
    T = lambda x: jnp.moveaxis(x, 0, -1)
    pts, nrm = T(a["points"]), T(a["normals"])  # (c, 3, B)
    N = [nrm[:, k] for k in range(3)]
    inv = jax.lax.rsqrt(jnp.maximum(N[0] ** 2 + N[1] ** 2 + N[2] ** 2, jnp.finfo(pts.dtype).tiny))
    raw = dict(P=[pts[:, k] for k in range(3)], N=[v * inv for v in N], mu=T(a["friction"]),
               wext=T(a["external_wrench"]), ref=T(a["reference_point"]),
               fmax=None if a["max_normal_force"] is None else T(a["max_normal_force"]))
    if a["grasp_matrix"] is not None:
        raw.update(Gg=T(a["grasp_matrix"]), wlo=T(a["wrench_lo"]), whi=T(a["wrench_hi"]))
        if a["jacobian_t"] is not None:
            raw.update(JT=T(a["jacobian_t"]), tlo=T(a["torque_lo"]), thi=T(a["torque_hi"]),
                       toff=T(a["torque_offset"]))
    return raw


def _sanitize(a):
    """Flags invalid problems (non-finite, negative friction or limits, lo > hi, zero normal)
    and replaces them by a harmless problem (batch-first flat arrays)."""
    B = a["points"].shape[0]
    bad = jnp.zeros((B,), bool)
    for k, v in a.items():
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
    safe = dict(points=np.stack([np.cos(ang), np.sin(ang), np.zeros(c)], -1),
                normals=np.tile([0.0, 0.0, 1.0], (c, 1)), friction=np.full(c, 0.5),
                external_wrench=np.array([0, 0, -1.0, 0, 0, 0]), reference_point=np.zeros(3),
                max_normal_force=np.full(c, 10.0))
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


def _default_tol(dtype):
    return 1e-8 if dtype == jnp.float64 else 1e-4


_INF_MARGIN = -1e30


def _chunk_data(a):
    """``(invalid, raw, nd)`` of one chunk's flat batch-first arrays."""
    invalid, a = _sanitize(a)
    raw = _raw_batch_last(a)
    return invalid, raw, cs.normalize(raw)


def _chunk(cone, sides, max_it, compact, tol, a):
    """One chunk (flat batch-first arrays in, batch-first outputs)."""
    invalid, raw, nd = _chunk_data(a)
    result = cs.ipm(nd, cone, sides, max_it, tol, compact_after=compact)
    return _chunk_outputs(invalid, raw, nd, result)


def _chunk_finish(cone, sides, tol, a, st):
    """The outputs of a chunk from its final state."""
    invalid, raw, nd = _chunk_data(a)
    return _chunk_outputs(invalid, raw, nd, cs.ipm_result(nd, cone, sides, tol, st))


def _chunk_outputs(invalid, raw, nd, result):
    x, y, lam, s, conv, bad, iters, inconsistent = result
    infeasible = inconsistent & ~invalid
    unusable = invalid | infeasible
    status = jnp.where(conv, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(bad & ~conv, Status.NUMERICAL_ERROR, status)
    status = jnp.where(infeasible, Status.INFEASIBLE, status)
    status = jnp.where(invalid, Status.INVALID_INPUT, status).astype(jnp.int32)
    s = jnp.where(unusable, _INF_MARGIN, s)
    W = nd["W"]
    # forces f = W (x_n n + mu (u1 t1 + u2 t2)), world frame, (c, 3, B)
    N, T1, T2, mu = raw["N"], nd["T1"], nd["T2"], raw["mu"]
    xn = x["n"] + x["s"]  # the solver's x["n"] is xi = x_n - s
    f = jnp.stack([W * (xn * N[k] + mu * (x["u1"] * T1[k] + x["u2"] * T2[k])) for k in range(3)], axis=1)
    zero = lambda t: jnp.where(unusable, 0.0, t)
    y = zero(y)
    lam = jax.tree_util.tree_map(zero, lam)
    xw = jax.tree_util.tree_map(zero, x)
    wr = W * x["w"] if "w" in x else jnp.zeros((0, W.shape[0]), W.dtype)
    T = lambda t: jnp.moveaxis(t, -1, 0)
    return (T(s), T(f), T(wr), T(status), T(iters), jax.tree_util.tree_map(T, xw), T(y),
            jax.tree_util.tree_map(T, lam))


def _run_chunked(fn, arrays, chunk_size):
    total = arrays["points"].shape[0]
    chunk = max(1, min(int(chunk_size), total))
    n_chunks = -(-total // chunk)
    pad = n_chunks * chunk - total

    def split(x):
        if x is None:
            return None
        if pad:
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])], axis=0)
        return x.reshape((n_chunks, chunk) + x.shape[1:])
    chunked = {k: split(v) for k, v in arrays.items()}
    if n_chunks == 1:
        outs = fn({k: (None if v is None else v[0]) for k, v in chunked.items()})
        outs = jax.tree_util.tree_map(lambda o: o[None], outs)
    else:
        outs = jax.lax.map(fn, chunked)
    return jax.tree_util.tree_map(lambda o: o.reshape((n_chunks * chunk,) + o.shape[2:])[:total], outs)



# A small chunk's iteration has a fixed cost that hardly shrinks with the number of problems
# still running in it, so gathering a chunk's slow problems into a smaller batch
# (cs.ipm_run) gains little there. With several small chunks the batch is solved in rounds
# instead (`_run_gathered`): the running problems of the whole batch are packed into full
# chunks, and each chunk iterates until at most half of its problems still run. Large chunks
# (accelerators) keep the gathering inside each chunk, as does a batch of a single chunk.
# This departs from "all iterations on a chunk before moving on": the whole batch's data and
# state stay in memory between rounds, for 20-37% less time on one core and 5-17% on two
# (benchmarks/RESULTS.md, Contacts, seventh session).
GATHER_MAX_CHUNK = 1024
GATHER_LEAVE = 0.5


_running_first = _batching.running_first   # (tested under this name)


def _run_gathered(cone, sides, max_it, compact, tol, arrays, chunk_size, gather=True):
    """Solves the flat batch ``arrays`` in chunks, packing the problems that still run into
    full chunks between rounds (see ``GATHER_MAX_CHUNK``). Each problem runs the iteration of
    :func:`_chunk` (up to float32 round-off: there the slow tail finishes in a smaller batch,
    compiled apart); its chunk-mates and its slot never enter its arithmetic, so the answers
    do not depend on which problems share the batch. Unlike :func:`_chunk`, the normalized
    data and the state of every problem of the batch (of a thread's part, or of a device's
    slice) are held at once, about 2 KB per problem in float32 with two grips."""
    total = arrays["points"].shape[0]
    chunk = max(1, min(int(chunk_size), total))
    n_chunks = -(-total // chunk)
    if n_chunks < 2 or not gather:
        return _run_chunked(functools.partial(_chunk, cone, sides, max_it, compact, tol), arrays,
                            chunk_size)
    n = n_chunks * chunk
    leave = int(GATHER_LEAVE * chunk)
    first_round = min(compact, max_it)
    data = _batching.pad_batch({k: v for k, v in arrays.items() if v is not None}, n)
    full = lambda d: {k: d.get(k) for k in arrays}
    by_chunk = lambda x: x.reshape((n_chunks, chunk) + x.shape[1:])

    # The iterations' data and state are kept batch-first, one row per problem, so that a
    # chunk of any problems is gathered (and its state put back) row by row; each chunk turns
    # its rows batch-last for the iterations.
    rows = lambda t: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), t)
    cols = lambda t: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), t)
    flat = lambda t: jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[2:]), t)

    def start(d):
        _, _, nd = _chunk_data(full(d))
        nd = {k: v for k, v in cs.with_balance_of_s(nd).items() if k in cs.ITERATION_DATA}
        return rows(nd), rows(cs.ipm_start(nd, cone, sides, max_it, tol))
    nd, st = flat(jax.lax.map(start, jax.tree_util.tree_map(by_chunk, data)))
    st["done"] = st["done"] | (jnp.arange(n) >= total)  # the padding needs no iterations

    def one_round(carry):
        st, r = carry
        order = _running_first(~st["done"])  # the running problems first
        running = jnp.sum((~st["done"]).astype(jnp.int32))
        # the last round (all running problems in one chunk) runs them to the end
        keep = jnp.where(running <= chunk, 0, leave)
        # every chunk of a round iterates at least once (a part-filled last chunk too)
        first = jnp.where(r == 0, first_round, 1)

        def chunk_body(j, st):
            ids = jax.lax.dynamic_slice_in_dim(order, j * chunk, chunk)
            take = lambda t: cols(jax.tree_util.tree_map(lambda x: jnp.take(x, ids, axis=0), t))
            s = cs.ipm_run(take(nd), cone, sides, max_it, tol, take(st), first=first, leave=keep)
            return jax.tree_util.tree_map(lambda x, y: x.at[ids].set(y, unique_indices=True),
                                          st, rows(s))
        return jax.lax.fori_loop(0, (running + chunk - 1) // chunk, chunk_body, st), r + 1

    st, _ = jax.lax.while_loop(lambda c: jnp.any(~c[0]["done"]), one_round,
                               (st, jnp.array(0, jnp.int32)))
    st = jax.tree_util.tree_map(by_chunk, st)
    outs = jax.lax.map(lambda ds: _chunk_finish(cone, sides, tol, full(ds[0]), cols(ds[1])),
                       (jax.tree_util.tree_map(by_chunk, data), st))
    return jax.tree_util.tree_map(lambda o: o.reshape((n,) + o.shape[2:])[:total], outs)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3, 4, 5, 6, 7))
def _solve_flat(cone, sides, max_it, compact, tol, chunk, shard, gather, arrays):
    run = lambda fn, arrays, chunk: _run_gathered(cone, sides, max_it, compact, tol, arrays, chunk,
                                                  gather)
    if shard:   # spread over the local devices, as solve_margin does
        return _run_sharded(None, arrays, chunk, run)
    return run(None, arrays, chunk)


@_solve_flat.defjvp
def _solve_flat_jvp(cone, sides, max_it, compact, tol, chunk, shard, gather, primals, tangents):
    (arrays,), (darrays,) = primals, tangents
    outs = _solve_flat(cone, sides, max_it, compact, tol, chunk, shard, gather, arrays)
    s, f, wr, status, iters, x, y, lam = outs
    consts = jax.tree_util.tree_map(jax.lax.stop_gradient, (x, y, lam))
    T = lambda t: jnp.moveaxis(t, 0, -1)
    xb, yb, lamb = jax.tree_util.tree_map(T, consts)

    def lag(a):
        nd = cs.normalize(_raw_batch_last(a))
        return cs.lagrangian(nd, cone, sides, xb, yb, lamb)
    # arrays that are None have no tangent; drop them from the jvp
    keys = [k for k, v in arrays.items() if v is not None]
    prim = {k: arrays[k] for k in keys}
    tan = {k: darrays[k] for k in keys}

    def lag_dict(p):
        full = dict(arrays)
        full.update(p)
        return lag(full)
    _, dl = jax.jvp(lag_dict, (prim,), (tan,))
    ds = jnp.where(s <= _INF_MARGIN, 0.0, -dl)

    def zt(o):
        if jnp.issubdtype(o.dtype, jnp.integer):
            return np.zeros(o.shape, dtype=jax.dtypes.float0)
        return jnp.zeros_like(o)
    tangent_out = (ds,) + tuple(jax.tree_util.tree_map(zt, o) for o in outs[1:])
    return outs, tangent_out


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5, 6, 7))
def _solve_flat_jit(cone, sides, max_it, compact, tol, chunk, shard, gather, arrays):
    """:func:`_solve_flat` without the primal-dual iterate, which only its JVP rule uses: when
    no derivative is taken, XLA then never moves it back to batch-first."""
    return _solve_flat(cone, sides, max_it, compact, tol, chunk, shard, gather, arrays)[:5]


# On a CPU the contact solver is fastest in small chunks (its per-problem normal matrix is
# large, and a chunk's working set must stay in the core's L2): 10,000 problems of
# benchmarks/contacts.py, both cores, best of 6 alternating calls, exact / pyramid cone:
# 32: 25.9 / 27.2, 40: 24.8 / 22.6, 48: 21.3 / 20.9, 512: 32.1 / 33.4 us per problem.
CPU_CHUNK = 48
ACCELERATOR_CHUNK = 65536


def _phi(s):
    neg = jnp.minimum(s, 0.0)
    return jnp.where(s >= 0, s, neg / (1.0 - neg))


def solve_contact_margin(problem: ContactProblem, *, cone: str = "exact", pyramid_sides: int = 8,
                         certify: bool = False,
                         options: Optional[SolverOptions] = None) -> ContactSolution:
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
      options: :class:`~jaxstab.SolverOptions` (``max_iterations``, ``tolerance`` (default
        ``1e-4`` in float32, ``1e-8`` in float64), ``chunk_size``, ``compact_after``,
        ``certify_tolerance``, ``shard``, ``threads``).

    Returns:
      A :class:`ContactSolution`. ``jax.grad`` / ``jax.jvp`` of ``margin`` give the
      envelope-theorem derivative at the optimal primal-dual solution.

    What a status guarantees, in either dtype: ``margin`` is always the margin that the
    returned ``forces`` and ``wrenches`` attain (they balance the load up to round-off), so it
    is a lower bound of the exact margin up to round-off. ``CONVERGED`` adds a weak-duality
    upper bound within ``tolerance * (1 + |raw_margin|)`` of it, from a dual point that satisfies
    the dual equations exactly (up to round-off): the margin is then within that tolerance
    below the exact one. Any other status gives the lower bound only. Measured (default
    tolerances, 10,000 problems each, benchmarks/RESULTS.md): with 8 contacts and 2 grips
    (``benchmarks/contacts.py``) float32 ends 99.6% ``CONVERGED`` and float64 99.9%; with 16
    contacts 97.1% and 99.9%; with friction up to 1.5, 98.0% and 99.9%; the rest
    ``MAX_ITERATIONS`` and, in float32, up to 0.3% ``NUMERICAL_ERROR``. Converged verdicts
    agreed with Clarabel's on every problem compared. The Newton directions lose accuracy
    below a duality gap of about the square root of the dtype's epsilon, so a ``tolerance``
    much below ``1e-4`` in float32 (``1e-8`` in float64) leaves more problems uncertified
    (``certify=True`` re-solves them).

    Raises:
      ValueError: called eagerly on wrong shapes, non-finite values, non-unit normals,
        negative friction or ``max_normal_force``, ``lo > hi``, an unknown ``cone`` (the
        message names the argument). Inside ``jit`` bad values give ``INVALID_INPUT``.
    """
    if cone not in _CONES:
        raise ValueError(f"cone: expected one of {_CONES}, got {cone!r}")
    if not (isinstance(pyramid_sides, (int, np.integer)) and pyramid_sides >= 3):
        raise ValueError(f"pyramid_sides: expected an int >= 3, got {pyramid_sides!r}")
    opts = options if options is not None else SolverOptions()
    batch, total, c, m, n, dtype, arrays = _prepare(problem)
    tol = opts.tolerance if opts.tolerance is not None else _default_tol(dtype)
    chunk = chunk_size_of(opts, cpu=CPU_CHUNK, accelerator=ACCELERATOR_CHUNK)
    sides = int(pyramid_sides) if cone == "pyramid" else 0
    if total == 0:
        z = jnp.zeros(batch, dtype)
        zi = jnp.zeros(batch, jnp.int32)
        return ContactSolution(z, z.astype(bool), jnp.zeros(batch + (c, 3), dtype),
                               jnp.zeros(batch + (m,), dtype), zi, zi, z)
    call = functools.partial(_solve_flat_jit, cone, sides, int(opts.max_iterations),
                             int(opts.compact_after), float(tol), chunk, bool(opts.shard),
                             chunk <= GATHER_MAX_CHUNK)
    # several CPU cores, one device: parts of whole chunks in host threads (same answers)
    s, f, wr, status, iters = _batching.threaded(call, arrays, chunk, opts.threads)
    margin = _phi(s)
    margin = jnp.where(s <= _INF_MARGIN, -1.0, margin)
    margin, s, f, wr, status, iters = (margin.reshape(batch), s.reshape(batch),
                                       f.reshape(batch + (c, 3)), wr.reshape(batch + (m,)),
                                       status.reshape(batch), iters.reshape(batch))
    if certify:
        margin, s, f, wr, status = _certify(problem, cone, int(pyramid_sides), margin, s, f, wr,
                                            status, opts)
    stable = (margin >= 0) & (status != Status.INVALID_INPUT) & (status != Status.INFEASIBLE)
    return ContactSolution(margin=margin, stable=stable, forces=f, wrenches=wr, status=status,
                           iterations=iters, raw_margin=s)


def _certify(problem, cone, sides, margin, s, f, wr, status, opts):
    from jaxstab._contact_ref import reference_margin

    for v in (margin, status):
        if isinstance(v, jax.core.Tracer):
            raise ValueError("certify=True needs concrete input: call solve_contact_margin outside jit")
    m_np, st_np = np.asarray(margin), np.asarray(status)
    mask = (np.abs(m_np) < opts.certify_tolerance) | (st_np != Status.CONVERGED)
    mask &= st_np != Status.INVALID_INPUT
    if not mask.any():
        return margin, s, f, wr, status
    ref = reference_margin(problem, cone=cone, pyramid_sides=sides, mask=mask)
    ok = mask & np.isfinite(ref.raw_margin)
    inf = mask & (ref.status == 1)
    new_s = np.where(ok, ref.raw_margin, np.asarray(s))
    new_s = np.where(inf, _INF_MARGIN, new_s)
    new_m = np.where(ok, ref.margin, m_np)
    new_m = np.where(inf, -1.0, new_m)
    new_f = np.where(ok[..., None, None], np.nan_to_num(ref.forces), np.asarray(f))
    new_w = np.where(ok[..., None], np.nan_to_num(ref.wrenches), np.asarray(wr))
    new_st = np.where(ok, Status.CERTIFIED, st_np)
    new_st = np.where(inf, Status.INFEASIBLE, new_st)
    d = margin.dtype
    return (jnp.asarray(new_m, d), jnp.asarray(new_s, d), jnp.asarray(new_f, d),
            jnp.asarray(new_w, d), jnp.asarray(new_st, jnp.int32))


# ---------------------------------------------------------------------------------------------
# Contact regions


def contact_patch(vertices=None, *, center=None, axes=None, half_sizes=None,
                  mode: str = "vertices", n: int = 3) -> Array:
    r"""Discretizes a planar contact patch into contact points.

    Give either a polygon's ``vertices`` or a rectangle's ``center``, in-plane ``axes`` and
    ``half_sizes``.

    For a *convex* planar patch with a linear (Coulomb, point-wise) friction model the
    vertices suffice: any pressure distribution over the patch produces a wrench in the
    convex hull of the wrench cones of its points, and every point of a convex polygon is a
    convex combination of its vertices, so (the contact wrench being linear in the point for
    a fixed normal) the patch's wrench set is the convex hull of the vertices' wrench cones.
    ``mode="grid"`` places points on a uniform grid instead: needed for a non-convex patch
    (whose hull would overstate what it can resist), or when the pressure distribution
    matters (e.g. per-point ``max_normal_force``).

    Args:
      vertices: Shape ``(..., v, 3)``: a planar polygon's vertices in order.
      center: Shape ``(..., 3)``: the rectangle's center.
      axes: Shape ``(..., 2, 3)``: two orthonormal in-plane axes of the rectangle.
      half_sizes: Shape ``(..., 2)``: half-lengths along ``axes``.
      mode: ``"vertices"`` or ``"grid"``.
      n: grid points per side (``mode="grid"``), ``>= 2``; the grid includes the corners.

    Returns:
      Shape ``(..., q, 3)`` points: the vertices (``q = v``, or 4 for a rectangle), or an
      ``n x n`` grid of the rectangle (``q = n^2``), or for a polygon in grid mode the points
      of an ``n x n`` grid of its bounding rectangle (in the plane of its first three
      vertices) that lie inside it, plus its vertices (host-side; ``vertices`` of shape
      ``(v, 3)`` only).

    Raises:
      ValueError: wrong shapes, an unknown ``mode``, ``n < 2``, both or neither description.
    """
    if mode not in ("vertices", "grid"):
        raise ValueError(f"mode: expected 'vertices' or 'grid', got {mode!r}")
    if mode == "grid" and not (isinstance(n, (int, np.integer)) and n >= 2):
        raise ValueError(f"n: expected an int >= 2, got {n!r}")
    rect = center is not None or axes is not None or half_sizes is not None
    if (vertices is None) == (not rect):
        raise ValueError("vertices: give either vertices or center/axes/half_sizes, not both or neither")
    if rect:
        if center is None or axes is None or half_sizes is None:
            raise ValueError("center, axes, half_sizes: all three are needed for a rectangle")
        center, axes, half_sizes = jnp.asarray(center), jnp.asarray(axes), jnp.asarray(half_sizes)
        if center.shape[-1:] != (3,):
            raise ValueError(f"center: expected shape (..., 3), got {center.shape}")
        if axes.shape[-2:] != (2, 3):
            raise ValueError(f"axes: expected shape (..., 2, 3), got {axes.shape}")
        if half_sizes.shape[-1:] != (2,):
            raise ValueError(f"half_sizes: expected shape (..., 2), got {half_sizes.shape}")
        if mode == "vertices":
            g = jnp.asarray([[-1, -1], [1, -1], [1, 1], [-1, 1]], center.dtype if jnp.issubdtype(center.dtype, jnp.floating) else float)
        else:
            t = jnp.linspace(-1.0, 1.0, n)
            g = jnp.stack(jnp.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)
        offs = g * half_sizes[..., None, :]  # (..., q, 2)
        return center[..., None, :] + jnp.einsum("...qa,...ai->...qi", offs, axes)
    v = jnp.asarray(vertices)
    if v.ndim < 2 or v.shape[-1] != 3 or v.shape[-2] < 3:
        raise ValueError(f"vertices: expected shape (..., v, 3) with v >= 3, got {v.shape}")
    if mode == "vertices":
        return v
    if v.ndim != 2:
        raise ValueError(f"vertices: grid mode of a polygon needs shape (v, 3), got {v.shape}")
    vn = np.asarray(v, np.float64)
    o = vn[0]
    e1 = vn[1] - o
    e1 /= np.linalg.norm(e1)
    nrm = np.cross(vn[1] - o, vn[2] - o)
    nrm /= np.linalg.norm(nrm)
    e2 = np.cross(nrm, e1)
    uv = np.stack([(vn - o) @ e1, (vn - o) @ e2], -1)
    lo, hi = uv.min(0), uv.max(0)
    t = np.linspace(0.0, 1.0, n)
    gu, gv = np.meshgrid(lo[0] + t * (hi[0] - lo[0]), lo[1] + t * (hi[1] - lo[1]), indexing="ij")
    pts = np.stack([gu.ravel(), gv.ravel()], -1)
    inside = _inside_polygon(pts, uv)
    pts = np.concatenate([uv, pts[inside]], 0)
    pts = np.unique(np.round(pts, 12), axis=0)
    out = o + pts[:, :1] * e1 + pts[:, 1:] * e2
    return jnp.asarray(out, v.dtype if jnp.issubdtype(v.dtype, jnp.floating) else None)


def _inside_polygon(pts, poly):
    """Even-odd rule (points on the boundary count as inside)."""
    x, y = pts[:, 0], pts[:, 1]
    inside = np.zeros(len(pts), bool)
    on_edge = np.zeros(len(pts), bool)
    k = len(poly)
    for i in range(k):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % k]
        cond = (y1 > y) != (y2 > y)
        xi = x1 + (y - y1) * (x2 - x1) / np.where(y2 != y1, y2 - y1, 1.0)
        inside ^= cond & (x < xi)
        cross = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
        seg = np.hypot(x2 - x1, y2 - y1)
        within = ((x - x1) * (x - x2) <= 1e-12) & ((y - y1) * (y - y2) <= 1e-12)
        on_edge |= (np.abs(cross) <= 1e-9 * max(seg, 1e-300)) & within
    return inside | on_edge


# ---------------------------------------------------------------------------------------------
# Contacts from a MuJoCo scene


class MujocoContacts(NamedTuple):
    """Contacts of one body found by MuJoCo's collision detection (numpy float64).

    Attributes:
      points: Shape ``(c, 3)``: contact positions (MuJoCo's ``contact.pos``), world frame.
      normals: Shape ``(c, 3)``: unit normals pointing into the body.
      friction: Shape ``(c,)``: the sliding friction coefficient (``contact.friction[0]``).
      geoms: Shape ``(c, 2)``, int: ``(object geom, other geom)`` of each contact.
      distances: Shape ``(c,)``: ``contact.dist`` (negative: penetration).
    """

    points: np.ndarray
    normals: np.ndarray
    friction: np.ndarray
    geoms: np.ndarray
    distances: np.ndarray

    def problem(self, external_wrench, reference_point=None, **kwargs) -> ContactProblem:
        """A :class:`ContactProblem` with these contacts (extra fields through ``kwargs``)."""
        return ContactProblem(points=self.points, normals=self.normals, friction=self.friction,
                              external_wrench=external_wrench, reference_point=reference_point,
                              **kwargs)


def contacts_from_mujoco(model, data, body: Union[int, str], *,
                         max_distance: Optional[float] = 0.0) -> MujocoContacts:
    """Collects the contacts MuJoCo detected between ``body`` and anything else.

    Run collision detection first (``mujoco.mj_forward`` or ``mj_collision``). MuJoCo's
    contact frame has its first row along the normal pointing from ``geom1`` to ``geom2``; the
    normal returned here points into ``body`` (the direction in which the other geom pushes
    it): ``frame[0:3]`` when ``body`` owns ``geom2``, its negative when it owns ``geom1``.

    Args:
      model: ``mujoco.MjModel``.
      data: ``mujoco.MjData`` after collision detection.
      body: body id or name (the object).
      max_distance: keep contacts with ``dist <= max_distance`` (``0``: touching or
        penetrating; ``None``: every contact MuJoCo reports, including those only within a
        geom's ``margin``).

    Returns:
      :class:`MujocoContacts`; ``points`` has shape ``(0, 3)`` when none was found.
    """
    import mujoco

    if isinstance(body, str):
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if bid < 0:
            raise ValueError(f"body: no body named {body!r} in the model")
    else:
        bid = int(body)
        if not 0 <= bid < model.nbody:
            raise ValueError(f"body: expected an id in [0, {model.nbody}), got {bid}")
    pts, nrm, fr, geoms, dist = [], [], [], [], []
    for i in range(data.ncon):
        con = data.contact[i]
        b1, b2 = model.geom_bodyid[con.geom1], model.geom_bodyid[con.geom2]
        if (b1 == bid) == (b2 == bid):
            continue
        if max_distance is not None and con.dist > max_distance:
            continue
        normal = np.array(con.frame[:3], np.float64)
        if b1 == bid:
            normal = -normal
            geoms.append((con.geom1, con.geom2))
        else:
            geoms.append((con.geom2, con.geom1))
        pts.append(np.array(con.pos, np.float64))
        nrm.append(normal / np.linalg.norm(normal))
        fr.append(float(con.friction[0]))
        dist.append(float(con.dist))
    if not pts:
        return MujocoContacts(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0,)),
                              np.zeros((0, 2), int), np.zeros((0,)))
    return MujocoContacts(np.stack(pts), np.stack(nrm), np.asarray(fr), np.asarray(geoms, int),
                          np.asarray(dist))
