"""Stability with environmental contacts: :class:`ContactProblem`, :func:`~jaxstab.solve_contact_margin`.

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
Contacts at one point (an RMS spread ``L`` of at most ``256 eps`` times their largest
coordinate, the round-off of their centroid) have no length scale: ``L = 1`` there, and their
moment arms about ``c0`` are taken as exactly zero.

**Cones.** ``cone="exact"`` solves the second-order cone program natively (a primal-dual
interior point with Nesterov-Todd scaling, :mod:`jaxstab.solvers.socp`).
``cone="pyramid"`` replaces each friction cone by the pyramid with ``pyramid_sides`` faces
*inscribed* in it (its edges lie on the cone), an LP. Every pyramid-feasible point is
cone-feasible, so ``margin_pyramid <= margin_exact``: stable under the pyramid implies stable
under the exact cone (conservative). The pyramid's orientation about the normal follows the
tangent basis of :func:`jaxstab.solvers.socp.normalize.tangent_basis`.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.problems.sanity import warn_contacts

Array = jax.Array
ArrayLike = jax.typing.ArrayLike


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

    points: ArrayLike
    normals: ArrayLike
    friction: ArrayLike
    external_wrench: ArrayLike
    reference_point: Optional[ArrayLike] = None
    max_normal_force: Optional[ArrayLike] = None
    grasp_matrix: Optional[ArrayLike] = None
    wrench_lo: Optional[ArrayLike] = None
    wrench_hi: Optional[ArrayLike] = None
    jacobian_t: Optional[ArrayLike] = None
    torque_lo: Optional[ArrayLike] = None
    torque_hi: Optional[ArrayLike] = None
    torque_offset: Optional[ArrayLike] = None

    @property
    def n_contacts(self) -> int:
        return int(jnp.shape(self.points)[-2])

    @property
    def n_wrench(self) -> int:
        return 0 if self.grasp_matrix is None else int(jnp.shape(self.grasp_matrix)[-1])


def _shape(x):
    return tuple(jnp.shape(x))


def check_problem(problem: ContactProblem):
    if not isinstance(problem, ContactProblem):
        raise ValueError(f"problem: expected a ContactProblem, got {type(problem).__name__}")
    ps = _shape(problem.points)
    if len(ps) < 2 or ps[-1] != 3 or ps[-2] < 1:
        raise ValueError(f"points: expected shape (..., c, 3) with c >= 1, got {ps}")
    c = ps[-2]
    m, n = _robot_sizes(problem)
    spec = [
        ("points", (c, 3)),
        ("normals", (c, 3)),
        ("friction", (c,)),
        ("external_wrench", (6,)),
        ("reference_point", (3,)),
        ("max_normal_force", (c,)),
        ("grasp_matrix", (6, m)),
        ("wrench_lo", (m,)),
        ("wrench_hi", (m,)),
        ("jacobian_t", (n, m)),
        ("torque_lo", (n,)),
        ("torque_hi", (n,)),
        ("torque_offset", (n,)),
    ]
    batch = _batch_shape(problem, spec)
    _check_finite(problem, [name for name, _ in spec])
    _check_unit_normals(problem)
    if _concrete(problem.points) and _concrete(problem.normals):
        warn_contacts(problem.points, problem.normals, stacklevel=4)
    _check_bounds(problem)
    return batch, c, m, n


def _robot_sizes(problem: ContactProblem) -> tuple[int, int]:
    """``(m, n)``: the grip-wrench variables (``grasp_matrix``'s columns, 0 without robot
    grips) and the torque rows (``jacobian_t``'s rows, 0 without one), with the fields that
    come with each checked present (or absent without it)."""
    if problem.grasp_matrix is not None:
        gs = _shape(problem.grasp_matrix)
        if len(gs) < 2 or gs[-2] != 6 or gs[-1] % 6 or gs[-1] == 0:
            raise ValueError(f"grasp_matrix: expected shape (..., 6, 6k) with k >= 1, got {gs}")
        m = gs[-1]
        if problem.wrench_lo is None or problem.wrench_hi is None:
            raise ValueError("wrench_lo, wrench_hi: required with grasp_matrix")
    else:
        m = 0
        for name in (
            "wrench_lo",
            "wrench_hi",
            "jacobian_t",
            "torque_lo",
            "torque_hi",
            "torque_offset",
        ):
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
    return m, n


def _batch_shape(problem: ContactProblem, spec) -> tuple:
    """The broadcast batch shape of the fields given, each checked to end in its trailing
    shape of ``spec`` (``(name, shape)`` pairs)."""
    batches = {}
    for name, want in spec:
        v = getattr(problem, name)
        if v is None:
            continue
        s = _shape(v)
        if len(s) < len(want) or s[len(s) - len(want) :] != want:
            raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, want))}), got {s}")
        batches[name] = s[: len(s) - len(want)]
    try:
        return tuple(np.broadcast_shapes(*batches.values()))
    except ValueError:
        raise ValueError(
            f"ContactProblem: the leading batch shapes do not broadcast: {batches}"
        ) from None


def _concrete(v) -> bool:
    """``v`` is given and not traced (its values can be checked)."""
    return v is not None and not isinstance(v, jax.core.Tracer)


def _check_finite(problem: ContactProblem, names) -> None:
    """The concrete fields among ``names`` are real arrays without NaN or infinities."""
    for name in names:
        v = getattr(problem, name)
        if v is None or isinstance(v, jax.core.Tracer):
            continue
        a = np.asarray(v)
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"{name}: expected a real floating-point array, got dtype {a.dtype}")
        if a.size and not np.all(np.isfinite(a)):
            raise ValueError(
                f"{name}: {int(a.size - np.count_nonzero(np.isfinite(a)))} entries are NaN or infinite"
            )


def _check_unit_normals(problem: ContactProblem) -> None:
    """Concrete normals are unit vectors (to 1e-3)."""
    if _concrete(problem.normals):
        nn = np.linalg.norm(np.asarray(problem.normals, np.float64), axis=-1)
        if nn.size and np.max(np.abs(nn - 1.0)) > 1e-3:
            i = np.unravel_index(np.argmax(np.abs(nn - 1.0)), nn.shape)
            raise ValueError(
                f"normals: expected unit vectors, got norm {nn[i]:.6g} at index "
                f"{tuple(int(k) for k in i)}"
            )


def _check_bounds(problem: ContactProblem) -> None:
    """Concrete friction coefficients and normal-force caps are >= 0, and the lower limits of
    the grip wrenches and torques are at most the upper ones."""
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


FIELDS = (
    "points",
    "normals",
    "friction",
    "external_wrench",
    "reference_point",
    "max_normal_force",
    "grasp_matrix",
    "wrench_lo",
    "wrench_hi",
    "jacobian_t",
    "torque_lo",
    "torque_hi",
    "torque_offset",
)


def trailing_shapes(c: int, m: int, n: int) -> dict:
    """The trailing shape of each of the problem's ``FIELDS`` (after the batch shape), for
    ``c`` contacts, ``m`` grip-wrench variables and ``n`` torque rows."""
    return dict(
        points=(c, 3),
        normals=(c, 3),
        friction=(c,),
        external_wrench=(6,),
        reference_point=(3,),
        max_normal_force=(c,),
        grasp_matrix=(6, m),
        wrench_lo=(m,),
        wrench_hi=(m,),
        jacobian_t=(n, m),
        torque_lo=(n,),
        torque_hi=(n,),
        torque_offset=(n,),
    )


def flat_arrays(problem: ContactProblem):
    """Validated, broadcast, flat (batch-first) arrays in one dtype; optional ones may be None."""
    batch, c, m, n = check_problem(problem)
    present = [getattr(problem, k) for k in FIELDS if getattr(problem, k) is not None]
    dtype = jnp.result_type(*present)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    dtype = jax.dtypes.canonicalize_dtype(dtype)
    total = int(np.prod(batch)) if batch else 1
    trail = trailing_shapes(c, m, n)
    arrays: dict[str, Optional[Array]] = {}
    for k in FIELDS:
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


def flat_host_arrays(problem: ContactProblem):
    """:func:`flat_arrays` in NumPy, for concrete input: no XLA program is compiled per shape."""
    batch, c, m, n = check_problem(problem)
    present = [np.asarray(getattr(problem, k)) for k in FIELDS if getattr(problem, k) is not None]
    dtype = jnp.result_type(*present)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(dtype))
    total = int(np.prod(batch)) if batch else 1
    trail = trailing_shapes(c, m, n)
    arrays: dict[str, Optional[np.ndarray]] = {}
    for k in FIELDS:
        v = getattr(problem, k)
        if v is None:
            if k == "reference_point":
                v = np.zeros((3,), dtype)
            elif k == "torque_offset" and problem.jacobian_t is not None:
                v = np.zeros((n,), dtype)
            else:
                arrays[k] = None
                continue
        a = np.broadcast_to(np.asarray(v).astype(dtype, copy=False), batch + trail[k])
        arrays[k] = a.reshape((total,) + trail[k])
    return batch, total, c, m, n, dtype, arrays
