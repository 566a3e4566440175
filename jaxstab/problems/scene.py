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
import types
from collections.abc import Mapping
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.problems.grasp import GraspProblem, problems_from_arrays
from jaxstab.problems.operations import ConicOperation, check_operation
from jaxstab.problems import scene_wrenches
from jaxstab.problems.scene_parts import (
    checked_scene_parts,
    Candidates,
    HeldObject,
    arr,
    check_finite_rows,
    skew,
)
from jaxstab.kinematics import native as _native_kin
from jaxstab.values import to_device
from jaxstab.problems.scene_tree import (
    SceneStructure,
    array_module,
    scene_digest,
    scene_flatten,
    scene_unflatten,
    structure_of,
)

Array = jax.Array


class Scene:
    """Arms, a held object, one grip per arm, and gravity.

    A scene is a value: immutable (assigning an attribute raises
    ``dataclasses.FrozenInstanceError``; :meth:`replace` returns a changed, validated copy),
    and equal to any scene with the same contents, with the hash of those contents (the
    robots' models, tools and bases, the object and its faces, the grips, gravity, the IK
    options and the default operation; a fingerprint computed once, at construction).

    A scene is also a pytree: its leaves are the arms' (:class:`~jaxstab.Robot`: joint and
    torque limits, moved bases), the grips' wrench boxes and the gravity vector; the rest is
    its static ``SceneStructure``. The compiled programs that take the scene as an
    argument (:func:`jaxstab.grasp_margin`, the kinematics and LP assembly of
    :meth:`candidate_arrays`) are keyed by the structure: a changed limit, base pose, grip box
    or gravity vector reuses the program, and ``jax.vmap`` or ``jax.grad`` may vary them
    (build the varied scene with :meth:`with_leaves`, which checks nothing and accepts traced
    values). Those that take it as a static argument (:func:`jaxstab.refine`) are keyed by its
    contents.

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
    arms: tuple  # Robot per arm, base poses applied
    obj: HeldObject
    grips: tuple  # Grip per arm
    arm_faces: tuple  # int per arm: its face in obj.faces
    gravity: bool
    gravity_vector: np.ndarray  # (3,), read-only
    ik_options: Mapping[str, Any]  # read-only
    _operation: Any
    _digest: bytes

    def __init__(
        self,
        arms,
        obj: HeldObject,
        grips,
        arm_faces,
        *,
        base_poses=None,
        gravity: bool = True,
        gravity_vector=(0.0, 0.0, -9.81),
        ik_options: Optional[dict] = None,
        operation=None,
    ):
        arms, grips, arm_faces, ik_view = checked_scene_parts(
            arms, obj, grips, arm_faces, base_poses, ik_options, operation, gravity
        )
        gravity_vector = arr("gravity_vector", gravity_vector, (3,))
        try:
            digest = scene_digest(
                arms, obj, grips, arm_faces, gravity, gravity_vector, ik_view, operation
            )
        except TypeError as e:
            raise ValueError(
                f"Scene: expected concrete (host) values in every argument: {e}"
            ) from None
        for name, value in (
            ("arms", arms),
            ("obj", obj),
            ("grips", grips),
            ("arm_faces", arm_faces),
            ("gravity", bool(gravity)),
            ("gravity_vector", gravity_vector),
            ("ik_options", ik_view),
            ("_operation", operation),
            ("_digest", digest),
        ):
            object.__setattr__(self, name, value)

    def _content_digest(self) -> bytes:
        """The fingerprint of every content (the structure and the leaves' values)."""
        return scene_digest(
            self.arms, self.obj, self.grips, self.arm_faces, self.gravity,
            self.gravity_vector, self.ik_options, self._operation,
        )  # fmt: skip

    def __getattr__(self, name):
        # (a scene rebuilt from its pytree leaves computes its digest when first asked;
        # a traced one has none: TypeError)
        if name == "_digest":
            d = self._content_digest()
            object.__setattr__(self, "_digest", d)
            return d
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name, value):
        raise dataclasses.FrozenInstanceError(
            f"Scene is immutable: cannot assign {name!r}; use scene.replace({name}=...) for a "
            f"changed copy"
        )

    def __delattr__(self, name):
        raise dataclasses.FrozenInstanceError(f"Scene is immutable: cannot delete {name!r}")

    def __reduce__(self):
        # pickling: the read-only view of the IK options travels as a dict
        state = dict(self.__dict__, ik_options=dict(self.ik_options))
        state.pop("_structure", None)  # (made again on first use)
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
        return (
            f"Scene(k={self.k}, dof={[a.dof for a in self.arms]}, "
            f"tools={[a.tool for a in self.arms]}, arm_faces={list(self.arm_faces)}, "
            f"gravity={self.gravity}, digest={self._digest.hex()[:12]})"
        )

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
        kw = dict(
            arms=self.arms,
            obj=self.obj,
            grips=self.grips,
            arm_faces=self.arm_faces,
            gravity=self.gravity,
            gravity_vector=self.gravity_vector,
            ik_options=dict(self.ik_options),
            operation=self._operation,
        )
        unknown = sorted(set(changes) - set(kw) - {"base_poses"})
        if unknown:
            raise ValueError(
                f"replace: unknown scene arguments {unknown}; expected some of "
                f"{sorted(kw) + ['base_poses']}"
            )
        kw.update(changes)
        return Scene(**kw)

    def with_leaves(self, *, arms=None, grips=None, gravity_vector=None) -> "Scene":
        """A copy with some pytree leaves replaced, unchecked (traced values allowed): the
        arms (robots of the same structures, e.g. from :meth:`jaxstab.Robot.with_leaves` or
        :meth:`~jaxstab.Robot.with_base`), the grips (:class:`~jaxstab.Grip` pytrees) or the
        gravity vector ``(3,)``. For code that varies a scene inside ``jit``, ``vmap`` or
        ``grad``; eager code should prefer the checked :meth:`replace`."""
        leaves = [
            self.arms if arms is None else tuple(arms),
            self.grips if grips is None else tuple(grips),
            self.gravity_vector if gravity_vector is None else gravity_vector,
        ]
        return scene_unflatten(self.structure, leaves)

    def torque_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, each ``(n,)``: every arm's joint-torque limits, arm by arm (JAX
        arrays where some are traced)."""
        lims = [a.torque_limits for a in self.arms]
        xp = array_module(*(x for l in lims for x in l))
        return xp.concatenate([l[0] for l in lims]), xp.concatenate([l[1] for l in lims])

    def wrench_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, each ``(6k,)``: the grips' wrench boxes, grip frames (JAX arrays
        where some are traced)."""
        his = [g.wrench_hi for g in self.grips]
        hi = array_module(*his).concatenate(his)
        return -hi, hi

    @property
    def structure(self) -> "SceneStructure":
        """The scene's static part as a pytree (what compiled functions that take the scene
        as an argument are keyed by): everything but the arms' and grips' leaves and the
        gravity vector."""
        return structure_of(self)

    def _dtype(self):
        return jnp.result_type(float)

    def weight_wrench(self, pose=None):
        """Shape ``(6,)``: the object's weight about the reference point, world (zero if off).

        Args:
          pose: Optional object pose ``(pos (..., 3), rot (..., 3, 3))`` in place of the
            scene's, possibly traced; then the result is a JAX array of shape ``(..., 6)``.
        """
        return scene_wrenches.weight_wrench(self, pose)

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
        return scene_wrenches.operation_wrenches(self, operation, pose)

    def external_wrenches(self, operation, pose=None):
        """Shape ``(P, 6)``: operation wrenches plus the weight (when gravity is on).

        With ``pose`` or a traced operation: a JAX array ``(..., P, 6)`` (see
        :meth:`operation_wrenches`)."""
        return scene_wrenches.external_wrenches(self, operation, pose)

    def force_to_wrench_matrix(self, operation, pose=None):
        """Shape ``(6, 3)``: ``d w_ext / d f`` for a force ``f`` (object frame) at the
        operation's point: ``[R_o ; [(x_w - r)]_x R_o]``.

        With ``pose`` or a traced operation: a JAX array ``(..., 6, 3)``."""
        return scene_wrenches.force_to_wrench_matrix(self, operation, pose)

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
            raise ValueError(
                f"candidates.q: expected {self.k} arrays (one per arm), got {len(candidates.q)}"
            )
        for i, (qi, a) in enumerate(zip(candidates.q, self.arms)):
            s = tuple(jnp.shape(qi))
            if s != (n, a.dof):
                raise ValueError(f"candidates.q[{i}]: expected shape ({n}, {a.dof}), got {s}")
        fields = [(f"q[{i}]", qi) for i, qi in enumerate(candidates.q)]
        for name, x in fields + [
            ("grip_pos", candidates.grip_pos),
            ("grip_rot", candidates.grip_rot),
        ]:
            check_finite_rows(f"candidates.{name}", x)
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
        r = r.reshape(-1, 3)  # (1, 3) or (n, 3): broadcasts over grips
        n = grip_pos.shape[0]
        k = self.k
        blocks_g, rows_jt, offs = [], [], []
        for i, arm in enumerate(self.arms):
            jac, grav = kin[i]
            R = grip_rot[:, i]
            p = grip_pos[:, i]
            z = jnp.zeros((n, 3, 3), dt)
            blocks_g.append(
                jnp.concatenate(
                    [
                        jnp.concatenate([R, z], axis=-1),
                        jnp.concatenate([skew(p - r) @ R, R], axis=-1),
                    ],
                    axis=-2,
                )
            )
            jt = jnp.concatenate(
                [jnp.swapaxes(jac[:, :3], -1, -2) @ R, jnp.swapaxes(jac[:, 3:], -1, -2) @ R],
                axis=-1,
            )
            row = [jnp.zeros((n, arm.dof, 6), dt)] * k
            row[i] = jt
            rows_jt.append(jnp.concatenate(row, axis=-1))
            offs.append(grav)
        return (
            jnp.concatenate(blocks_g, axis=-1),
            jnp.concatenate(rows_jt, axis=-2),
            jnp.concatenate(offs, axis=-1),
        )

    def _kin_jit(self, q):
        """:meth:`_kinematics_impl`, compiled once per scene structure (the scene a pytree
        argument: changed limits, bases or grip boxes reuse the program)."""
        return kinematics_jit(jax.tree_util.tree_map(to_device, self), q)

    def _asm_jit(self, kin, grip_pos, grip_rot):
        """:meth:`_assemble_impl` with the scene's reference point, compiled once per scene
        structure."""
        return _assemble_jit(jax.tree_util.tree_map(to_device, self), kin, grip_pos, grip_rot)

    def kinematics(self, candidates: Candidates):
        """Per arm ``(J_i (n, 6, dof_i), g_i (n, dof_i))``: native where
        :func:`jaxstab.kinematics.native.arms_kinematics` applies, else jitted JAX."""
        self.check_candidates(candidates)
        dt = self._dtype()
        out = _native_kin.arms_kinematics(self.arms, candidates.q, self.gravity, dt)
        return out or self._kin_jit(tuple(jnp.asarray(qi, dt) for qi in candidates.q))

    def assemble(self, kin, candidates: Candidates):
        """Jitted LP data from :meth:`kinematics` output: ``(G, J^T, tau_offset)``."""
        dt = self._dtype()
        return self._asm_jit(
            kin, jnp.asarray(candidates.grip_pos, dt), jnp.asarray(candidates.grip_rot, dt)
        )

    def candidate_arrays(self, candidates: Candidates):
        """Kinematics and the candidate-dependent LP data (jitted).

        Returns:
          ``(G (n, 6, 6k), J^T (n, N, 6k), tau_offset (n, N))``.
        """
        return self.assemble(self.kinematics(candidates), candidates)

    def problems_from_arrays(
        self, arrays, external_wrench, *, per_candidate: bool = False
    ) -> GraspProblem:
        """A :class:`GraspProblem` from :meth:`candidate_arrays` output and external wrenches.

        Args:
          arrays: ``(G (n, 6, 6k), J^T (n, N, 6k), tau_off (n, N))``.
          external_wrench: Shape ``(6,)`` (batch ``(n,)``) or ``(P, 6)`` (batch ``(n, P)``),
            or with ``per_candidate=True`` shape ``(n, 6)`` (batch ``(n,)``): one per candidate,
            or ``(n, P, 6)`` (batch ``(n, P)``): ``P`` per candidate.
        """
        return problems_from_arrays(
            arrays, external_wrench, self.limits(), per_candidate=per_candidate
        )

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
        return self.problems_from_arrays(
            self.candidate_arrays(candidates), self.external_wrenches(operation)
        )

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
        po, Ro = scene_wrenches.pose_arrays(self, pose, dt)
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

    def sample_candidates(
        self, n: int, key, *, fill: bool = False, max_rounds: int = 20,
        ik_tol: Optional[float] = None, collisions: str = "flag", block: Optional[int] = None,
    ) -> Candidates:  # fmt: skip
        """Random grasps on the graspable faces, with joint angles from batched DLS IK.

        Each arm's grip point is uniform on its face (``arm_faces``), its roll uniform in the
        face's ``roll_range``. IK (:func:`jaxstab.kinematics.ik.solve_ik`) runs for all arms
        from their seed tables (:mod:`jaxstab.problems.ik_seeds`; ``ik_options={"seed_table":
        False}``: from the middle of the limits); candidates whose IK missed ``ik_tol`` in
        position (m) or orientation (rad), or whose joints leave their limits, are dropped and
        counted in ``n_dropped_ik``, ``n_dropped_limits`` (``n_requested``: the number drawn);
        drawn in blocks of ``block`` (default :data:`jaxstab.defaults.SAMPLE_BLOCK`) with keys
        of their own (those of :func:`jaxstab.screen_stream`).

        Args:
          n: Number of candidates to draw (``fill=False``) or to return (``fill=True``: draws
            more rounds until ``n`` are kept, at most ``max_rounds`` rounds).
          key: a ``jax.random`` key.
          ik_tol: Tolerance (default ``ik_options['tol']`` or 1e-5).
          collisions: ``"flag"`` (default: ``collision`` marks the candidates that
            :func:`jaxstab.check_collisions` finds colliding), ``"drop"`` (counted in
            ``n_dropped_collision``) or ``"off"``.

        Returns:
          :class:`Candidates`; every kept candidate's tool poses equal its grip poses to ``ik_tol``.
        """
        # (local import: sampling uses the scene's methods, the scene delegates to it)
        from jaxstab.problems.sampling import sample_candidates

        return sample_candidates(self, n, key, fill, max_rounds, ik_tol, collisions, block)

    def _sample_once(self, n, k_params, k_ik, tol, opts, detail: bool = False):
        """One round of :meth:`sample_candidates`; with ``detail`` also each arm's IK answers
        for every drawn grip (``q``, ``pos_err``, ``rot_err``, ``converged``,
        ``within_limits``, numpy) and the grip poses ``(gp, gr)``."""
        from jaxstab.problems.sampling import sample_once

        return sample_once(self, n, k_params, k_ik, tol, opts, detail)

    # ------------------------------------------------------------------ check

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


jax.tree_util.register_pytree_node(Scene, scene_flatten, scene_unflatten)


def _scene_from_state(state: dict) -> Scene:
    scene = object.__new__(Scene)
    for name, value in state.items():
        if name == "_structure":
            continue
        if name == "ik_options":
            value = types.MappingProxyType(dict(value))
        object.__setattr__(scene, name, value)
    return scene


@jax.jit
def kinematics_jit(scene: Scene, q):
    return scene._kinematics_impl(q)


@jax.jit
def _assemble_jit(scene: Scene, kin, grip_pos, grip_rot):
    return scene._assemble_impl(kin, grip_pos, grip_rot)
