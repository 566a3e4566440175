"""The arms of a scene file: its ``[[robot]]`` tables (model file, tool, base, torque limits,
gripped face) and grip limits, read through the scene file's table reader (``load_scene``)."""

from __future__ import annotations

import os

import numpy as np


def read_grip(r, Grip):
    """A ``[grip]`` table (``force_max``, ``torque_max``) as a ``Grip``."""
    g = Grip(
        force_max=r.vector("force_max", 3, nonneg=True),
        torque_max=r.vector("torque_max", 3, nonneg=True),
    )
    r.finish()
    return g


def read_robots(top, folder: str, face_names: list, grip_default, gvec):
    """``(arms, grips, arm_faces, base_poses, model_gravity)`` from the ``[[robot]]`` tables of
    the reader ``top``: per arm its ``Robot``, its grip limits (its own ``[grip]`` table, else
    ``grip_default``), the index of its face among ``face_names`` and its base pose (``None``
    without a ``base`` table); ``model_gravity`` is the first model's gravity (the models'
    gravity is set to ``gvec`` when given). Robot files are relative to ``folder``."""
    from jaxstab.problems.scene_parts import Grip

    models: dict = {}
    arms, grips, arm_faces, bases = [], [], [], []
    robot_gravity = None
    for rr in top.tables("robot", required=True):
        file = rr.string("file")
        full = file if os.path.isabs(file) else os.path.join(folder, file)
        tool = rr.string("tool")
        bases.append(_optional_pose(rr, "base"))
        tool_offset = _optional_pose(rr, "tool_offset")
        torque_limits = _torque_limits(rr)
        arm_faces.append(_face_index(rr, face_names))
        g_over = rr.sub("grip")
        grips.append(read_grip(g_over, Grip) if g_over is not None else grip_default)
        if grips[-1] is None:
            rr.fail("grip", "no grip limits: give a top-level [grip] table or one for this robot")
        rr.finish()
        model, efforts = _model(models, full, gvec, rr)
        if robot_gravity is None:
            robot_gravity = np.array(model.opt.gravity, np.float64)
        arms.append(_robot(model, efforts, tool, tool_offset, torque_limits, rr, file))
    return arms, grips, arm_faces, bases, robot_gravity


def _optional_pose(rr, name: str):
    """The pose ``(pos, rot)`` of the table ``name`` of a robot, ``None`` without one."""
    t = rr.sub(name)
    if t is None:
        return None
    pose = t.pose()
    t.finish()
    return pose


def _torque_limits(rr):
    """``(-t, t)`` from a robot's ``torque_max`` (a number or one per joint), or ``None``."""
    tmax = rr.raw("torque_max", None)
    if tmax is None:
        return None
    if isinstance(tmax, list):
        t = rr.vector("torque_max", len(tmax), nonneg=True)
    else:
        t = np.asarray(rr.number("torque_max", nonneg=True))
    return (-t, t)


def _face_index(rr, face_names: list) -> int:
    """The index of the face a robot grips, from its ``face`` (a name of ``face_names``)."""
    fname = rr.string("face")
    if fname not in face_names:
        rr.fail(
            "face",
            f"no face named {fname!r} in object.face (names: "
            f"{', '.join(repr(n) for n in face_names)})",
        )
    return face_names.index(fname)


def _model(cache: dict, full: str, gvec, rr):
    """The MuJoCo model of a robot file (one per file: arms in one file share it)."""
    from jaxstab.kinematics.loading import load_model

    key = os.path.realpath(full)
    if key in cache:
        return cache[key]
    if not os.path.isfile(full):
        rr.fail("file", f"robot file not found: {full}")
    try:
        model, efforts = load_model(full)
    except (ValueError, OSError) as e:
        msg = " ".join(str(e).split())
        rr.fail("file", msg[len("path: ") :] if msg.startswith("path: ") else msg)
    if gvec is not None:
        model.opt.gravity[:] = gvec
    cache[key] = (model, efforts)
    return cache[key]


def _robot(model, efforts, tool, tool_offset, torque_limits, rr, file: str):
    from jaxstab.kinematics.robot import Robot

    def build(limits):
        try:
            return Robot._build(model, tool, tool_offset, limits, "jax", efforts)
        except ValueError as e:
            msg = " ".join(str(e).split())
            if msg.startswith("tool:"):
                rr.fail("tool", f"no body or site named {tool!r} in {file}" + _names_hint(msg))
            if msg.startswith("torque_limits"):
                rr.fail("torque_max", msg.partition(": ")[2])
            rr.fail("file", msg)

    robot = build(None)  # the arm's joints (path base -> tool), before its torque limits
    if torque_limits is not None:
        n = int(np.size(torque_limits[1]))
        if np.ndim(torque_limits[1]) and n != robot.dof:
            rr.fail(
                "torque_max",
                f"torque_max needs {robot.dof} numbers for this arm, one per "
                f"joint from the base to '{tool}' "
                f"({', '.join(robot.joint_names)}), or one number for all; "
                f"got {n}",
            )
        robot = build(torque_limits)
    lo, hi = robot._tlim
    missing = [
        n for n, a, b in zip(robot.joint_names, lo, hi) if not (np.isfinite(a) and np.isfinite(b))
    ]
    if missing:
        rr.fail(
            "torque_max",
            f"the robot file gives no torque limits for joints "
            f"{', '.join(missing)}; set torque_max",
        )
    return robot


def _names_hint(msg: str) -> str:
    # "tool: no body or site named 'x'; bodies: a, b; sites: c" -> " (bodies: ...; sites: ...)"
    parts = msg.split("; ", 1)
    if len(parts) == 2:
        hint = parts[1]
        return f" ({hint if len(hint) < 400 else hint[:397] + '...'})"
    return ""
