"""A :class:`~jaxstab.Robot` as a pytree: which of its arrays are leaves, and its static
:class:`RobotStructure` (the rest), hashable by a fingerprint computed on first use."""

from __future__ import annotations

from typing import Optional

import mujoco
import numpy as np

from jaxstab.values import fingerprint

# The robot's arrays that are pytree leaves (the rest is its static structure); the base only
# once the robot is moved (``_base_static`` false).
LEAVES = ("_base_pos", "_base_rot", "_jlim", "_tlim")
# Not part of the static structure: the leaves, caches and the digests.
_NOT_STATIC = LEAVES + ("_digest", "_static", "_mjx_cache")


class RobotStructure:
    """The static part of a :class:`~jaxstab.Robot` as a pytree: the MuJoCo model, the path's
    bodies and joints (placements, axes, lumped masses), the tool frame, the gravity vector,
    the backend and flags. Equal (and hashed) by a fingerprint of these, computed on first
    use and kept, so every robot with the same structure shares the compiled programs that
    take robots as arguments."""

    def __init__(self, fields: dict, leaves: tuple, mjx_cache: dict):
        self.fields = fields
        self.leaves = leaves
        self.mjx_cache = mjx_cache  # (the MJX model of the structure: mjx_backend)
        self._digest: Optional[bytes] = None

    def digest(self) -> bytes:
        if self._digest is None:
            m = self.fields["_model"]
            buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
            mujoco.mj_saveModel(m, None, buf)
            rest = {k: v for k, v in self.fields.items() if k != "_model"}
            self._digest = fingerprint("RobotStructure", buf.tobytes(), rest, self.leaves)
        return self._digest

    def __eq__(self, other) -> bool:
        if self is other:
            return True
        return isinstance(other, RobotStructure) and self.digest() == other.digest()

    def __hash__(self) -> int:
        return hash(self.digest())

    def __repr__(self) -> str:  # (part of the program cache's key: jaxstab.program_cache)
        return f"RobotStructure({self.digest().hex()})"


def structure_of(robot) -> RobotStructure:
    """The robot's :class:`RobotStructure`, made on first use and kept on the robot."""
    st = robot.__dict__.get("_static")
    if st is None:
        leaves = LEAVES[2:] if robot.__dict__.get("_base_static") else LEAVES
        fields = {k: v for k, v in robot.__dict__.items() if k not in _NOT_STATIC}
        st = RobotStructure(fields, leaves, robot.__dict__.setdefault("_mjx_cache", {}))
        object.__setattr__(robot, "_static", st)
    return st


def robot_flatten(robot):
    st = structure_of(robot)
    return tuple(robot.__dict__[k] for k in st.leaves), st


def robot_unflatten(cls, st: RobotStructure, children):
    """A robot of class ``cls`` from its structure and leaves: no validation and no copies
    (the children may be tracers, or JAX's placeholders)."""
    robot = object.__new__(cls)
    robot.__dict__.update(st.fields)
    if "_base_pos" not in st.leaves:
        robot.__dict__.update(_base_pos=np.zeros(3), _base_rot=np.eye(3))
    robot.__dict__.update(zip(st.leaves, children))
    robot.__dict__.update(_static=st, _mjx_cache=st.mjx_cache)
    return robot
