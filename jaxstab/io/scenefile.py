"""Scene files: a :class:`~jaxstab.Scene` and its named operations from TOML, :func:`~jaxstab.load_scene`.

The format is documented key by key in ``docs/scene_files.md``; the shipped default scene is
``jaxstab/assets/dual_arm_board.toml`` (the same scene as :func:`jaxstab.scenes.dual_arm_board`).

Conventions of the file:

* Lengths in m, forces in N, torques in N·m, masses in kg, angles in **degrees** (keys ending
  in ``_deg``).
* A pose is ``pos = [x, y, z]`` and ``rpy_deg = [roll, pitch, yaw]``: fixed-axis X-Y-Z angles,
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (the URDF ``rpy`` convention, in degrees).
* Paths (robot files) are relative to the scene file's folder.

Every problem in a file is reported as one :class:`SceneFileError` that names the file, the
key (``robot[1].tool``, ``object.mass``, ``operation.drill.half_angle_deg``) and what is wrong.
"""

from __future__ import annotations

import difflib
import math
import os
from typing import Any, Optional

import numpy as np

from jaxstab.io.arm_file import read_grip, read_robots
from jaxstab.io.environment_file import ENVIRONMENT_KEYS, read_environment

__all__ = ["SceneFileError", "load_scene", "default_scene_path", "rpy_deg_to_matrix"]

_SIDES = {"+x": 0, "-x": 0, "+y": 1, "-y": 1, "+z": 2, "-z": 2}
# Keys of the file's top level (not tables): TOML puts a key written after a [table] header
# into that table, so finding one in a table means it was written too late.
_TOP_KEYS = ("gravity", "default_operation")
# Every key of the format (docs/scene_files.md), whatever its table: a missing required key is
# blamed on a close unknown spelling only when that spelling is valid nowhere.
ALL_KEYS = frozenset(
    _TOP_KEYS
    + (
        "robot",
        "object",
        "grip",
        "operation",
        "ik",
        "file",
        "tool",
        "face",
        "base",
        "tool_offset",
        "torque_max",
        "pos",
        "rpy_deg",
        "mass",
        "size",
        "com",
        "ref_point",
        "name",
        "side",
        "half_size",
        "offset",
        "centre",
        "normal",
        "u",
        "roll_deg",
        "force_max",
        "type",
        "point",
        "force",
        "axis",
        "magnitude",
        "half_angle_deg",
        "n_primitives",
        "iterations",
        "restarts",
        "tol",
    )
    + ENVIRONMENT_KEYS
)


class SceneFileError(ValueError):
    """A scene file that cannot be loaded: ``str(e)`` is ``"FILE: key 'KEY': PROBLEM"``.

    Attributes:
      path: The scene file, as given.
      key: The dotted key (``"object.mass"``, ``"robot[0].file"``), or ``""`` for the whole file.
      problem: What is wrong, one line.
    """

    def __init__(self, path: str, key: str, problem: str):
        self.path, self.key, self.problem = str(path), key, " ".join(str(problem).split())
        where = f"key '{key}': " if key else ""
        super().__init__(f"{self.path}: {where}{self.problem}")


def default_scene_path() -> str:
    """Path of the shipped ``dual_arm_board.toml``."""
    import importlib.resources

    return str(importlib.resources.files("jaxstab").joinpath("assets", "dual_arm_board.toml"))


def rpy_deg_to_matrix(rpy_deg) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` from ``[roll, pitch, yaw]`` in degrees, shape ``(3, 3)``."""
    r, p, y = (math.radians(float(a)) for a in rpy_deg)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


# ----------------------------------------------------------------------------- reading keys


class _Reader:
    """Typed access to one TOML table, with errors naming the file and the dotted key."""

    def __init__(self, path: str, table: dict, prefix: str):
        self.path, self.table, self.prefix = path, table, prefix
        self.used: set = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def fail(self, name: str, problem: str):
        raise SceneFileError(self.path, self.key(name) if name else self.prefix, problem)

    def has(self, name: str) -> bool:
        return name in self.table

    def raw(self, name: str, default: Any = ..., required: bool = False):
        self.used.add(name)
        if name not in self.table:
            if required or default is ...:
                # A misspelt key (half_angle for half_angle_deg) is the usual cause: name it.
                close = difflib.get_close_matches(name, self._unread(), n=1, cutoff=0.6)
                if close:
                    self.fail(
                        close[0], f"unknown key; did you mean '{name}'? ('{name}' is required here)"
                    )
                self.fail(name, "missing (required)")
            return default
        return self.table[name]

    def _unread(self) -> list:
        """Keys of this table not read so far and valid nowhere in the format."""
        return [k for k in self.table if k not in self.used and k not in ALL_KEYS]

    def number(
        self,
        name: str,
        default: Any = ...,
        *,
        positive=False,
        nonneg=False,
        integer=False,
        lo=None,
        hi=None,
    ):
        v = self.raw(name, default)
        if v is None or (v is default and name not in self.table):
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.fail(
                name,
                f"expected {'an integer' if integer else 'a number'}, got {_type(v)} {_show(v)}",
            )
        if integer and not isinstance(v, int):
            self.fail(name, f"expected an integer, got {_show(v)}")
        if not math.isfinite(v):
            self.fail(name, f"must be finite (got {_show(v)})")
        if positive and not v > 0:
            self.fail(name, f"must be positive (got {_show(v)})")
        if nonneg and not v >= 0:
            self.fail(name, f"must be non-negative (got {_show(v)})")
        if lo is not None and v < lo:
            self.fail(name, f"must be >= {lo} (got {_show(v)})")
        if hi is not None and v > hi:
            self.fail(name, f"must be <= {hi} (got {_show(v)})")
        return v

    def vector(self, name: str, n: int, default: Any = ..., *, nonneg=False, nonzero=False):
        v = self.raw(name, default)
        if name not in self.table:
            return None if v is None else np.asarray(v, np.float64)
        if (
            not isinstance(v, list)
            or len(v) != n
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)
        ):
            self.fail(name, f"expected a list of {n} numbers, got {_show(v)}")
        a = np.asarray(v, np.float64)
        if not np.all(np.isfinite(a)):
            self.fail(name, f"must be finite (got {_show(v)})")
        if nonneg and np.any(a < 0):
            self.fail(name, f"every entry must be non-negative (got {_show(v)})")
        if nonzero and np.linalg.norm(a) < 1e-12:
            self.fail(name, f"must be a nonzero vector (got {_show(v)})")
        return a

    def string(self, name: str, default: Any = ..., choices=None):
        v = self.raw(name, default)
        if name not in self.table:
            return v
        if not isinstance(v, str):
            self.fail(name, f"expected a string, got {_type(v)} {_show(v)}")
        if choices is not None and v not in choices:
            self.fail(name, f"must be one of {', '.join(repr(c) for c in choices)} (got {v!r})")
        return v

    def sub(self, name: str, required: bool = False) -> Optional["_Reader"]:
        v = self.raw(name, None if not required else ...)
        if v is None:
            return None
        if not isinstance(v, dict):
            self.fail(name, f"expected a table, got {_type(v)} {_show(v)}")
        return _Reader(self.path, v, self.key(name))

    def tables(self, name: str, required: bool = False) -> list:
        """An array of tables ``[[name]]``: a list of readers keyed ``name[i]``."""
        v = self.raw(name, None if not required else ...)
        if v is None:
            return []
        if isinstance(v, dict):
            v = [v]
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            self.fail(name, f"expected an array of tables ([[{self.key(name)}]]), got {_show(v)}")
        if required and not v:
            self.fail(name, "expected at least one entry")
        return [_Reader(self.path, t, f"{self.key(name)}[{i}]") for i, t in enumerate(v)]

    def pose(self):
        """``(pos, rot)`` from ``pos`` and ``rpy_deg`` of this table (both default to zero)."""
        pos = self.vector("pos", 3, [0.0, 0.0, 0.0])
        for bad in ("rpy", "quat", "quaternion", "rot", "euler"):
            if bad in self.table:
                self.fail(
                    bad,
                    "orientations are given as rpy_deg = [roll, pitch, yaw] "
                    "(degrees, R = Rz Ry Rx)",
                )
        rpy = self.vector("rpy_deg", 3, [0.0, 0.0, 0.0])
        return pos, rpy_deg_to_matrix(rpy)

    def finish(self, extra_ok=()):
        """Unknown keys are errors (they are usually typos): the message suggests the closest
        known key, and says so when a top-level key was written after a table."""
        for k in self.table:
            if k not in self.used and k not in extra_ok:
                known = sorted(self.used | set(extra_ok))
                if self.prefix and k in _TOP_KEYS:
                    base = self.prefix.split("[")[0]
                    header = f"[[{base}]]" if "[" in self.prefix else f"[{base}]"
                    self.fail(
                        k,
                        f"'{k}' is a top-level key, but it comes after the {header} "
                        f"table header, so TOML puts it in that table: top-level "
                        f"keys must come before the first table of the file",
                    )
                close = difflib.get_close_matches(k, known, n=1, cutoff=0.6)
                hint = f"did you mean '{close[0]}'? " if close else ""
                self.fail(k, f"unknown key ({hint}known here: {', '.join(known) or '-'})")


def _type(v) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a table",
    }.get(type(v), type(v).__name__)


def _show(v) -> str:
    s = repr(v) if isinstance(v, str) else str(v).replace("'", "")
    if isinstance(v, float) and v.is_integer():
        s = str(int(v))
    return s if len(s) <= 80 else s[:77] + "..."


# ----------------------------------------------------------------------------- the loader


def load_scene(path):
    """Loads a scene file.

    Args:
      path: A TOML scene file (see ``docs/scene_files.md``).

    Returns:
      ``(scene, operations)``: the :class:`~jaxstab.Scene` (its default operation set to the
      file's ``default_operation``, else the first operation) and a dict from operation name to
      :class:`~jaxstab.ConicOperation` / :class:`~jaxstab.ForcefulOperation`, in file order.

    Raises:
      SceneFileError: naming the file, the key and the problem (a ``ValueError``).
    """
    from jaxstab.problems.environment_scene import EnvironmentScene
    from jaxstab.problems.scene import Scene
    from jaxstab.problems.scene_parts import Grip

    spath = os.fspath(path)
    top = _Reader(spath, _read_toml(spath), "")
    folder = os.path.dirname(os.path.abspath(spath))
    gravity_on, gvec = _read_gravity(top)  # (needed before the robots: set in their models)
    obj, size, face_names = _read_object(top)  # (its faces resolve the robots' face names)
    gr = top.sub("grip")  # grip limits (shared; a robot may override)
    grip_default = None if gr is None else read_grip(gr, Grip)
    arms, grips, arm_faces, bases, robot_gravity = read_robots(
        top, folder, face_names, grip_default, gvec
    )
    ops, default = _read_operations(top)
    ik_options = _read_ik(top)
    env = read_environment(top, size, lambda k, e: _rewrap(spath, k, e))
    top.finish()

    if gvec is None:
        gvec = robot_gravity if robot_gravity is not None else np.array([0.0, 0.0, -9.81])
    try:
        kind, extra = (Scene, {}) if env is None else (EnvironmentScene, dict(environment=env))
        scene = kind(
            **extra,
            arms=arms,
            obj=obj,
            grips=grips,
            arm_faces=arm_faces,
            base_poses=bases if any(b is not None for b in bases) else None,
            gravity=gravity_on,
            gravity_vector=gvec,
            ik_options=ik_options,
            operation=ops[default],
        )
    except ValueError as e:
        _rewrap(spath, "", e)
    ordered = {default: ops[default], **{k: v for k, v in ops.items() if k != default}}
    return scene, ordered


def _read_toml(spath: str) -> dict:
    """The parsed TOML of a scene file; SceneFileError when it is missing or unreadable."""
    import tomllib

    if not os.path.isfile(spath):
        raise SceneFileError(spath, "", "scene file not found")
    try:
        with open(spath, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise SceneFileError(spath, "", f"not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFileError(spath, "", f"cannot read: {e}") from None


def _read_gravity(top):
    """``(gravity_on, gravity_vector)`` from the top-level ``gravity``: a boolean (no vector:
    the models' own) or a vector of 3 numbers."""
    g = top.raw("gravity", True)
    if isinstance(g, bool):
        return g, None
    if isinstance(g, list):
        gvec = top.vector("gravity", 3)
        return bool(np.linalg.norm(gvec) > 0), gvec
    top.fail("gravity", f"expected true, false or a list of 3 numbers (m/s^2), got {_show(g)}")


def _read_object(top):
    """``(obj, size, face_names)``: the ``[object]`` table as a ``HeldObject`` with its faces,
    its ``size`` (``None`` when absent) and the names of its faces, in file order."""
    from jaxstab.problems.scene_parts import Face, HeldObject

    ob = top.sub("object", required=True)
    obj_pos, obj_rot = ob.pose()
    mass = ob.number("mass", nonneg=True)
    size = ob.vector("size", 3, None, nonneg=True)
    com = ob.vector("com", 3, [0.0, 0.0, 0.0])
    ref = ob.vector("ref_point", 3, [0.0, 0.0, 0.0])
    faces, face_names = [], []
    for fr in ob.tables("face", required=True):
        faces.append(_face(fr, size, ob, Face))
        face_names.append(faces[-1].name)
    for i, nm in enumerate(face_names):
        if nm in face_names[:i]:
            raise SceneFileError(top.path, f"object.face[{i}].name", f"duplicate face name {nm!r}")
    ob.finish()
    try:
        obj = HeldObject(
            pos=obj_pos, rot=obj_rot, mass=mass, com=com, ref_point=ref, faces=tuple(faces)
        )
    except ValueError as e:
        _rewrap(top.path, "object", e)
    return obj, size, face_names


def _read_operations(top):
    """``(operations, default)``: the ``[operation.NAME]`` tables, by name in file order, and
    the name of the default one (``default_operation``, else the first)."""
    ops: dict = {}
    opt = top.sub("operation", required=True)
    for name in list(opt.table):
        o = opt.sub(name)
        ops[name] = _read_operation(o)
    if not ops:
        top.fail("operation", "expected at least one [operation.NAME] table")
    default = top.string("default_operation", next(iter(ops)))
    if default not in ops:
        top.fail(
            "default_operation",
            f"no operation named {default!r} (names: {', '.join(repr(n) for n in ops)})",
        )
    return ops, default


def _read_operation(o):
    """One ``[operation.NAME]`` table: a ``ConicOperation`` or a ``ForcefulOperation``."""
    from jaxstab.problems.operations import ConicOperation, ForcefulOperation

    kind = o.string("type", choices=("conic", "idealized"))
    point = o.vector("point", 3)
    try:
        if kind == "conic":
            axis = o.vector("axis", 3, nonzero=True)
            mag = o.number("magnitude", nonneg=True)
            half = o.number("half_angle_deg", lo=0.0)
            if not half < 90.0:
                o.fail("half_angle_deg", f"must be < 90 (got {_show(half)})")
            op = ConicOperation(
                point=point,
                axis=axis,
                magnitude=mag,
                half_angle=math.radians(half),
                n_primitives=o.number("n_primitives", 8, integer=True, lo=3),
            )
        else:
            op = ForcefulOperation(point=point, force=o.vector("force", 3))
    except ValueError as e:
        if isinstance(e, SceneFileError):
            raise
        _rewrap(o.path, o.prefix, e)
    o.finish()
    return op


def _read_ik(top) -> dict:
    """The ``[ik]`` options given (``iterations``, ``restarts``, ``tol``)."""
    ik = top.sub("ik")
    ik_options = {}
    if ik is not None:
        for k, kw in (
            ("iterations", dict(integer=True, lo=1)),
            ("restarts", dict(integer=True, lo=0)),
            ("tol", dict(positive=True)),
        ):
            v = ik.number(k, None, **kw)
            if v is not None:
                ik_options[k] = v
        ik.finish()
    return ik_options


def _rewrap(path, key, e):
    msg = " ".join(str(e).split())
    sub, sep, rest = msg.partition(": ")
    if sep and sub.replace("_", "").replace("[", "").replace("]", "").isalnum():
        key = f"{key}.{sub}" if key else sub
        msg = rest
    raise SceneFileError(path, key, msg) from None


def _face(r: _Reader, size, ob: _Reader, Face):
    name = r.string("name")
    roll = r.vector("roll_deg", 2, [-180.0, 180.0])
    if roll[0] > roll[1]:
        r.fail("roll_deg", f"expected [lo, hi] with lo <= hi (got {_show(roll.tolist())})")
    if np.any(np.abs(roll) > 360.0) or roll[1] - roll[0] > 360.0:
        r.fail(
            "roll_deg",
            f"expected [lo, hi] in degrees, each within [-360, 360] and at most "
            f"360 apart (got {_show(roll.tolist())})",
        )
    roll = (math.radians(roll[0]), math.radians(roll[1]))
    if r.has("side"):
        side = r.string("side", choices=tuple(_SIDES))
        for bad in ("centre", "normal", "u"):
            if r.has(bad):
                r.fail(
                    bad,
                    "give either side (a face of the box) or centre/normal/u "
                    "(an explicit rectangle), not both",
                )
        if size is None:
            ob.fail("size", "missing (required when a face is given by side)")
        ax = _SIDES[side]
        sign = 1.0 if side[0] == "+" else -1.0
        n = np.zeros(3)
        n[ax] = sign
        uax = 1 if ax == 0 else 0
        u = np.eye(3)[uax]
        v = np.cross(n, u)
        vax = int(np.argmax(np.abs(v)))
        full = np.array([size[uax] / 2, size[vax] / 2])
        hs = r.vector("half_size", 2, full, nonneg=True)
        offset = r.vector("offset", 2, [0.0, 0.0])
        reach = np.abs(offset) + hs
        if np.any(reach > full + 1e-9):
            r.fail(
                "half_size",
                f"the grip region (offset +- half_size = +-{_show(reach.tolist())}) "
                f"leaves the {side} face (half extents {_show(full.tolist())})",
            )
        centre = n * size[ax] / 2 + offset[0] * u + offset[1] * v
    else:
        for need in ("centre", "normal", "u", "half_size"):
            if not r.has(need):
                r.fail(
                    need, "missing (a face needs either side, or centre, normal, u and half_size)"
                )
        centre = r.vector("centre", 3)
        n = r.vector("normal", 3, nonzero=True)
        u = r.vector("u", 3, nonzero=True)
        if abs(np.dot(n, u)) > 0.999 * np.linalg.norm(n) * np.linalg.norm(u):
            r.fail("u", "must not be parallel to normal")
        hs = r.vector("half_size", 2, nonneg=True)
    r.finish()
    try:
        return Face(centre=centre, normal=n, u=u, half_size=hs, roll_range=roll, name=name)
    except ValueError as e:
        _rewrap(r.path, r.prefix, e)
