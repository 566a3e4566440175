"""The parts of a scene (graspable faces, grips, the held object) and candidate grasps, with the
validation of their fields."""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import warnings
from typing import Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.problems.operations import check_operation
from jaxstab.problems.sanity import warn_scene
from jaxstab.values import host_array, to_device, under_trace
from jaxstab.values import ValueEquality

Array = jax.Array


def arr(name: str, value, shape: tuple) -> np.ndarray:
    """A read-only float64 copy of ``value``, checked for its shape and finite values."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a real array of shape {shape}, got {value!r}") from None
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got {a.tolist()}")
    return read_only(a)


def read_only(a: np.ndarray) -> np.ndarray:
    """``a`` marked read-only: the scene's parts are values (hashed by their contents), so
    their arrays may not change in place."""
    a.setflags(write=False)
    return a


def rotation_matrix(name: str, value) -> np.ndarray:
    r = arr(name, value, (3, 3))
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-6) and np.linalg.det(r) > 0):
        raise ValueError(
            f"{name}: expected a rotation matrix (orthonormal, det +1), got {r.tolist()}"
        )
    return r


def check_finite_rows(name: str, x) -> None:
    """ValueError naming the rows (candidates) of ``x (n, ...)`` that hold NaN or inf; a
    no-op for traced values. The reduction runs where the data lives; rows are looked up
    only when it fails."""
    if isinstance(x, jax.core.Tracer) or not np.size(x):
        return
    host = host_array(x)
    if host is not None:
        ok = bool(np.all(np.isfinite(host)))
    elif isinstance(x, jax.Array) and not under_trace():
        ok = bool(jnp.all(jnp.isfinite(x)))
    else:
        ok = bool(np.all(np.isfinite(np.asarray(x))))
    if ok:
        return
    a = np.asarray(x).reshape(np.shape(x)[0], -1)
    bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
    shown = ", ".join(str(int(j)) for j in bad[:10]) + (", ..." if bad.size > 10 else "")
    raise ValueError(
        f"{name}: expected finite values, got NaN or infinite entries in "
        f"{bad.size} of {a.shape[0]} candidates (indices {shown})"
    )


def _take(x, idx):
    """``x[idx]`` along the candidate axis as a JAX array; data on the host is indexed in
    numpy (no compiled gather for every index shape), an accelerator's where it lives."""
    host = host_array(x)
    if host is not None and not isinstance(idx, jax.Array):
        return to_device(host[idx])
    return jnp.asarray(x)[idx]


def skew(v):
    """``[v]_x`` with ``[v]_x u = v x u``; shape ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


# A roll range's ends lie within a full turn either side of zero: (-45, 45) means degrees.
_ROLL_BOUND = 2 * math.pi + 1e-9


@dataclasses.dataclass(frozen=True, eq=False)
class Face(ValueEquality):
    """A graspable rectangle on the object, object frame.

    Immutable (read-only arrays); equal faces (same contents) compare and hash equal.

    Attributes:
      centre: Shape ``(3,)``. Centre of the rectangle (m).
      normal: Shape ``(3,)``. Outward unit normal; the grip approaches along ``-normal``.
      u: Shape ``(3,)``. First in-plane unit axis (orthogonal to ``normal``).
      half_size: Shape ``(2,)``. Half extents along ``u`` and ``v = normal x u`` (m), ``>= 0``:
        grip points are drawn in ``centre + a u + b v``, ``|a| <= half_size[0]``,
        ``|b| <= half_size[1]``.
      roll_range: ``(lo, hi)`` of the grip's rotation about the normal (rad), measured from
        ``u`` to the grip's x axis about ``-normal``; each end within ``[-2 pi, 2 pi]`` and
        ``hi - lo <= 2 pi`` (a range like ``(-45, 45)``, degrees, is refused).
      name: Optional label.
    """

    centre: np.ndarray
    normal: np.ndarray
    u: np.ndarray
    half_size: np.ndarray
    roll_range: tuple = (-math.pi, math.pi)
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "centre", arr("centre", self.centre, (3,)))
        n = arr("normal", self.normal, (3,))
        if np.linalg.norm(n) < 1e-12:
            raise ValueError(f"normal: expected a nonzero vector, got {n.tolist()}")
        n = n / np.linalg.norm(n)
        u = arr("u", self.u, (3,))
        u = u - (u @ n) * n
        if np.linalg.norm(u) < 1e-9:
            raise ValueError("u: expected an in-plane axis not parallel to normal")
        object.__setattr__(self, "normal", read_only(n))
        object.__setattr__(self, "u", read_only(u / np.linalg.norm(u)))
        hs = arr("half_size", self.half_size, (2,))
        if np.any(hs < 0):
            raise ValueError(f"half_size: expected values >= 0, got {hs.tolist()}")
        object.__setattr__(self, "half_size", hs)
        rr = arr("roll_range", self.roll_range, (2,))
        if rr[0] > rr[1]:
            raise ValueError(f"roll_range: expected lo <= hi, got {rr.tolist()}")
        if np.any(np.abs(rr) > _ROLL_BOUND) or rr[1] - rr[0] > 2 * math.pi + 1e-9:
            hint = ""
            if np.all(np.abs(rr) <= 360.0) and rr[1] - rr[0] <= 360.0:
                rad = tuple(round(math.radians(x), 4) for x in rr)
                hint = f" (in radians, {tuple(rr.tolist())} degrees is {rad})"
            raise ValueError(
                f"roll_range: expected (lo, hi) in radians, each within [-2 pi, 2 pi] and at "
                f"most 2 pi apart, got {tuple(rr.tolist())}; degrees? convert them with "
                f"numpy.radians{hint}"
            )
        object.__setattr__(self, "roll_range", (float(rr[0]), float(rr[1])))

    @property
    def v(self) -> np.ndarray:
        """Second in-plane axis ``normal x u``, shape ``(3,)``."""
        return np.cross(self.normal, self.u)

    def grip_frames(self, a, b, roll):
        """Grip poses on the face, object frame.

        Args:
          a, b: Shape ``(...)``, in-plane coordinates along ``u`` and ``v`` (m).
          roll: Shape ``(...)``, rotation about the normal (rad).

        Returns:
          ``(pos (..., 3), rot (..., 3, 3))``; ``rot``'s columns are the grip's x, y, z axes,
          with z = ``-normal``.
        """
        a, b, roll = (jnp.asarray(x) for x in (a, b, roll))
        dt = a.dtype
        lead = (1,) * max(a.ndim, b.ndim, roll.ndim)  # the face's vectors, batch-broadcast
        c, n, u, v = (
            jnp.asarray(x, dt).reshape(lead + (3,))
            for x in (self.centre, self.normal, self.u, self.v)
        )
        pos = c + a[..., None] * u + b[..., None] * v
        z = jnp.broadcast_to(-n, pos.shape)
        # x turns from u towards -v, so that (x, y, z) stays right-handed with z = -n.
        x = jnp.cos(roll)[..., None] * u - jnp.sin(roll)[..., None] * v
        y = jnp.cross(z, x)
        return pos, jnp.stack([x, y, z], axis=-1)


@dataclasses.dataclass(frozen=True, eq=False)
class Grip(ValueEquality):
    """A parallel-plate grip's wrench box in its own frame (both signs of every component).

    Immutable (read-only arrays); equal grips compare and hash equal.

    Attributes:
      force_max: Shape ``(3,)``. Largest force along the grip's x, y, z axes (N), ``>= 0``.
      torque_max: Shape ``(3,)``. Largest torque about the grip's x, y, z axes (N·m), ``>= 0``.
    """

    force_max: np.ndarray
    torque_max: np.ndarray

    def __post_init__(self):
        for name in ("force_max", "torque_max"):
            a = arr(name, getattr(self, name), (3,))
            if np.any(a < 0):
                raise ValueError(f"{name}: expected values >= 0, got {a.tolist()}")
            object.__setattr__(self, name, a)

    @property
    def wrench_hi(self) -> np.ndarray:
        """Shape ``(6,)``: ``[force_max, torque_max]`` (a JAX array where they are traced)."""
        traced = any(isinstance(x, jax.core.Tracer) for x in (self.force_max, self.torque_max))
        return (jnp if traced else np).concatenate([self.force_max, self.torque_max])


def _grip_flatten(grip: Grip):
    return (grip.force_max, grip.torque_max), None


def _grip_unflatten(_, children):
    # (no validation: the children may be tracers, or JAX's placeholders)
    grip = object.__new__(Grip)
    object.__setattr__(grip, "force_max", children[0])
    object.__setattr__(grip, "torque_max", children[1])
    return grip


# A pytree: its wrench box is its leaves (a Scene's grips vary without a new program).
jax.tree_util.register_pytree_node(Grip, _grip_flatten, _grip_unflatten)


@dataclasses.dataclass(frozen=True, eq=False)
class HeldObject(ValueEquality):
    """The held object: pose, inertia and graspable faces.

    Immutable (read-only arrays); equal objects compare and hash equal.

    Attributes:
      pos: Shape ``(3,)``. World position of the object frame (m).
      rot: Shape ``(3, 3)``. World rotation of the object frame.
      mass: Mass (kg), ``>= 0``.
      com: Shape ``(3,)``. Centre of mass, object frame.
      ref_point: Shape ``(3,)``. Reference point of the grasp matrix, object frame.
      faces: Graspable faces (:class:`Face`), object frame.
    """

    pos: np.ndarray
    rot: np.ndarray
    mass: float
    com: np.ndarray
    ref_point: np.ndarray
    faces: tuple

    def __post_init__(self):
        object.__setattr__(self, "pos", arr("pos", self.pos, (3,)))
        object.__setattr__(self, "rot", rotation_matrix("rot", self.rot))
        m = float(self.mass)
        if not (math.isfinite(m) and m >= 0):
            raise ValueError(f"mass: expected a finite value >= 0, got {self.mass!r}")
        object.__setattr__(self, "mass", m)
        object.__setattr__(self, "com", arr("com", self.com, (3,)))
        object.__setattr__(self, "ref_point", arr("ref_point", self.ref_point, (3,)))
        faces = tuple(self.faces)
        for i, f in enumerate(faces):
            if not isinstance(f, Face):
                raise ValueError(f"faces[{i}]: expected a Face, got {type(f).__name__}")
        object.__setattr__(self, "faces", faces)

    def to_world(self, p) -> np.ndarray:
        """Object-frame points ``(..., 3)`` to world."""
        return self.pos + np.asarray(p) @ self.rot.T


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["q", "grip_pos", "grip_rot", "obj_pos", "obj_rot", "collision"],
    meta_fields=[
        "n_requested",
        "n_dropped_ik",
        "n_dropped_limits",
        "n_dropped_placement",
        "n_dropped_collision",
    ],
)
@dataclasses.dataclass(frozen=True)
class Candidates:
    """Candidate configurations: grip poses and the joint angles that reach them.

    Attributes:
      q: A tuple with one array per arm, shape ``(n, dof_i)``.
      grip_pos: Shape ``(n, k, 3)``. Grip points, world frame (``k`` = number of arms).
      grip_rot: Shape ``(n, k, 3, 3)``. Grip frames, world frame (columns: grip x, y, z).
      n_requested: How many candidates were drawn before dropping (static; ``-1`` if unknown).
      n_dropped_ik: How many were dropped because IK missed the tolerance (static).
      n_dropped_limits: How many were dropped for joint-limit violations (static).
      n_dropped_placement: How many were dropped because their object placement intersected
        a support or fixture or touched none (a scene with an environment; static).
      obj_pos: Shape ``(n, 3)`` or ``None``: the object's world position per candidate (a
        scene with an environment places the object; ``None``: the scene's object pose).
      obj_rot: Shape ``(n, 3, 3)`` or ``None``: the object's world rotation per candidate.
      collision: Shape ``(n,)``, bool, or ``None`` (not checked): which candidates collide
        (:func:`jaxstab.check_collisions`), as ``Scene.sample_candidates`` flags them.
      n_dropped_collision: How many were dropped because they collide (static).
    """

    q: tuple
    grip_pos: Union[Array, np.ndarray]
    grip_rot: Union[Array, np.ndarray]
    n_requested: int = -1
    n_dropped_ik: int = 0
    n_dropped_limits: int = 0
    n_dropped_placement: int = 0
    obj_pos: Union[Array, np.ndarray, None] = None
    obj_rot: Union[Array, np.ndarray, None] = None
    collision: Union[Array, np.ndarray, None] = None
    n_dropped_collision: int = 0

    @property
    def n(self) -> int:
        """Number of candidates."""
        return int(self.grip_pos.shape[0])

    @property
    def n_dropped(self) -> int:
        """Candidates drawn but dropped (IK, joint limits, placements or collisions)."""
        return (
            self.n_dropped_ik
            + self.n_dropped_limits
            + self.n_dropped_placement
            + self.n_dropped_collision
        )

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, idx) -> "Candidates":
        """A subset (index array, slice or boolean mask along the candidate axis)."""
        if isinstance(idx, (int, np.integer)):
            idx = slice(int(idx), int(idx) + 1)
        return Candidates(
            q=tuple(_take(qi, idx) for qi in self.q),
            grip_pos=_take(self.grip_pos, idx),
            grip_rot=_take(self.grip_rot, idx),
            n_requested=-1,
            obj_pos=None if self.obj_pos is None else _take(self.obj_pos, idx),
            obj_rot=None if self.obj_rot is None else _take(self.obj_rot, idx),
            collision=None if self.collision is None else _take(self.collision, idx),
        )

    @staticmethod
    def concatenate(parts: Sequence["Candidates"]) -> "Candidates":
        """Joins candidate sets (with the same arms) along the candidate axis."""
        parts = list(parts)
        if not parts:
            raise ValueError("parts: expected at least one Candidates")
        placed = all(p.obj_pos is not None for p in parts)
        if not placed and any(p.obj_pos is not None for p in parts):
            raise ValueError("parts: expected all or none of the parts to carry object poses")
        return Candidates(
            obj_pos=jnp.concatenate([p.obj_pos for p in parts]) if placed else None,  # type: ignore[misc]
            obj_rot=jnp.concatenate([p.obj_rot for p in parts]) if placed else None,  # type: ignore[misc]
            q=tuple(jnp.concatenate([p.q[i] for p in parts]) for i in range(len(parts[0].q))),
            grip_pos=jnp.concatenate([p.grip_pos for p in parts]),
            grip_rot=jnp.concatenate([p.grip_rot for p in parts]),
            n_requested=sum(p.n_requested for p in parts)
            if all(p.n_requested >= 0 for p in parts)
            else -1,
            n_dropped_ik=sum(p.n_dropped_ik for p in parts),
            n_dropped_limits=sum(p.n_dropped_limits for p in parts),
            n_dropped_placement=sum(p.n_dropped_placement for p in parts),
            collision=None
            if any(p.collision is None for p in parts)
            else jnp.concatenate([jnp.asarray(p.collision) for p in parts]),
            n_dropped_collision=sum(p.n_dropped_collision for p in parts),
        )


def _check_torque_limits(i: int, arm) -> None:
    """Arm ``i``'s torque limits: finite (NaN named as such), and a warning when a joint's
    range excludes zero torque."""
    raw = getattr(arm, "_tlim", None)
    if raw is not None:
        lo, hi = (np.asarray(x, np.float64) for x in raw)
        nan = np.isnan(lo) | np.isnan(hi)
        if nan.any():
            names = [n for n, b in zip(arm.joint_names, nan) if b]
            raise ValueError(
                f"arms[{i}].torque_limits: expected finite numbers (lo, hi) for every joint, "
                f"got NaN for joints {names} (lo={lo.tolist()}, hi={hi.tolist()})"
            )
    lo, hi = arm.torque_limits  # raises when the model gives none for some joint
    off = (lo > 0) | (hi < 0)
    if off.any():
        bad = ", ".join(
            f"{n} [{a:g}, {b:g}]" for n, a, b, o in zip(arm.joint_names, lo, hi, off) if o
        )
        warnings.warn(
            f"arms[{i}].torque_limits: the range of joints {bad} excludes zero torque, so "
            f"those joints must always push one way and a candidate is stable only if "
            f"gravity and the operation load them so; limits are usually (-t, t) with t > 0",
            UserWarning,
            stacklevel=4,
        )  # (the caller of Scene(...))


def checked_scene_parts(
    arms, obj, grips, arm_faces, base_poses, ik_options, operation, gravity=False
):
    """The validated parts of a :class:`~jaxstab.Scene` (its constructor's checks):
    ``(arms, grips, arm_faces, ik_view)`` with the base poses applied, one grip per arm and a
    read-only view of the IK options. Raises ``ValueError`` naming the argument."""
    arms = tuple(arms)
    if not arms:
        raise ValueError("arms: expected at least one Robot")
    for i, a in enumerate(arms):
        if not all(hasattr(a, name) for name in ("kinematics", "fk", "dof", "joint_limits")):
            raise ValueError(f"arms[{i}]: expected a jaxstab.Robot, got {type(a).__name__}")
        if gravity and not getattr(a, "has_masses", True):  # (a pytorch_kinematics chain's)
            raise ValueError(
                f"arms[{i}]: gravity=True needs the arm's masses, and this robot has none; "
                "pass masses= to Robot.from_pytorch_kinematics, or gravity=False"
            )
    if base_poses is not None:
        base_poses = tuple(base_poses)
        if len(base_poses) != len(arms):
            raise ValueError(
                f"base_poses: expected {len(arms)} entries (one per arm), got {len(base_poses)}"
            )
        arms = tuple(a if bp is None else a.with_base(*bp) for a, bp in zip(arms, base_poses))
    if not isinstance(obj, HeldObject):
        raise ValueError(f"obj: expected a HeldObject, got {type(obj).__name__}")
    if isinstance(grips, Grip):
        grips = (grips,) * len(arms)
    grips = tuple(grips)
    if len(grips) != len(arms) or not all(isinstance(g, Grip) for g in grips):
        raise ValueError(f"grips: expected {len(arms)} Grip objects (one per arm), got {grips!r}")
    arm_faces = tuple(int(f) for f in arm_faces)
    if len(arm_faces) != len(arms):
        raise ValueError(f"arm_faces: expected {len(arms)} face indices, got {len(arm_faces)}")
    for i, f in enumerate(arm_faces):
        if not 0 <= f < len(obj.faces):
            raise ValueError(
                f"arm_faces[{i}]: expected a face index in [0, {len(obj.faces)}), got {f}"
            )
    if ik_options is not None and not hasattr(ik_options, "items"):
        raise ValueError(
            f"ik_options: expected a mapping of keyword arguments, got {type(ik_options).__name__}"
        )
    ik_view = types.MappingProxyType(dict(ik_options or {}))
    if operation is not None:
        check_operation(operation)
    for i, a in enumerate(arms):  # fail early on robots without torque limits
        _check_torque_limits(i, a)
    warn_scene(arms, obj, arm_faces, operation, stacklevel=3)  # (the caller of Scene(...))
    return arms, grips, arm_faces, ik_view


def face_coordinates(scene, grip_pos, grip_rot):
    """Face coordinates of world grip poses, and how far they are from lying on the faces.

    Args:
      scene: the :class:`~jaxstab.Scene` (its object and ``arm_faces``).
      grip_pos: Shape ``(n, k, 3)``, world. grip_rot: Shape ``(n, k, 3, 3)``, world.

    Returns:
      ``(params (n, k, 3), off (n, k))`` as numpy: ``(a, b, roll)`` per grip (roll wrapped
      into the face's range where possible) and the largest violation (m or rad) of: distance
      to the face's plane, ``|a| <= h_a``, ``|b| <= h_b``, roll inside its range, grip z axis
      equal to ``-normal``.
    """
    gp = np.asarray(grip_pos, np.float64)
    gr = np.asarray(grip_rot, np.float64)
    o = scene.obj
    p_obj = (gp - o.pos) @ o.rot  # (n, k, 3) object frame
    r_obj = np.einsum("ji,nkjl->nkil", o.rot, gr)
    params = np.zeros(gp.shape[:2] + (3,))
    off = np.zeros(gp.shape[:2])
    for i, fi in enumerate(scene.arm_faces):
        f = o.faces[fi]
        d = p_obj[:, i] - f.centre
        a, b, h = d @ f.u, d @ f.v, d @ f.normal
        x = r_obj[:, i, :, 0]
        z = r_obj[:, i, :, 2]
        roll = np.arctan2(-(x @ f.v), x @ f.u)
        lo, hi = f.roll_range
        if hi - lo < 2 * math.pi - 1e-9:
            mid = 0.5 * (lo + hi)
            roll = mid + np.mod(roll - mid + math.pi, 2 * math.pi) - math.pi
            roll_off = np.maximum(np.maximum(lo - roll, roll - hi), 0.0)
        else:
            roll_off = np.zeros_like(roll)
        params[:, i] = np.stack([a, b, roll], -1)
        off[:, i] = np.max(
            np.stack(
                [
                    np.abs(h),
                    np.maximum(np.abs(a) - f.half_size[0], 0),
                    np.maximum(np.abs(b) - f.half_size[1], 0),
                    roll_off,
                    np.linalg.norm(z + f.normal, axis=-1),
                ],
                -1,
            ),
            axis=-1,
        )
    return params, off
