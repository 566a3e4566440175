"""Building a :class:`~jaxstab.Robot` from a MuJoCo model: the tool frame, the path of joints
from the root to the tool with the masses lumped onto it, and the torque limits."""

from __future__ import annotations

from typing import NamedTuple, Tuple

import mujoco
import numpy as np

from jaxstab.kinematics.chain import quat_to_mat
from jaxstab.kinematics.loading import Body, Joint, object_names


def tool_frame(model, tool):
    """``(kind, tool_body, site, site_pos, site_rot)`` of the body or site named ``tool``
    (``kind`` ``"body"`` or ``"site"``; a body tool's site part is the identity).

    Raises:
      ValueError: ``tool`` is no string, or names no body or site of the model.
    """
    if not isinstance(tool, str):
        raise ValueError(f"tool: expected a body or site name (str), got {type(tool).__name__}")
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, tool)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, tool)
    if bid >= 0:
        return "body", bid, sid, np.zeros(3), np.eye(3)
    if sid >= 0:
        site_pos = np.array(model.site_pos[sid], dtype=np.float64)
        return "site", int(model.site_bodyid[sid]), sid, site_pos, quat_to_mat(model.site_quat[sid])
    bodies = object_names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    sites = object_names(model, mujoco.mjtObj.mjOBJ_SITE, model.nsite)
    raise ValueError(
        f"tool: no body or site named {tool!r}; bodies: {', '.join(bodies) or '-'}; "
        f"sites: {', '.join(sites) or '-'}"
    )


class PathChain(NamedTuple):
    """The path root -> tool: its bodies (masses lumped) and joints."""

    bodies: Tuple[Body, ...]
    names: Tuple[str, ...]  # the joints', root first
    qadr: np.ndarray  # (dof,) int64: in qpos
    dofadr: np.ndarray  # (dof,) int64: in qvel
    qref: np.ndarray  # (dof,): qpos0
    joint_limits: Tuple[np.ndarray, np.ndarray]  # (lo, hi), +-inf for unlimited joints


def _lumped_masses(model, path):
    """``{path body: (mass, mass * com)}``: every body lumped onto its nearest ancestor-or-self
    on the path (rigid at ``qpos0``), the centre in that body's frame."""
    on_path = set(path)
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    lump_m = {p: 0.0 for p in path}
    lump_mc = {p: np.zeros(3) for p in path}
    for body in range(1, model.nbody):
        a = body
        while a != 0 and a not in on_path:
            a = int(model.body_parentid[a])
        if a == 0:
            continue
        m = float(model.body_mass[body])
        rel = data.xmat[a].reshape(3, 3).T @ (data.xipos[body] - data.xpos[a])
        lump_m[a] += m
        lump_mc[a] += m * rel
    return lump_m, lump_mc


def _body_joints(model, body, tool):
    """The joints of ``body``: ``[(Joint, name, qadr, dofadr, lo, hi)]``."""
    out = []
    for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
        jt = int(model.jnt_type[j])
        jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        if jt == mujoco.mjtJoint.mjJNT_HINGE:
            k = "hinge"
        elif jt == mujoco.mjtJoint.mjJNT_SLIDE:
            k = "slide"
        else:
            raise ValueError(
                f"tool: the path to {tool!r} crosses joint {jname!r} of type "
                f"{mujoco.mjtJoint(jt).name}; only hinge and slide joints are supported on the path"
            )
        q0 = float(model.qpos0[model.jnt_qposadr[j]])
        axis, pos = np.array(model.jnt_axis[j], np.float64), np.array(model.jnt_pos[j], np.float64)
        if model.jnt_limited[j]:
            lo, hi = float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1])
        else:
            lo, hi = -np.inf, np.inf
        qadr, dofadr = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
        out.append((Joint(k, axis, pos, q0), jname, qadr, dofadr, lo, hi))
    return out


def path_chain(model, tool_body: int, tool: str) -> PathChain:
    """The path from the model's root to ``tool_body``.

    Raises:
      ValueError: a joint on the path is neither a hinge nor a slide, or there is none.
    """
    path = []
    b = tool_body
    while b != 0:
        path.append(b)
        b = int(model.body_parentid[b])
    path = path[::-1]
    lump_m, lump_mc = _lumped_masses(model, path)
    bodies, joints = [], []
    for body in path:
        js = _body_joints(model, body, tool)
        joints += js
        m = lump_m[body]
        com = lump_mc[body] / m if m > 0 else np.zeros(3)
        pos, rot = np.array(model.body_pos[body], np.float64), quat_to_mat(model.body_quat[body])
        bodies.append(Body(pos, rot, tuple(j[0] for j in js), m, com))
    if not joints:
        raise ValueError(f"tool: {tool!r} is fixed to the world; no joints lie on its path")
    return PathChain(
        bodies=tuple(bodies),
        names=tuple(j[1] for j in joints),
        qadr=np.array([j[2] for j in joints], dtype=np.int64),
        dofadr=np.array([j[3] for j in joints], dtype=np.int64),
        qref=np.array([j[0].qpos0 for j in joints], dtype=np.float64),
        joint_limits=(np.array([j[4] for j in joints]), np.array([j[5] for j in joints])),
    )


def torque_limits_from(model, names, efforts, given):
    """``(lo, hi)`` torque limits of the path joints ``names``: ``given`` (checked), else the
    URDF efforts, the joints' actuator force ranges and their actuators' ranges."""
    n = len(names)
    if given is not None:
        try:
            glo, ghi = given
        except (TypeError, ValueError):
            raise ValueError("torque_limits: expected (lo, hi), each of shape (dof,)") from None
        try:
            glo = np.broadcast_to(np.asarray(glo, np.float64), (n,)).copy()
            ghi = np.broadcast_to(np.asarray(ghi, np.float64), (n,)).copy()
        except ValueError:
            raise ValueError(
                f"torque_limits: expected lo and hi broadcastable to ({n},), got shapes "
                f"{np.shape(given[0])} and {np.shape(given[1])}"
            ) from None
        nan = np.isnan(glo) | np.isnan(ghi)
        if nan.any():
            raise ValueError(
                "torque_limits: expected numbers (lo, hi) for every joint, got NaN for joints "
                f"{[names[i] for i in np.flatnonzero(nan)]}"
            )
        if np.any(glo > ghi):
            raise ValueError("torque_limits: lo > hi for some joint")
        return glo, ghi
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    for i, name in enumerate(names):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if name in efforts and efforts[name] > 0:
            lo[i], hi[i] = -efforts[name], efforts[name]
        if j >= 0 and model.jnt_actfrclimited[j]:
            lo[i] = max(lo[i], model.jnt_actfrcrange[j, 0])
            hi[i] = min(hi[i], model.jnt_actfrcrange[j, 1])
        # Actuators acting on this joint: force = gear * actuator force.
        alo = ahi = 0.0
        found = False
        for a in range(model.nu):
            if (
                model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT
                or model.actuator_trnid[a, 0] != j
            ):
                continue
            gear = float(model.actuator_gear[a, 0])
            rng = None
            if model.actuator_forcelimited[a]:
                rng = model.actuator_forcerange[a]
            elif (
                model.actuator_ctrllimited[a]
                and model.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
                and model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
            ):
                rng = model.actuator_ctrlrange[a] * model.actuator_gainprm[a, 0]
            if rng is None:
                continue
            t = sorted((gear * float(rng[0]), gear * float(rng[1])))
            alo += t[0]
            ahi += t[1]
            found = True
        if found:
            lo[i] = max(lo[i], alo)
            hi[i] = min(hi[i], ahi)
    return lo, hi
