"""Loading robot models: URDF and MJCF files through MuJoCo, names, poses, the joint and body
records of the chain."""

from __future__ import annotations

import dataclasses
import os
import xml.etree.ElementTree as ET
from typing import Tuple, Union

import mujoco
import numpy as np


def _one_line(msg: object) -> str:
    return " ".join(str(msg).split())


def _prepare_urdf(text: str, path: str) -> Tuple[str, dict]:
    """Strips meshes and visuals from a URDF and asks MuJoCo to keep fixed-joint links.

    Returns the new XML and ``{joint name: effort}`` read from the ``<limit>`` tags.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise ValueError(f"path: cannot parse URDF file {path!r}: {_one_line(e)}") from None
    if root.tag != "robot":
        raise ValueError(
            f"path: {path!r} is not a URDF file (root tag <{root.tag}>, expected <robot>)"
        )
    efforts = {}
    for joint in root.iter("joint"):
        lim = joint.find("limit")
        effort, name = (None if lim is None else lim.get("effort")), joint.get("name")
        if effort is not None and name:
            efforts[name] = float(effort)
    for link in root.iter("link"):
        for vis in link.findall("visual"):
            link.remove(vis)
        for col in link.findall("collision"):
            geom = col.find("geometry")
            if geom is None or geom.find("mesh") is not None:
                link.remove(col)
    # Kinematics needs no meshes: drop mesh assets; keep fixed-joint links as bodies.
    mj = root.find("mujoco")
    if mj is None:
        mj = ET.SubElement(root, "mujoco")
    comp = mj.find("compiler")
    if comp is None:
        comp = ET.SubElement(mj, "compiler")
    comp.set("fusestatic", "false")
    comp.set("discardvisual", "true")
    comp.set("strippath", "false")
    return ET.tostring(root, encoding="unicode"), efforts


def load_model(path: Union[str, os.PathLike]) -> Tuple[mujoco.MjModel, dict]:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"path: robot file {path!r} does not exist")
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"path: {path!r} is not a text (URDF or MJCF) file") from None
    stripped = text.lstrip()
    try:
        first = ET.fromstring(text) if stripped else None
    except ET.ParseError as e:
        raise ValueError(f"path: cannot parse robot file {path!r}: {_one_line(e)}") from None
    if first is None:
        raise ValueError(f"path: robot file {path!r} is empty")
    efforts: dict = {}
    try:
        if first.tag == "robot":
            xml, efforts = _prepare_urdf(text, path)
            model = mujoco.MjModel.from_xml_string(xml)
        elif first.tag == "mujoco":
            model = mujoco.MjModel.from_xml_path(path)
        else:
            raise ValueError(
                f"path: {path!r} is neither URDF nor MJCF (root tag <{first.tag}>, expected <robot>"
                " or <mujoco>)"
            )
    except ValueError as e:
        msg = _one_line(e)
        if msg.startswith("path:"):
            raise ValueError(msg) from None
        raise ValueError(f"path: MuJoCo cannot load {path!r}: {msg}") from None
    return model, efforts


def object_names(model: mujoco.MjModel, objtype, count: int) -> list:
    out = []
    for i in range(count):
        n = mujoco.mj_id2name(model, objtype, i)
        if n:
            out.append(n)
    return out


def as_pose(pose, what: str) -> Tuple[np.ndarray, np.ndarray]:
    if pose is None:
        return np.zeros(3), np.eye(3)
    try:
        pos, rot = pose
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected a pose (pos (3,), rot (3, 3))") from None
    pos = np.asarray(pos, dtype=np.float64)
    rot = np.asarray(rot, dtype=np.float64)
    if pos.shape != (3,):
        raise ValueError(f"{what}: expected pos of shape (3,), got {pos.shape}")
    if rot.shape != (3, 3):
        raise ValueError(f"{what}: expected rot of shape (3, 3), got {rot.shape}")
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ValueError(f"{what}: rot is not a rotation matrix")
    return pos, rot


@dataclasses.dataclass(frozen=True)
class Joint:
    kind: str  # "hinge" or "slide"
    axis: np.ndarray  # (3,) in the body frame
    pos: np.ndarray  # (3,) anchor in the body frame
    qpos0: float


@dataclasses.dataclass(frozen=True)
class Body:
    pos: np.ndarray  # (3,) in the parent frame
    rot: np.ndarray  # (3, 3) in the parent frame
    joints: Tuple[Joint, ...]
    mass: float  # this body plus every body rigidly hanging from it (frozen off-path joints)
    com: np.ndarray  # (3,) centre of that mass, body frame
