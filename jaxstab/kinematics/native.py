"""Native kinematics and IK of a serial chain (``csrc/ik_dls.cc``), called with ``ctypes``.

Both work on an arm's *root chain*: the chain seen from the frame of its first path body,
with the base and that body's placement taken out (:func:`in_root_frame`). Two arms of the
same make (the two Pandas of a dual-arm cell) have equal root chains, so they share one
compiled JAX IK program (:class:`RootChain` is the static argument of
:func:`jaxstab.kinematics.ik.dls_steps`), and the native calls need no per-arm setup.

Everything here is float64 numpy in and out, on the host's cores, with nothing to compile:
it is what a CPU runs by default for the IK of :func:`~jaxstab.kinematics.ik.solve_ik` and
for the candidates' kinematics of a screen (:meth:`jaxstab.Scene.kinematics`). The JAX twins
(:func:`~jaxstab.kinematics.ik.dls_steps` and :func:`~jaxstab.kinematics.chain.unrolled_chain`)
run everywhere else (GPUs, traced values, the MJX backend); ``tests/test_ik_native.py``
compares the two.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools

import jax
import numpy as np

from jaxstab import native_library as _lib
from jaxstab.values import fingerprint, host_array, to_device

# Longest chain the native code takes (csrc/ik_dls.h, kIkMaxDof and kIkMaxBody).
MAX_DOF = 32
MAX_BODIES = 64


class RootChain:
    """An arm's chain seen from its root frame (:func:`in_root_frame`).

    Equal (and hashed) by the chain's kinematic numbers alone: the bodies' placements and
    joints, the tool frame, the joint limits. The masses are left out (the IK does not use
    them, and the lumped centres of mass of two arms of one model differ in round-off).
    Evaluates through a root-relative copy of the robot (``robot``).
    """

    def __init__(self, robot):
        self.robot = robot
        self._digest = fingerprint(
            [(b.pos, b.rot, b.joints) for b in robot._bodies],
            robot._tool_pos,
            robot._tool_rot,
            robot.joint_limits,
        )

    def __eq__(self, other):
        return isinstance(other, RootChain) and self._digest == other._digest

    def __hash__(self):
        return hash(self._digest)

    def kinematics(self, q):
        """``(pos, rot, jac, None)``: the JAX chain's tool pose and Jacobian (no gravity)."""
        return self.robot._jax_eval(q, want_jac=True, want_gravity=False)

    def fk(self, q):
        return self.robot._jax_eval(q, want_jac=False, want_gravity=False)[:2]

    @functools.cached_property
    def arrays(self):
        """The chain as ``csrc/ik_dls.h`` takes it: ``(body (nbody, 12), joint_body (dof,)
        int32, joint (dof, 8), tool (12,))``, float64."""
        bodies = self.robot._bodies
        body = np.array([np.concatenate([b.pos, np.reshape(b.rot, 9)]) for b in bodies])
        joint_body, joint = [], []
        for i, b in enumerate(bodies):
            for j in b.joints:
                joint_body.append(i)
                joint.append([0.0 if j.kind == "hinge" else 1.0, *j.axis, *j.pos, j.qpos0])
        tool = np.concatenate([self.robot._tool_pos, np.reshape(self.robot._tool_rot, 9)])
        return (
            np.ascontiguousarray(body, np.float64),
            np.asarray(joint_body, np.int32),
            np.ascontiguousarray(joint, np.float64),
            np.ascontiguousarray(tool, np.float64),
        )

    @functools.cached_property
    def masses(self):
        """``(mass (nbody,), com (nbody, 3))``: each path body's lumped mass and its centre in
        the body's frame, float64."""
        bodies = self.robot._bodies
        mass = np.array([b.mass for b in bodies], np.float64)
        com = np.ascontiguousarray([b.com for b in bodies], np.float64).reshape(-1, 3)
        return mass, com


def _chain_flatten(chain):
    return (), chain


def _chain_unflatten(chain, children):
    return chain


# A pytree with no leaves: a compiled function that takes one (the JAX IK) is keyed by it.
jax.tree_util.register_pytree_node(RootChain, _chain_flatten, _chain_unflatten)


@functools.lru_cache(maxsize=64)
def in_root_frame(robot):
    """``(chain, p0, r0)``: the robot's chain relative to its root frame ``(p0, r0)`` (the
    world pose of the first path body before its joints) as a :class:`RootChain`, for the
    JAX backend; ``(robot, 0, I)`` for the others. The DLS step is the same in any frame:
    the Jacobian and the error both turn with the frame, so ``J^T (J J^T + l^2 I)^{-1} e``
    and ``|e|`` do not change. Kept per robot (robots are equal by contents)."""
    if robot.backend != "jax":
        return robot, np.zeros(3), np.eye(3)
    b0 = robot._bodies[0]
    p0 = robot._base_pos + robot._base_rot @ b0.pos
    r0 = robot._base_rot @ b0.rot
    rel = robot._replace(
        _base_pos=np.zeros(3),
        _base_rot=np.eye(3),
        _bodies=(dataclasses.replace(b0, pos=np.zeros(3), rot=np.eye(3)),) + robot._bodies[1:],
    )
    return RootChain(rel), p0, r0


def available() -> bool:
    """Whether the native library is built and holds these functions (a build from before
    them does not)."""
    return _lib.available() and hasattr(_lib.load(), "jaxstab_chain_kinematics")


def usable(robot) -> bool:
    """Whether the native functions can evaluate ``robot``: the library is built, the robot
    uses the JAX chain (not MJX) and fits the native sizes."""
    return (
        robot.backend == "jax"
        and robot.dof <= MAX_DOF
        and len(robot._bodies) <= MAX_BODIES
        and available()
    )


_P, _I, _D, _N = ctypes.c_void_p, ctypes.c_int, ctypes.c_double, ctypes.c_int64
_SIGNATURES = {
    "jaxstab_ik_dls": [
        _I,
        _I,
        _P,
        _P,
        _P,
        _P,
        _P,
        _P,
        _I,
        _D,
        _D,
        _D,
        _N,
        _P,
        _P,
        _P,
        _P,
        _P,
        _P,
        _P,
        _I,
    ],  # fmt: skip
    "jaxstab_chain_kinematics": [
        _I,
        _I,
        _P,
        _P,
        _P,
        _P,
        _P,
        _P,
        _P,
        _P,
        _N,
        _P,
        _P,
        _P,
        _P,
        _P,
        _I,
    ],
}


@functools.lru_cache(maxsize=None)
def _function(name: str):
    fn = getattr(_lib.load(), name)
    fn.argtypes = _SIGNATURES[name]
    fn.restype = ctypes.c_int
    return fn


def thread_count() -> int:
    return _lib.default_threads()


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, np.float64)


def _ptr(a) -> int:
    return a.ctypes.data


def _check(code: int, what: str) -> None:
    if code != 0:  # the chain was built and checked in Python; a code here is a bug
        raise RuntimeError(f"native {what} rejected its input (code {code}; csrc/ik_dls.h)")


def dls(
    chain: RootChain, q0, target_pos, target_rot, lo, hi, iterations, damping_min, max_step,
    stop_tol: float = 0.0, steps_out=None,
):  # fmt: skip
    """:func:`jaxstab.kinematics.ik.dls_steps` natively: ``(q (n, dof), pos_err (n,), rot_err
    (n,))``, float64, the targets in the chain's root frame. ``stop_tol > 0`` stops each
    instance once both its errors are below it; ``steps_out`` (an ``(n,)`` int32 array, if
    given) receives the steps each instance took."""
    body, joint_body, joint, tool = chain.arrays
    q0, tp, tr, lo, hi = _f64(q0), _f64(target_pos), _f64(target_rot), _f64(lo), _f64(hi)
    n, dof = q0.shape
    q, pe, re = np.empty((n, dof)), np.empty(n), np.empty(n)
    if steps_out is not None and (
        steps_out.dtype != np.int32 or steps_out.shape != (n,) or not steps_out.flags.c_contiguous
    ):
        raise ValueError(f"steps_out: expected a contiguous int32 array of shape ({n},)")
    code = _function("jaxstab_ik_dls")(
        dof, body.shape[0], _ptr(body), _ptr(joint_body), _ptr(joint), _ptr(tool), _ptr(lo),
        _ptr(hi), int(iterations), float(damping_min), float(max_step), float(stop_tol), n,
        _ptr(q0), _ptr(tp), _ptr(tr), _ptr(q), _ptr(pe), _ptr(re),
        None if steps_out is None else _ptr(steps_out), thread_count(),
    )  # fmt: skip
    _check(code, "IK")
    return q, pe, re


def kinematics(robot, q, want_gravity: bool = True):
    """:meth:`jaxstab.Robot.kinematics` natively, in the world frame: ``(pos (n, 3), rot (n,
    3, 3), jac (n, 6, dof), gravity_torque (n, dof) or None)``, float64, for ``q (n, dof)``
    (host data) of a robot that :func:`usable` accepts."""
    chain, p0, r0 = in_root_frame(robot)
    body, joint_body, joint, tool = chain.arrays
    mass, com = chain.masses
    g = _f64(r0.T @ robot._gravity)  # gravity in the root frame
    root = _f64(np.concatenate([p0, np.reshape(r0, 9)]))  # the outputs' frame
    q = _f64(q)
    n, dof = q.shape
    pos, rot, jac = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 6, dof))
    grav = np.empty((n, dof)) if want_gravity else None
    code = _function("jaxstab_chain_kinematics")(
        dof, body.shape[0], _ptr(body), _ptr(joint_body), _ptr(joint), _ptr(tool), _ptr(root),
        _ptr(mass), _ptr(com), _ptr(g), n, _ptr(q), _ptr(pos), _ptr(rot), _ptr(jac),
        _ptr(grav) if grav is not None else None, thread_count(),
    )  # fmt: skip
    _check(code, "kinematics")
    return pos, rot, jac, grav  # world frame (the gravity torques are the same in any frame)


def arms_kinematics(arms, qs, gravity: bool, dtype):
    """:meth:`jaxstab.Scene.kinematics` natively where it applies, else ``None``: on a CPU,
    every ``q`` on the host, every arm :func:`usable` and concrete (no traced leaf). A tuple
    of ``(J_i (n, 6, dof_i), g_i (n, dof_i))`` JAX arrays of ``dtype`` (``g_i`` zero with
    ``gravity`` off)."""
    hosted = [host_array(q) for q in qs]
    if jax.default_backend() != "cpu" or any(h is None for h in hosted):
        return None
    if not all(usable(arm) for arm in arms):
        return None
    leaves = jax.tree_util.tree_leaves(arms)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return None
    out = []
    for arm, q in zip(arms, hosted):
        _, _, jac, grav = kinematics(arm, q, want_gravity=gravity)
        grav = grav if grav is not None else np.zeros(np.shape(q))
        out.append((to_device(jac, dtype), to_device(grav, dtype)))
    return tuple(out)
