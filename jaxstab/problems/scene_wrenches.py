"""The wrenches of a :class:`~jaxstab.Scene`'s object: its weight, the operation's forces and
their sum about the reference point, host (numpy) or traced (JAX); the bodies of the scene's
methods of the same names."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxstab.problems.operations import check_operation
from jaxstab.problems.scene_parts import skew
from jaxstab.problems.scene_tree import array_module


def pose_arrays(scene, pose, dtype):
    """The object's world pose as JAX arrays: ``pose = (pos (..., 3), rot (..., 3, 3))``
    or ``None`` for the scene's."""
    if pose is None:
        return jnp.asarray(scene.obj.pos, dtype), jnp.asarray(scene.obj.rot, dtype)
    pos, rot = pose
    return jnp.asarray(pos, dtype), jnp.asarray(rot, dtype)


def weight_wrench(scene, pose=None):
    """:meth:`jaxstab.Scene.weight_wrench`."""
    if pose is None and array_module(scene.gravity_vector) is jnp:  # a traced gravity vector
        pose = (scene.obj.pos, scene.obj.rot)
    if pose is None:
        if not scene.gravity:
            return np.zeros(6)
        o = scene.obj
        wgt = o.mass * scene.gravity_vector
        arm = o.rot @ (o.com - o.ref_point)
        return np.concatenate([wgt, np.cross(arm, wgt)])
    dt = jnp.result_type(pose[1])
    _, rot = pose_arrays(scene, pose, dt)
    o = scene.obj
    if not scene.gravity:
        return jnp.zeros(rot.shape[:-2] + (6,), dt)
    if array_module(scene.gravity_vector) is np:  # (the product in float64, as the host path)
        wgt = jnp.asarray(o.mass * scene.gravity_vector, dt)
    else:
        wgt = o.mass * jnp.asarray(scene.gravity_vector, dt)
    arm = jnp.einsum("...ij,j->...i", rot, jnp.asarray(o.com - o.ref_point, dt))
    wgt = jnp.broadcast_to(wgt, arm.shape)
    return jnp.concatenate([wgt, jnp.cross(arm, wgt)], axis=-1)


def operation_wrenches(scene, operation, pose=None):
    """:meth:`jaxstab.Scene.operation_wrenches`."""
    check_operation(operation)
    o = scene.obj
    if pose is None and not operation.traced:
        f = operation.forces() @ o.rot.T
        arm = o.rot @ (operation.point - o.ref_point)
        return np.concatenate([f, np.cross(arm, f)], axis=-1)
    forces = operation.forces()
    dt = jnp.result_type(forces) if pose is None else jnp.result_type(pose[1])
    _, rot = pose_arrays(scene, pose, dt)
    forces = jnp.asarray(forces, dt)
    lever = jnp.asarray(operation.point, dt) - jnp.asarray(o.ref_point, dt)
    f = jnp.einsum("...ij,pj->...pi", rot, forces)
    arm = jnp.einsum("...ij,j->...i", rot, lever)[..., None, :]
    return jnp.concatenate([f, jnp.cross(jnp.broadcast_to(arm, f.shape), f)], axis=-1)


def external_wrenches(scene, operation, pose=None):
    """:meth:`jaxstab.Scene.external_wrenches`."""
    if pose is None and not operation.traced:
        return scene.operation_wrenches(operation) + scene.weight_wrench()
    w = scene.operation_wrenches(operation, pose)
    if pose is None:
        return w + jnp.asarray(scene.weight_wrench(), w.dtype).reshape((1,) * (w.ndim - 1) + (6,))
    return w + scene.weight_wrench(pose)[..., None, :]


def force_to_wrench_matrix(scene, operation, pose=None):
    """:meth:`jaxstab.Scene.force_to_wrench_matrix`."""
    o = scene.obj
    if pose is None and not operation.traced:
        arm = o.rot @ (operation.point - o.ref_point)
        sk = np.array([[0, -arm[2], arm[1]], [arm[2], 0, -arm[0]], [-arm[1], arm[0], 0]])
        return np.concatenate([o.rot, sk @ o.rot], axis=0)
    dt = jnp.result_type(operation.point) if pose is None else jnp.result_type(pose[1])
    _, rot = pose_arrays(scene, pose, dt)
    lever = jnp.asarray(operation.point, dt) - jnp.asarray(o.ref_point, dt)
    arm = jnp.einsum("...ij,j->...i", rot, lever)
    return jnp.concatenate([rot, skew(arm) @ rot], axis=-2)
