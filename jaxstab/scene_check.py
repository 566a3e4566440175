"""``jaxstab.check_scene``: what a scene's robots can reach and hold, reported before a long screen."""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax
import numpy as np

from jaxstab.problems.collision import check_collisions
from jaxstab.problems.operations import ConicOperation, check_operation
from jaxstab.problems.sanity import arm_reach, operation_messages, scene_messages
from jaxstab.problems.scene import Scene
from jaxstab.problems.scene_parts import Candidates

# The approach (last joint -> tool point) more than this far from the tool's z axis is reported.
APPROACH_TOL_DEG = 30.0


_AXES = {
    "+x": (1, 0, 0),
    "-x": (-1, 0, 0),
    "+y": (0, 1, 0),
    "-y": (0, -1, 0),
    "+z": (0, 0, 1),
    "-z": (0, 0, -1),
}


# tool_offset rpy_deg (R = Rz Ry Rx) whose z axis is the named axis of the old tool frame.
_TURN_RPY = {
    "+x": (0, 90, 0),
    "-x": (0, -90, 0),
    "+y": (-90, 0, 0),
    "-y": (90, 0, 0),
    "-z": (180, 0, 0),
    "+z": (0, 0, 0),
}


@dataclasses.dataclass(frozen=True, eq=False)
class SceneReport:
    """What :func:`~jaxstab.check_scene` found. ``print(report)`` gives a readable summary.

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
      collision: Shape ``(candidates.n,)``, bool: which of them collide
        (:func:`jaxstab.check_collisions`), or ``None``.
    """

    facts: tuple
    warnings: tuple
    arms: tuple
    candidates: Candidates
    margins: np.ndarray
    operation: object = None
    collision: Optional[np.ndarray] = None

    @property
    def ok(self) -> bool:
        """No warnings."""
        return not self.warnings

    def best_candidate(self) -> Optional[Candidates]:
        """The candidate with the largest margin (one entry) among those that do not collide
        (among all when every one does), or ``None`` without any."""
        if self.candidates.n == 0:
            return None
        clear = np.ones(self.candidates.n, bool)
        if self.collision is not None and not np.all(self.collision):
            clear = ~np.asarray(self.collision, bool)
        if self.margins.size != self.candidates.n:
            return self.candidates[int(np.argmax(clear))]
        return self.candidates[int(np.argmax(np.where(clear, self.margins, -np.inf)))]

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
    none = [
        nm for nm, a, b in zip(arm.joint_names, lo, hi) if not (np.isfinite(a) and np.isfinite(b))
    ]
    if given is not None:
        return given, none
    own_lo, own_hi = arm._torque_limits_from(arm.model, {}, None)
    same = (
        np.isclose(lo, own_lo) & np.isclose(hi, own_hi) & np.isfinite(own_lo) & np.isfinite(own_hi)
    )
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
    else:  # gimbal lock: put the whole turn about z into yaw
        roll, yaw = 0.0, np.arctan2(-R[0, 1], R[1, 1])
    out = [round(float(np.degrees(x)), 6) + 0.0 for x in (roll, pitch, yaw)]
    return [int(x) if x == int(x) else x for x in out]


def _angle_deg(a, b) -> np.ndarray:
    c = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _fmt_vec(v) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in np.asarray(v, np.float64)) + "]"


def check_scene(
    scene: "Scene",
    n: int = 16,
    key=None,
    *,
    operation=None,
    torque_sources: Optional[Sequence[Optional[str]]] = None,
) -> SceneReport:
    """Checks ``scene`` on a few sampled grips and reports what looks wrong.

    For ``n`` grips drawn as :meth:`~jaxstab.Scene.sample_candidates` draws them (IK per arm, with the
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
      under ``operation``, and a warning when none holds; **collisions** of those grips
      (:func:`jaxstab.check_collisions`) and **physical sanity** (:class:`jaxstab.PhysicalSanityWarning`).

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
    n, key, operation, sources = _checked(scene, n, key, operation, torque_sources)
    o = scene.obj
    # physical sanity (scale, face normals, the operation against the object)
    warns = list(scene_messages(scene.arms, o, scene.arm_faces))
    if operation is not None:
        reach = max(arm_reach(a)[0] for a in scene.arms)
        warns += operation_messages(o, operation, reach)
    facts, more = _scene_report(scene)
    warns += more
    # sampled grips, IK per arm
    opts = dict(scene.ik_options)
    tol = float(opts.pop("tol", 1e-5))
    k_params, k_ik = jax.random.split(key)
    cands, per_arm, (gp, gr) = scene._sample_once(n, k_params, k_ik, tol, opts, detail=True)
    arms_info = []
    for i, info in enumerate(per_arm):
        arm_facts, arm_warns, entry = _arm_report(scene, i, info, sources[i], n)
        facts += arm_facts
        warns += arm_warns
        arms_info.append(entry)
    # stability of the grips every arm reached
    facts.append(
        f"candidates: {cands.n} of {n} sampled grips reached by every arm "
        f"({cands.n_dropped_ik} missed by the IK, {cands.n_dropped_limits} beyond the "
        f"joint limits)"
    )
    coll = None
    if cands.n:
        coll = check_collisions(scene, cands)
        facts.append(f"collisions: {coll.summary()}")
        if coll.n and np.any(coll.collides):
            warns.append(
                f"{100 * coll.fraction:.0f}% of the reachable candidates collide: "
                f"{coll.summary()}; sample_candidates(..., collisions='drop') leaves them "
                f"out (check the base poses and the object's pose if most do)"
            )
    margins = _stability_report(scene, cands, operation, facts, warns)
    return SceneReport(
        facts=tuple(facts),
        warnings=tuple(warns),
        arms=tuple(arms_info),
        candidates=cands,
        margins=margins,
        operation=operation,
        collision=None if coll is None else coll.collides,
    )


def _checked(scene, n, key, operation, torque_sources):
    """:func:`~jaxstab.check_scene`'s arguments checked, with their defaults: ``(n, key, operation,
    torque source labels per arm)``; a ``ValueError`` naming a bad one."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    n = int(n)
    if torque_sources is not None:
        torque_sources = tuple(torque_sources)
        if len(torque_sources) != scene.k or not all(
            t is None or isinstance(t, str) for t in torque_sources
        ):
            raise ValueError(
                f"torque_sources: expected {scene.k} labels (str or None, one per "
                f"arm), got {torque_sources!r}"
            )
    sources: Sequence[Optional[str]] = (
        (None,) * scene.k if torque_sources is None else tuple(torque_sources)
    )
    if operation is None:
        operation = scene._operation
    if operation is not None:
        check_operation(operation)
    if key is None:
        key = jax.random.PRNGKey(0)
    elif isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        key = jax.random.PRNGKey(int(key))
    return n, key, operation, sources


def _scene_report(scene) -> tuple[list, list]:
    """``(facts, warnings)`` of the scene itself: its gravity (against each arm model's),
    the object, and the environment's supports, fixtures and placements."""
    facts, warns = [], []
    o = scene.obj
    if scene.gravity:
        g = scene.gravity_vector
        facts.append(
            f"gravity: on, {_fmt_vec(g)} m/s^2 (object weight "
            f"{o.mass * np.linalg.norm(g):.3g} N, and the arms' gravity torques)"
        )
        for i, arm in enumerate(scene.arms):
            ga = np.asarray(arm._gravity, np.float64)
            if not np.allclose(ga, g, atol=1e-6):
                warns.append(
                    f"arms[{i}]: its model's gravity {_fmt_vec(ga)} m/s^2 differs from "
                    f"the scene's {_fmt_vec(g)} (the arms' gravity torques and the "
                    f"object's weight disagree); set the same vector in both"
                )
    else:
        facts.append("gravity: off (no object weight, no gravity torques)")
    facts.append(
        f"object: {o.mass:g} kg at {_fmt_vec(o.pos)}, {len(o.faces)} faces "
        f"({', '.join(f.name or str(j) for j, f in enumerate(o.faces))})"
    )
    env = getattr(scene, "environment", None)
    if env is not None:  # supports, fixtures, placements
        env_facts, env_warns = env.placement_report((o.pos, o.rot))
        facts += env_facts
        warns += env_warns
    return facts, warns


def _arm_report(scene, i: int, info: dict, source: Optional[str], n: int):
    """``(facts, warnings, entry)`` of arm ``i`` (``entry``: its :attr:`~jaxstab.SceneReport.arms`
    dict) from its IK on the ``n`` sampled grips (``info``): its torque limits, its reach
    and its tool frame against the face."""
    arm = scene.arms[i]
    face = scene.obj.faces[scene.arm_faces[i]]
    fname = face.name or f"faces[{scene.arm_faces[i]}]"
    facts, warns, src = _limits_report(arm, i, source, fname)
    reached = info["converged"] & info["within_limits"]
    n_reach = int(np.sum(reached))
    beyond = int(np.sum(info["converged"] & ~info["within_limits"]))
    pe, re = info["pos_err"], info["rot_err"]
    facts.append(
        f"arms[{i}]: reaches {n_reach}/{n} sampled grips on {fname!r} (IK error "
        f"median {np.median(pe):.2g} m / {np.median(re):.2g} rad, max "
        f"{np.max(pe):.2g} m / {np.max(re):.2g} rad; {beyond} beyond the joint "
        f"limits)"
    )
    if n_reach == 0:
        warns.append(
            f"arms[{i}] reaches none of the {n} sampled grips on face {fname!r} "
            f"(median IK error {np.median(pe):.2g} m, {np.median(re):.2g} rad; "
            f"{beyond} only beyond the joint limits): is the face within reach, "
            f"the base pose (base) and the object pose right?"
        )
    elif n_reach < 0.25 * n:
        warns.append(
            f"arms[{i}] reaches only {n_reach} of the {n} sampled grips on face "
            f"{fname!r}: most candidates will be dropped"
        )
    v, label = approach_axis(arm)
    entry = dict(
        tool=arm.tool,
        face=fname,
        drawn=n,
        reached=n_reach,
        beyond_limits=beyond,
        pos_err=(float(np.median(pe)), float(np.max(pe))),
        rot_err=(float(np.median(re)), float(np.max(re))),
        approach=(v, label),
        approach_angle_deg=float("nan"),
        torque_source=src,
    )
    idx = np.flatnonzero(reached)
    if idx.size:
        inward = -(scene.obj.rot @ face.normal)
        entry["approach_angle_deg"] = _approach_report(
            arm, i, (v, label), [info["q"][j] for j in idx[:8]], idx.size, inward, facts, warns
        )
    return facts, warns, entry


def _limits_report(arm, i: int, source: Optional[str], fname: str):
    """``(facts, warnings, source)`` of arm ``i``'s torque limits: where they come from
    (:func:`_torque_source`), their half ranges, the joints without any."""
    src, none = _torque_source(arm, source)
    lo, hi = (np.asarray(x, np.float64) for x in arm._tlim)
    fin = np.isfinite(lo) & np.isfinite(hi)
    rng_txt = (
        f"{np.min(hi[fin] - lo[fin]) / 2:.3g}..{np.max(hi[fin] - lo[fin]) / 2:.3g}"
        if fin.any()
        else "-"
    )
    facts = [
        f"arms[{i}]: {arm.dof} joints, tool {arm.tool!r} ({arm.tool_kind}), grips "
        f"face {fname!r}; torque limits from {src} (half ranges {rng_txt})"
    ]
    warns = []
    if none:
        warns.append(
            f"arms[{i}]: no torque limits for joints {', '.join(none)} (none in "
            f"the model file and none given)"
        )
    return facts, warns, src


def _approach_report(arm, i: int, approach, qs, n_reached: int, inward, facts, warns) -> float:
    """Appends the facts (and the warning) of arm ``i``'s tool frame on a few of its
    ``n_reached`` reached grips (joints ``qs``, through MuJoCo's C kinematics) against the
    face's inward normal ``inward``; ``approach``: :func:`approach_axis`'s ``(v, label)``.
    Returns the smallest angle of the approach to the normal."""
    v, label = approach
    ang_z = float(_angle_deg(v, np.array([0.0, 0.0, 1.0])))
    zs, apps = [], []
    for q in qs:
        _, _, Rt = tool_chain(arm, q)
        zs.append(Rt[:, 2])
        apps.append(Rt @ v)
    z_ang = _angle_deg(np.array(zs), inward)
    a_ang = _angle_deg(np.array(apps), inward)
    facts.append(
        f"arms[{i}]: tool frame on {len(zs)} reached grips: z against the "
        f"face's inward normal {np.max(z_ang):.2g} deg (max); approach "
        f"(last joint -> tool point) along the tool's {label} "
        f"({ang_z:.0f} deg from z), {np.min(a_ang):.0f} deg from the inward "
        f"normal"
    )
    if np.min(a_ang) > APPROACH_TOL_DEG:
        fix = ""
        if ang_z > 45:
            # the whole tool offset that turns z onto the approach axis (composed with
            # the offset the arm already has)
            total = arm._offset_rot @ _rpy_deg_matrix(_TURN_RPY[label])
            fix = (
                f"; tool_offset = {{ rpy_deg = {_matrix_rpy_deg(total)} }} in the "
                f"scene file (Robot tool_offset=(pos, R) in Python) turns its z "
                f"onto the approach"
            )
        warns.append(
            f"arms[{i}]: the tool frame {arm.tool!r} approaches along its {label} axis, "
            f"not z: the grips put the tool's z axis into the face, so for none of "
            f"the {n_reached} reachable grips does the gripper point into the face "
            f"({np.min(a_ang):.0f} deg off at best){fix}"
        )
    return float(np.min(a_ang))


def _stability_report(scene, cands: Candidates, operation, facts, warns) -> np.ndarray:
    """Appends the facts (and the warning) of the candidates' margins under ``operation``
    (:func:`jaxstab.screen`); returns the margins (empty without an operation or a
    candidate)."""
    if operation is None:
        facts.append("stability: no operation (the scene has no default one)")
        return np.zeros(0)
    if not cands.n:
        return np.zeros(0)
    from jaxstab.screening import screen

    res = screen(scene, cands, operation, progress=False)
    margins = np.asarray(res.margin, np.float64)
    stable = int(np.sum(res.stable))
    kind = "conic" if isinstance(operation, ConicOperation) else "idealized"
    facts.append(
        f"stability under the {kind} operation: {stable}/{cands.n} stable, margin "
        f"min {np.min(margins):+.3f}, median {np.median(margins):+.3f}, max "
        f"{np.max(margins):+.3f}"
    )
    if stable == 0:
        warns.append(
            f"none of the {cands.n} reachable candidates holds under the "
            f"operation (best margin {np.max(margins):+.3f}): limits too tight, "
            f"the force too large, or a frame wrong?"
        )
    return margins
