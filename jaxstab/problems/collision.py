"""Collision checks of candidate configurations with MuJoCo's collision detection.

For every candidate the arms' geometry is placed at its joint angles and MuJoCo's
``mj_collision`` is run on one model that holds every arm's pieces, the held object, the plane
the arms stand on and the scene's environment. A candidate *collides* when any of these is
reported (a contact closer than ``clearance``):

* **object**: an arm's link inside the held object. The hand (the body of the arm's last
  joint and everything attached to it: flange, gripper, fingers) touches the object by
  design at the grip and is not checked against it;
* **arms**: a piece of one arm against a piece of another (an arm is not checked against
  itself: adjacent links overlap at their joints);
* **base_plane**: a piece below the *base plane*, the plane through the lowest arm root
  (the parent of the first joint's body: the mount) normal to the scene's gravity (world
  ``+z`` without one), i.e. the floor or table the arms stand on;
* **environment**: a piece against the geometry of the arms' models that is fixed to the
  world and collides in MuJoCo (a geom with a nonzero ``contype`` or ``conaffinity``: the
  shipped model's table), or against the ``environment`` geoms given.

The pieces of an arm are, link by link (a link is the body moved by one path joint with every
body fixed to it, the tool and fingers included): the link's collision geoms (``contype`` or
``conaffinity`` nonzero) where it has some; else its primitive geoms (spheres, capsules,
ellipsoids, cylinders, boxes: a model whose geoms are all non-colliding, as the shipped dual
Panda's, keeps its shapes); else a capsule of radius ``link_radius`` from the link's joint
anchor to the next joint's anchor (to the tool point for the last link; its length taken at
the reference configuration, which a slide joint changes) -- the URDF loader
drops mesh geometry, so a URDF arm such as example-robot-data's UR5 gets capsules. A mesh
geom is replaced by its bounding box (MuJoCo's ``geom_aabb``: conservative). The arm's fixed
base (bodies that no path joint moves) is not checked.

The held object is the smallest box about its frame's origin that holds every graspable face
(as ``jaxstab show`` draws it), or the box of half extents ``object_half_size``.

A piece that touches the base plane or the environment in every one of a few random
configurations of the arms (a shoulder link resting on its mount, say) cannot tell a
candidate from another: such pairs are excluded, as MoveIt's setup assistant disables
"always in collision" pairs (an object or another arm overlapping a link in every posture is
a collision of the scene, and is reported).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
from typing import Optional, Sequence

import mujoco
import numpy as np

from jaxstab.problems.collision_kinematics import (
    ArmPieces,
    frame_z,
    qrot,
    quat_from_mat,
    quat_mul,
    quat_rotate,
    quat_z_to,
    path_frames,
)
from jaxstab.problems.collision_spheres import SpherePrecheck
from jaxstab.problems.collision_types import KINDS, CollisionResult, EnvironmentGeom
from jaxstab.problems.environment_collision import check_placed

_G = mujoco.mjtGeom
_PRIMITIVES = (
    int(_G.mjGEOM_SPHERE),
    int(_G.mjGEOM_CAPSULE),
    int(_G.mjGEOM_ELLIPSOID),
    int(_G.mjGEOM_CYLINDER),
    int(_G.mjGEOM_BOX),
)
_OBJ_BIT = 1 << 29
_ENV_BIT = 1 << 30
_MAX_ARMS = 29
# Candidates placed and checked at a time (a thread's share is cut into such pieces).
_ROWS = 2048
# Random configurations of the arms that decide which pairs are always in contact.
_ALWAYS_SAMPLES = 32


@dataclasses.dataclass
class _Arm:
    gids: np.ndarray  # geoms of the arm's model used as pieces
    boxes: np.ndarray  # (g,) bool: replaced by its bounding box (a mesh)
    hand_geom: np.ndarray  # (g,) bool
    seg: list  # capsules: (joint index, next joint index or -1 for the tool)
    hand_seg: np.ndarray  # (s,) bool
    jids: list  # the path joints' ids in the arm's model


def _ancestors(m, b) -> list:
    out = [b]
    while b != 0:
        b = int(m.body_parentid[b])
        out.append(b)
    return out


def _arm_layout(arm) -> _Arm:
    m = arm.model
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, nm) for nm in arm.joint_names]
    jbody = [int(m.jnt_bodyid[j]) for j in jids]
    link_of = {}
    for b in range(1, m.nbody):
        anc = _ancestors(m, b)
        hits = [k for k in range(len(jbody)) if jbody[k] in anc]
        if hits:
            link_of[b] = max(hits, key=lambda k: (len(_ancestors(m, jbody[k])), k))
    last = len(jbody) - 1
    gids, boxes, hand_g, seg, hand_s = [], [], [], [], []
    for k in range(len(jbody)):
        if k < last and jbody[k + 1] == jbody[k]:
            continue  # several joints on one body: one link
        bodies = [b for b, lk in link_of.items() if lk == k]
        geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in bodies]
        coll = [g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
        prim = [g for g in geoms if int(m.geom_type[g]) in _PRIMITIVES]
        use = coll or prim
        use = [g for g in use if int(m.geom_type[g]) not in (int(_G.mjGEOM_PLANE),)]
        if use:
            for g in use:
                gids.append(g)
                boxes.append(int(m.geom_type[g]) not in _PRIMITIVES)
                hand_g.append(k == last)
        else:
            nxt = k + 1
            while nxt <= last and jbody[nxt] == jbody[k]:
                nxt += 1
            seg.append((k, nxt if nxt <= last else -1))
            hand_s.append(k == last)
    return _Arm(
        np.asarray(gids, int), np.asarray(boxes, bool), np.asarray(hand_g, bool), seg,
        np.asarray(hand_s, bool), jids,
    )  # fmt: skip


def object_box(obj, half_size=None) -> np.ndarray:
    """Half extents ``(3,)`` of the held object's box about its frame's origin: ``half_size``
    if given, else the smallest such box that holds every face rectangle (at least 1 mm)."""
    if half_size is not None:
        return np.asarray(half_size, np.float64)
    h = np.full(3, 1e-3)
    for f in obj.faces:
        for sa in (-1, 1):
            for sb in (-1, 1):
                p = f.centre + sa * f.half_size[0] * f.u + sb * f.half_size[1] * f.v
                h = np.maximum(h, np.abs(p))
    return h


def base_plane(scene) -> tuple[np.ndarray, np.ndarray]:
    """``(point, unit normal)`` of the base plane, world frame (see the module docstring)."""
    g = np.asarray(scene.gravity_vector, np.float64)
    up = -g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
    roots = []
    for arm in scene.arms:
        m = arm.model
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, arm.joint_names[0])
        root = d.xpos[int(m.body_parentid[int(m.jnt_bodyid[j])])]
        bp, bR = arm.base
        roots.append(bp + bR @ root)
    lowest = min(roots, key=lambda p: float(p @ up))
    return lowest, up


class Checker:
    """The combined MuJoCo model of a scene's pieces, and the per-candidate evaluation."""

    def __init__(self, scene, link_radius, clearance, plane, environment, object_half_size,
                 placed=False):  # fmt: skip
        if scene.k > _MAX_ARMS:
            raise ValueError(f"scene: at most {_MAX_ARMS} arms for the collision check")
        self.scene = scene
        self.layout = [_arm_layout(a) for a in scene.arms]
        self.pieces = [ArmPieces(a, lay.gids, lay.boxes) for a, lay in zip(scene.arms, self.layout)]
        self.radius = float(link_radius)
        self.clearance = float(clearance)
        spec = mujoco.MjSpec()
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
        self.category = []  # per geom of the combined model: arm index, or -1 obj, -2 plane, -3 env
        self.names = []
        self.arm_geoms = []  # per arm: (first combined body index, count)
        self._add_arms(spec.worldbody)
        self.n_free = len(self.category)
        o = scene.obj
        # (placed: the object's pose is each candidate's, a mocap body moved per candidate)
        box = object_box(o, object_half_size)
        self._add_static(
            spec.worldbody, "object", _G.mjGEOM_BOX, box, o.pos, o.rot, _OBJ_BIT, -1, bool(placed)
        )
        if plane:
            p, up = base_plane(scene)
            rot = frame_z(up[None])[0]
            self._add_static(spec.worldbody, "base_plane", _G.mjGEOM_PLANE, [1, 1, 1], p, rot,
                             _ENV_BIT, -2)  # fmt: skip
        self._add_model_geometry(spec.worldbody)
        for e, eg in enumerate(environment):
            self._add_static(spec.worldbody, f"env{e}", KINDS[eg.kind], eg.size, eg.pos, eg.rot,
                             _ENV_BIT, -3)  # fmt: skip
        self.spec = spec
        self.model = spec.compile()
        self._exclude_always()
        self.spheres = SpherePrecheck(self.model, self.n_free, self.always)

    def _add_piece(self, w, name, gtype, size, i, hand):
        """A free body of arm ``i`` (a link geometry or a segment capsule), colliding with the
        other arms, the environment and (unless it is part of the ``hand``) the object."""
        all_arms = (1 << self.scene.k) - 1
        b = w.add_body(name=name)
        b.add_freejoint()
        aff = (all_arms & ~(1 << i)) | _ENV_BIT | (0 if hand else _OBJ_BIT)
        b.add_geom(type=gtype, size=size, contype=1 << i, conaffinity=aff,
                   margin=self.clearance, gap=0.0)  # fmt: skip
        self.category.append(i)
        self.names.append(name)

    def _add_arms(self, w) -> None:
        """The arms' pieces, arm by arm: their link geometries (a mesh as its bounding box) and
        the capsules of their segments between joint anchors (a sphere for a zero length)."""
        for i, (arm, lay) in enumerate(zip(self.scene.arms, self.layout)):
            start = len(self.category)
            m = arm.model
            for j, g in enumerate(lay.gids):
                if lay.boxes[j]:
                    size = np.maximum(m.geom_aabb[g, 3:], 1e-4)
                    self._add_piece(w, f"a{i}g{g}", _G.mjGEOM_BOX, size, i, lay.hand_geom[j])
                else:
                    self._add_piece(
                        w, f"a{i}g{g}", m.geom_type[g], m.geom_size[g], i, lay.hand_geom[j]
                    )
            lens = self._segment_lengths(arm, lay)
            for s, length in enumerate(lens):
                if length < 1e-6:
                    size = [self.radius, 0, 0]
                    self._add_piece(w, f"a{i}s{s}", _G.mjGEOM_SPHERE, size, i, lay.hand_seg[s])
                else:
                    size = [self.radius, length / 2, 0]
                    self._add_piece(w, f"a{i}s{s}", _G.mjGEOM_CAPSULE, size, i, lay.hand_seg[s])
            self.arm_geoms.append((start, len(self.category) - start))

    def _add_static(self, w, name, gtype, size, pos, rot, bit, cat, mocap=False):
        """A fixed (or ``mocap``) body of the world of category ``cat``, of collision bit
        ``bit``."""
        b = w.add_body(name=name, pos=pos, quat=quat_from_mat(rot), mocap=mocap)
        b.add_geom(type=gtype, size=size, contype=bit, conaffinity=0, margin=self.clearance)
        self.category.append(cat)
        self.names.append(name)

    def _add_model_geometry(self, w) -> None:
        """The fixed, colliding world geometry of the arms' models (once per model and base),
        placed by each arm's base; a mesh as its bounding box."""
        seen = set()
        for i, arm in enumerate(self.scene.arms):
            m = arm.model
            key = (id(m), arm.base[0].tobytes(), arm.base[1].tobytes())
            if key in seen:
                continue
            seen.add(key)
            d = mujoco.MjData(m)
            mujoco.mj_kinematics(m, d)
            bp, bR = arm.base
            for g in range(m.ngeom):
                if m.body_weldid[m.geom_bodyid[g]] != 0 or not (
                    m.geom_contype[g] or m.geom_conaffinity[g]
                ):
                    continue
                gt, size, R = int(m.geom_type[g]), m.geom_size[g], d.geom_xmat[g].reshape(3, 3)
                pos = bp + bR @ d.geom_xpos[g]
                if gt not in _PRIMITIVES and gt != int(_G.mjGEOM_PLANE):
                    pos = pos + bR @ R @ m.geom_aabb[g, :3]
                    gt, size = int(_G.mjGEOM_BOX), np.maximum(m.geom_aabb[g, 3:], 1e-4)
                self._add_static(w, f"m{i}g{g}", gt, size, pos, bR @ R, _ENV_BIT, -3)

    def _segment_lengths(self, arm, lay):
        d = mujoco.MjData(arm.model)
        mujoco.mj_kinematics(arm.model, d)
        a, tool = self._anchors(arm, d)
        return [np.linalg.norm((tool if b < 0 else a[b]) - a[k]) for k, b in lay.seg]

    @staticmethod
    def _anchors(arm, d):
        m = arm.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, nm) for nm in arm.joint_names]
        b = arm._tool_body
        return d.xanchor[jids].copy(), d.xpos[b] + d.xmat[b].reshape(3, 3) @ arm._tool_pos

    def arm_qpos(self, qs, vectorized: bool = True) -> np.ndarray:
        """The combined model's ``qpos (n, 7 * bodies)`` for the arms' joint angles: the
        pieces placed for the whole batch in numpy (:mod:`.collision_kinematics`), or with
        ``vectorized=False`` by MuJoCo's ``mj_kinematics`` candidate by candidate."""
        n = int(np.shape(qs[0])[0])
        out = np.zeros((n, self.n_free, 7))
        pieces = self._pieces_numpy(qs) if vectorized else self._pieces_mujoco(qs)
        for i, arm in enumerate(self.scene.arms):
            P, R = pieces[i]
            bp, bR = arm.base
            s, cnt = self.arm_geoms[i]
            out[:, s : s + cnt, :3] = bp + P @ bR.T
            out[:, s : s + cnt, 3:] = quat_mul(quat_from_mat(bR)[None, None], R)
        return out.reshape(n, -1)

    def _segments(self, lay, tool, an):
        """Centres and quaternions of an arm's capsules, from the tool point and the path
        joints' anchors ``an (n, dof, 3)``."""
        a = np.stack([an[:, k] for k, _ in lay.seg], 1)
        b = np.stack([tool if j < 0 else an[:, j] for _, j in lay.seg], 1)
        return (a + b) / 2, quat_z_to(b - a)

    def _pieces_numpy(self, qs) -> list:
        out = []
        for i, (arm, lay) in enumerate(zip(self.scene.arms, self.layout)):
            P, Q, an = path_frames(arm, qs[i])
            gp, gq = self.pieces[i].poses(P, Q)
            pos, quat = [gp], [gq]
            if lay.seg:
                tool = (P[-1] + qrot(Q[-1], arm._tool_pos)).T
                c, qt = self._segments(lay, tool, np.moveaxis(an, -1, 0))
                pos.append(c)
                quat.append(qt)
            out.append((np.concatenate(pos, 1), np.concatenate(quat, 1)))
        return out

    def _pieces_mujoco(self, qs) -> list:
        n = int(np.shape(qs[0])[0])
        # arms of one model with disjoint joints move together: one kinematics pass per group
        groups: list = []  # [model, arm indices]
        for i, arm in enumerate(self.scene.arms):
            for g in groups:
                used = np.concatenate([self.scene.arms[j].qpos_indices for j in g[1]])
                if g[0] is arm.model and not np.intersect1d(used, arm.qpos_indices).size:
                    g[1].append(i)
                    break
            else:
                groups.append([arm.model, [i]])
        poses = {}  # arm index -> (geom_xpos (n, ngeom, 3), xquat (n, nbody, 4), xpos, xanchor)
        for m, mine in groups:
            qadr = np.concatenate([self.scene.arms[j].qpos_indices for j in mine])
            q = np.concatenate([np.asarray(qs[j], np.float64) for j in mine], axis=1)
            d = mujoco.MjData(m)
            d.qpos[:] = m.qpos0
            G = np.empty((n, m.ngeom, 3))
            Q = np.empty((n, m.nbody, 4))
            X = np.empty((n, m.nbody, 3))
            A = np.empty((n, m.njnt, 3))
            qv, gv, bq, bx, av = d.qpos, d.geom_xpos, d.xquat, d.xpos, d.xanchor  # (views)
            for c in range(n):
                qv[qadr] = q[c]
                mujoco.mj_kinematics(m, d)
                G[c] = gv
                Q[c] = bq
                X[c] = bx
                A[c] = av
            for j in mine:
                poses[j] = (G, Q, X, A)
        out = []
        for i, (arm, lay) in enumerate(zip(self.scene.arms, self.layout)):
            m = arm.model
            G, Q, X, A = poses[i]
            gb = m.geom_bodyid[lay.gids]
            gq = quat_mul(Q[:, gb], m.geom_quat[lay.gids])  # the geoms' world quaternions
            gp = G[:, lay.gids]
            if lay.boxes.any():  # a mesh's bounding box: its centre is off the geom's origin
                gp = gp + quat_rotate(gq, m.geom_aabb[lay.gids, :3] * lay.boxes[:, None])
            pos, quat = [gp], [gq]
            if lay.seg:
                tb = arm._tool_body
                tool = X[:, tb] + quat_rotate(Q[:, tb], arm._tool_pos)
                c, qt = self._segments(lay, tool, A[:, lay.jids])
                pos.append(c)
                quat.append(qt)
            out.append((np.concatenate(pos, 1), np.concatenate(quat, 1)))
        return out

    def contacts(self, qpos, model=None, obj=None):
        """Per candidate: ``(categories hit (set of (a, b)), depth)`` lists; ``obj``: the
        placed object's poses ``(pos (n, 3), rot (n, 3, 3))``."""
        m = self.model if model is None else model
        d = mujoco.MjData(m)
        cat = np.asarray(self.category)
        hits, depth = [], np.zeros(len(qpos))
        oq = None if obj is None else quat_from_mat(np.asarray(obj[1], np.float64))
        for c in range(len(qpos)):
            d.qpos[:] = qpos[c]
            if oq is not None:
                d.mocap_pos[0], d.mocap_quat[0] = obj[0][c], oq[c]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            if d.ncon:
                g = d.contact.geom[: d.ncon]
                hits.append((cat[g[:, 0]], cat[g[:, 1]], g))
                depth[c] = -float(np.min(d.contact.dist[: d.ncon]))
            else:
                hits.append(None)
        return hits, depth

    def _exclude_always(self):
        rng = np.random.default_rng(0)
        qs = []
        for arm in self.scene.arms:
            lo, hi = arm.joint_limits
            lo, hi = np.maximum(lo, -np.pi), np.minimum(hi, np.pi)
            qs.append(rng.uniform(lo, hi, (_ALWAYS_SAMPLES, arm.dof)))
        hits, _ = self.contacts(self.arm_qpos(qs))
        counts: dict = {}
        for h in hits:
            pairs = set() if h is None else {tuple(sorted(p)) for p in h[2].tolist()}
            for p in pairs:
                counts[p] = counts.get(p, 0) + 1
        cat = self.category
        # (only against the plane and the environment: an arm's mount; an object or another
        # arm overlapping a link in every posture is a collision of the scene itself)
        always = [
            p for p, c in counts.items() if c == _ALWAYS_SAMPLES and min(cat[p[0]], cat[p[1]]) <= -2
        ]
        gb = self.model.geom_bodyid
        self.always, self.excluded = always, []
        for g1, g2 in always:
            b1, b2 = (mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, int(gb[g]))
                      for g in (g1, g2))  # fmt: skip
            self.spec.add_exclude(bodyname1=b1, bodyname2=b2)
            self.excluded.append((self.names[g1], self.names[g2]))
        if always:
            self.model = self.spec.compile()

    def sphere_clear(self, qpos):
        """:meth:`contacts`, with MuJoCo run only where the bounding-volume pre-check
        (:class:`~jaxstab.problems.collision_spheres.SpherePrecheck`) finds a pair that may touch (the same answers)."""
        idx = np.flatnonzero(self.spheres.may_touch(qpos))
        hits, depth = [None] * len(qpos), np.zeros(len(qpos))
        if idx.size:
            h, d = self.contacts(qpos[idx])
            for j, c in enumerate(idx):
                hits[c] = h[j]
            depth[idx] = d
        return hits, depth

    def check(self, qs, threads: Optional[int] = None, obj=None) -> CollisionResult:
        n = int(np.shape(qs[0])[0])
        cat = np.asarray(self.category)
        threads = max(1, min(int(1 if threads is None else threads), n // 256 or 1))

        def part(sl):  # (in pieces: the poses of a piece's candidates stay a few MB)
            if obj is not None:  # (an object placed per candidate: no pre-check, which
                # knows the object at the scene's pose only)
                mine = tuple(np.asarray(a, np.float64)[sl] for a in obj)
                return self.contacts(self.arm_qpos([np.asarray(q)[sl] for q in qs]), obj=mine)
            out = [self.sphere_clear(self.arm_qpos([np.asarray(q)[s] for q in qs]))
                   for s in _pieces(sl, _ROWS)]  # fmt: skip
            return [h for o in out for h in o[0]], np.concatenate([o[1] for o in out])

        bounds = np.linspace(0, n, threads + 1).astype(int)
        slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        if threads == 1:
            outs = [part(slices[0])]
        else:
            with concurrent.futures.ThreadPoolExecutor(threads) as ex:
                outs = list(ex.map(part, slices))
        hits = [h for o in outs for h in o[0]]
        depth = np.concatenate([o[1] for o in outs]) if outs else np.zeros(0)
        flags = {k: np.zeros(n, bool) for k in ("object", "arms", "base_plane", "environment")}
        for c, h in enumerate(hits):
            if h is None:
                continue
            a, b, _ = h
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            flags["object"][c] = np.any((lo == -1) & (hi >= 0))
            flags["arms"][c] = np.any((lo >= 0) & (hi >= 0) & (lo != hi))
            flags["base_plane"][c] = np.any(lo == -2)
            flags["environment"][c] = np.any(lo == -3)
        del cat
        coll = flags["object"] | flags["arms"] | flags["base_plane"] | flags["environment"]
        return CollisionResult(collides=coll, depth=np.where(coll, depth, 0.0), **flags)


def _pieces(sl: slice, rows: int) -> list:
    return [slice(a, min(a + rows, sl.stop)) for a in range(sl.start, sl.stop, rows)] or [sl]


@functools.lru_cache(maxsize=16)
def checker(scene, link_radius, clearance, plane, environment, object_half_size, placed=False):
    return Checker(scene, link_radius, clearance, plane, environment, object_half_size, placed)


def check_collisions(
    scene,
    candidates,
    *,
    link_radius: float = 0.05,
    clearance: float = 0.0,
    base_plane: bool = True,
    environment: Sequence[EnvironmentGeom] = (),
    object_half_size=None,
    threads: Optional[int] = None,
) -> CollisionResult:
    """Which candidates put an arm through the object, another arm, the base plane or the
    environment (the module docstring says what is checked and how). For a scene with an
    environment, also through its supports and fixtures, with the object at each candidate's
    placement (:mod:`jaxstab.problems.environment_collision`).

    Args:
      scene: the :class:`~jaxstab.Scene`.
      candidates: :class:`~jaxstab.Candidates` (their joint angles are used), or a sequence
        of per-arm joint-angle arrays ``(n, dof_i)``.
      link_radius: Radius (m) of the capsules along the links that have no geometry in their
        model, ``> 0``.
      clearance: Pieces closer than this (m, ``>= 0``) count as colliding.
      base_plane: Check against the base plane.
      environment: Extra fixed geometry (:class:`EnvironmentGeom`, world frame).
      object_half_size: Shape ``(3,)``: the object's box half extents (object frame, centred
        on its origin); default: the smallest box that holds the faces.
      threads: Host threads (default 1: the per-candidate loop is mostly Python, which holds
        the GIL, so more threads gained nothing measurable on 2 cores).

    Returns:
      A :class:`CollisionResult`.

    Raises:
      ValueError: naming the argument that is out of range.
    """
    r = float(link_radius)
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"link_radius: expected a finite number > 0 (m), got {link_radius!r}")
    cl = float(clearance)
    if not (np.isfinite(cl) and cl >= 0):
        raise ValueError(f"clearance: expected a finite number >= 0 (m), got {clearance!r}")
    env = tuple(environment)
    for i, e in enumerate(env):
        if not isinstance(e, EnvironmentGeom):
            raise ValueError(f"environment[{i}]: expected an EnvironmentGeom, got {e!r}")
    ohs: Optional[tuple] = None
    if object_half_size is not None:
        a = np.asarray(object_half_size, np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(
                f"object_half_size: expected 3 finite numbers > 0 (m), got {object_half_size!r}"
            )
        ohs = tuple(float(x) for x in a)
    qs = candidates.q if hasattr(candidates, "q") else tuple(candidates)
    if len(qs) != scene.k:
        raise ValueError(f"candidates: expected joint angles of {scene.k} arms, got {len(qs)}")
    qs = [np.asarray(q, np.float64) for q in qs]
    for i, (q, arm) in enumerate(zip(qs, scene.arms)):
        if q.ndim != 2 or q.shape[1] != arm.dof or q.shape[0] != qs[0].shape[0]:
            raise ValueError(
                f"candidates.q[{i}]: expected shape ({qs[0].shape[0]}, {arm.dof}), got {q.shape}"
            )
        bad = np.flatnonzero(~np.all(np.isfinite(q), axis=1))
        if bad.size:
            raise ValueError(
                f"candidates.q[{i}]: expected finite joint angles, got NaN or infinite entries "
                f"in {bad.size} candidates (first {bad[0]})"
            )
    if qs[0].shape[0] == 0:
        z = np.zeros(0, bool)
        return CollisionResult(z, z, z, z, z, np.zeros(0))
    if getattr(scene, "environment", None) is not None:
        args = (r, cl, bool(base_plane), env, ohs)
        return check_placed(checker, scene, candidates, qs, args, threads)
    return checker(scene, r, cl, bool(base_plane), env, ohs).check(qs, threads)
