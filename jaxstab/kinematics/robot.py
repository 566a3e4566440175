"""Batched kinematics of a serial chain read from a MuJoCo model: ``jaxstab.Robot``.

A :class:`Robot` is the path of joints from the model's root to one *tool* (a body, a link
that a fixed joint attaches, or a site). For a configuration ``q`` of those joints it gives

* the tool pose ``(p, R)`` in the world frame,
* the geometric Jacobian ``J`` at the tool point, world-aligned, rows ``[linear(3); angular(3)]``
  (the layout of MuJoCo's ``mj_jac`` stacked as ``[jacp; jacr]``),
* the generalized gravity force ``g(q)``, equal to MuJoCo's ``qfrc_bias`` at zero velocity.

Joints off the path (fingers, a second arm) are held at the model's reference configuration
``qpos0``; bodies downstream of a path joint count in its gravity torque whether or not they
are on the path.

Two backends share this API:

* ``backend="jax"`` (default): the chain is unrolled at trace time from the model's arrays
  (``body_pos``, ``body_quat``, ``jnt_axis``, ``jnt_pos``, masses and centres of mass). Every
  constant is folded in Python, so a joint about a coordinate axis costs a handful of scalar
  multiplies, and the whole of ``kinematics`` is one elementwise XLA fusion over the batch.
  Gravity uses the subtree centre-of-mass form: for a hinge ``j`` with world axis ``a_j``
  through the anchor ``p_j``, carrying the subtree mass ``M_j`` with centre of mass ``c_j``,

      g_j = -(a_j x (c_j - p_j)) . (M_j g)         (hinge)
      g_j = -a_j . (M_j g)                          (slide)

  with ``g`` the gravity acceleration (``opt.gravity``), which is MuJoCo's ``qfrc_bias`` sign
  (the torque the motors must supply to hold the arm still).
* ``backend="mjx"``: MJX's ``kinematics``, ``com_pos``, ``jac`` and ``rne`` on the full model,
  vmapped over the batch. Slow on a CPU; it is the reference for the fast path.

A ``Robot`` is immutable and is a pytree in the manner of MJX's models: its *leaves* are the
joint limits, the torque limits and, once it is moved (:meth:`~jaxstab.Robot.with_base`), its base pose;
its *structure* (``RobotStructure``, the pytree's static part) is everything else: the
MuJoCo model, the path's bodies and joints, the tool frame, the masses, the gravity vector, the
backend. A function compiled with robots as ordinary arguments is keyed by their structure
only: a changed limit or base pose reuses the program, and ``vmap`` and ``grad`` see the leaves.
The structure's numbers stay compile-time constants folded into the traced code (a joint about
a coordinate axis costs a handful of scalar multiplies); so does the base of a robot at its
model's frame (as loaded; :meth:`~jaxstab.Robot.without_base`): the first move of such a robot changes
its structure (one compilation), later moves do not. Robots also compare and hash by their
contents (structure and leaves: :func:`jaxstab.values.fingerprint`), for the code that keeps
taking them as static arguments.
"""

from __future__ import annotations

import importlib.resources
import math
import os
from typing import Any, Optional, Tuple, Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxstab.defaults import KINEMATICS_CHUNK
from jaxstab.kinematics.chain import unrolled_chain
from jaxstab.kinematics.loading import Body, as_pose, load_model
from jaxstab.kinematics.robot_parts import path_chain, tool_frame, torque_limits_from
from jaxstab.kinematics.robot_tree import (
    LEAVES,
    robot_flatten,
    robot_unflatten,
    structure_of,
)
from jaxstab.values import ValueEquality, fingerprint

Array = jax.Array


Pose = Tuple[Any, Any]


_BACKENDS = ("jax", "mjx")


# Batches larger than this are evaluated chunk by chunk (its home and measurement:
# jaxstab.defaults).
_CHUNK = KINEMATICS_CHUNK


class Robot(ValueEquality):
    """The joints on the path from a MuJoCo model's root to a tool, with batched kinematics.

    Build with :meth:`from_file` or :meth:`from_mujoco`. Immutable; ``with_base`` returns a new
    robot. A pytree (module docstring): the limits and a moved base are its leaves, the rest
    its static ``RobotStructure``. Equality and hash follow the contents (two loads of
    one file are equal), for use as a static argument.

    Attributes:
      dof: Number of joints on the path root -> tool (hinge or slide).
      joint_names: Their names, root first.
      joint_limits: ``(lo, hi)``, numpy arrays of shape ``(dof,)``; ``-inf``/``inf`` for
        unlimited joints.
      torque_limits: ``(lo, hi)``, numpy arrays of shape ``(dof,)`` (N·m or N). Raises
        ``ValueError`` when the model has none for some joint and none were given.
      q_ref: Shape ``(dof,)``. The model's reference configuration ``qpos0`` of the path joints.
      tool: The tool's name; ``tool_kind`` is ``"body"`` or ``"site"``.
      backend: ``"jax"`` or ``"mjx"``.
      model: The ``mujoco.MjModel`` the robot was built from (do not mutate it).
    """

    # Set once by _build / _replace (object.__setattr__); declared for readers and type checkers.
    _model: mujoco.MjModel
    _tool: str
    _tool_kind: str
    _tool_body: int
    _tool_site: int
    _tool_pos: np.ndarray  # (3,) tool point in the tool body's frame
    _tool_rot: np.ndarray  # (3, 3) tool frame in the tool body's frame
    _offset_pos: np.ndarray  # (3,) the tool_offset alone
    _offset_rot: np.ndarray  # (3, 3)
    _bodies: Tuple[Body, ...]
    _names: Tuple[str, ...]
    _qadr: np.ndarray  # (dof,) int64
    _dofadr: np.ndarray  # (dof,) int64
    _qref: np.ndarray  # (dof,)
    _jlim: Tuple[np.ndarray, np.ndarray]
    _tlim: Tuple[np.ndarray, np.ndarray]
    _gravity: np.ndarray  # (3,)
    _base_pos: np.ndarray  # (3,)
    _base_rot: np.ndarray  # (3, 3)
    _backend: str
    _mjx_cache: dict

    def __init__(self, *args, **kwargs):
        raise TypeError("use Robot.from_file(...) or Robot.from_mujoco(...)")

    # ----------------------------------------------------------------------- construction

    @classmethod
    def from_file(
        cls,
        path: Union[str, os.PathLike],
        tool: str,
        tool_offset: Optional[Pose] = None,
        torque_limits: Optional[Tuple[Any, Any]] = None,
        backend: str = "jax",
    ) -> "Robot":
        """Loads a URDF or MJCF file through MuJoCo.

        URDF meshes (``package://`` or unresolvable paths) and visuals are dropped before loading,
        inertials are kept, and links attached by fixed joints are kept as bodies so that they can
        be used as tools. Torque limits default to the URDF ``effort`` or the MJCF actuator force
        ranges.

        Args:
          path: A ``.urdf`` or MJCF ``.xml`` file.
          tool: Name of a body (link) or site.
          tool_offset: Optional pose ``(pos (3,), rot (3, 3))`` in the tool frame that moves the
            tool point and frame.
          torque_limits: Optional ``(lo, hi)``, each broadcastable to ``(dof,)``; overrides the
            file's limits.
          backend: ``"jax"`` (fast, default) or ``"mjx"`` (reference).

        Raises:
          FileNotFoundError: ``path`` does not exist.
          ValueError: the file does not parse, or ``tool`` names nothing in it.
        """
        model, efforts = load_model(path)
        return cls._build(model, tool, tool_offset, torque_limits, backend, efforts)

    @classmethod
    def from_mujoco(
        cls,
        model: mujoco.MjModel,
        tool: str,
        tool_offset: Optional[Pose] = None,
        torque_limits: Optional[Tuple[Any, Any]] = None,
        backend: str = "jax",
    ) -> "Robot":
        """Builds a robot from a compiled ``mujoco.MjModel``; arguments as :meth:`from_file`."""
        if not isinstance(model, mujoco.MjModel):
            raise ValueError(f"model: expected a mujoco.MjModel, got {type(model).__name__}")
        return cls._build(model, tool, tool_offset, torque_limits, backend, {})

    @classmethod
    def from_pytorch_kinematics(
        cls, chain, tool=None, tool_offset=None, torque_limits=None, masses=None, backend="jax"
    ) -> "Robot":
        """Builds a robot from a ``pytorch_kinematics`` ``Chain`` or ``SerialChain``.

        Joint axes, origins and limits and the effort limits are the chain's, so ``fk`` and
        ``jacobian`` equal ``chain.forward_kinematics`` and ``chain.jacobian`` (world = the
        chain's root frame). Chains carry no inertia: give ``masses`` for gravity torques.

        Args:
          chain: the chain (its tensors are read once, in float64).
          tool: a frame name; default a ``SerialChain``'s end frame.
          tool_offset, torque_limits, backend: as :meth:`from_file`.
          masses: ``{frame name: mass}`` or ``{frame name: (mass, com (3,) in the frame)}``
            (kg, m); other frames are massless. ``None``: no masses, and
            :meth:`gravity_torque` (or a ``Scene`` with gravity on) raises ``ValueError``
            (:meth:`kinematics` still answers, its gravity torques zero).
        """
        from jaxstab.kinematics.torch_chain import robot_from_chain

        return robot_from_chain(cls, chain, tool, tool_offset, torque_limits, masses, backend)

    @classmethod
    def _build(cls, model, tool, tool_offset, torque_limits, backend, efforts) -> "Robot":
        if backend not in _BACKENDS:
            raise ValueError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
        kind, tool_body, sid, site_pos, site_rot = tool_frame(model, tool)
        off_pos, off_rot = as_pose(tool_offset, "tool_offset")
        path = path_chain(model, tool_body, tool)
        self = object.__new__(cls)
        fields = dict(
            _model=model,
            _tool=tool,
            _tool_kind=kind,
            _tool_body=tool_body,
            _tool_site=sid if kind == "site" else -1,
            # Tool frame in the tool body's frame: site pose composed with the offset.
            _tool_pos=site_pos + site_rot @ off_pos,
            _tool_rot=site_rot @ off_rot,
            # The tool_offset alone (relative to the site frame, or the body frame for a body tool).
            _offset_pos=off_pos,
            _offset_rot=off_rot,
            _bodies=path.bodies,
            _names=path.names,
            _qadr=path.qadr,
            _dofadr=path.dofadr,
            _qref=path.qref,
            _jlim=path.joint_limits,
            _gravity=np.array(model.opt.gravity, dtype=np.float64),
            _base_static=True,
            _base_pos=np.zeros(3),
            _base_rot=np.eye(3),
            _backend=backend,
            _mjx_cache={},
            _tlim=torque_limits_from(model, path.names, efforts, torque_limits),
        )
        for k, v in fields.items():
            object.__setattr__(self, k, v)
        return self

    def _torque_limits_from(self, model, efforts, given):
        """The torque limits that ``model`` (and ``efforts``, ``given``) give this robot's
        joints (``robot_parts.torque_limits_from``)."""
        return torque_limits_from(model, self._names, efforts, given)

    def __setattr__(self, name, value):
        raise AttributeError("Robot is immutable; use with_base(...) for a moved copy")

    def __getstate__(self):
        # pickling: the structure (which holds the model once more) is made again on first use
        return {k: v for k, v in self.__dict__.items() if k != "_static"}

    def _replace(self, **kw) -> "Robot":
        new = object.__new__(type(self))
        structural = any(k not in LEAVES for k in kw)
        drop = ("_digest", "_static", "_mjx_cache") if structural else ("_digest",)
        for k, v in self.__dict__.items():
            if k not in drop:
                object.__setattr__(new, k, v)
        if structural:
            object.__setattr__(new, "_mjx_cache", {})
        for k, v in kw.items():
            object.__setattr__(new, k, v)
        return new

    def _fingerprint(self) -> bytes:
        """SHA-256 digest of the robot's contents: its structure (``RobotStructure``:
        the MuJoCo model, path, tool frame, backend) and its leaves (base, gravity, limits);
        computed once. Concrete robots only (a traced leaf raises ``TypeError``)."""
        d = self.__dict__.get("_digest")
        if d is None:
            st = structure_of(self)
            d = fingerprint(st.digest(), [self.__dict__[k] for k in LEAVES])
            object.__setattr__(self, "_digest", d)
        return d

    # == and hash: ValueEquality's, from the fingerprint above

    def __repr__(self) -> str:
        return (
            f"Robot(dof={self.dof}, tool={self._tool!r} ({self._tool_kind}), "
            f"backend={self._backend!r}, joints={list(self._names)})"
        )

    # ----------------------------------------------------------------------- properties

    @property
    def dof(self) -> int:
        """Number of joints on the path root -> tool."""
        return len(self._names)

    @property
    def has_masses(self) -> bool:
        """False for a chain built without masses (:meth:`from_pytorch_kinematics`)."""
        return bool(self.__dict__.get("_has_masses", True))

    @property
    def joint_names(self) -> Tuple[str, ...]:
        """Names of the path joints, root first."""
        return self._names

    @property
    def joint_limits(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, each ``(dof,)``; ``-inf`` / ``inf`` for unlimited joints."""
        return _copy(self._jlim[0]), _copy(self._jlim[1])

    @property
    def torque_limits(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, each ``(dof,)``: the joint torque (force) limits.

        Raises:
          ValueError: some path joint has no limit in the file and none were given.
        """
        lo, hi = self._tlim
        if _traced(lo, hi):  # (checked on the concrete robot it came from)
            return lo, hi
        missing = [
            n for n, l, h in zip(self._names, lo, hi) if not (np.isfinite(l) and np.isfinite(h))
        ]
        if missing:
            raise ValueError(
                f"torque_limits: the model gives no torque limits for joints {missing}; pass "
                "torque_limits=(lo, hi) to Robot.from_file / Robot.from_mujoco"
            )
        return lo.copy(), hi.copy()

    @property
    def q_ref(self) -> np.ndarray:
        """Shape ``(dof,)``: the model's reference configuration of the path joints."""
        return self._qref.copy()

    @property
    def tool(self) -> str:
        return self._tool

    @property
    def tool_kind(self) -> str:
        return self._tool_kind

    @property
    def backend(self) -> str:
        return self._backend

    @property
    def model(self) -> mujoco.MjModel:
        return self._model

    @property
    def base(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(pos, rot)`` of the model's world frame in this robot's world frame."""
        return _copy(self._base_pos), _copy(self._base_rot)

    @property
    def qpos_indices(self) -> np.ndarray:
        """Indices of the path joints in the model's ``qpos``."""
        return self._qadr.copy()

    @property
    def dof_indices(self) -> np.ndarray:
        """Indices of the path joints in the model's ``qvel`` / ``qfrc``."""
        return self._dofadr.copy()

    @property
    def base_is_leaf(self) -> bool:
        """True once the robot is moved (:meth:`with_base`), its base pose then a pytree
        leaf; false for a robot at its model's frame (as loaded), whose identity base is
        folded into its static structure."""
        return not self.__dict__.get("_base_static", False)

    def with_backend(self, backend: str) -> "Robot":
        """The same robot computed by another backend (``"jax"`` or ``"mjx"``)."""
        if backend not in _BACKENDS:
            raise ValueError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
        return self._replace(_backend=backend)

    def with_base(self, pos, rot) -> "Robot":
        """A robot whose world frame is moved: the model's world sits at ``(pos, rot)``.

        ``fk`` and ``jacobian`` of the result are expressed in the new world frame. Gravity keeps
        the vector of the model's ``opt.gravity`` *in the new world frame* (so an arm mounted
        upside down feels gravity along its own +z). Composes with an earlier ``with_base``.

        Args:
          pos: Shape ``(3,)``.
          rot: Shape ``(3, 3)``, a rotation matrix.
        """
        if _traced(pos, rot, self._base_pos, self._base_rot):  # (no checks on traced values)
            tp, tr = jnp.asarray(pos), jnp.asarray(rot)
            if self.__dict__.get("_base_static"):
                return self._replace(_base_static=False, _base_pos=tp, _base_rot=tr)
            return self._replace(_base_pos=tp + tr @ self._base_pos, _base_rot=tr @ self._base_rot)
        p, r = as_pose((pos, rot), "with_base")
        if self.__dict__.get("_base_static"):
            return self._replace(_base_static=False, _base_pos=p, _base_rot=r)
        return self._replace(_base_pos=p + r @ self._base_pos, _base_rot=r @ self._base_rot)

    def without_base(self) -> "Robot":
        """The robot at its model's world frame (no base pose, as loaded): the identity base
        is part of its static structure rather than a pytree leaf, and compiled code folds
        it in."""
        return self._replace(_base_static=True, _base_pos=np.zeros(3), _base_rot=np.eye(3))

    def with_leaves(self, **leaves) -> "Robot":
        """A copy with some pytree leaves replaced, unchecked (traced values allowed):
        ``base=(pos, rot)`` (replacing the base, not composing), ``joint_limits`` and
        ``torque_limits`` ``(lo, hi)`` each ``(dof,)``. For code that
        varies a robot inside ``jit``, ``vmap`` or ``grad``; eager code should prefer the
        checked constructors and :meth:`with_base`."""
        names = {"joint_limits": "_jlim", "torque_limits": "_tlim"}
        kw: dict = {}
        for name, value in leaves.items():
            if name == "base":
                kw.update(_base_static=False, _base_pos=value[0], _base_rot=value[1])
            elif name in names:
                kw[names[name]] = tuple(value)
            else:
                raise ValueError(
                    f"with_leaves: unknown leaf {name!r}; expected some of "
                    f"{['base'] + sorted(names)}"
                )
        return self._replace(**kw)

    # ----------------------------------------------------------------------- evaluation

    def _check_q(self, q):
        q = jnp.asarray(q)
        if q.ndim == 0 or q.shape[-1] != self.dof:
            raise ValueError(
                f"q: expected shape (..., {self.dof}) for the {self.dof} joints {list(self._names)}, "
                f"got shape {tuple(q.shape)}"
            )
        if not jnp.issubdtype(q.dtype, jnp.floating):
            q = q.astype(jnp.result_type(float))
        return q

    def kinematics(self, q) -> Tuple[Array, Array, Array, Array]:
        """Tool pose, Jacobian and gravity torque in one traversal of the chain.

        Args:
          q: Shape ``(..., dof)``.

        Returns:
          ``(pos, rot, jac, gravity_torque)`` of shapes ``(..., 3)``, ``(..., 3, 3)``,
          ``(..., 6, dof)`` and ``(..., dof)``, in the dtype of ``q``.
        """
        q = self._check_q(q)
        if self._backend == "mjx":
            from jaxstab.kinematics import mjx_backend as _mjx_backend

            return _mjx_backend.kinematics(self, q, want_gravity=True)
        return self._jax_eval(q, want_jac=True, want_gravity=True)

    def fk(self, q) -> Tuple[Array, Array]:
        """Tool frame in the world frame: ``(pos (..., 3), rot (..., 3, 3))``."""
        q = self._check_q(q)
        if self._backend == "mjx":
            from jaxstab.kinematics import mjx_backend as _mjx_backend

            return _mjx_backend.kinematics(self, q, want_gravity=False)[:2]
        return self._jax_eval(q, want_jac=False, want_gravity=False)[:2]

    def jacobian(self, q) -> Array:
        """Geometric Jacobian at the tool point, world-aligned: shape ``(..., 6, dof)``.

        Rows ``0:3`` map joint velocities to the tool point's linear velocity, rows ``3:6`` to the
        angular velocity (MuJoCo's ``mj_jac`` ``[jacp; jacr]``).
        """
        q = self._check_q(q)
        if self._backend == "mjx":
            from jaxstab.kinematics import mjx_backend as _mjx_backend

            return _mjx_backend.kinematics(self, q, want_gravity=False)[2]
        return self._jax_eval(q, want_jac=True, want_gravity=False)[2]

    def gravity_torque(self, q) -> Array:
        """Generalized gravity force on the path joints, shape ``(..., dof)``.

        Equal to MuJoCo's ``qfrc_bias`` at zero velocity: ``g(q) = -sum_b J_b(q)^T m_b g`` over
        every body ``b`` downstream of a path joint (off-path bodies included), i.e. the torque the
        joints must apply to hold the configuration still.
        """
        if not self.has_masses:
            raise ValueError(
                "gravity: this robot was built from a pytorch_kinematics chain without masses; "
                "pass masses= to Robot.from_pytorch_kinematics, or turn gravity off"
            )
        q = self._check_q(q)
        if self._backend == "mjx":
            from jaxstab.kinematics import mjx_backend as _mjx_backend

            return _mjx_backend.kinematics(self, q, want_gravity=True)[3]
        return self._jax_eval(q, want_jac=False, want_gravity=True)[3]

    def _jax_eval(self, q, want_jac: bool, want_gravity: bool):
        batch = q.shape[:-1]
        n = math.prod(batch)
        if n <= _CHUNK:
            return self._jax_chain(q, want_jac, want_gravity)
        flat = q.reshape((n, self.dof))
        chunks = -(-n // _CHUNK)
        pad = chunks * _CHUNK - n
        if pad:
            flat = jnp.concatenate([flat, jnp.zeros((pad, self.dof), q.dtype)], axis=0)
        outs = jax.lax.map(
            lambda x: self._jax_chain(x, want_jac, want_gravity),
            flat.reshape((chunks, _CHUNK, self.dof)),
        )

        def unchunk(a):
            if a is None:
                return None
            a = a.reshape((chunks * _CHUNK,) + a.shape[2:])
            return a[:n].reshape(batch + a.shape[1:])

        return tuple(unchunk(a) for a in outs)

    def _jax_chain(self, q, want_jac: bool, want_gravity: bool):
        return unrolled_chain(self, q, want_jac, want_gravity)


jax.tree_util.register_pytree_node(
    Robot, robot_flatten, lambda st, children: robot_unflatten(Robot, st, children)
)


def _traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def _copy(x):
    return x.copy() if isinstance(x, np.ndarray) else x


def default_dual_arm_path() -> str:
    """Path of the shipped dual-Panda MJCF (``jaxstab/assets/dual_panda.xml``)."""
    ref = importlib.resources.files("jaxstab").joinpath("assets", "dual_panda.xml")
    return str(ref)


def load_dual_arm(backend: str = "jax") -> Tuple[Robot, Robot]:
    """The shipped two-Panda model: ``(left, right)`` robots with tools ``left_tool``, ``right_tool``.

    Both share one MuJoCo model and one world frame; the arms' bases sit at ``y = -0.6`` (left)
    and ``y = +0.6`` (right), facing each other. Each tool is the Panda hand's TCP (z out of the
    gripper, 0.1034 m beyond the hand flange).
    """
    model, _ = load_model(default_dual_arm_path())
    left = Robot.from_mujoco(model, tool="left_tool", backend=backend)
    right = Robot.from_mujoco(model, tool="right_tool", backend=backend)
    return left, right
