"""A :class:`~jaxstab.Robot` from a ``pytorch_kinematics`` chain
(:meth:`jaxstab.Robot.from_pytorch_kinematics`).

A pytorch-kinematics frame ``f`` with parent ``p`` sits at

    T_f(q) = T_p(q) @ L_f @ O_f @ M_f(q_f)

with ``L_f`` its link offset, ``O_f`` its joint offset (both constant 4x4 transforms) and
``M_f`` the joint's motion: a rotation by ``q_f`` about the joint axis (revolute), a
translation by ``q_f`` along it (prismatic) or the identity (fixed), the axis in the frame's
own coordinates. The chain is written out as an MJCF model with one body per frame, placed at
``L_f @ O_f`` in its parent, with a hinge or slide joint through the body's origin along the
axis; MuJoCo compiles it and :meth:`~jaxstab.Robot.from_mujoco`'s builder takes it from there.
That is pytorch-kinematics' own convention whatever file the chain came from (its MJCF reader
puts a joint's ``pos`` into ``O_f``), so the robot's tool pose and Jacobian are those of
``chain.forward_kinematics`` and ``chain.jacobian``.

The chain's tensors are read once, in float64, on the host; torch itself is not imported.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from typing import Any, Mapping, Optional

import mujoco
import numpy as np

# MuJoCo refuses moving bodies without mass: the model is compiled with these lower bounds,
# then every body's mass is set to the one given (zero where none is): the robot's gravity
# torques use the model's masses, so they are exactly those given.
_BOUND_MASS = 1e-9
_BOUND_INERTIA = 1e-12


def _matrix(transform) -> np.ndarray:
    """A pytorch-kinematics ``Transform3d`` (or ``None``) as a float64 ``(4, 4)`` array."""
    if transform is None:
        return np.eye(4)
    m = transform.get_matrix()
    m = np.asarray(m.detach().cpu().double().numpy() if hasattr(m, "detach") else m, np.float64)
    return m.reshape(-1, 4, 4)[0]


def _numbers(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, np.float64).reshape(-1)


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.ravel(v))


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, np.float64).reshape(9))
    return q


def _root_frame(chain):
    serial = getattr(chain, "_serial_frames", None)
    if serial:
        return serial[0]
    root = getattr(chain, "_root", None)
    if root is None:
        raise ValueError(
            f"chain: expected a pytorch_kinematics Chain or SerialChain, got {type(chain).__name__}"
        )
    return root


def _parse_masses(masses, frame_names) -> dict:
    out: dict = {}
    if masses is None:
        return out
    if not isinstance(masses, Mapping):
        raise ValueError(
            "masses: expected a mapping {frame name: mass} or {frame name: (mass, com (3,))}, "
            f"got {type(masses).__name__}"
        )
    for name, value in masses.items():
        if name not in frame_names:
            raise ValueError(
                f"masses: no frame named {name!r} in the chain; frames: {', '.join(frame_names)}"
            )
        if isinstance(value, (tuple, list)) and len(value) == 2:
            m, com = float(value[0]), _numbers(value[1])
        else:
            m, com = float(value), np.zeros(3)
        if not (math.isfinite(m) and m >= 0) or com.shape != (3,) or not np.all(np.isfinite(com)):
            raise ValueError(
                f"masses[{name!r}]: expected a finite mass >= 0 (kg) and a centre of mass of "
                f"shape (3,) in the frame, got {value!r}"
            )
        out[name] = (m, com)
    return out


def chain_model(chain, masses=None):
    """The MJCF model of a pytorch-kinematics chain (module docstring).

    Returns:
      ``(model, efforts, has_masses)``: the compiled ``mujoco.MjModel`` (its bodies' masses
      those of ``masses``, zero elsewhere), ``{joint name: effort}`` from the chain's effort
      limits, and whether ``masses`` was given.
    """
    root = _root_frame(chain)
    frames = []

    def walk(frame):
        frames.append(frame)
        for child in getattr(frame, "children", ()):
            walk(child)

    walk(root)
    names = [str(f.name).strip() for f in frames]
    if len(set(names)) != len(names):
        raise ValueError("chain: frame names must be unique")
    given = _parse_masses(masses, names)
    efforts: dict = {}
    top = ET.Element("mujoco", model="pytorch_kinematics_chain")
    compiler = {"angle": "radian", "boundmass": repr(_BOUND_MASS)}
    compiler["boundinertia"] = repr(_BOUND_INERTIA)
    ET.SubElement(top, "compiler", compiler)
    world = ET.SubElement(top, "worldbody")

    def placement(frame) -> np.ndarray:
        return _matrix(getattr(frame.link, "offset", None)) @ _matrix(
            getattr(frame.joint, "offset", None)
        )

    def emit(frame, parent_el, before: np.ndarray):
        name = str(frame.name).strip()
        joint = frame.joint
        place = before @ placement(frame)
        el = ET.SubElement(
            parent_el, "body", name=name, pos=_fmt(place[:3, 3]), quat=_fmt(_quat(place[:3, :3]))
        )
        kind = getattr(joint, "joint_type", "fixed")
        if kind in ("revolute", "prismatic"):
            jname = str(joint.name)
            attrs = {
                "name": jname,
                "type": "hinge" if kind == "revolute" else "slide",
                "pos": "0 0 0",
                "axis": _fmt(_numbers(joint.axis)),
            }
            lim = getattr(joint, "limits", None)
            if lim is not None:
                lo, hi = float(_numbers(lim[0])[0]), float(_numbers(lim[1])[0])
                # (0, 0) is MuJoCo's "unlimited", and what pytorch-kinematics reads from an
                # MJCF joint without a range
                if math.isfinite(lo) and math.isfinite(hi) and lo < hi:
                    attrs.update(limited="true", range=f"{lo!r} {hi!r}")
            eff = getattr(joint, "effort_limits", None)
            if eff is not None:
                e = float(np.max(np.abs(np.concatenate([_numbers(eff[0]), _numbers(eff[1])]))))
                if math.isfinite(e) and e > 0:
                    efforts[jname] = e
            ET.SubElement(el, "joint", attrs)
        elif kind != "fixed":
            raise ValueError(f"chain: frame {name!r} has a joint of unsupported type {kind!r}")
        for child in getattr(frame, "children", ()):
            emit(child, el, np.eye(4))

    # The root frame is the world (its name may be MuJoCo's "world"): its children hang from
    # the worldbody, placed by the root's own placement.
    if getattr(root.joint, "joint_type", "fixed") != "fixed":
        raise ValueError(f"chain: the root frame {names[0]!r} has a moving joint")
    for child in getattr(root, "children", ()):
        emit(child, world, placement(root))
    model = mujoco.MjModel.from_xml_string(ET.tostring(top, encoding="unicode"))
    for b in range(1, model.nbody):
        bname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)
        m, com = given.get(bname, (0.0, np.zeros(3)))
        model.body_mass[b] = m
        model.body_ipos[b] = com
    return model, efforts, bool(given)


def robot_from_chain(
    cls,
    chain,
    tool: Optional[str],
    tool_offset: Any,
    torque_limits: Any,
    masses: Any,
    backend: str,
):
    """:meth:`jaxstab.Robot.from_pytorch_kinematics` (its docstring)."""
    model, efforts, has_masses = chain_model(chain, masses)
    if tool is None:
        serial = getattr(chain, "_serial_frames", None)
        if not serial:
            raise ValueError(
                "tool: expected the name of a frame of the chain (a Chain has no end frame; a "
                "SerialChain's is the default)"
            )
        tool = str(serial[-1].name).strip()
    robot = cls._build(model, tool, tool_offset, torque_limits, backend, efforts)
    object.__setattr__(robot, "_has_masses", has_masses)
    return robot
