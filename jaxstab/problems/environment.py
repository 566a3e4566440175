"""The environment of a scene: supports and fixtures, the object's placement on them, the
gripper pads, and the contacts that follow from the geometry.

A scene with an environment (:class:`~jaxstab.EnvironmentScene`) holds a box-shaped object
(``Environment.object_size``, centred on the object frame's origin, along its axes). A
candidate places the object on a support (its ``-z`` face on the support's top surface) at
``(x, y, yaw)`` of the support's frame, within the ranges of :class:`Placement`; with a
``fixture`` the object is then slid along the fixture's inward face normal until it touches
the fixture's face. The contacts of a placement come from the geometry (:func:`contact_regions`):
every face of the object's box that lies on a face of a support or fixture (coplanar within
``TOUCH_TOL``, normals opposite) and overlaps it with a positive area is a contact region, the
convex polygon of the overlap; its vertices are the contact points (the friction cones at the
vertices of a convex polygon cover every pressure distribution over it, see
:func:`jaxstab.contact_patch`), with the support's friction and, where it has one, its
``max_normal_force`` shared evenly among the vertices (conservative: any distribution with
that split is one the region can carry).

Frames: a support's ``pos`` and ``rot`` are its centre and axes in the world frame; a box has
``half_size`` along its axes and its *top surface* is its local ``+z`` face; a plane is the
surface through ``pos`` with normal ``rot[:, 2]`` (unbounded).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import numpy as np

from jaxstab.problems.scene_parts import arr, read_only, rotation_matrix
from jaxstab.values import ValueEquality

SHAPES = ("box", "plane")
#: Distance (m) within which a face lies on a surface, and below which an object vertex inside
#: a support counts as touching rather than intersecting.
TOUCH_TOL = 1e-6
#: Smallest contact-region area (m^2); a smaller overlap is no contact.
MIN_AREA = 1e-10


def _friction(name: str, value) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name}: expected a finite friction coefficient >= 0, got {value!r}")
    return v


@dataclasses.dataclass(frozen=True, eq=False)
class Support(ValueEquality):
    """A rigid body of the environment: a support (the table) or a fixture (a stop).

    Immutable; equal supports compare and hash equal.

    Attributes:
      shape: ``"box"`` or ``"plane"``.
      pos: Shape ``(3,)``. World position: the box's centre, or a point of the plane (m).
      rot: Shape ``(3, 3)``. World rotation; a plane's normal is ``rot[:, 2]``.
      half_size: Shape ``(3,)``. A box's half extents along its axes (m), each ``> 0``
        (ignored for a plane).
      friction: Coulomb friction coefficient against the object, ``>= 0``.
      max_normal_force: Optional largest normal force (N) one contact region on it carries,
        ``> 0``; ``None``: unbounded.
      name: Label (a scene's supports and fixtures have distinct names).
    """

    shape: str
    pos: np.ndarray
    rot: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    half_size: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    friction: float = 0.5
    max_normal_force: Optional[float] = None
    name: str = ""

    def __post_init__(self):
        who = f"support {self.name!r}" if self.name else "support"
        if self.shape not in SHAPES:
            raise ValueError(f"{who}: shape: expected one of {SHAPES}, got {self.shape!r}")
        object.__setattr__(self, "pos", arr(f"{who}: pos", self.pos, (3,)))
        object.__setattr__(self, "rot", rotation_matrix(f"{who}: rot", self.rot))
        hs = arr(f"{who}: half_size", self.half_size, (3,))
        if self.shape == "box" and not np.all(hs > 0):
            raise ValueError(f"{who}: half_size: expected 3 values > 0, got {hs.tolist()}")
        object.__setattr__(self, "half_size", hs)
        object.__setattr__(self, "friction", _friction(f"{who}: friction", self.friction))
        if self.max_normal_force is not None:
            f = float(self.max_normal_force)
            if not (math.isfinite(f) and f > 0):
                raise ValueError(
                    f"{who}: max_normal_force: expected a finite value > 0 or None, got "
                    f"{self.max_normal_force!r}"
                )
            object.__setattr__(self, "max_normal_force", f)

    @property
    def normal(self) -> np.ndarray:
        """The top surface's outward normal ``rot[:, 2]`` (world)."""
        return self.rot[:, 2]

    def top_point(self) -> np.ndarray:
        """The centre of the top surface (world)."""
        return self.pos + (self.half_size[2] if self.shape == "box" else 0.0) * self.normal

    def faces(self):
        """The surfaces an object can touch: ``(centre, normal, u, v, half_u, half_v)`` each
        (world; ``inf`` half-sizes for a plane)."""
        R = self.rot
        if self.shape == "plane":
            return [(self.pos, R[:, 2], R[:, 0], R[:, 1], math.inf, math.inf)]
        return _box_faces(self.pos, R, self.half_size)


def _box_faces(pos, R, h):
    """The 6 faces of a box: ``(centre, outward normal, u, v, half_u, half_v)``."""
    out = []
    for ax in range(3):
        a1, a2 = (ax + 1) % 3, (ax + 2) % 3
        for sgn in (1.0, -1.0):
            n = sgn * R[:, ax]
            out.append((pos + h[ax] * n, n, R[:, a1], R[:, a2], h[a1], h[a2]))
    return out


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True, eq=False)
class Placement(ValueEquality):
    """Where candidates put the object: on ``support``, at ``(x, y, yaw)`` of its frame.

    Immutable. Each candidate draws ``x``, ``y`` and ``yaw`` uniformly in the ranges (a range
    ``(a, a)`` fixes the value). With ``fixture``, the object is then slid along the
    fixture's face that faces it until it touches: the coordinate along that direction is
    set by the contact, and the object's faces must be parallel to the fixture's (``yaw``
    ranges that turn them are refused when a placement is computed).

    Attributes:
      support: Name of the support the object rests on.
      x_range, y_range: ``(lo, hi)`` of the object's centre in the support's frame (m).
      yaw_range: ``(lo, hi)`` of the object's rotation about the support's normal (rad).
      fixture: Optional name of the fixture the object is pushed against.
    """

    support: str
    x_range: tuple = (0.0, 0.0)
    y_range: tuple = (0.0, 0.0)
    yaw_range: tuple = (0.0, 0.0)
    fixture: Optional[str] = None

    def __post_init__(self):
        for name in ("x_range", "y_range", "yaw_range"):
            r = arr(f"placement: {name}", getattr(self, name), (2,))
            if r[0] > r[1]:
                raise ValueError(f"placement: {name}: expected lo <= hi, got {r.tolist()}")
            object.__setattr__(self, name, (float(r[0]), float(r[1])))


@dataclasses.dataclass(frozen=True, eq=False)
class Pads(ValueEquality):
    """The gripper pads as robot contacts (the ``"contacts"`` model).

    Each grip presses a square pad of half-side ``half_size`` centred on the grip point, in
    the grip frame's x-y plane, along the grip's ``z`` (into the face): 4 contact points, the
    pad's friction, and ``max_normal_force`` shared evenly among them.

    Attributes:
      friction: Pad friction coefficient, ``>= 0``.
      max_normal_force: Largest normal force of one pad (N), ``> 0``.
      half_size: Half side of the pad (m), ``> 0``.
    """

    friction: float = 0.8
    max_normal_force: float = 70.0
    half_size: float = 0.01

    def __post_init__(self):
        object.__setattr__(self, "friction", _friction("pads: friction", self.friction))
        for name in ("max_normal_force", "half_size"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"pads: {name}: expected a finite value > 0, got {v!r}")
            object.__setattr__(self, name, v)


@dataclasses.dataclass(frozen=True, eq=False)
class Environment(ValueEquality):
    """Supports, fixtures, the object's box, its placement and the gripper pads.

    Immutable; equal environments compare and hash equal.

    Attributes:
      supports: :class:`Support` entries the object may rest on (a table).
      fixtures: :class:`Support` entries the object may bear against (a stop, a vise jaw).
      object_size: Shape ``(3,)``. Full extents of the object's box along its axes (m),
        centred on the object frame's origin, each ``> 0``.
      placement: The :class:`Placement` of candidates.
      pads: The :class:`Pads` of the grips (the ``"contacts"`` model).
    """

    supports: tuple
    object_size: np.ndarray
    placement: Placement
    fixtures: tuple = ()
    pads: Pads = dataclasses.field(default_factory=Pads)

    def __post_init__(self):
        for group in ("supports", "fixtures"):
            items = tuple(getattr(self, group))
            for i, s in enumerate(items):
                if not isinstance(s, Support):
                    raise ValueError(f"{group}[{i}]: expected a Support, got {type(s).__name__}")
            object.__setattr__(self, group, items)
        if not self.supports:
            raise ValueError("supports: expected at least one Support")
        names = [s.name for s in self.supports + self.fixtures]
        for i, nm in enumerate(names):
            if nm in names[:i]:
                raise ValueError(f"support {nm!r}: duplicate name among supports and fixtures")
        size = arr("object_size", self.object_size, (3,))
        if not np.all(size > 0):
            raise ValueError(f"object_size: expected 3 values > 0, got {size.tolist()}")
        object.__setattr__(self, "object_size", size)
        if not isinstance(self.placement, Placement):
            raise ValueError(
                f"placement: expected a Placement, got {type(self.placement).__name__}"
            )
        if not isinstance(self.pads, Pads):
            raise ValueError(f"pads: expected Pads, got {type(self.pads).__name__}")
        p = self.placement
        sup = [s for s in self.supports if s.name == p.support]
        if not sup:
            raise ValueError(
                f"placement: support: no support named {p.support!r} (names: "
                f"{[s.name for s in self.supports]})"
            )
        if p.fixture is not None and not any(f.name == p.fixture for f in self.fixtures):
            raise ValueError(
                f"placement: fixture: no fixture named {p.fixture!r} (names: "
                f"{[f.name for f in self.fixtures]})"
            )

    @property
    def bodies(self) -> tuple:
        """Supports then fixtures."""
        return self.supports + self.fixtures

    def body(self, name: str) -> Support:
        """The support or fixture named ``name``."""
        for s in self.bodies:
            if s.name == name:
                return s
        raise ValueError(f"name: no support or fixture named {name!r}")

    # ------------------------------------------------------------------ placement

    def sample_placement_params(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform ``(x, y, yaw)`` draws ``(n, 3)`` within the placement's ranges."""
        p = self.placement
        lo = np.array([p.x_range[0], p.y_range[0], p.yaw_range[0]])
        hi = np.array([p.x_range[1], p.y_range[1], p.yaw_range[1]])
        return lo + rng.random((n, 3)) * (hi - lo)

    def placement_poses(self, params) -> tuple[np.ndarray, np.ndarray]:
        """Object poses ``(pos (n, 3), rot (n, 3, 3))`` (world) of placement parameters.

        The object's ``-z`` face rests on the support's top surface, its centre above
        ``(x, y)`` of the support's frame, turned by ``yaw`` about the support's normal; with
        a fixture, then slid along the fixture face's inward normal until it touches.

        Raises:
          ValueError: with a fixture, a ``yaw`` that leaves no object face parallel to the
            fixture's facing face, or a fixture with no face towards the object.
        """
        params = np.asarray(params, np.float64).reshape(-1, 3)
        p = self.placement
        sup = self.body(p.support)
        half = self.object_size / 2
        R = np.einsum("ij,njk->nik", sup.rot, np.stack([_rz(y) for y in params[:, 2]]))
        base = sup.top_point() + params[:, :1] * sup.rot[:, 0] + params[:, 1:2] * sup.rot[:, 1]
        pos = base + half[2] * sup.normal
        if p.fixture is None:
            return pos, R
        fx = self.body(p.fixture)
        for i in range(pos.shape[0]):
            pos[i] = _slide_to(fx, pos[i], R[i], half, sup.normal)
        return pos, R

    def placement_report(self, nominal=None) -> tuple[list, list]:
        """``(facts, warnings)`` (lines) of the placement: the bodies, the contacts at the
        middle of the placement ranges, and every corner of the ranges (and the ``nominal``
        pose ``(pos, rot)``, the scene's object pose) that intersects a body or floats."""
        facts = [
            f"environment: {len(self.supports)} supports, {len(self.fixtures)} fixtures ("
            + ", ".join(
                f"{s.name!r} {s.shape}, friction {s.friction:g}"
                + ("" if s.max_normal_force is None else f", at most {s.max_normal_force:g} N")
                for s in self.bodies
            )
            + ")"
        ]
        warns: list = []
        p = self.placement
        mid = [[sum(p.x_range) / 2, sum(p.y_range) / 2, sum(p.yaw_range) / 2]]
        corners = [[x, y, a] for x in p.x_range for y in p.y_range for a in p.yaw_range]
        try:
            (pos,), (rot,) = self.placement_poses(mid)
            regs = contact_regions(self, pos, rot)
            facts.append(
                f"placement on {p.support!r}"
                + (f" against {p.fixture!r}" if p.fixture else "")
                + ": at the middle of its ranges the object touches "
                + (
                    ", ".join(f"{r['body']!r} ({len(r['points'])} points)" for r in regs)
                    or "nothing"
                )
            )
            poses = list(zip(*self.placement_poses(corners)))
        except ValueError as e:
            return facts, warns + [f"placement: {e}"]
        for (x, y, a), (pos, rot) in zip(corners, poses):
            ok, why = self.check_pose(pos, rot)
            if not ok:
                warns.append(
                    f"placement (x, y, yaw) = ({x:g}, {y:g}, {math.degrees(a):g} deg): the "
                    f"object {why}"
                )
        if nominal is not None:
            ok, why = self.check_pose(*nominal)
            if not ok:
                warns.append(f"object pose (nominal): the object {why}")
        return facts, warns

    def check_pose(self, pos, rot) -> tuple[bool, str]:
        """``(ok, problem)``: whether the object at ``(pos, rot)`` intersects no support or
        fixture (deeper than ``TOUCH_TOL``) and touches at least one (else it floats)."""
        corners = _box_corners(pos, rot, self.object_size / 2)
        for s in self.bodies:
            depth = _penetration(s, corners, pos, rot, self.object_size / 2)
            if depth > TOUCH_TOL:
                return False, f"intersects {s.name!r} by {depth:.3g} m"
        if not contact_regions(self, pos, rot):
            return False, "floats: touches no support or fixture"
        return True, ""


def _box_corners(pos, R, h) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return pos + (signs * h) @ R.T


def _penetration(s: Support, corners, pos, R, h) -> float:
    """How deep (m) the object's box and ``s`` overlap along the separating-axis test's
    smallest axis (0 when separated or touching); a plane: the deepest corner below it."""
    if s.shape == "plane":
        return float(max(0.0, -np.min((corners - s.pos) @ s.normal)))
    axes = [R[:, i] for i in range(3)] + [s.rot[:, i] for i in range(3)]
    for i in range(3):
        for j in range(3):
            c = np.cross(R[:, i], s.rot[:, j])
            if np.linalg.norm(c) > 1e-9:
                axes.append(c / np.linalg.norm(c))
    d = s.pos - pos
    depth = math.inf
    for a in axes:
        ra = np.sum(h * np.abs(R.T @ a))
        rb = np.sum(s.half_size * np.abs(s.rot.T @ a))
        depth = min(depth, ra + rb - abs(d @ a))
        if depth <= 0:
            return 0.0
    return float(depth)


def _slide_to(fx: Support, pos, R, half, up) -> np.ndarray:
    """``pos`` moved along the fixture face's inward normal until the box touches the face."""
    faces = fx.faces()
    # the fixture's face towards the object, among those orthogonal to the support's normal
    cand = [f for f in faces if abs(f[1] @ up) < 1e-9]
    if not cand:
        raise ValueError(f"placement: fixture: {fx.name!r} has no vertical face")
    c, n, *_ = max(cand, key=lambda f: (pos - f[0]) @ f[1] if fx.shape == "box" else 0.0)
    ext = np.abs(R.T @ n)
    if not np.isclose(np.max(ext), 1.0, atol=1e-9):
        raise ValueError(
            f"placement: yaw_range: the object's faces must be parallel to fixture "
            f"{fx.name!r}'s face (normal {np.round(n, 6).tolist()}); got an object turned "
            f"{math.degrees(math.acos(min(1.0, float(np.max(ext))))):.3g} degrees from it"
        )
    reach = float(np.sum(half * ext))  # the box's half-extent along n
    dist = (pos - c) @ n
    return pos + (reach - dist) * n


# ---------------------------------------------------------------------------------- contacts


def clip_polygon(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    """The part of the convex 2-D polygon ``poly (v, 2)`` with ``x . a <= b``."""
    if not poly.size:
        return poly
    out = []
    v = len(poly)
    for i in range(v):
        p, q = poly[i], poly[(i + 1) % v]
        fp, fq = p @ a - b, q @ a - b
        if fp <= 0:
            out.append(p)
        if (fp < 0 < fq) or (fq < 0 < fp):
            out.append(p + (q - p) * (fp / (fp - fq)))
    return np.array(out).reshape(-1, 2)


def polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def turn_sign(poly: np.ndarray) -> float:
    """Twice the signed area of the polygon's first three vertices (> 0: counter-clockwise)."""
    a, b = poly[1] - poly[0], poly[2] - poly[1]
    return float(a[0] * b[1] - a[1] * b[0])


def dedupe(poly: np.ndarray, tol: float) -> np.ndarray:
    keep = [p for i, p in enumerate(poly) if np.linalg.norm(p - poly[i - 1]) > tol]
    return np.array(keep).reshape(-1, 2)


def contact_regions(env: Environment, pos, rot) -> list:
    """The contact regions of the object at ``(pos (3,), rot (3, 3))`` (world, numpy).

    Returns:
      A list of dicts, one per region, with ``body`` (the support's or fixture's name),
      ``points (v, 3)`` (the overlap polygon's vertices, world), ``normal (3,)`` (into the
      object), ``friction`` and ``max_normal_force`` (per point: the body's value divided
      by ``v``, or ``None``).
    """
    pos, rot = np.asarray(pos, np.float64), np.asarray(rot, np.float64)
    half = env.object_size / 2
    obj_faces = _box_faces(pos, rot, half)
    regions = []
    for s in env.bodies:
        for c, n, u, v, hu, hv in s.faces():
            for oc, on, ou, ov, ohu, ohv in obj_faces:
                if on @ n > -1 + 1e-9 or abs((oc - c) @ n) > TOUCH_TOL:
                    continue
                # the object's face in the surface's (u, v) coordinates, clipped to the surface
                corners = np.array(
                    [
                        oc + a * ohu * ou + b * ohv * ov
                        for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))
                    ]
                )
                poly = np.stack([(corners - c) @ u, (corners - c) @ v], -1)
                if polygon_area(poly) > 0 and turn_sign(poly) < 0:
                    poly = poly[::-1]
                for a, b in (
                    (np.array([1.0, 0]), hu),
                    (np.array([-1.0, 0]), hu),
                    (np.array([0, 1.0]), hv),
                    (np.array([0, -1.0]), hv),
                ):
                    if math.isfinite(b):
                        poly = clip_polygon(poly, a, b)
                poly = dedupe(poly, 1e-12)
                if polygon_area(poly) <= MIN_AREA:
                    continue
                pts = c + poly[:, :1] * u + poly[:, 1:] * v
                fmax = None if s.max_normal_force is None else s.max_normal_force / len(pts)
                regions.append(
                    dict(
                        body=s.name,
                        points=read_only(pts),
                        normal=n.copy(),
                        friction=s.friction,
                        max_normal_force=fmax,
                    )
                )
    return regions


def pad_points(pads: Pads, grip_pos, grip_rot):
    """The pads' contact points of grips at ``grip_pos (..., 3)``, ``grip_rot (..., 3, 3)``:
    ``(points (..., 4, 3), normals (..., 4, 3))`` (numpy), normals the grips' ``z``."""
    gp, gr = np.asarray(grip_pos, np.float64), np.asarray(grip_rot, np.float64)
    h = pads.half_size
    offs = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    pts = gp[..., None, :] + np.einsum("qa,...ia->...qi", offs, gr[..., :, :2])
    nrm = np.broadcast_to(gr[..., None, :, 2], pts.shape)
    return pts, nrm


def supports_from_mujoco(model, geoms, *, max_normal_force=None) -> tuple:
    """:class:`Support` entries from a MuJoCo model's geoms (boxes and planes).

    Each geom's world pose after ``mj_kinematics`` at the model's reference configuration,
    its ``size`` (a box's half extents) and its sliding friction (``geom_friction[:, 0]``)
    make one support named as the geom.

    Args:
      model: a ``mujoco.MjModel``.
      geoms: geom names (or ids).
      max_normal_force: optional per-support bound (N), for every entry.

    Raises:
      ValueError: an unknown geom, or a geom that is neither a box nor a plane (naming it).
    """
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    out = []
    for g in geoms:
        gid = (
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) if isinstance(g, str) else int(g)
        )
        if not 0 <= gid < model.ngeom:
            raise ValueError(f"geoms: no geom {g!r} in the model")
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid) or f"geom{gid}"
        kind = int(model.geom_type[gid])
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            shape, hs = "box", np.array(model.geom_size[gid], np.float64)
        elif kind == mujoco.mjtGeom.mjGEOM_PLANE:
            shape, hs = "plane", np.zeros(3)
        else:
            raise ValueError(
                f"geoms: geom {name!r} has shape {mujoco.mjtGeom(kind).name}; expected a box or "
                f"a plane"
            )
        out.append(
            Support(
                shape,
                np.array(data.geom_xpos[gid], np.float64),
                np.array(data.geom_xmat[gid], np.float64).reshape(3, 3),
                hs,
                float(model.geom_friction[gid, 0]),
                max_normal_force,
                name,
            )
        )
    return tuple(out)
