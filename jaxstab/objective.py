r"""The grasp margin as a differentiable function of the scene: :func:`~jaxstab.grasp_margin`.

A configuration is given by :class:`GraspParams`, every field optional:

* ``grip``, shape ``(..., k, 3)``: each arm's grip on its face, ``(a, b, roll)`` as in
  :meth:`~jaxstab.Face.grip_frames` (position along the face's ``u`` and ``v``, m, and the
  roll about its normal, rad); default the face's centre and the middle of its roll range;
* ``q``, ``k`` arrays of shape ``(..., dof_i)``: the arms' postures, the warm start of the IK
  that puts each tool on its grip; default the middle of the joint limits (a cold start);
* ``object_twist``, shape ``(..., 6)``: a rigid motion ``[t, omega]`` of the object from its
  scene pose, ``p_o -> p_o + t``, ``R_o -> exp([omega]_x) R_o`` (world axes; the grips, the
  operation and the weight move with the object); default zero;
* ``base_twist``, shape ``(..., k, 6)``: the same motion of each arm's base,
  ``p_b -> p_b + t_i``, ``R_b -> exp([omega_i]_x) R_b`` (``(p_b, R_b)`` the base pose of the
  scene's arm, the rotation about the base's origin); default zero.

The operation's point, force (idealized) or axis, magnitude and half angle (conic) are the
leaves of the operation argument itself (operations are pytrees).

The map from these to the margin, per configuration::

    (p_i, R_i)  = (p_o + R_o c_i(a, b),  R_o F_i(roll))             grips in the world
    q_i         = Pi_i(q0_i; p_i, R_i)                               IK (warm-started DLS)
    J_i, g_i    = kinematics of arm i at q_i (base moved by its twist)
    w_ext,f     = [R_o f ; R_o (x - r) x R_o f] + weight             every checked force f
    margin      = min_f  margin_LP(G(p, R), J^T(q, R), g(q), w_ext,f)

with the checked forces those of :func:`jaxstab.screen` (the operation's forces and, for a
conic operation, the apex: the weight alone). Gradients:

* the LP margin's by the envelope theorem (:func:`jaxstab.solve_margin`), or with ``smooth=T``
  the smooth margin's (:func:`jaxstab.smooth_margin`) and a soft minimum over the forces
  ``-T log sum_f exp(-S_f / T)`` (a lower bound of the minimum, like ``refine``'s objective);
* the IK's by the implicit function theorem (``jaxstab.kinematics.ik.project``): the joints follow
  the grip's twist through the Jacobian's pseudo-inverse, and the gradient with respect to
  ``q`` is its null-space part (a redundant arm's self-motion: the only change of posture that
  keeps the tool on the grip). So ``jax.grad`` with respect to ``grip`` is the physical one:
  the arm moves with the grip.

These are derivatives of the converged IK: exact where ``info.ik_error`` is at round-off with
every joint strictly inside its limits (``info.within_limits``) and the Jacobian of full row
rank. Check ``info.ok`` (or re-screen ``info.to_candidates()``) before trusting a margin.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab import program_cache
from jaxstab import grasp_evaluation
from jaxstab.grasp_evaluation import Evaluation, so3_exp
from jaxstab.kinematics.ik import default_start
from jaxstab.problems.operations import ConicOperation, check_operation
from jaxstab.problems.scene import Scene
from jaxstab.problems.scene_parts import Candidates, face_coordinates
from jaxstab.solvers.options import SolverOptions
from jaxstab.solvers.status import usable as usable_status
from jaxstab.values import fingerprint, to_device

Array = jax.Array

__all__ = ["GraspParams", "GraspMarginInfo", "grasp_margin"]

# Default IK iterations: from a warm start ``q`` (a sampled or refined candidate, a previous
# step of an optimizer) a few Gauss-Newton-like steps converge; from the cold start as many
# as the sampler's first attempt (``scene.ik_options["iterations"]``, default 80).
WARM_ITERATIONS = 10
COLD_ITERATIONS = 80


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["grip", "q", "object_twist", "base_twist"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class GraspParams:
    """The differentiable parameters of :func:`~jaxstab.grasp_margin` (a pytree; ``None`` fields take
    the scene's values). ``...`` is a batch shape; the fields' batch shapes broadcast.

    Attributes:
      grip: Shape ``(..., k, 3)``. Per arm, ``(a, b, roll)`` on its face (m, m, rad):
        the grip point ``centre + a u + b v`` and the roll about the normal
        (:meth:`~jaxstab.Face.grip_frames`). Not clipped to the face's rectangle or roll range
        (``info.on_face`` says whether it lies in them; :meth:`clip_to_faces` clips).
        ``None``: ``(0, 0, mid-roll)``.
      q: ``k`` arrays of shape ``(..., dof_i)``: the arms' postures, the warm starts of the
        IK (rad or m). The gradient with respect to ``q`` is the null-space (self-motion)
        part. ``None``: the middle of the joint limits, with more IK iterations.
      object_twist: Shape ``(..., 6)``. ``[t, omega]``: the object moves by ``t`` (m) and
        turns by the rotation vector ``omega`` (rad, world axes) about its frame's origin.
        ``None``: zero.
      base_twist: Shape ``(..., k, 6)``. The same motion of each arm's base about the base's
        origin. ``None``: zero.
    """

    grip: Optional[Array] = None
    q: Optional[tuple] = None
    object_twist: Optional[Array] = None
    base_twist: Optional[Array] = None

    def __post_init__(self):
        if isinstance(self.q, list):
            object.__setattr__(self, "q", tuple(self.q))

    @classmethod
    def from_candidates(cls, scene: Scene, candidates: Candidates) -> "GraspParams":
        """The grip parameters and postures of sampled (or refined) candidates, batch ``(n,)``.

        Args:
          scene: the :class:`~jaxstab.Scene`.
          candidates: :class:`~jaxstab.Candidates` whose grips lie on their faces (as
            :meth:`~jaxstab.Scene.sample_candidates` gives them).

        Raises:
          ValueError: a grip is off its face by more than ``1e-4`` (m or rad).
        """
        scene.check_candidates(candidates)
        params, off = face_coordinates(scene, candidates.grip_pos, candidates.grip_rot)
        if params.size and np.max(off) > 1e-4:
            j, i = np.unravel_index(np.argmax(off), off.shape)
            raise ValueError(
                f"candidates: grip {i} of candidate {j} is {np.max(off):.3g} off "
                f"its face (expected grips on the scene's faces)"
            )
        dt = jnp.result_type(candidates.grip_pos)
        return cls(grip=jnp.asarray(params, dt), q=tuple(jnp.asarray(q, dt) for q in candidates.q))

    def clip_to_faces(self, scene: Scene) -> "GraspParams":
        """The same parameters with each grip clipped into its face's rectangle
        (``|a| <= half_size[0]``, ``|b| <= half_size[1]``) and roll range (traceable): the
        projection a gradient step on ``grip`` needs to stay on the faces."""
        if self.grip is None:
            return self
        lo, hi = [], []
        for fi in scene.arm_faces:
            f = scene.obj.faces[fi]
            r0, r1 = f.roll_range
            if r1 - r0 >= 2 * math.pi - 1e-9:
                r0, r1 = -np.inf, np.inf
            lo.append([-f.half_size[0], -f.half_size[1], r0])
            hi.append([f.half_size[0], f.half_size[1], r1])
        grip = jnp.asarray(self.grip)
        grip = jnp.clip(grip, jnp.asarray(lo, grip.dtype), jnp.asarray(hi, grip.dtype))
        return dataclasses.replace(self, grip=grip)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "margins",
        "status",
        "q",
        "grip_pos",
        "grip_rot",
        "ik_error",
        "within_limits",
        "on_face",
        "usable",
        "ok",
    ],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class GraspMarginInfo:
    """What :func:`~jaxstab.grasp_margin` returns beside the margin with ``return_info=True``.

    ``...`` is the batch shape, ``Q`` the number of checked forces (``n_primitives + 1`` for a
    conic operation, the apex last; ``1`` for an idealized one).

    Attributes:
      margins: Shape ``(..., Q)``. The margin (exact or smooth) under each checked force.
      status: Shape ``(..., Q)``, int32: the solver's :class:`~jaxstab.Status` of each LP
        (``smooth=None``), or ``None`` (smooth: see ``usable``).
      q: ``k`` arrays ``(..., dof_i)``: the postures after the IK (the joints of the margin).
      grip_pos: Shape ``(..., k, 3)``. grip_rot: Shape ``(..., k, 3, 3)``. World grip poses.
      ik_error: Shape ``(..., k)``. Per arm, the larger of the IK's position (m) and
        orientation (rad) errors, in the arm's moved base frame.
      within_limits: Shape ``(..., k)``, bool: every joint within its limits.
      on_face: Shape ``(..., k)``, bool: the grip lies in its face's rectangle and roll range.
      usable: Shape ``(...)``, bool: no LP was ``INVALID_INPUT`` or ``INFEASIBLE`` (else the
        margin is the dtype's lowest finite value, which cannot pass for a margin).
      ok: Shape ``(...)``, bool: ``usable``, every ``ik_error`` below the scene's IK tolerance
        (``scene.ik_options['tol']``, default ``1e-5``), within limits and on the faces: the
        margin is that of a physical configuration.
    """

    margins: Array
    status: Optional[Array]
    q: tuple
    grip_pos: Array
    grip_rot: Array
    ik_error: Array
    within_limits: Array
    on_face: Array
    usable: Array
    ok: Array

    def to_candidates(self) -> Candidates:
        """The configurations as :class:`~jaxstab.Candidates` (batch flattened to ``(n,)``),
        e.g. for an exact, certified :func:`jaxstab.screen` of what an optimizer found."""
        k = self.grip_pos.shape[-2]
        return Candidates(
            q=tuple(jnp.reshape(q, (-1, q.shape[-1])) for q in self.q),
            grip_pos=jnp.reshape(self.grip_pos, (-1, k, 3)),
            grip_rot=jnp.reshape(self.grip_rot, (-1, k, 3, 3)),
        )


# ------------------------------------------------------------------------------ pieces


def evaluate(scene: Scene, face, qs, wall, **kwargs) -> Evaluation:
    """:func:`jaxstab.grasp_evaluation.evaluate` (its home until the callers import it from
    there)."""
    return grasp_evaluation.evaluate(scene, face, qs, wall, **kwargs)


# ------------------------------------------------------------------------------ public


@dataclasses.dataclass(frozen=True)
class _Config:
    temperature: Optional[float]
    options: Optional[SolverOptions]
    ik_iterations: int
    ik_tol: float


def _face_checks(scene: Scene, grip):
    """``on_face (n, k)``: each grip inside its face's rectangle and roll range (1e-9 slack)."""
    cols = []
    for i, fi in enumerate(scene.arm_faces):
        f = scene.obj.faces[fi]
        a, b, roll = grip[:, i, 0], grip[:, i, 1], grip[:, i, 2]
        ok = (jnp.abs(a) <= f.half_size[0] + 1e-9) & (jnp.abs(b) <= f.half_size[1] + 1e-9)
        lo, hi = f.roll_range
        if hi - lo < 2 * math.pi - 1e-9:
            ok &= (roll >= lo - 1e-9) & (roll <= hi + 1e-9)
        cols.append(ok)
    return jnp.stack(cols, -1)


def _weights(scene: Scene):
    """``(m g (3,), weight wrench (6,))`` of the scene's object at its pose: computed on the
    host in float64 where the scene is concrete (as :meth:`~jaxstab.Scene.weight_wrench`
    does), in JAX where its gravity vector is traced."""
    return scene.obj.mass * scene.gravity_vector, scene.weight_wrench()


def _external(scene: Scene, operation, pose, weights):
    """The external wrenches of every checked force (:meth:`~jaxstab.Scene.external_wrenches`,
    and the apex of a conic operation: the weight alone), the weight from ``weights``
    (:func:`_weights`, in the arguments' dtype)."""
    mg, ww = weights
    w = scene.operation_wrenches(operation, pose)  # (P, 6) or (n, P, 6)
    if pose is None:
        weight = ww
        w = w + weight.reshape((1,) * (w.ndim - 1) + (6,))
    else:
        rot = pose[1]
        if scene.gravity:
            lever = jnp.asarray(scene.obj.com - scene.obj.ref_point, rot.dtype)
            arm = jnp.einsum("...ij,j->...i", rot, lever)
            wgt = jnp.broadcast_to(mg, arm.shape)
            weight = jnp.concatenate([wgt, jnp.cross(arm, wgt)], axis=-1)
        else:
            weight = jnp.zeros(rot.shape[:-2] + (6,), rot.dtype)
        w = w + weight[..., None, :]
    if isinstance(operation, ConicOperation):
        w = jnp.concatenate([w, weight[..., None, :]], axis=-2)
    return w


@functools.partial(jax.jit, static_argnames=("cfg",))
def _run(scene: Scene, cfg: _Config, weights, grip, qs, object_twist, base_twist, operation):
    dt = grip.dtype
    pose = None
    if object_twist is not None:
        po = jnp.asarray(scene.obj.pos, dt)[None] + object_twist[:, :3]
        Ro = so3_exp(object_twist[:, 3:]) @ jnp.asarray(scene.obj.rot, dt)
        pose = (po, Ro)
    wall = jnp.asarray(_external(scene, operation, pose, weights), dt)
    ev = evaluate(
        scene,
        grip,
        qs,
        wall,
        ik_iterations=cfg.ik_iterations,
        temperature=cfg.temperature,
        options=cfg.options,
        pose=pose,
        base_twist=base_twist,
    )
    floor = jnp.finfo(dt).min
    if cfg.temperature is None:
        unusable = ~usable_status(ev.status)
        margin = jnp.min(ev.values, axis=-1)
    else:
        T = cfg.temperature
        unusable = ev.values == floor
        clean = jnp.where(unusable, 0.0, ev.values)
        margin = -T * jax.nn.logsumexp(-clean / T, axis=-1)
        margin = jnp.where(jnp.any(unusable, -1), floor, margin)
    usable = ~jnp.any(unusable, axis=-1)
    on_face = _face_checks(scene, grip)
    ok = (
        usable
        & jnp.all(ev.ik_error < cfg.ik_tol, -1)
        & jnp.all(ev.within_limits, -1)
        & jnp.all(on_face, -1)
    )
    info = GraspMarginInfo(
        margins=ev.values,
        status=ev.status,
        q=ev.q,
        grip_pos=ev.grip_pos,
        grip_rot=ev.grip_rot,
        ik_error=ev.ik_error,
        within_limits=ev.within_limits,
        on_face=on_face,
        usable=usable,
        ok=ok,
    )
    return margin, info


def _shape(x):
    return tuple(jnp.shape(x))


def _check_finite(name, x):
    if x is None or isinstance(x, jax.core.Tracer):
        return
    a = np.asarray(x)
    if not np.all(np.isfinite(a)):
        bad = int(a.size - np.count_nonzero(np.isfinite(a)))
        raise ValueError(
            f"params.{name}: expected finite values, got {bad} NaN or infinite entries"
        )


def _as_float(name, x):
    try:
        a = jnp.asarray(x)
    except (TypeError, ValueError):
        raise ValueError(f"params.{name}: expected a real array, got {x!r}") from None
    if not (jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer)):
        raise ValueError(f"params.{name}: expected a real array, got dtype {a.dtype}")
    return a


def _checked_params(scene: Scene, params: GraspParams):
    """``(grip, qs, ot, bt, batch, dt)``: the fields of ``params`` as arrays (``None`` where
    absent), checked for their shapes (and, eagerly, values), their common batch shape and
    floating dtype. Raises ``ValueError`` naming the field."""
    k = scene.k
    grip = None if params.grip is None else _as_float("grip", params.grip)
    qs = None
    if params.q is not None:
        if not isinstance(params.q, tuple) or len(params.q) != k:
            raise ValueError(
                f"params.q: expected a tuple of {k} arrays (one per arm), got "
                f"{type(params.q).__name__} of length "
                f"{len(params.q) if hasattr(params.q, '__len__') else '?'}"
            )
        qs = tuple(_as_float(f"q[{i}]", q) for i, q in enumerate(params.q))
    ot = None if params.object_twist is None else _as_float("object_twist", params.object_twist)
    bt = None if params.base_twist is None else _as_float("base_twist", params.base_twist)
    batches = []
    if grip is not None:
        if grip.ndim < 2 or grip.shape[-2:] != (k, 3):
            raise ValueError(f"params.grip: expected shape (..., {k}, 3), got {_shape(grip)}")
        batches.append(grip.shape[:-2])
    if qs is not None:
        for i, (q, arm) in enumerate(zip(qs, scene.arms)):
            if q.ndim < 1 or q.shape[-1] != arm.dof:
                raise ValueError(f"params.q[{i}]: expected shape (..., {arm.dof}), got {_shape(q)}")
            batches.append(q.shape[:-1])
    if ot is not None:
        if ot.ndim < 1 or ot.shape[-1] != 6:
            raise ValueError(f"params.object_twist: expected shape (..., 6), got {_shape(ot)}")
        batches.append(ot.shape[:-1])
    if bt is not None:
        if bt.ndim < 2 or bt.shape[-2:] != (k, 6):
            raise ValueError(f"params.base_twist: expected shape (..., {k}, 6), got {_shape(bt)}")
        batches.append(bt.shape[:-2])
    try:
        batch = tuple(np.broadcast_shapes(*batches)) if batches else ()
    except ValueError:
        raise ValueError(f"params: the fields' batch shapes {batches} do not broadcast") from None
    for name, x in (("grip", grip), ("object_twist", ot), ("base_twist", bt)):
        _check_finite(name, x)
    for i, q in enumerate(qs or ()):
        _check_finite(f"q[{i}]", q)
    leaves = [x for x in [grip, ot, bt, *(qs or ())] if x is not None]
    floats = [x.dtype for x in leaves if jnp.issubdtype(x.dtype, jnp.floating)]
    dt = jnp.result_type(*floats) if floats else jnp.result_type(float)
    return grip, qs, ot, bt, batch, dt


def grasp_margin(
    scene: Scene,
    params: Optional[GraspParams] = None,
    operation=None,
    smooth: Optional[float] = None,
    *,
    options: Optional[SolverOptions] = None,
    ik_iterations: Optional[int] = None,
    return_info: bool = False,
):
    r"""The stability margin of configurations, differentiable in every scene parameter.

    For each configuration of ``params`` (see :class:`GraspParams` and the module docstring):
    the grips are placed on their faces, the arms are put on them by IK warm-started at
    ``params.q``, and the margin is the smallest over the forces that :func:`jaxstab.screen`
    checks (every force of ``operation``, and the apex for a conic one)::

        margin = min_f  max { s : G w + w_ext,f = 0,  limits shrunk by s }      (smooth=None)
        margin = -T log sum_f exp(-S_f / T),  S_f = smooth_margin(problem_f, T)  (smooth=T)

    ``jax.grad`` (or ``jax.jacfwd``, ``jax.vmap``, ``jax.jit``) with respect to ``params`` and
    to the leaves of ``operation`` gives the envelope-theorem gradient of the LP (or of the
    smooth margin) composed with the implicit-function gradient of the IK (see the module
    docstring for when it is exact). ``smooth=None`` is the exact margin (the same number as
    ``jaxstab.screen`` up to the solver's tolerance, where the IK converged), whose gradient
    jumps where the tightest limit changes; ``smooth=T`` is a lower bound within about
    ``T log(2p + 1)`` (``p`` limit rows) of it for the tightest force, smooth in everything,
    the better objective for gradient ascent.

    Example::

        scene = jaxstab.scenes.dual_arm_board()
        cands = scene.sample_candidates(8, jax.random.PRNGKey(0))
        params = jaxstab.GraspParams.from_candidates(scene, cands)
        g = jax.grad(lambda p: jaxstab.grasp_margin(scene, p).sum())(params)
        g.grip      # (8, 2, 3): d margin / d (a, b, roll) of each grip

    Args:
      scene: the :class:`~jaxstab.Scene`.
      params: a :class:`GraspParams` (``None``: every field at its default); its arrays'
        batch shapes ``(...)`` broadcast together.
      operation: a :class:`~jaxstab.ForcefulOperation` or :class:`~jaxstab.ConicOperation`
        (its leaves may be traced); ``None``: ``scene.default_operation()``.
      smooth: ``None`` for the exact LP margin, or the temperature ``T > 0`` of the smooth
        margin (a Python float; margin units).
      options: :class:`~jaxstab.SolverOptions` (``None``: defaults; the LP then runs the
        native kernel on a CPU, the smooth margin always the JAX one).
      ik_iterations: DLS steps of the IK (static). Default ``10`` with ``params.q`` (a warm
        start), else ``scene.ik_options.get("iterations", 80)`` from the middle of the joint
        limits (which, unlike the sampler, has no random restarts: check ``info.ok``).
      return_info: also return a :class:`GraspMarginInfo` (use ``jax.grad(..., has_aux=True)``).

    Returns:
      ``margin`` of shape ``(...)`` in the params' floating dtype (float32, or float64 with
      ``jax_enable_x64``), or ``(margin, info)``. A configuration whose LP is invalid (NaN
      reaching it inside ``jit``) or infeasible gets the dtype's lowest finite value and
      ``info.usable = False``, with zero gradient.

    Raises:
      ValueError: naming the argument: a ``scene`` that is not a Scene, ``params`` fields of
        the wrong shape (or, called eagerly, holding NaN or infinite values), a bad
        ``operation``, ``smooth``, ``options`` or ``ik_iterations``.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a jaxstab.Scene, got {type(scene).__name__}")
    if params is None:
        params = GraspParams()
    if not isinstance(params, GraspParams):
        raise ValueError(f"params: expected a jaxstab.GraspParams, got {type(params).__name__}")
    if operation is None:
        operation = scene.default_operation()
    check_operation(operation)
    if smooth is not None and (
        isinstance(smooth, bool)
        or not isinstance(smooth, (int, float))
        or not (math.isfinite(smooth) and smooth > 0)
    ):
        raise ValueError(
            f"smooth: expected None or a positive Python float (the temperature), got {smooth!r}"
        )
    if options is not None and not isinstance(options, SolverOptions):
        raise ValueError(
            f"options: expected a jaxstab.SolverOptions or None, got {type(options).__name__}"
        )
    k = scene.k
    grip, qs, ot, bt, batch, dt = _checked_params(scene, params)
    if ik_iterations is None:
        ik_iterations = (
            WARM_ITERATIONS
            if qs is not None
            else int(scene.ik_options.get("iterations", COLD_ITERATIONS))
        )
    if (
        isinstance(ik_iterations, bool)
        or not isinstance(ik_iterations, (int, np.integer))
        or ik_iterations < 1
    ):
        raise ValueError(f"ik_iterations: expected an integer >= 1, got {ik_iterations!r}")

    if grip is None:
        mid = [0.5 * sum(scene.obj.faces[fi].roll_range) for fi in scene.arm_faces]
        grip = np.stack([np.zeros(k), np.zeros(k), np.asarray(mid)], -1)
    if qs is None:
        qs = tuple(default_start(arm) for arm in scene.arms)
    tol = float(scene.ik_options.get("tol", 1e-5))
    cfg = _Config(
        temperature=None if smooth is None else float(smooth),
        options=options,
        ik_iterations=int(ik_iterations),
        ik_tol=tol,
    )
    run = functools.partial(_flat_run, cfg, batch, dt)
    # (the scene's host arrays as fresh device arrays of the canonical dtypes: JAX may keep a
    # numpy argument's device copy across calls, which must not outlive a change of x64 mode)
    leaves = jax.tree_util.tree_map(to_device, scene)
    args = (leaves, _weights(scene), grip, qs, ot, bt, operation)
    # the outputs' tree, known without tracing (the status is None for the smooth margin)
    z: Any = 0  # (a placeholder leaf: only the tree's structure is used)
    info_tree = GraspMarginInfo(z, z if smooth is None else None, (z,) * k, *(z,) * 7)
    # (the scene is an argument: its structure is part of the arguments' tree, which the
    # program's key holds, by the structures' digests)
    static = fingerprint("grasp_margin", cfg, batch, str(np.dtype(dt)))
    margin, info = program_cache.cached_call(
        "grasp_margin", static, run, args, jax.tree_util.tree_structure((0, info_tree))
    )
    return (margin, info) if return_info else margin


def _flat_run(cfg: _Config, batch: tuple, dt, scene: Scene, weights, grip, qs, ot, bt, operation):
    """:func:`_run` on the batch flattened to ``(n,)``, its answers reshaped back to
    ``batch`` (the body of :func:`~jaxstab.grasp_margin` after validation; the program that
    :mod:`jaxstab.program_cache` stores)."""
    k = scene.k
    n = int(np.prod(batch)) if batch else 1

    def flat(x, tail):
        return jnp.broadcast_to(jnp.asarray(x, dt), batch + tail).reshape((n,) + tail)

    grip = flat(grip, (k, 3))
    qs = tuple(flat(q, (arm.dof,)) for q, arm in zip(qs, scene.arms))
    ot = None if ot is None else flat(ot, (6,))
    bt = None if bt is None else flat(bt, (k, 6))
    op = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dt), operation)
    weights = tuple(jnp.asarray(x, dt) for x in weights)
    margin, info = _run(scene, cfg, weights, grip, qs, ot, bt, op)

    def unflat(x):
        return None if x is None else x.reshape(batch + x.shape[1:])

    return unflat(margin), jax.tree_util.tree_map(unflat, info)
