"""Evaluating grasp configurations for :func:`~jaxstab.grasp_margin` and :func:`jaxstab.refine`:
:func:`evaluate` places the grips, runs the IK, the kinematics (arms with moved bases in their
models' frames, turned back explicitly) and the margin LPs of a flat batch; :func:`so3_exp`."""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.kinematics.ik import joint_limit_arrays, project
from jaxstab.problems.scene import Scene
from jaxstab.problems.scene_parts import skew
from jaxstab.solvers.lp.solve import smooth_margin, solve_margin
from jaxstab.solvers.options import SolverOptions

Array = jax.Array


def so3_exp(w):
    r"""Rotation matrices ``exp([w]_x)`` of rotation vectors (Rodrigues), differentiable at 0.

    ``R = I + (sin t / t) K + ((1 - cos t) / t^2) K^2`` with ``K = [w]_x``, ``t = |w|``; below
    ``t^2 = 1e-8`` the coefficients' Taylor series (``1 - t^2/6``, ``1/2 - t^2/24``), so that
    the derivative at ``w = 0`` is ``dR = [dw]_x`` (no NaN from the norm).

    Args:
      w: Shape ``(..., 3)``.

    Returns:
      Shape ``(..., 3, 3)``.
    """
    t2 = jnp.sum(w * w, axis=-1)
    small = t2 < 1e-8
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / t2s)
    K = skew(w)
    eye = jnp.eye(3, dtype=w.dtype).reshape((1,) * (K.ndim - 2) + (3, 3))
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _unit_gravity_arms(arm):
    """Copies of ``arm`` under unit gravity along x, y, z: the gravity torque is linear in the
    gravity vector, ``g(q; gamma) = sum_j gamma_j g(q; e_j)``."""
    return tuple(arm._replace(_gravity=np.eye(3)[j]) for j in range(3))


def _moved_arm(scene: Scene, arm, q0, tp, tr, twist, ik_iterations, dt):
    """IK and kinematics of an arm whose base moves (a pytree leaf, possibly traced, and
    ``twist`` ``(n, 6)`` or ``None``): the targets are taken into the model's frame, where the
    arm computes with its base folded in (:meth:`~jaxstab.Robot.without_base`), and the
    answers are turned back, so that derivatives with respect to the base flow through these
    explicit maps. Returns ``(q, pos_err, rot_err, jac, grav)``."""
    pb, Rb = (jnp.asarray(x, dt) for x in arm.base)
    pb, Rb = pb[None], jnp.broadcast_to(Rb, (tp.shape[0], 3, 3))
    if twist is not None:  # p_b -> p_b + t, R_b -> E R_b (about the base's origin)
        E = so3_exp(twist[:, 3:])
        pb, Rb = pb + twist[:, :3], E @ Rb
    model = arm.without_base()
    tpm = jnp.einsum("nji,nj->ni", Rb, tp - pb)
    trm = jnp.einsum("nji,njk->nik", Rb, tr)
    q, pe, re = project(model, ik_iterations, q0, tpm, trm)
    _, _, jac, grav = model.kinematics(q)
    jac = jnp.concatenate([Rb @ jac[:, :3], Rb @ jac[:, 3:]], axis=1)
    if scene.gravity:
        # The moved arm feels the world's gravity gamma as R_b^T gamma in its model's frame.
        gam = jnp.einsum("nji,j->ni", Rb, jnp.asarray(arm._gravity, dt))
        grav = sum(
            gam[:, j, None] * a.gravity_torque(q) for j, a in enumerate(_unit_gravity_arms(model))
        )
    else:
        grav = jnp.zeros_like(grav)
    return q, pe, re, jac, grav


class Evaluation(NamedTuple):
    """What :func:`evaluate` returns (flat batch ``(n,)``, ``Q`` forces)."""

    values: Array  # (n, Q) margins (exact) or smooth margins
    status: Optional[Array]  # (n, Q) int32, exact only
    q: tuple  # k arrays (n, dof_i)
    grip_pos: Array  # (n, k, 3)
    grip_rot: Array  # (n, k, 3, 3)
    ik_error: Array  # (n, k)
    within_limits: Array  # (n, k) bool


def evaluate(
    scene: Scene,
    face,
    qs,
    wall,
    *,
    ik_iterations: int,
    temperature=None,
    options: Optional[SolverOptions] = None,
    pose=None,
    base_twist=None,
) -> Evaluation:
    """The margin of every configuration of a flat batch under every checked force
    (traceable; shared by :func:`~jaxstab.grasp_margin` and :func:`jaxstab.refine`).

    Args:
      scene: the :class:`~jaxstab.Scene`.
      face: Shape ``(n, k, 3)``: grip parameters ``(a, b, roll)``.
      qs: ``k`` arrays ``(n, dof_i)``: IK warm starts.
      wall: Shape ``(Q, 6)`` or ``(n, Q, 6)``: the external wrenches (world, weight included).
      ik_iterations: DLS steps of the projection.
      temperature: ``None`` for the LP margin, else the smooth margin's ``T``.
      options: :class:`~jaxstab.SolverOptions`.
      pose: Optional object pose ``(pos (n, 3), rot (n, 3, 3))``; ``None``: the scene's.
      base_twist: Optional ``(n, k, 6)``: the arms' base motions; ``None``: none.
    """
    dt = face.dtype
    gp, gr = scene.grip_poses(face, pose)
    qp, errs, within, kin = [], [], [], []
    moved = base_twist is not None or any(arm.base_is_leaf for arm in scene.arms)
    for i, arm in enumerate(scene.arms):
        tp, tr = gp[:, i], gr[:, i]
        if moved:
            twist = None if base_twist is None else base_twist[:, i]
            q, pe, re, jac, grav = _moved_arm(scene, arm, qs[i], tp, tr, twist, ik_iterations, dt)
            kin.append((jac, grav))
        else:
            q, pe, re = project(arm, ik_iterations, qs[i], tp, tr)
        qp.append(q)
        errs.append(jnp.maximum(pe, re))
        lo, hi = joint_limit_arrays(arm, dt)
        within.append(jnp.all((q >= lo[None]) & (q <= hi[None]), axis=-1))
    qt = tuple(qp)
    kt = tuple(kin) if moved else scene._kin_jit(qt)
    if pose is None:
        arrays = scene._asm_jit(kt, gp, gr)
    else:
        o = scene.obj
        ref = pose[0] + jnp.einsum("nij,j->ni", pose[1], jnp.asarray(o.ref_point, dt))
        arrays = scene._assemble_impl(kt, gp, gr, ref)
    prob = scene.problems_from_arrays(arrays, wall)  # batch (n, Q)
    if temperature is None:
        sol = solve_margin(prob, options=options)
        values, status = sol.margin, sol.status
    else:
        values, status = smooth_margin(prob, temperature, options=options), None
    return Evaluation(values, status, qt, gp, gr, jnp.stack(errs, -1), jnp.stack(within, -1))
