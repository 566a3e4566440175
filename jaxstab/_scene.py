"""Scenes (arms, held object, grips, gravity), candidate grasps, and the LPs they pose.

Frames: the world frame is the robots' common world (after ``Robot.with_base``). The object
has a world pose ``(pos, rot)``; its centre of mass, reference point, graspable faces and the
operation's point and force are given in the object frame. A grip frame has its origin at the
grip point and the tool's axes: its z axis points *into* the face (the approach direction,
``-normal``), its x axis makes the angle ``roll`` with the face's first in-plane axis.

For candidate ``c`` with grips ``i = 1..k`` at world poses ``(p_i, R_i)``, joint angles
``q_i`` of arm ``i``, and a force ``f`` (object frame) at the operation point ``x``, the LP
data are (``r`` the world reference point, ``[a]_x`` the cross-product matrix)::

    G        = [ G_1 ... G_k ],   G_i = [[R_i, 0], [[p_i - r]_x R_i, R_i]]         (6, 6k)
    J^T      = blockdiag_i  J_i(q_i)^T blockdiag(R_i, R_i)                          (n, 6k)
    w_ext    = [R_o f ; (x_w - r) x R_o f] + [m g ; (c_w - r) x m g]                (6,)
    tau_off  = concat_i g_i(q_i)                                                    (n,)

with ``x_w``, ``c_w`` the world positions of the operation point and the centre of mass,
``g_i`` the arms' gravity torques, and the wrench box and torque limits from the grips and
robots. With gravity off, the weight and ``tau_off`` are zero.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import warnings
from collections.abc import Mapping
from typing import Any, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab._batching import under_trace
from jaxstab._fingerprint import ValueEquality, fingerprint
from jaxstab._ik import solve_ik
from jaxstab._operations import ConicOperation, check_operation
from jaxstab._problem import GraspProblem

Array = jax.Array


# ------------------------------------------------------------------------------ validation

def _arr(name: str, value, shape: tuple) -> np.ndarray:
    """A read-only float64 copy of ``value``, checked for its shape and finite values."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a real array of shape {shape}, got {value!r}") from None
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got {a.tolist()}")
    return _read_only(a)


def _read_only(a: np.ndarray) -> np.ndarray:
    """``a`` marked read-only: the scene's parts are values (hashed by their contents), so
    their arrays may not change in place."""
    a.setflags(write=False)
    return a


def _rotation(name: str, value) -> np.ndarray:
    r = _arr(name, value, (3, 3))
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-6) and np.linalg.det(r) > 0):
        raise ValueError(f"{name}: expected a rotation matrix (orthonormal, det +1), got {r.tolist()}")
    return r


def _check_finite_rows(name: str, x) -> None:
    """ValueError naming the rows (candidates) of ``x (n, ...)`` that hold NaN or inf; a
    no-op for traced values. The reduction runs where the data lives; rows are looked up
    only when it fails."""
    if isinstance(x, jax.core.Tracer) or not np.size(x):
        return
    if isinstance(x, jax.Array) and not under_trace():
        ok = bool(jnp.all(jnp.isfinite(x)))
    else:
        ok = bool(np.all(np.isfinite(np.asarray(x))))
    if ok:
        return
    a = np.asarray(x).reshape(np.shape(x)[0], -1)
    bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
    shown = ", ".join(str(int(j)) for j in bad[:10]) + (", ..." if bad.size > 10 else "")
    raise ValueError(f"{name}: expected finite values, got NaN or infinite entries in "
                     f"{bad.size} of {a.shape[0]} candidates (indices {shown})")


def _skew(v):
    """``[v]_x`` with ``[v]_x u = v x u``; shape ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


# ------------------------------------------------------------------------------ scene parts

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
        object.__setattr__(self, "centre", _arr("centre", self.centre, (3,)))
        n = _arr("normal", self.normal, (3,))
        if np.linalg.norm(n) < 1e-12:
            raise ValueError(f"normal: expected a nonzero vector, got {n.tolist()}")
        n = n / np.linalg.norm(n)
        u = _arr("u", self.u, (3,))
        u = u - (u @ n) * n
        if np.linalg.norm(u) < 1e-9:
            raise ValueError("u: expected an in-plane axis not parallel to normal")
        object.__setattr__(self, "normal", _read_only(n))
        object.__setattr__(self, "u", _read_only(u / np.linalg.norm(u)))
        hs = _arr("half_size", self.half_size, (2,))
        if np.any(hs < 0):
            raise ValueError(f"half_size: expected values >= 0, got {hs.tolist()}")
        object.__setattr__(self, "half_size", hs)
        rr = _arr("roll_range", self.roll_range, (2,))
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
                f"numpy.radians{hint}")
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
        lead = (1,) * max(a.ndim, b.ndim, roll.ndim)   # the face's vectors, batch-broadcast
        c, n, u, v = (jnp.asarray(x, dt).reshape(lead + (3,))
                      for x in (self.centre, self.normal, self.u, self.v))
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
            a = _arr(name, getattr(self, name), (3,))
            if np.any(a < 0):
                raise ValueError(f"{name}: expected values >= 0, got {a.tolist()}")
            object.__setattr__(self, name, a)

    @property
    def wrench_hi(self) -> np.ndarray:
        """Shape ``(6,)``: ``[force_max, torque_max]``."""
        return np.concatenate([self.force_max, self.torque_max])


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
        object.__setattr__(self, "pos", _arr("pos", self.pos, (3,)))
        object.__setattr__(self, "rot", _rotation("rot", self.rot))
        m = float(self.mass)
        if not (math.isfinite(m) and m >= 0):
            raise ValueError(f"mass: expected a finite value >= 0, got {self.mass!r}")
        object.__setattr__(self, "mass", m)
        object.__setattr__(self, "com", _arr("com", self.com, (3,)))
        object.__setattr__(self, "ref_point", _arr("ref_point", self.ref_point, (3,)))
        faces = tuple(self.faces)
        for i, f in enumerate(faces):
            if not isinstance(f, Face):
                raise ValueError(f"faces[{i}]: expected a Face, got {type(f).__name__}")
        object.__setattr__(self, "faces", faces)

    def to_world(self, p) -> np.ndarray:
        """Object-frame points ``(..., 3)`` to world."""
        return self.pos + np.asarray(p) @ self.rot.T


# ------------------------------------------------------------------------------ candidates

@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["q", "grip_pos", "grip_rot"],
    meta_fields=["n_requested", "n_dropped_ik", "n_dropped_limits"])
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
    """

    q: tuple
    grip_pos: Union[Array, np.ndarray]
    grip_rot: Union[Array, np.ndarray]
    n_requested: int = -1
    n_dropped_ik: int = 0
    n_dropped_limits: int = 0

    @property
    def n(self) -> int:
        """Number of candidates."""
        return int(self.grip_pos.shape[0])

    @property
    def n_dropped(self) -> int:
        """Candidates drawn but dropped (IK or joint limits)."""
        return self.n_dropped_ik + self.n_dropped_limits

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, idx) -> "Candidates":
        """A subset (index array, slice or boolean mask along the candidate axis)."""
        if isinstance(idx, (int, np.integer)):
            idx = slice(int(idx), int(idx) + 1)
        return Candidates(q=tuple(jnp.asarray(qi)[idx] for qi in self.q),
                          grip_pos=jnp.asarray(self.grip_pos)[idx],
                          grip_rot=jnp.asarray(self.grip_rot)[idx],
                          n_requested=-1)

    @staticmethod
    def concatenate(parts: Sequence["Candidates"]) -> "Candidates":
        """Joins candidate sets (with the same arms) along the candidate axis."""
        parts = list(parts)
        if not parts:
            raise ValueError("parts: expected at least one Candidates")
        return Candidates(
            q=tuple(jnp.concatenate([p.q[i] for p in parts]) for i in range(len(parts[0].q))),
            grip_pos=jnp.concatenate([p.grip_pos for p in parts]),
            grip_rot=jnp.concatenate([p.grip_rot for p in parts]),
            n_requested=sum(p.n_requested for p in parts) if all(
                p.n_requested >= 0 for p in parts) else -1,
            n_dropped_ik=sum(p.n_dropped_ik for p in parts),
            n_dropped_limits=sum(p.n_dropped_limits for p in parts))


# ------------------------------------------------------------------------------ scene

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
                f"got NaN for joints {names} (lo={lo.tolist()}, hi={hi.tolist()})")
    lo, hi = arm.torque_limits       # raises when the model gives none for some joint
    off = (lo > 0) | (hi < 0)
    if off.any():
        bad = ", ".join(f"{n} [{a:g}, {b:g}]" for n, a, b, o in
                        zip(arm.joint_names, lo, hi, off) if o)
        warnings.warn(
            f"arms[{i}].torque_limits: the range of joints {bad} excludes zero torque, so "
            f"those joints must always push one way and a candidate is stable only if "
            f"gravity and the operation load them so; limits are usually (-t, t) with t > 0",
            UserWarning, stacklevel=3)


class Scene:
    """Arms, a held object, one grip per arm, and gravity.

    A scene is a value: immutable (assigning an attribute raises
    ``dataclasses.FrozenInstanceError``; :meth:`replace` returns a changed, validated copy),
    and equal to any scene with the same contents, with the hash of those contents (the
    robots' models, tools and bases, the object and its faces, the grips, gravity, the IK
    options and the default operation; a fingerprint computed once, at construction). The
    compiled programs that take a scene as a static argument (:func:`jaxstab.grasp_margin`,
    :func:`jaxstab.refine`, the kinematics and LP assembly of :meth:`candidate_arrays`) are
    therefore keyed by its contents: equal scenes share a program, and a changed scene never
    reuses the program of another.

    Args:
      arms: The robots (:class:`~jaxstab.Robot`), arm ``i`` holding grip ``i``.
      obj: The :class:`HeldObject`.
      grips: One :class:`Grip` per arm (or a single one, shared).
      arm_faces: For each arm, the index in ``obj.faces`` of the face it grips.
      base_poses: Optional ``(pos, rot)`` per arm (or ``None`` entries): applied with
        ``Robot.with_base``.
      gravity: Whether gravity acts (arms' gravity torques and the object's weight).
      gravity_vector: Shape ``(3,)``, world frame (m/s^2). Should match the robots' models.
      ik_options: Keyword arguments of the batched IK (``iterations``, ``restarts``, ``tol``,
        ...); kept as a read-only mapping.
      operation: Optional default operation, returned by :meth:`default_operation`.

    Raises:
      ValueError: naming the argument that is inconsistent.
    """

    # Set once by __init__ (object.__setattr__); declared for readers and type checkers.
    arms: tuple           # Robot per arm, base poses applied
    obj: HeldObject
    grips: tuple          # Grip per arm
    arm_faces: tuple      # int per arm: its face in obj.faces
    gravity: bool
    gravity_vector: np.ndarray       # (3,), read-only
    ik_options: Mapping[str, Any]    # read-only
    _operation: Any
    _digest: bytes

    def __init__(self, arms, obj: HeldObject, grips, arm_faces, *, base_poses=None,
                 gravity: bool = True, gravity_vector=(0.0, 0.0, -9.81),
                 ik_options: Optional[dict] = None, operation=None):
        arms = tuple(arms)
        if not arms:
            raise ValueError("arms: expected at least one Robot")
        for i, a in enumerate(arms):
            if not all(hasattr(a, name) for name in ("kinematics", "fk", "dof", "joint_limits")):
                raise ValueError(f"arms[{i}]: expected a jaxstab.Robot, got {type(a).__name__}")
        if base_poses is not None:
            base_poses = tuple(base_poses)
            if len(base_poses) != len(arms):
                raise ValueError(
                    f"base_poses: expected {len(arms)} entries (one per arm), got {len(base_poses)}")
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
                    f"arm_faces[{i}]: expected a face index in [0, {len(obj.faces)}), got {f}")
        if ik_options is not None and not hasattr(ik_options, "items"):
            raise ValueError(f"ik_options: expected a mapping of keyword arguments, got "
                             f"{type(ik_options).__name__}")
        ik_view = types.MappingProxyType(dict(ik_options or {}))
        if operation is not None:
            check_operation(operation)
        for i, a in enumerate(arms):   # fail early on robots without torque limits
            _check_torque_limits(i, a)
        gravity_vector = _arr("gravity_vector", gravity_vector, (3,))
        try:
            digest = fingerprint("Scene", arms, obj, grips, arm_faces, bool(gravity),
                                 gravity_vector, dict(ik_view), operation)
        except TypeError as e:
            raise ValueError(f"Scene: expected concrete (host) values in every argument: {e}") \
                from None
        for name, value in (("arms", arms), ("obj", obj), ("grips", grips),
                            ("arm_faces", arm_faces), ("gravity", bool(gravity)),
                            ("gravity_vector", gravity_vector), ("ik_options", ik_view),
                            ("_operation", operation), ("_digest", digest)):
            object.__setattr__(self, name, value)

    def __setattr__(self, name, value):
        raise dataclasses.FrozenInstanceError(
            f"Scene is immutable: cannot assign {name!r}; use scene.replace({name}=...) for a "
            f"changed copy")

    def __delattr__(self, name):
        raise dataclasses.FrozenInstanceError(f"Scene is immutable: cannot delete {name!r}")

    def __reduce__(self):
        # pickling: the read-only view of the IK options travels as a dict
        state = dict(self.__dict__, ik_options=dict(self.ik_options))
        return _scene_from_state, (state,)

    def __eq__(self, other) -> bool:
        if self is other:
            return True
        if not isinstance(other, Scene):
            return NotImplemented
        return self._digest == other._digest

    def __hash__(self) -> int:
        return hash(self._digest)

    def __repr__(self) -> str:
        return (f"Scene(k={self.k}, dof={[a.dof for a in self.arms]}, "
                f"tools={[a.tool for a in self.arms]}, arm_faces={list(self.arm_faces)}, "
                f"gravity={self.gravity}, digest={self._digest.hex()[:12]})")

    # ------------------------------------------------------------------ basic data

    @property
    def k(self) -> int:
        """Number of grips (one per arm)."""
        return len(self.arms)

    @property
    def n_torque(self) -> int:
        """Joint torques of all arms together."""
        return sum(a.dof for a in self.arms)

    def replace(self, **changes) -> "Scene":
        """A new scene with some constructor arguments changed (``gravity=False``,
        ``grips=...``, ``operation=...``), validated as the constructor validates.

        ``base_poses`` moves the scene's arms further (``Robot.with_base`` composes).

        Raises:
          ValueError: a name that is no constructor argument, or a changed value the
            constructor refuses.
        """
        kw = dict(arms=self.arms, obj=self.obj, grips=self.grips, arm_faces=self.arm_faces,
                  gravity=self.gravity, gravity_vector=self.gravity_vector,
                  ik_options=dict(self.ik_options), operation=self._operation)
        unknown = sorted(set(changes) - set(kw) - {"base_poses"})
        if unknown:
            raise ValueError(f"replace: unknown scene arguments {unknown}; expected some of "
                             f"{sorted(kw) + ['base_poses']}")
        kw.update(changes)
        return Scene(**kw)

    def torque_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, each ``(n,)``: every arm's joint-torque limits, arm by arm."""
        lims = [a.torque_limits for a in self.arms]
        return np.concatenate([l[0] for l in lims]), np.concatenate([l[1] for l in lims])

    def wrench_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, each ``(6k,)``: the grips' wrench boxes, grip frames."""
        hi = np.concatenate([g.wrench_hi for g in self.grips])
        return -hi, hi

    def _dtype(self):
        return jnp.result_type(float)

    def _pose_arrays(self, pose, dtype):
        """The object's world pose as JAX arrays: ``pose = (pos (..., 3), rot (..., 3, 3))``
        or ``None`` for the scene's."""
        if pose is None:
            return jnp.asarray(self.obj.pos, dtype), jnp.asarray(self.obj.rot, dtype)
        pos, rot = pose
        return jnp.asarray(pos, dtype), jnp.asarray(rot, dtype)

    def weight_wrench(self, pose=None):
        """Shape ``(6,)``: the object's weight about the reference point, world (zero if off).

        Args:
          pose: Optional object pose ``(pos (..., 3), rot (..., 3, 3))`` in place of the
            scene's, possibly traced; then the result is a JAX array of shape ``(..., 6)``.
        """
        if pose is None:
            if not self.gravity:
                return np.zeros(6)
            o = self.obj
            wgt = o.mass * self.gravity_vector
            arm = o.rot @ (o.com - o.ref_point)
            return np.concatenate([wgt, np.cross(arm, wgt)])
        dt = jnp.result_type(pose[1])
        _, rot = self._pose_arrays(pose, dt)
        o = self.obj
        if not self.gravity:
            return jnp.zeros(rot.shape[:-2] + (6,), dt)
        wgt = jnp.asarray(o.mass * self.gravity_vector, dt)
        arm = jnp.einsum("...ij,j->...i", rot, jnp.asarray(o.com - o.ref_point, dt))
        wgt = jnp.broadcast_to(wgt, arm.shape)
        return jnp.concatenate([wgt, jnp.cross(arm, wgt)], axis=-1)

    def operation_wrenches(self, operation, pose=None):
        r"""Shape ``(P, 6)``: the operation's forces (``operation.forces()``) as wrenches about
        the reference point, world frame, without the weight.

        For a force ``f`` (object frame) at the operation point ``x``, with the object at
        ``(p_o, R_o)`` and reference point ``r`` (object frame), the wrench is
        ``[R_o f ; R_o (x - r) x R_o f]``.

        Args:
          operation: a :class:`~jaxstab.ForcefulOperation` or :class:`~jaxstab.ConicOperation`
            (its values may be traced).
          pose: Optional object pose ``(pos (..., 3), rot (..., 3, 3))`` in place of the
            scene's, possibly traced.

        Returns:
          NumPy ``(P, 6)`` for a host operation and ``pose=None`` (float64); otherwise a JAX
          array of shape ``(..., P, 6)`` (the pose's batch).
        """
        check_operation(operation)
        o = self.obj
        if pose is None and not operation.traced:
            f = operation.forces() @ o.rot.T
            arm = o.rot @ (operation.point - o.ref_point)
            return np.concatenate([f, np.cross(arm, f)], axis=-1)
        forces = operation.forces()
        dt = jnp.result_type(forces) if pose is None else jnp.result_type(pose[1])
        _, rot = self._pose_arrays(pose, dt)
        forces = jnp.asarray(forces, dt)
        lever = jnp.asarray(operation.point, dt) - jnp.asarray(o.ref_point, dt)
        f = jnp.einsum("...ij,pj->...pi", rot, forces)
        arm = jnp.einsum("...ij,j->...i", rot, lever)[..., None, :]
        return jnp.concatenate([f, jnp.cross(jnp.broadcast_to(arm, f.shape), f)], axis=-1)

    def external_wrenches(self, operation, pose=None):
        """Shape ``(P, 6)``: operation wrenches plus the weight (when gravity is on).

        With ``pose`` or a traced operation: a JAX array ``(..., P, 6)`` (see
        :meth:`operation_wrenches`)."""
        if pose is None and not operation.traced:
            return self.operation_wrenches(operation) + self.weight_wrench()
        w = self.operation_wrenches(operation, pose)
        if pose is None:
            return w + jnp.asarray(self.weight_wrench(), w.dtype).reshape(
                (1,) * (w.ndim - 1) + (6,))
        return w + self.weight_wrench(pose)[..., None, :]

    def force_to_wrench_matrix(self, operation, pose=None):
        """Shape ``(6, 3)``: ``d w_ext / d f`` for a force ``f`` (object frame) at the
        operation's point: ``[R_o ; [(x_w - r)]_x R_o]``.

        With ``pose`` or a traced operation: a JAX array ``(..., 6, 3)``."""
        o = self.obj
        if pose is None and not operation.traced:
            arm = o.rot @ (operation.point - o.ref_point)
            sk = np.array([[0, -arm[2], arm[1]], [arm[2], 0, -arm[0]], [-arm[1], arm[0], 0]])
            return np.concatenate([o.rot, sk @ o.rot], axis=0)
        dt = jnp.result_type(operation.point) if pose is None else jnp.result_type(pose[1])
        _, rot = self._pose_arrays(pose, dt)
        lever = jnp.asarray(operation.point, dt) - jnp.asarray(o.ref_point, dt)
        arm = jnp.einsum("...ij,j->...i", rot, lever)
        return jnp.concatenate([rot, _skew(arm) @ rot], axis=-2)

    # ------------------------------------------------------------------ kinematics and LPs

    def check_candidates(self, candidates: Candidates) -> int:
        """Validates shapes, and values where they are concrete; returns ``n``.

        Joint angles and grip poses must be finite. The check runs on concrete arrays (an
        eager call, as :func:`jaxstab.screen` and :func:`jaxstab.refine` make); traced ones
        (inside ``jit``) are not checked: there a non-finite candidate's LPs get the solver's
        status ``INVALID_INPUT`` with the dtype's lowest finite margin (``Status``), never a
        NaN and never a value that passes for a margin.

        Raises:
          ValueError: naming the field, the expected shape and the one received, or the
            candidates (indices) whose values are NaN or infinite.
        """
        if not isinstance(candidates, Candidates):
            raise ValueError(f"candidates: expected Candidates, got {type(candidates).__name__}")
        gp = tuple(jnp.shape(candidates.grip_pos))
        if len(gp) != 3 or gp[1:] != (self.k, 3):
            raise ValueError(f"candidates.grip_pos: expected shape (n, {self.k}, 3), got {gp}")
        n = gp[0]
        gr = tuple(jnp.shape(candidates.grip_rot))
        if gr != (n, self.k, 3, 3):
            raise ValueError(f"candidates.grip_rot: expected shape ({n}, {self.k}, 3, 3), got {gr}")
        if len(candidates.q) != self.k:
            raise ValueError(f"candidates.q: expected {self.k} arrays (one per arm), got "
                             f"{len(candidates.q)}")
        for i, (qi, a) in enumerate(zip(candidates.q, self.arms)):
            s = tuple(jnp.shape(qi))
            if s != (n, a.dof):
                raise ValueError(f"candidates.q[{i}]: expected shape ({n}, {a.dof}), got {s}")
        fields = [(f"q[{i}]", qi) for i, qi in enumerate(candidates.q)]
        for name, x in fields + [("grip_pos", candidates.grip_pos),
                                 ("grip_rot", candidates.grip_rot)]:
            _check_finite_rows(f"candidates.{name}", x)
        return n

    def _kinematics_impl(self, q):
        """Per arm: ``(J_i (n, 6, dof_i), g_i (n, dof_i))`` (zero ``g_i`` with gravity off)."""
        out = []
        for i, arm in enumerate(self.arms):
            _, _, jac, grav = arm.kinematics(q[i])
            out.append((jac, grav if self.gravity else jnp.zeros_like(grav)))
        return tuple(out)

    def _assemble_impl(self, kin, grip_pos, grip_rot, ref=None):
        """``G (n, 6, 6k)``, ``J^T (n, N, 6k)``, ``tau_off (n, N)`` from kinematics and grips;
        ``ref`` (``(3,)`` or ``(n, 3)``, world) is the reference point, default the scene's."""
        dt = grip_pos.dtype
        r = jnp.asarray(self.obj.to_world(self.obj.ref_point) if ref is None else ref, dt)
        r = r.reshape(-1, 3)                          # (1, 3) or (n, 3): broadcasts over grips
        n = grip_pos.shape[0]
        k = self.k
        blocks_g, rows_jt, offs = [], [], []
        for i, arm in enumerate(self.arms):
            jac, grav = kin[i]
            R = grip_rot[:, i]
            p = grip_pos[:, i]
            z = jnp.zeros((n, 3, 3), dt)
            blocks_g.append(jnp.concatenate([
                jnp.concatenate([R, z], axis=-1),
                jnp.concatenate([_skew(p - r) @ R, R], axis=-1)], axis=-2))
            jt = jnp.concatenate([jnp.swapaxes(jac[:, :3], -1, -2) @ R,
                                  jnp.swapaxes(jac[:, 3:], -1, -2) @ R], axis=-1)
            row = [jnp.zeros((n, arm.dof, 6), dt)] * k
            row[i] = jt
            rows_jt.append(jnp.concatenate(row, axis=-1))
            offs.append(grav)
        return (jnp.concatenate(blocks_g, axis=-1), jnp.concatenate(rows_jt, axis=-2),
                jnp.concatenate(offs, axis=-1))

    def _kin_jit(self, q):
        """:meth:`_kinematics_impl`, compiled once per distinct scene (by contents)."""
        return _kinematics_jit(self, q)

    def _asm_jit(self, kin, grip_pos, grip_rot):
        """:meth:`_assemble_impl` with the scene's reference point, compiled once per distinct
        scene (by contents)."""
        return _assemble_jit(self, kin, grip_pos, grip_rot)

    def kinematics(self, candidates: Candidates):
        """Jitted kinematics of every arm: a tuple of ``(J_i (n, 6, dof_i), g_i (n, dof_i))``."""
        self.check_candidates(candidates)
        dt = self._dtype()
        return self._kin_jit(tuple(jnp.asarray(qi, dt) for qi in candidates.q))

    def assemble(self, kin, candidates: Candidates):
        """Jitted LP data from :meth:`kinematics` output: ``(G, J^T, tau_offset)``."""
        dt = self._dtype()
        return self._asm_jit(kin, jnp.asarray(candidates.grip_pos, dt),
                             jnp.asarray(candidates.grip_rot, dt))

    def candidate_arrays(self, candidates: Candidates):
        """Kinematics and the candidate-dependent LP data (jitted).

        Returns:
          ``(G (n, 6, 6k), J^T (n, N, 6k), tau_offset (n, N))``.
        """
        return self.assemble(self.kinematics(candidates), candidates)

    def problems_from_arrays(self, arrays, external_wrench, *,
                             per_candidate: bool = False) -> GraspProblem:
        """A :class:`GraspProblem` from :meth:`candidate_arrays` output and external wrenches.

        Args:
          arrays: ``(G (n, 6, 6k), J^T (n, N, 6k), tau_off (n, N))``.
          external_wrench: Shape ``(6,)`` (batch ``(n,)``) or ``(P, 6)`` (batch ``(n, P)``),
            or with ``per_candidate=True`` shape ``(n, 6)`` (batch ``(n,)``): one per candidate,
            or ``(n, P, 6)`` (batch ``(n, P)``): ``P`` per candidate.
        """
        return problems_from_arrays(arrays, external_wrench, self.limits(),
                                    per_candidate=per_candidate)

    def limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(tau_lo, tau_hi, w_lo, w_hi)``: :meth:`torque_limits` and :meth:`wrench_box`."""
        return self.torque_limits() + self.wrench_box()

    def grasp_problems(self, candidates: Candidates, operation) -> GraspProblem:
        """The margin LPs of every candidate under every force of the operation.

        Args:
          candidates: :class:`Candidates` with ``n`` entries.
          operation: a :class:`~jaxstab.ForcefulOperation` (``P = 1``) or
            :class:`~jaxstab.ConicOperation` (``P = n_primitives``).

        Returns:
          A :class:`GraspProblem` with batch shape ``(n, P)`` (fields materialized at full
          batch shape).
        """
        check_operation(operation)
        return self.problems_from_arrays(self.candidate_arrays(candidates),
                                         self.external_wrenches(operation))

    def apex_problems(self, candidates: Candidates) -> GraspProblem:
        """The LPs at the conic model's apex (zero operation force: weight only), batch ``(n,)``."""
        return self.problems_from_arrays(self.candidate_arrays(candidates), self.weight_wrench())

    # ------------------------------------------------------------------ sampling

    def grip_poses(self, params, pose=None) -> tuple[Array, Array]:
        """World grip poses from face parameters.

        A grip at ``(p, R)`` in the object frame (:meth:`Face.grip_frames`) is at
        ``(p_o + R_o p, R_o R)`` in the world, ``(p_o, R_o)`` the object's pose.

        Args:
          params: Shape ``(n, k, 3)``: ``(a, b, roll)`` per arm on its face (see
            :meth:`Face.grip_frames`).
          pose: Optional object pose ``(pos (n, 3) or (3,), rot (n, 3, 3) or (3, 3))`` in
            place of the scene's, possibly traced.

        Returns:
          ``(grip_pos (n, k, 3), grip_rot (n, k, 3, 3))``, world frame.
        """
        params = jnp.asarray(params)
        if params.ndim != 3 or params.shape[1:] != (self.k, 3):
            raise ValueError(f"params: expected shape (n, {self.k}, 3), got {tuple(params.shape)}")
        dt = params.dtype
        po, Ro = self._pose_arrays(pose, dt)
        ps, rs = [], []
        for i, fi in enumerate(self.arm_faces):
            p, r = self.obj.faces[fi].grip_frames(params[:, i, 0], params[:, i, 1], params[:, i, 2])
            if pose is None:
                ps.append(po[None] + p @ Ro.T)
            else:
                ps.append(po + jnp.einsum("...ij,...j->...i", Ro, p))
            rs.append(Ro @ r)
        return jnp.stack(ps, axis=1), jnp.stack(rs, axis=1)

    def sample_grip_params(self, n: int, key) -> Array:
        """Uniform grip parameters ``(n, k, 3)`` on each arm's face: position and roll."""
        cols = []
        keys = jax.random.split(key, self.k)
        dt = self._dtype()
        for i, fi in enumerate(self.arm_faces):
            f = self.obj.faces[fi]
            u = jax.random.uniform(keys[i], (n, 3), dtype=dt)
            lo = jnp.asarray([-f.half_size[0], -f.half_size[1], f.roll_range[0]], dt)
            hi = jnp.asarray([f.half_size[0], f.half_size[1], f.roll_range[1]], dt)
            cols.append(lo[None] + u * (hi - lo)[None])
        return jnp.stack(cols, axis=1)

    def sample_candidates(self, n: int, key, *, fill: bool = False, max_rounds: int = 20,
                          ik_tol: Optional[float] = None) -> Candidates:
        """Random grasps on the graspable faces, with joint angles from batched DLS IK.

        Each arm's grip point is uniform on its face (``arm_faces``), its roll uniform in the
        face's ``roll_range``. IK (:func:`jaxstab._ik.solve_ik`) runs for all arms; candidates
        whose IK missed ``ik_tol`` in position (m) or orientation (rad), or whose joints leave
        their limits, are dropped and counted in the result's ``n_dropped_ik`` and
        ``n_dropped_limits`` (``n_requested`` is the number drawn).

        Args:
          n: Number of candidates to draw (``fill=False``) or to return (``fill=True``: draws
            more rounds until ``n`` are kept, at most ``max_rounds`` rounds).
          key: a ``jax.random`` key.
          ik_tol: Tolerance (default ``ik_options['tol']`` or 1e-5).

        Returns:
          :class:`Candidates`; every kept candidate's tool poses equal its grip poses to
          ``ik_tol``.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n: expected an integer >= 1, got {n!r}")
        n = int(n)
        opts = dict(self.ik_options)
        tol = float(ik_tol if ik_tol is not None else opts.pop("tol", 1e-5))
        opts.pop("tol", None)
        parts: list[Candidates] = []
        kept = 0
        for rnd in range(max_rounds if fill else 1):
            key, k_params, k_ik = jax.random.split(key, 3)
            want = n - kept
            draw = want if not fill or rnd == 0 else int(min(4 * want, max(
                want * parts[0].n_requested / max(parts[0].n, 1) * 1.2 + 8, want)))
            part = self._sample_once(draw, k_params, k_ik, tol, opts)
            if fill and part.n > want:
                part = dataclasses.replace(part[:want], n_requested=part.n_requested,
                                           n_dropped_ik=part.n_dropped_ik,
                                           n_dropped_limits=part.n_dropped_limits)
            parts.append(part)
            kept += part.n
            if kept >= n:
                break
        return Candidates.concatenate(parts) if len(parts) > 1 else parts[0]

    def _sample_once(self, n, k_params, k_ik, tol, opts, detail: bool = False):
        """One round of :meth:`sample_candidates`; with ``detail`` also each arm's IK answers
        for every drawn grip (``q``, ``pos_err``, ``rot_err``, ``converged``,
        ``within_limits``, numpy) and the grip poses ``(gp, gr)``."""
        params = self.sample_grip_params(n, k_params)
        gp, gr = self.grip_poses(params)
        qs, ok_ik, ok_lim = [], np.ones(n, bool), np.ones(n, bool)
        per_arm = []
        keys = jax.random.split(k_ik, self.k)
        for i, arm in enumerate(self.arms):
            q, pe, re, conv = solve_ik(arm, gp[:, i], gr[:, i], keys[i], tol=tol, **opts)
            lo, hi = arm.joint_limits
            lim = np.all((q >= lo - 1e-6) & (q <= hi + 1e-6), axis=-1)
            ok_lim &= lim
            ok_ik &= conv
            qs.append(q)
            per_arm.append(dict(q=q, pos_err=pe, rot_err=re, converged=conv, within_limits=lim))
        keep = ok_ik & ok_lim
        dt = self._dtype()
        idx = np.flatnonzero(keep)
        cands = Candidates(
            q=tuple(jnp.asarray(q[idx], dt) for q in qs),
            grip_pos=jnp.asarray(np.asarray(gp)[idx], dt),
            grip_rot=jnp.asarray(np.asarray(gr)[idx], dt),
            n_requested=n, n_dropped_ik=int(np.sum(~ok_ik)),
            n_dropped_limits=int(np.sum(ok_ik & ~ok_lim)))
        if detail:
            return cands, per_arm, (np.asarray(gp), np.asarray(gr))
        return cands

    # ------------------------------------------------------------------ check

    def check(self, n: int = 16, key=None, *, operation=None,
              torque_sources: Optional[Sequence[str]] = None) -> "SceneReport":
        """Checks the scene on a few sampled grips and reports what looks wrong.

        For ``n`` grips drawn as :meth:`sample_candidates` draws them (IK per arm, with the
        scene's IK options):

        * **reachability** of each arm's face: how many grips its IK reached, the residuals
          (position m, orientation rad) and how many ended beyond the joint limits;
        * **the tool frame against the face normal**, on the grips each arm reached: the
          angle between the tool's z axis and the face's inward normal ``-n`` (zero up to the
          IK's tolerance, since the IK puts z into the face) and the angle between ``-n`` and
          the tool's *approach*, the direction from the last joint's anchor to the tool point
          (the way the gripper points, whatever its frame says). A warning when the approach
          is more than 30 degrees off z for every reachable grip: the tool frame does not
          follow the grip-frame convention (z into the face), as the Kinova
          ``j2s6s200_end_effector`` frame (x along the approach) or a ROS ``ee_link``; the
          warning says which ``tool_offset`` turns z onto the approach;
        * **torque limits**: per arm where they come from (``model file``: the robot file's
          actuator ranges or URDF efforts; ``given``: passed as ``torque_limits``, or the
          ``torque_sources`` labels; ``none``), their range, and warnings for joints
          without limits;
        * **gravity**: on or off, its vector and the object's weight; a warning when an
          arm's model gravity differs from the scene's;
        * **stability**: the margins (:func:`jaxstab.screen`) of the grips every arm reached
          under ``operation``, and a warning when none holds.

        Args:
          n: Grips to draw (``>= 1``).
          key: a ``jax.random`` key or an integer seed (default ``PRNGKey(0)``).
          operation: the operation of the stability part (default the scene's, if any).
          torque_sources: Optional label per arm for limits that are not the model file's
            (the command line passes ``"scene file (robot[i].torque_max)"``).

        Returns:
          A :class:`SceneReport` (``print`` it).

        Raises:
          ValueError: a bad ``n``, ``operation`` or ``torque_sources``.
        """
        return _check_scene(self, n, key, operation, torque_sources)

    # ------------------------------------------------------------------ defaults

    def default_operation(self, n_primitives: Optional[int] = None):
        """The scene's default operation (for :func:`jaxstab.scenes.dual_arm_board`: drilling
        into the board's top face), optionally with another number of primitives.

        Raises:
          ValueError: the scene was built without ``operation``.
        """
        if self._operation is None:
            raise ValueError("operation: this scene was built without a default operation")
        op = self._operation
        if n_primitives is not None and isinstance(op, ConicOperation):
            op = op.with_primitives(n_primitives)
        return op


def _scene_from_state(state: dict) -> Scene:
    scene = object.__new__(Scene)
    for name, value in state.items():
        if name == "ik_options":
            value = types.MappingProxyType(dict(value))
        object.__setattr__(scene, name, value)
    return scene


@functools.partial(jax.jit, static_argnums=0)
def _kinematics_jit(scene: Scene, q):
    return scene._kinematics_impl(q)


@functools.partial(jax.jit, static_argnums=0)
def _assemble_jit(scene: Scene, kin, grip_pos, grip_rot):
    return scene._assemble_impl(kin, grip_pos, grip_rot)


# ------------------------------------------------------------------------------ scene check

# The approach (last joint -> tool point) more than this far from the tool's z axis is reported.
APPROACH_TOL_DEG = 30.0
_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0),
         "+z": (0, 0, 1), "-z": (0, 0, -1)}
# tool_offset rpy_deg (R = Rz Ry Rx) whose z axis is the named axis of the old tool frame.
_TURN_RPY = {"+x": (0, 90, 0), "-x": (0, -90, 0), "+y": (-90, 0, 0), "-y": (90, 0, 0),
             "-z": (180, 0, 0), "+z": (0, 0, 0)}


@dataclasses.dataclass(frozen=True, eq=False)
class SceneReport:
    """What :meth:`Scene.check` found. ``print(report)`` gives a readable summary.

    Attributes:
      facts: Lines of what the check measured.
      warnings: Lines of what looks wrong (empty when nothing does).
      arms: Per arm, a dict: ``tool``, ``face``, ``reached`` (of ``drawn``),
        ``beyond_limits``, ``pos_err`` and ``rot_err`` (median and max over the grips),
        ``approach`` (unit vector in the tool frame and its nearest axis label),
        ``approach_angle_deg`` (smallest over the reached grips), ``torque_source``.
      candidates: The drawn grips that every arm reached (:class:`Candidates`).
      margins: Shape ``(candidates.n,)``: their margins under the operation (empty without).
      operation: The operation of the stability part, or ``None``.
    """

    facts: tuple
    warnings: tuple
    arms: tuple
    candidates: Candidates
    margins: np.ndarray
    operation: object = None

    @property
    def ok(self) -> bool:
        """No warnings."""
        return not self.warnings

    def best_candidate(self) -> Optional[Candidates]:
        """The candidate with the largest margin (one entry), or ``None`` without any."""
        if self.candidates.n == 0:
            return None
        if self.margins.size != self.candidates.n:
            return self.candidates[0]
        return self.candidates[int(np.argmax(self.margins))]

    def __str__(self) -> str:
        import textwrap

        def wrap(text, first, rest):
            return textwrap.wrap(text, 100, initial_indent=first, subsequent_indent=rest)
        lines = ["scene check:"]
        for f in self.facts:
            lines += wrap(f, "  ", "      ")
        if self.warnings:
            lines.append(f"warnings ({len(self.warnings)}):")
            for w in self.warnings:
                lines += wrap(w, "  - ", "    ")
        else:
            lines.append("no warnings")
        return "\n".join(lines)


def tool_chain(arm, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arm's chain at one configuration, through MuJoCo's C kinematics (float64).

    Args:
      arm: a :class:`~jaxstab.Robot`.
      q: Shape ``(dof,)``.

    Returns:
      ``(points (dof + 2, 3), tool_pos (3,), tool_rot (3, 3))`` in the robot's (scene's) world
      frame: the root of the path (the first moving body's parent), every path joint's
      anchor, the tool point; and the tool frame.
    """
    import mujoco

    m = arm.model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[arm.qpos_indices] = np.asarray(q, np.float64)
    mujoco.mj_kinematics(m, d)
    b = arm._tool_body
    Rb = d.xmat[b].reshape(3, 3)
    pt = d.xpos[b] + Rb @ arm._tool_pos
    Rt = Rb @ arm._tool_rot
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, nm) for nm in arm.joint_names]
    root = d.xpos[int(m.body_parentid[int(m.jnt_bodyid[jids[0]])])]
    pts = np.concatenate([root[None], d.xanchor[jids], pt[None]])
    bp, bR = arm.base
    return bp + pts @ bR.T, bp + bR @ pt, bR @ Rt


def approach_axis(arm) -> tuple[np.ndarray, str]:
    """The tool's approach in its own frame: the unit vector from the last path joint's anchor
    to the tool point (the last joint's axis when they coincide), and the nearest axis label
    (``"+z"`` for a tool frame that follows the grip-frame convention)."""
    pts, pt, Rt = tool_chain(arm, arm.q_ref)
    v = Rt.T @ (pt - pts[-2])
    if np.linalg.norm(v) < 1e-3:
        import mujoco

        m = arm.model
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        mujoco.mj_kinematics(m, d)
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, arm.joint_names[-1])
        b = arm._tool_body
        v = (d.xmat[b].reshape(3, 3) @ arm._tool_rot).T @ d.xaxis[j]
    v = v / np.linalg.norm(v)
    label = max(_AXES, key=lambda k: float(np.dot(_AXES[k], v)))
    return v, label


def _torque_source(arm, given: Optional[str]) -> tuple[str, list]:
    """``(source, joints without limits)`` of an arm's torque limits."""
    lo, hi = (np.asarray(x, np.float64) for x in arm._tlim)
    none = [nm for nm, a, b in zip(arm.joint_names, lo, hi)
            if not (np.isfinite(a) and np.isfinite(b))]
    if given is not None:
        return given, none
    own_lo, own_hi = arm._torque_limits_from(arm.model, {}, None)
    same = np.isclose(lo, own_lo) & np.isclose(hi, own_hi) & np.isfinite(own_lo) & np.isfinite(own_hi)
    if np.all(same):
        return "model file", none
    if not np.any(same):
        return "given (torque_limits)", none
    mixed = ", ".join(nm for nm, s_ in zip(arm.joint_names, same) if not s_)
    return f"model file, given for {mixed}", none


def _rpy_deg_matrix(rpy_deg) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` from ``[roll, pitch, yaw]`` in degrees (the scene
    files' convention)."""
    r, p, y = np.radians(np.asarray(rpy_deg, np.float64))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _matrix_rpy_deg(R) -> list:
    """``[roll, pitch, yaw]`` (degrees, rounded to 1e-6) with ``R = Rz Ry Rx``."""
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) < 1 - 1e-9:
        roll, yaw = np.arctan2(R[2, 1], R[2, 2]), np.arctan2(R[1, 0], R[0, 0])
    else:                      # gimbal lock: put the whole turn about z into yaw
        roll, yaw = 0.0, np.arctan2(-R[0, 1], R[1, 1])
    out = [round(float(np.degrees(x)), 6) + 0.0 for x in (roll, pitch, yaw)]
    return [int(x) if x == int(x) else x for x in out]


def _angle_deg(a, b) -> np.ndarray:
    c = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _fmt_vec(v) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in np.asarray(v, np.float64)) + "]"


def _check_scene(scene: "Scene", n, key, operation, torque_sources) -> SceneReport:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    n = int(n)
    if torque_sources is not None:
        torque_sources = tuple(torque_sources)
        if len(torque_sources) != scene.k or not all(
                t is None or isinstance(t, str) for t in torque_sources):
            raise ValueError(f"torque_sources: expected {scene.k} labels (str or None, one per "
                             f"arm), got {torque_sources!r}")
    else:
        torque_sources = (None,) * scene.k
    if operation is None:
        operation = scene._operation
    if operation is not None:
        check_operation(operation)
    if key is None:
        key = jax.random.PRNGKey(0)
    elif isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        key = jax.random.PRNGKey(int(key))
    facts, warns, arms_info = [], [], []
    o = scene.obj

    # --- gravity
    if scene.gravity:
        g = scene.gravity_vector
        facts.append(f"gravity: on, {_fmt_vec(g)} m/s^2 (object weight "
                     f"{o.mass * np.linalg.norm(g):.3g} N, and the arms' gravity torques)")
        for i, arm in enumerate(scene.arms):
            ga = np.asarray(arm._gravity, np.float64)
            if not np.allclose(ga, g, atol=1e-6):
                warns.append(f"arms[{i}]: its model's gravity {_fmt_vec(ga)} m/s^2 differs from "
                             f"the scene's {_fmt_vec(g)} (the arms' gravity torques and the "
                             f"object's weight disagree); set the same vector in both")
    else:
        facts.append("gravity: off (no object weight, no gravity torques)")
    facts.append(f"object: {o.mass:g} kg at {_fmt_vec(o.pos)}, {len(o.faces)} faces "
                 f"({', '.join(f.name or str(j) for j, f in enumerate(o.faces))})")

    # --- sampled grips, IK per arm
    opts = dict(scene.ik_options)
    tol = float(opts.pop("tol", 1e-5))
    k_params, k_ik = jax.random.split(key)
    cands, per_arm, (gp, gr) = scene._sample_once(n, k_params, k_ik, tol, opts, detail=True)
    for i, (arm, info) in enumerate(zip(scene.arms, per_arm)):
        face = o.faces[scene.arm_faces[i]]
        fname = face.name or f"faces[{scene.arm_faces[i]}]"
        src, none = _torque_source(arm, torque_sources[i])
        lo, hi = (np.asarray(x, np.float64) for x in arm._tlim)
        fin = np.isfinite(lo) & np.isfinite(hi)
        rng_txt = (f"{np.min(hi[fin] - lo[fin]) / 2:.3g}..{np.max(hi[fin] - lo[fin]) / 2:.3g}"
                   if fin.any() else "-")
        facts.append(f"arms[{i}]: {arm.dof} joints, tool {arm.tool!r} ({arm.tool_kind}), grips "
                     f"face {fname!r}; torque limits from {src} (half ranges {rng_txt})")
        if none:
            warns.append(f"arms[{i}]: no torque limits for joints {', '.join(none)} (none in "
                         f"the model file and none given)")
        reached = info["converged"] & info["within_limits"]
        n_reach = int(np.sum(reached))
        beyond = int(np.sum(info["converged"] & ~info["within_limits"]))
        pe, re = info["pos_err"], info["rot_err"]
        facts.append(f"arms[{i}]: reaches {n_reach}/{n} sampled grips on {fname!r} (IK error "
                     f"median {np.median(pe):.2g} m / {np.median(re):.2g} rad, max "
                     f"{np.max(pe):.2g} m / {np.max(re):.2g} rad; {beyond} beyond the joint "
                     f"limits)")
        if n_reach == 0:
            warns.append(f"arms[{i}] reaches none of the {n} sampled grips on face {fname!r} "
                         f"(median IK error {np.median(pe):.2g} m, {np.median(re):.2g} rad; "
                         f"{beyond} only beyond the joint limits): is the face within reach, "
                         f"the base pose (base) and the object pose right?")
        elif n_reach < 0.25 * n:
            warns.append(f"arms[{i}] reaches only {n_reach} of the {n} sampled grips on face "
                         f"{fname!r}: most candidates will be dropped")
        v, label = approach_axis(arm)
        ang_z = float(_angle_deg(v, np.array([0.0, 0.0, 1.0])))
        entry = dict(tool=arm.tool, face=fname, drawn=n, reached=n_reach, beyond_limits=beyond,
                     pos_err=(float(np.median(pe)), float(np.max(pe))),
                     rot_err=(float(np.median(re)), float(np.max(re))),
                     approach=(v, label), approach_angle_deg=float("nan"), torque_source=src)
        idx = np.flatnonzero(reached)
        if idx.size:
            inward = -(o.rot @ face.normal)
            zs, apps = [], []
            for j in idx[:8]:      # a few reached grips, through MuJoCo's C kinematics
                _, _, Rt = tool_chain(arm, info["q"][j])
                zs.append(Rt[:, 2])
                apps.append(Rt @ v)
            z_ang = _angle_deg(np.array(zs), inward)
            a_ang = _angle_deg(np.array(apps), inward)
            entry["approach_angle_deg"] = float(np.min(a_ang))
            facts.append(f"arms[{i}]: tool frame on {len(zs)} reached grips: z against the "
                         f"face's inward normal {np.max(z_ang):.2g} deg (max); approach "
                         f"(last joint -> tool point) along the tool's {label} "
                         f"({ang_z:.0f} deg from z), {np.min(a_ang):.0f} deg from the inward "
                         f"normal")
            if np.min(a_ang) > APPROACH_TOL_DEG:
                fix = ""
                if ang_z > 45:
                    # the whole tool offset that turns z onto the approach axis (composed with
                    # the offset the arm already has)
                    total = arm._offset_rot @ _rpy_deg_matrix(_TURN_RPY[label])
                    fix = (f"; tool_offset = {{ rpy_deg = {_matrix_rpy_deg(total)} }} in the "
                           f"scene file (Robot tool_offset=(pos, R) in Python) turns its z "
                           f"onto the approach")
                warns.append(
                    f"arms[{i}]: the tool frame {arm.tool!r} approaches along its {label} axis, "
                    f"not z: the grips put the tool's z axis into the face, so for none of "
                    f"the {idx.size} reachable grips does the gripper point into the face "
                    f"({np.min(a_ang):.0f} deg off at best){fix}")
        arms_info.append(entry)

    # --- stability of the grips every arm reached
    margins = np.zeros(0)
    facts.append(f"candidates: {cands.n} of {n} sampled grips reached by every arm "
                 f"({cands.n_dropped_ik} missed by the IK, {cands.n_dropped_limits} beyond the "
                 f"joint limits)")
    if operation is None:
        facts.append("stability: no operation (the scene has no default one)")
    elif cands.n:
        from jaxstab._screen import screen   # local import: the check composes screen

        res = screen(scene, cands, operation, progress=False)
        margins = np.asarray(res.margin, np.float64)
        stable = int(np.sum(res.stable))
        kind = "conic" if isinstance(operation, ConicOperation) else "idealized"
        facts.append(f"stability under the {kind} operation: {stable}/{cands.n} stable, margin "
                     f"min {np.min(margins):+.3f}, median {np.median(margins):+.3f}, max "
                     f"{np.max(margins):+.3f}")
        if stable == 0:
            warns.append(f"none of the {cands.n} reachable candidates holds under the "
                         f"operation (best margin {np.max(margins):+.3f}): limits too tight, "
                         f"the force too large, or a frame wrong?")
    return SceneReport(facts=tuple(facts), warnings=tuple(warns), arms=tuple(arms_info),
                       candidates=cands, margins=margins, operation=operation)


def problems_from_arrays(arrays, external_wrench, limits, *,
                         per_candidate: bool = False) -> GraspProblem:
    """:meth:`Scene.problems_from_arrays` with the limits given (``Scene.limits()``): traceable,
    so that building and solving a chunk's LPs can be one compiled function."""
    G, JT, off = arrays
    dt = G.dtype
    wext = jnp.asarray(external_wrench, dt)
    tlo, thi, wlo, whi = (jnp.asarray(x, dt) for x in limits)
    n = G.shape[0]
    batch: tuple[int, ...]
    if wext.ndim == 1 or per_candidate:
        batch, ex = (n,), (lambda a: a)
    else:
        batch, ex = (n, wext.shape[-2]), (lambda a: a[:, None])
    bc = lambda a, t: jnp.broadcast_to(a, batch + t)
    m, N = G.shape[-1], JT.shape[-2]
    return GraspProblem(
        grasp_matrix=bc(ex(G), (6, m)), jacobian_t=bc(ex(JT), (N, m)),
        torque_lo=bc(tlo, (N,)), torque_hi=bc(thi, (N,)),
        wrench_lo=bc(wlo, (m,)), wrench_hi=bc(whi, (m,)),
        external_wrench=bc(wext, (6,)), torque_offset=bc(ex(off), (N,)))
