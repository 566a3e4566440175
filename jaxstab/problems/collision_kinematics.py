"""The collision check's arm poses for a batch of candidates at once, in numpy.

:func:`jaxstab.check_collisions` places every piece of every arm (a geom, or a capsule between
joint anchors) at the candidate's joint angles. MuJoCo's ``mj_kinematics``, called once per
candidate from Python, costs about 5 us a call, most of it the call; here the path bodies'
frames are computed for the whole batch by the same recursion MuJoCo runs (each body placed in
its parent, then its hinge or slide joints applied in order about their anchors), and every
piece is carried by the path body it is rigidly attached to, at the offset it has at the
model's reference configuration (the joints off the path, a gripper's fingers, stay at
``qpos0``, as the per-candidate loop sets them). ``tests/test_collision.py`` compares the
pieces' poses with MuJoCo's.
"""

from __future__ import annotations

import mujoco
import numpy as np


def _qmul(a, b):
    """Hamilton products of quaternions stored batch-last, ``(4, n)`` or ``(4,)``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])  # fmt: skip


def qrot(q, v):
    """``v`` (``(3,)`` or ``(3, n)``) turned by unit quaternions ``q (4, n)``: ``(3, n)``."""
    w, u = q[0], q[1:]
    v = np.asarray(v, np.float64).reshape(3, -1)
    t = 2.0 * np.stack([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2],
                        u[0] * v[1] - u[1] * v[0]])  # fmt: skip
    c = np.stack([u[1] * t[2] - u[2] * t[1], u[2] * t[0] - u[0] * t[2], u[0] * t[1] - u[1] * t[0]])
    return v + w * t + c


def path_frames(robot, q: np.ndarray):
    """Frames of ``robot``'s path bodies in its model's frame (no ``robot.base``), batch-last:
    ``(pos (nb, 3, n), quat (nb, 4, n), anchors (dof, 3, n))`` at joint angles ``q (n, dof)``,
    the anchors as MuJoCo's ``xanchor`` (taken before the joint moves its body), the
    rotations as unit quaternions (composed as MuJoCo composes them)."""
    q = np.asarray(q, np.float64)
    n = q.shape[0]
    P = np.zeros((3, n))
    Q = np.zeros((4, n))
    Q[0] = 1.0
    pos, quat, anchors = [], [], []
    j = 0
    for body in robot._bodies:
        P = P + qrot(Q, body.pos)
        Q = _qmul(Q, quat_from_mat(body.rot)[:, None])
        for jt in body.joints:
            anchor = P + qrot(Q, jt.pos)
            anchors.append(anchor)
            if jt.kind == "hinge":
                ax = jt.axis / np.linalg.norm(jt.axis)
                half = 0.5 * (q[:, j] - jt.qpos0)
                Q = _qmul(Q, np.concatenate([np.cos(half)[None], np.sin(half)[None] * ax[:, None]]))
                P = anchor - qrot(Q, jt.pos)
            else:
                P = P + (q[:, j] - jt.qpos0)[None] * qrot(Q, jt.axis)
            j += 1
        Q = Q / np.sqrt(np.sum(Q * Q, axis=0, keepdims=True))
        pos.append(P)
        quat.append(Q)
    return np.stack(pos), np.stack(quat), np.stack(anchors) if anchors else np.zeros((0, 3, n))


class ArmPieces:
    """The offsets of an arm's geom pieces from the path bodies that carry them.

    Args:
      arm: the :class:`~jaxstab.Robot`.
      gids: the arm model's geoms used as pieces.
      boxes: ``(g,)`` bool: the geom is replaced by its bounding box (its centre is off the
        geom's origin by ``geom_aabb[:3]``).
    """

    def __init__(self, arm, gids, boxes):
        m = arm.model
        path, b = [], arm._tool_body
        while b != 0:
            path.append(b)
            b = int(m.body_parentid[b])
        path = path[::-1]
        if len(path) != len(arm._bodies):  # (the robot's chain is this path: a loader bug)
            raise RuntimeError("collision kinematics: the robot's chain is not its model's path")
        index = {body: i for i, body in enumerate(path)}
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        mujoco.mj_kinematics(m, d)
        carrier, off_p, off_q = [], [], []
        for g, box in zip(np.asarray(gids, int), np.asarray(boxes, bool)):
            a = int(m.geom_bodyid[g])
            while a not in index:
                a = int(m.body_parentid[a])
            Ra = d.xmat[a].reshape(3, 3)
            Rg = d.geom_xmat[g].reshape(3, 3)
            centre = d.geom_xpos[g] + (Rg @ m.geom_aabb[g, :3] if box else 0.0)
            carrier.append(index[a])
            off_p.append(Ra.T @ (centre - d.xpos[a]))
            off_q.append(quat_from_mat(Ra.T @ Rg))
        self.carrier = np.asarray(carrier, int)
        self.off_p = np.asarray(off_p).reshape(-1, 3)
        self.off_q = np.asarray(off_q).reshape(-1, 4)

    def poses(self, P: np.ndarray, Q: np.ndarray):
        """``(pos (n, g, 3), quat (n, g, 4))`` of the pieces, model frame, from the
        batch-last path frames of :func:`path_frames`."""
        n = P.shape[-1]
        pos, quat = np.empty((n, self.carrier.size, 3)), np.empty((n, self.carrier.size, 4))
        for k, c in enumerate(self.carrier):
            pos[:, k] = (P[c] + qrot(Q[c], self.off_p[k])).T
            quat[:, k] = _qmul(Q[c], self.off_q[k]).T
        return pos, quat


def quat_from_mat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` (w, x, y, z) of rotation matrices ``(..., 3, 3)``."""
    R = np.asarray(R, np.float64)
    t = np.stack(
        [
            1 + R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2],
            1 + R[..., 0, 0] - R[..., 1, 1] - R[..., 2, 2],
            1 - R[..., 0, 0] + R[..., 1, 1] - R[..., 2, 2],
            1 - R[..., 0, 0] - R[..., 1, 1] + R[..., 2, 2],
        ],
        -1,
    )
    i = np.argmax(t, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(t, i[..., None], -1)[..., 0], 1e-300)) * 2
    q = np.empty(R.shape[:-2] + (4,))
    w = [
        np.stack([s / 4, (R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                  (R[..., 1, 0] - R[..., 0, 1]) / s], -1),
        np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, s / 4, (R[..., 0, 1] + R[..., 1, 0]) / s,
                  (R[..., 0, 2] + R[..., 2, 0]) / s], -1),
        np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s, (R[..., 0, 1] + R[..., 1, 0]) / s, s / 4,
                  (R[..., 1, 2] + R[..., 2, 1]) / s], -1),
        np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                  (R[..., 1, 2] + R[..., 2, 1]) / s, s / 4], -1),
    ]  # fmt: skip
    for c in range(4):
        q = np.where((i == c)[..., None], w[c], q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a b`` of quaternions ``(..., 4)`` (w, x, y, z), broadcast."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v (..., 3)`` rotated by unit quaternions ``q (..., 4)``, broadcast."""
    w, u = q[..., :1], q[..., 1:]
    t = 2 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_z_to(d: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` of rotations taking ``+z`` onto the direction of
    ``d (..., 3)`` (``+z`` itself where ``d`` is zero; a half turn about x for ``-z``)."""
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    u = np.where(n > 1e-12, d / np.maximum(n, 1e-300), [0.0, 0.0, 1.0])
    q = np.concatenate([1 + u[..., 2:], -u[..., 1:2], u[..., :1], np.zeros_like(n)], -1)
    qn = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(qn > 1e-9, q / np.maximum(qn, 1e-300), [0.0, 1.0, 0.0, 0.0])


def frame_z(d: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` whose z axis is the unit vector ``d (..., 3)``."""
    a = np.where(np.abs(d[..., :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    x = np.cross(a, d)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(d, x)
    return np.stack([x, y, d], -1)
