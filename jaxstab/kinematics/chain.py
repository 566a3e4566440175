"""The unrolled kinematic chain of a robot: tiny symbolic 3-vector / 3x3 algebra, whose entries are
Python floats (constants, folded at trace time: every multiply by 0 or +-1 vanishes) or arrays (the
batch), and the chain's tool pose, Jacobian and gravity torques written in it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# Constants from the model within this of 0 or +-1 are snapped (rpy angles of pi/2 give
# cos = 6e-17): the change is far below float64 round-off of the results, and the snapped
# entries vanish from the traced code.
_SNAP = 1e-15


def _c(x) -> bool:
    return isinstance(x, float)


def _snap(x: float) -> float:
    x = float(x)
    if abs(x) < _SNAP:
        return 0.0
    if abs(x - 1.0) < _SNAP:
        return 1.0
    if abs(x + 1.0) < _SNAP:
        return -1.0
    return x


def _mul(a, b):
    if _c(a) and _c(b):
        return a * b
    if _c(b):
        a, b = b, a
    if _c(a):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
    return a * b


def _add(a, b):
    if _c(a) and a == 0.0:
        return b
    if _c(b) and b == 0.0:
        return a
    return a + b


def _neg(a):
    return -a


def _sub(a, b):
    return _add(a, _neg(b))


def _sum(terms):
    out = 0.0
    for t in terms:
        out = _add(out, t)
    return out


def _mv(m, v):
    return [_sum(_mul(m[i][k], v[k]) for k in range(3)) for i in range(3)]


def _mm(a, b):
    return [[_sum(_mul(a[i][k], b[k][j]) for k in range(3)) for j in range(3)] for i in range(3)]


def _vadd(a, b):
    return [_add(a[i], b[i]) for i in range(3)]


def _vsub(a, b):
    return [_sub(a[i], b[i]) for i in range(3)]


def _vscale(s, v):
    return [_mul(s, v[i]) for i in range(3)]


def _cross(a, b):
    return [
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    ]


def _dot(a, b):
    return _sum(_mul(a[i], b[i]) for i in range(3))


def _const_vec(v) -> list:
    return [_snap(x) for x in np.asarray(v, dtype=np.float64).reshape(3)]


def _const_mat(m) -> list:
    m = np.asarray(m, dtype=np.float64).reshape(3, 3)
    return [[_snap(m[i, j]) for j in range(3)] for i in range(3)]


def _leaf_vec(v, dtype) -> list:
    """A robot leaf ``(3,)`` as a vector: constants when it is concrete (folded), else its
    traced entries in ``dtype``."""
    if isinstance(v, jax.core.Tracer):
        v = jnp.asarray(v, dtype)
        return [v[i] for i in range(3)]
    return _const_vec(v)


def _leaf_mat(m, dtype) -> list:
    if isinstance(m, jax.core.Tracer):
        m = jnp.asarray(m, dtype)
        return [[m[i, j] for j in range(3)] for i in range(3)]
    return _const_mat(m)


def quat_to_mat(quat) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=np.float64))
    return out.reshape(3, 3)


def _hinge_rot(axis: np.ndarray, c, s):
    """Rotation about a constant unit ``axis`` by the angle with cosine ``c`` and sine ``s``.

    ``R = a a^T + c (I - a a^T) + s [a]_x`` (Rodrigues), with each constant coefficient folded.
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    outer = np.outer(a, a)
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    rest = np.eye(3) - outer
    return [
        [
            _sum([_snap(outer[i, j]), _mul(_snap(rest[i, j]), c), _mul(_snap(skew[i, j]), s)])
            for j in range(3)
        ]
        for i in range(3)
    ]


def unrolled_chain(robot, q, want_jac: bool, want_gravity: bool):
    """Tool pose, Jacobian and gravity torques of ``robot`` at ``q`` (``(..., dof)``), the chain
    unrolled at trace time with the model's constants folded (:meth:`~jaxstab.Robot.kinematics`);
    a moved robot's base (a pytree leaf) is folded too where it is concrete, and enters as
    values where it is traced."""
    dtype = q.dtype
    batch = q.shape[:-1]
    cols = [q[..., i] for i in range(robot.dof)]

    # World pose of the model's world frame (constants).
    P = _leaf_vec(robot._base_pos, dtype)
    R = _leaf_mat(robot._base_rot, dtype)
    joints = []  # (kind, world axis, world anchor, body index)
    frames = []  # (P, R) of each path body after its joints
    i = 0
    for bi, body in enumerate(robot._bodies):
        P = _vadd(P, _mv(R, _const_vec(body.pos)))
        R = _mm(R, _const_mat(body.rot))
        for jnt in body.joints:
            qi = cols[i]
            if jnt.qpos0 != 0.0:
                qi = qi - jnt.qpos0
            axis_w = _mv(R, _const_vec(jnt.axis))
            jp = _const_vec(jnt.pos)
            anchor = _vadd(P, _mv(R, jp))
            if jnt.kind == "hinge":
                R = _mm(R, _hinge_rot(jnt.axis, jnp.cos(qi), jnp.sin(qi)))
                P = _vsub(anchor, _mv(R, jp))
            else:
                P = _vadd(P, _vscale(qi, axis_w))
            joints.append((jnt.kind, axis_w, anchor, bi))
            i += 1
        frames.append((P, R))

    tp = _vadd(P, _mv(R, _const_vec(robot._tool_pos)))
    tr = _mm(R, _const_mat(robot._tool_rot))

    def mat(x):
        if _c(x):
            return jnp.full(batch, x, dtype=dtype)
        return jnp.broadcast_to(x.astype(dtype), batch)  # (a traced leaf's entry: 0-d)

    pos = jnp.stack([mat(x) for x in tp], axis=-1)
    rot = jnp.stack([jnp.stack([mat(x) for x in row], axis=-1) for row in tr], axis=-2)

    jac = None
    if want_jac:
        columns = []
        for kind, axis_w, anchor, _ in joints:
            if kind == "hinge":
                lin = _cross(axis_w, _vsub(tp, anchor))
                ang = axis_w
            else:
                lin, ang = axis_w, [0.0, 0.0, 0.0]
            columns.append(jnp.stack([mat(x) for x in lin + ang], axis=-1))
        jac = jnp.stack(columns, axis=-1)

    grav = None
    if want_gravity:
        g = _const_vec(robot._gravity)
        # Suffix sums over the path: subtree mass and first moment (mass * com).
        sub_m = [0.0] * len(robot._bodies)
        sub_mc: list = [None] * len(robot._bodies)
        acc_m, acc_mc = 0.0, [0.0, 0.0, 0.0]
        for bi in range(len(robot._bodies) - 1, -1, -1):
            body = robot._bodies[bi]
            if body.mass > 0:
                Pb, Rb = frames[bi]
                c = _vadd(Pb, _mv(Rb, _const_vec(body.com)))
                acc_mc = _vadd(acc_mc, _vscale(_snap(body.mass), c))
                acc_m += body.mass
            sub_m[bi], sub_mc[bi] = acc_m, acc_mc
        taus = []
        for kind, axis_w, anchor, bi in joints:
            gxa = _cross(g, axis_w)
            if kind == "hinge":
                # -(a x (c - p)) . (M g) = -(M c - M p) . (g x a)
                r = _vsub(sub_mc[bi], _vscale(_snap(sub_m[bi]), anchor))
                tau = _neg(_dot(r, gxa))
            else:
                tau = _mul(-sub_m[bi], _dot(axis_w, g))
            taus.append(mat(tau))
        grav = jnp.stack(taus, axis=-1)
    return pos, rot, jac, grav
