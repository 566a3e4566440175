"""The collision check's value types (:class:`EnvironmentGeom`, :class:`CollisionResult`), apart
from the check itself (:mod:`jaxstab.problems.collision`), so that the check of placed objects
(:mod:`jaxstab.problems.environment_collision`) and the check share them without importing
each other."""

from __future__ import annotations

import dataclasses
from typing import Optional

import mujoco
import numpy as np

from jaxstab.values import ValueEquality

_G = mujoco.mjtGeom
KINDS = {
    "box": _G.mjGEOM_BOX,
    "sphere": _G.mjGEOM_SPHERE,
    "capsule": _G.mjGEOM_CAPSULE,
    "cylinder": _G.mjGEOM_CYLINDER,
    "plane": _G.mjGEOM_PLANE,
}


@dataclasses.dataclass(frozen=True, eq=False)
class EnvironmentGeom(ValueEquality):
    """A fixed piece of environment for the collision check (world frame).

    Attributes:
      kind: ``"box"``, ``"sphere"``, ``"capsule"``, ``"cylinder"`` or ``"plane"``.
      size: Shape ``(3,)``: MuJoCo's ``size`` of that geom type (a box's half extents; a
        sphere's radius first; a capsule's or cylinder's radius and half length; a plane's
        is ignored: planes are infinite half-spaces below their z axis).
      pos: Shape ``(3,)``: centre (a plane: a point on it).
      rot: Shape ``(3, 3)``: orientation (a plane's normal is its z axis).
      name: Optional label.
    """

    kind: str
    size: np.ndarray
    pos: np.ndarray
    rot: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    name: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind: expected one of {sorted(KINDS)}, got {self.kind!r}")
        for field, shape in (("size", (3,)), ("pos", (3,)), ("rot", (3, 3))):
            a = np.array(getattr(self, field), np.float64)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"{field}: expected finite values of shape {shape}, got {a!r}")
            a.setflags(write=False)
            object.__setattr__(self, field, a)
        r = self.rot
        if not (np.allclose(r.T @ r, np.eye(3), atol=1e-6) and np.linalg.det(r) > 0):
            raise ValueError(f"rot: expected a rotation matrix, got {r.tolist()}")
        if self.kind != "plane" and np.any(self.size[: {"box": 3}.get(self.kind, 1)] <= 0):
            raise ValueError(f"size: expected positive sizes for a {self.kind}, got {self.size}")


@dataclasses.dataclass(frozen=True, eq=False)
class CollisionResult:
    """What :func:`check_collisions` found, per candidate (numpy, ``n`` candidates).

    Attributes:
      collides: Shape ``(n,)``, bool: any of the four below.
      object: Shape ``(n,)``, bool: an arm (its hand aside) inside the held object.
      arms: Shape ``(n,)``, bool: two arms touch.
      base_plane: Shape ``(n,)``, bool: a piece below the base plane.
      environment: Shape ``(n,)``, bool: a piece in the environment geometry.
      depth: Shape ``(n,)``: the deepest penetration found (m; ``0`` where clear, a negative
        value ``-d`` where the closest reported pair is ``d`` apart within ``clearance``).
      placement: Shape ``(n,)``, bool, or ``None`` (a scene without an environment): the
        object's placement intersects a support or fixture (part of ``collides``).
    """

    collides: np.ndarray
    object: np.ndarray
    arms: np.ndarray
    base_plane: np.ndarray
    environment: np.ndarray
    depth: np.ndarray
    placement: Optional[np.ndarray] = None

    @property
    def n(self) -> int:
        return int(self.collides.shape[0])

    @property
    def fraction(self) -> float:
        """The fraction of candidates that collide (NaN without candidates)."""
        return float(np.mean(self.collides)) if self.n else float("nan")

    def summary(self) -> str:
        """One line: how many collide, and with what."""
        parts = [
            f"{int(np.sum(getattr(self, k)))} {label}"
            for k, label in (
                ("base_plane", "below the base plane"),
                ("object", "through the object"),
                ("arms", "arm against arm"),
                ("environment", "in the environment"),
                ("placement", "object placed into a support"),
            )
            if getattr(self, k) is not None and np.any(getattr(self, k))
        ]
        return f"{int(np.sum(self.collides))} of {self.n} candidates collide" + (
            f" ({', '.join(parts)})" if parts else ""
        )
