"""Collision checks of candidates (``jaxstab.check_collisions``): hand-built configurations
(an elbow through the table, a clear posture), agreement with MuJoCo's own ``mj_collision``
on the shipped dual-Panda model made colliding, a closed-form capsule-plane test on
example-robot-data's UR5 (capsules along its links), and the options of
``sample_candidates``, ``screen`` and ``Scene.check``."""

import dataclasses
import functools
import importlib.metadata
import math
import re

import jax
import mujoco
import numpy as np
import pytest

import jaxstab
from jaxstab import EnvironmentGeom, check_collisions
from jaxstab.kinematics.robot import default_dual_arm_path
from jaxstab.scenes import BOARD_SIZE, dual_arm_board

# The capsules' radius of links without geometry (check_collisions' default), m.
LINK_RADIUS = 0.05
# Franka's "ready" posture, elbow up, hand down.
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@functools.lru_cache(maxsize=None)
def ur5_path() -> str:
    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files:
        if str(f).replace("\\", "/").endswith("ur_description/urdf/ur5_robot.urdf"):
            return str(dist.locate_file(f))
    raise FileNotFoundError("ur5_robot.urdf")


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=None)
def ur5_scene():
    """Two UR5s (example-robot-data, tool0) on the floor at y = -+0.6, facing each other,
    holding the default board: the new user's scene of the issue."""
    left = jaxstab.Robot.from_file(ur5_path(), tool="tool0").with_base(
        [0.0, -0.6, 0.0], _rz(math.pi / 2)
    )
    right = jaxstab.Robot.from_file(ur5_path(), tool="tool0").with_base(
        [0.0, 0.6, 0.0], _rz(-math.pi / 2)
    )
    return dual_arm_board().replace(arms=(left, right))


def _panda_anchors(arm, q):
    """World joint anchors of a Panda arm at ``q`` (MuJoCo C kinematics)."""
    m = arm.model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[arm.qpos_indices] = q
    mujoco.mj_kinematics(m, d)
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, nm) for nm in arm.joint_names]
    return d.xanchor[ids].copy()


def _world_anchors(arm, q):
    bp, bR = arm.base
    return bp + _panda_anchors(arm, np.asarray(q, np.float64)) @ bR.T


def test_elbow_through_the_floor_is_flagged_and_upright_posture_is_clear():
    scene = ur5_scene()
    left = scene.arms[0]
    # shoulder pitched down, elbow below the floor, the wrist back above it (checked through
    # MuJoCo's kinematics first): only the elbow's capsules cross the base plane
    elbow = np.array([1.57, 0.7, -1.4, -0.9, -1.57, 0.0])
    a = _world_anchors(left, elbow)
    assert a[2, 2] < -0.15 and np.all(np.delete(a[:, 2], 2) > LINK_RADIUS)
    up = np.array([0.0, -1.57, 0.0, -1.57, 0.0, 0.0])
    for arm in scene.arms:
        assert np.all(_world_anchors(arm, up)[:, 2] > LINK_RADIUS + 0.03)
    qs = (np.stack([elbow, up]), np.stack([up, up]))
    r = check_collisions(scene, qs)
    assert r.collides.tolist() == [True, False]
    assert r.base_plane.tolist() == [True, False]
    assert not r.arms.any() and not r.object.any() and not r.environment.any()
    assert r.depth[0] > 0.15 and r.depth[1] == 0.0
    assert "1 of 2 candidates collide (1 below the base plane)" == r.summary()
    assert not check_collisions(scene, qs, base_plane=False).collides.any()
    # a clearance larger than the upright posture's distance to the floor flags it too
    assert check_collisions(scene, qs, clearance=0.2).collides.all()


def test_wrist_through_the_table_is_flagged_and_ready_posture_is_clear():
    scene = dual_arm_board()
    left = scene.arms[0]
    # the Panda's forearm folded down: the wrist (joint 5's anchor) under the table top
    down = np.array([0.0, 1.76, 0.0, -1.5, 0.0, 1.8, 0.0])
    a = _panda_anchors(left, down)
    assert a[4, 2] < -0.15 and abs(a[4, 0]) < 0.45 and abs(a[4, 1]) < 0.8
    for arm in scene.arms:
        assert np.all(_panda_anchors(arm, READY)[:, 2] > 0.3)
    qs = (np.stack([down, READY]), np.stack([READY, READY]))
    r = check_collisions(scene, qs)
    assert r.collides.tolist() == [True, False]
    assert r.base_plane.tolist() == [True, False]
    assert r.environment.tolist() == [True, False]  # the model's table (a colliding geom)
    assert not r.arms.any() and not r.object.any()
    r2 = check_collisions(scene, qs, base_plane=False)  # the table alone still catches it
    assert r2.collides.tolist() == [True, False] and not r2.base_plane.any()


def test_environment_geoms_and_the_object():
    scene = dual_arm_board()
    ready = np.stack([READY])
    a = _panda_anchors(scene.arms[0], READY)
    elbow = a[3]
    box = EnvironmentGeom("box", [0.05, 0.05, 0.05], elbow)
    r = check_collisions(scene, (ready, ready), environment=(box,))
    assert r.environment.tolist() == [True] and not r.base_plane.any()
    far = EnvironmentGeom("box", [0.05, 0.05, 0.05], elbow + [0.0, 0.0, 2.0])
    assert not check_collisions(scene, (ready, ready), environment=(far,)).collides.any()
    # the object moved onto the left arm's elbow
    moved = scene.replace(obj=jaxstab.HeldObject(
        pos=elbow, rot=np.eye(3), mass=1.0, com=np.zeros(3), ref_point=np.zeros(3),
        faces=scene.obj.faces,
    ))  # fmt: skip
    r = check_collisions(moved, (ready, ready))
    assert r.object.tolist() == [True]
    # and the object's own box can be given
    r = check_collisions(scene, (ready, ready), object_half_size=[0.01, 0.01, 0.01])
    assert not r.object.any()  # a 2 cm cube at (0.4, 0, 0.25) touches neither arm ...
    r = check_collisions(scene, (ready, ready), object_half_size=[0.4, 0.7, 0.4])
    assert r.object.tolist() == [True]  # ... a box 1.4 m long reaches both shoulders


def _colliding_dual_panda():
    """The shipped dual-Panda MJCF with every geom colliding, the board as a world box and
    the base plane z = 0 added: MuJoCo's own model of what check_collisions checks."""
    with open(default_dual_arm_path()) as f:
        xml = f.read()
    xml = xml.replace('<geom contype="0" conaffinity="0"', '<geom contype="1" conaffinity="1"')
    w, l, t = BOARD_SIZE
    xml = xml.replace(
        '<geom name="floor"',
        f'<geom name="board" type="box" pos="0.4 0 0.25" size="{w / 2} {l / 2} {t / 2}"/>'
        '<geom name="base_plane" type="plane" size="2 2 0.1"/><geom name="floor"',
    )
    return mujoco.MjModel.from_xml_string(xml)


def _reference_categories(m, d):
    """``{object, arms, base_plane, environment}`` from MuJoCo's contacts of the full model,
    with check_collisions' rules: no pair within one arm, no hand (link7 and below) against
    the board, the bases (link0) left out, the table as environment."""

    def arm_of(b):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        side = "left" if name.startswith("left") else "right" if name.startswith("right") else None
        if side is None or name.endswith("link0"):
            return None, False
        # hand: link7, the hand and the fingers (below joint 7)
        anc, hand = b, False
        while anc:
            nm = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, anc) or ""
            hand |= nm.endswith("link7")
            anc = int(m.body_parentid[anc])
        return side, hand

    out = dict(object=False, arms=False, base_plane=False, environment=False)
    names = {
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, k): k
        for k in ("board", "base_plane", "table")
    }
    for c in d.contact[: d.ncon]:
        g = (int(c.geom1), int(c.geom2))
        sides = [arm_of(int(m.geom_bodyid[x])) for x in g]
        for x, (side, hand), (other_side, _) in (
            (g[0], sides[0], sides[1]),
            (g[1], sides[1], sides[0]),
        ):
            other = g[1] if x == g[0] else g[0]
            if side is None:
                continue
            what = names.get(other)
            if what == "board" and not hand:
                out["object"] = True
            elif what == "base_plane":
                out["base_plane"] = True
            elif what == "table":
                out["environment"] = True
            elif other_side is not None and other_side != side:
                out["arms"] = True
    return out


def test_agrees_with_mujoco_collision_on_the_full_model():
    scene = dual_arm_board()
    m = _colliding_dual_panda()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    arms = scene.arms
    qs = []
    for arm in arms:
        lo, hi = arm.joint_limits
        qs.append(rng.uniform(lo, hi, (120, arm.dof)))
    # a few hand-made ones: both arms reaching into the middle (arm against arm) and the ready
    # posture
    qs[0][:2] = [[0.0, 1.0, 0.0, -0.5, 0.0, 1.5, 0.0], READY]
    qs[1][:2] = [[0.0, 1.0, 0.0, -0.5, 0.0, 1.5, 0.0], READY]
    r = check_collisions(scene, qs)
    seen = {k: 0 for k in ("object", "arms", "base_plane", "environment")}
    for c in range(qs[0].shape[0]):
        d.qpos[:] = m.qpos0
        for arm, q in zip(arms, qs):
            d.qpos[arm.qpos_indices] = q[c]
        mujoco.mj_forward(m, d)
        ref = _reference_categories(m, d)
        for k, v in ref.items():
            assert bool(getattr(r, k)[c]) == v, (c, k, ref)
            seen[k] += v
    # the sample covers every kind of collision, and clear configurations
    assert all(v > 0 for v in seen.values()), seen
    assert (~r.collides).sum() > 0


def test_ur5_capsules_against_the_base_plane_in_closed_form():
    scene = ur5_scene()
    cands = scene.sample_candidates(300, jax.random.PRNGKey(0), collisions="off")
    assert cands.collision is None
    r = check_collisions(scene, cands)
    # capsules of radius r from joint anchor to joint anchor: one is below z = 0 exactly when
    # an anchor is lower than r (the last link, the hand, is the URDF's small ee_link box at
    # the tool, on the board)
    low = np.zeros(cands.n, bool)
    for i, arm in enumerate(scene.arms):
        m = arm.model
        d = mujoco.MjData(m)
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, nm) for nm in arm.joint_names]
        bp, bR = arm.base
        for c in range(cands.n):
            d.qpos[arm.qpos_indices] = np.asarray(cands.q[i][c], np.float64)
            mujoco.mj_kinematics(m, d)
            z = (bp + d.xanchor[ids] @ bR.T)[:, 2]
            low[c] |= bool(np.min(z) < LINK_RADIUS)
    np.testing.assert_array_equal(r.base_plane, low)
    # the case: about half of the UR5 candidates put a link through the floor
    assert 0.3 < r.base_plane.mean() < 0.8


def test_sample_candidates_flag_and_drop():
    scene = ur5_scene()
    key = jax.random.PRNGKey(1)
    flagged = scene.sample_candidates(200, key)  # collisions="flag" by default
    again = check_collisions(scene, flagged).collides
    np.testing.assert_array_equal(np.asarray(flagged.collision), again)
    assert 0 < again.sum() < flagged.n
    dropped = scene.sample_candidates(200, key, collisions="drop")
    assert dropped.n == flagged.n - int(again.sum())
    assert dropped.n_dropped_collision == int(again.sum())
    assert not check_collisions(scene, dropped).collides.any()
    full = scene.sample_candidates(120, key, collisions="drop", fill=True)
    assert full.n == 120 and not check_collisions(scene, full).collides.any()
    assert full.n_requested >= full.n + full.n_dropped  # (the last round's surplus is cut)
    # subsets carry the flags
    np.testing.assert_array_equal(np.asarray(flagged[5:9].collision), again[5:9])
    with pytest.raises(ValueError, match="collisions: expected one of"):
        scene.sample_candidates(4, key, collisions="yes")


def test_screen_reports_collisions_apart_from_stability():
    scene = ur5_scene()
    cands = scene.sample_candidates(96, jax.random.PRNGKey(2))
    res = jaxstab.screen(scene, cands, progress=False)
    flags = np.asarray(cands.collision)
    np.testing.assert_array_equal(res.collision, flags)
    np.testing.assert_array_equal(res.clear_and_stable, res.stable & ~flags)
    assert np.any(res.stable & flags)  # the LP alone passes colliding candidates
    off = jaxstab.screen(scene, cands, progress=False, collisions=False)
    assert off.collision is None
    np.testing.assert_array_equal(off.stable, res.stable)
    bare = jaxstab.Candidates(q=cands.q, grip_pos=cands.grip_pos, grip_rot=cands.grip_rot)
    assert jaxstab.screen(scene, bare, progress=False).collision is None
    now = jaxstab.screen(scene, bare, progress=False, collisions=True)
    np.testing.assert_array_equal(now.collision, flags)
    assert "collision" in now.timings
    with pytest.raises(ValueError, match="collisions: expected None, True or False"):
        jaxstab.screen(scene, cands, progress=False, collisions="drop")


def test_scene_check_warns_with_the_fraction():
    report = jaxstab.check_scene(ur5_scene(), n=24)
    warn = [w for w in report.warnings if "collide" in w]
    assert len(warn) == 1
    m = re.match(r"(\d+)% of the reachable candidates collide", warn[0])
    assert m and 20 <= int(m.group(1)) <= 90
    assert "below the base plane" in warn[0]
    board = jaxstab.check_scene(dual_arm_board(), n=16)
    assert not [w for w in board.warnings if "collide" in w]
    assert any(f.startswith("collisions: 0 of") for f in board.facts)


def test_bad_arguments():
    scene = dual_arm_board()
    q = (np.stack([READY]), np.stack([READY]))
    with pytest.raises(ValueError, match="link_radius: expected a finite number > 0"):
        check_collisions(scene, q, link_radius=0.0)
    with pytest.raises(ValueError, match="clearance: expected a finite number >= 0"):
        check_collisions(scene, q, clearance=-1.0)
    with pytest.raises(ValueError, match="environment\\[0\\]: expected an EnvironmentGeom"):
        check_collisions(scene, q, environment=("table",))
    with pytest.raises(ValueError, match="object_half_size: expected 3 finite numbers > 0"):
        check_collisions(scene, q, object_half_size=[0.1, 0.1])
    with pytest.raises(ValueError, match="candidates: expected joint angles of 2 arms"):
        check_collisions(scene, q[:1])
    nan = (np.stack([READY * np.nan]), np.stack([READY]))
    with pytest.raises(ValueError, match=r"candidates.q\[0\]: expected finite joint angles"):
        check_collisions(scene, nan)
    with pytest.raises(ValueError, match=r"candidates.q\[1\]: expected shape \(1, 7\)"):
        check_collisions(scene, (np.stack([READY]), np.stack([READY[:6]])))
    with pytest.raises(ValueError, match="kind: expected one of"):
        EnvironmentGeom("cone", [1, 1, 1], [0, 0, 0])


def test_one_robot_used_for_both_arms():
    # one loaded UR5 (one MuJoCo model) moved to both bases: the arms share the model's joints,
    # so they are posed one after the other, and agree with two separately loaded robots
    scene = ur5_scene()
    one = jaxstab.Robot.from_file(ur5_path(), tool="tool0")
    arms = tuple(one.with_base(*a.base) for a in scene.arms)
    shared = scene.replace(arms=arms)
    assert shared.arms[0].model is shared.arms[1].model
    cands = scene.sample_candidates(64, jax.random.PRNGKey(4), collisions="off")
    a, b = check_collisions(scene, cands), check_collisions(shared, cands)
    for k in ("collides", "object", "arms", "base_plane", "environment"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-12)


UR5_TOML = """
gravity = true
default_operation = "drill"

[[robot]]
file = "{path}"
tool = "tool0"
face = "left_end"
base = {{ pos = [0.0, -0.6, 0.0], rpy_deg = [0.0, 0.0, 90.0] }}

[[robot]]
file = "{path}"
tool = "tool0"
face = "right_end"
base = {{ pos = [0.0, 0.6, 0.0], rpy_deg = [0.0, 0.0, -90.0] }}

[object]
pos = [0.40, 0.0, 0.25]
mass = 2.5
size = [0.3, 0.6, 0.03]

[[object.face]]
name = "left_end"
side = "-y"
half_size = [0.12, 0.0]
roll_deg = [-45.0, 45.0]

[[object.face]]
name = "right_end"
side = "+y"
half_size = [0.12, 0.0]
roll_deg = [-45.0, 45.0]

[[object.face]]
name = "top"
side = "+z"

[grip]
force_max = [35.0, 70.0, 35.0]
torque_max = [1.5, 1.0, 1.5]

[operation.drill]
type = "conic"
point = [0.0, 0.0, 0.015]
axis = [0.0, 0.0, -1.0]
magnitude = 50.0
half_angle_deg = 12.0
"""


def test_cli_screen_and_check_count_collisions(tmp_path, capsys):
    import json

    from jaxstab.cli import main as _main

    toml = tmp_path / "ur5.toml"
    toml.write_text(UR5_TOML.format(path=ur5_path()))
    out = tmp_path / "r.npz"
    assert _main.main(["screen", str(toml), "--n", "48", "--out", str(out), "--seed", "1"]) == 0
    text = capsys.readouterr().out
    m = re.search(r"collisions: (\d+) of (\d+) candidates put an arm through", text)
    assert m and 0 < int(m.group(1)) < int(m.group(2)), text
    z = np.load(out)
    assert z["collision"].shape == z["margin"].shape and int(z["collision"].sum()) == int(
        m.group(1)
    )
    summary = json.loads((tmp_path / "r.json").read_text())
    assert summary["collisions"]["colliding"] == int(m.group(1))
    assert summary["collisions"]["stable_and_colliding"] == int(
        np.sum(z["collision"] & z["stable"])
    )
    assert _main.main(["check", str(toml), "--n", "16"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"\d+% of the reachable candidates collide", text), text


def test_a_mount_touching_in_every_posture_is_excluded_an_object_is_not():
    scene = dual_arm_board()
    ready = (np.stack([READY]), np.stack([READY]))
    # a pedestal block around the left shoulder's sphere (which joint 1 turns in place): in
    # contact in every posture, so the pair tells nothing and is left out
    shoulder = _panda_anchors(scene.arms[0], READY)[0]
    block = EnvironmentGeom("box", [0.08, 0.08, 0.08], shoulder)
    assert not check_collisions(scene, ready, environment=(block,)).collides.any()
    # the same block as the held object's box: reported
    moved = scene.replace(obj=jaxstab.HeldObject(
        pos=shoulder, rot=np.eye(3), mass=1.0, com=np.zeros(3), ref_point=np.zeros(3),
        faces=scene.obj.faces,
    ))  # fmt: skip
    r = check_collisions(moved, ready, object_half_size=[0.08, 0.08, 0.08])
    assert r.object.tolist() == [True]


def test_scene_check_best_candidate_is_a_clear_one():
    rep = jaxstab.check_scene(ur5_scene(), n=24)
    assert rep.collision is not None and rep.collision.any() and not rep.collision.all()
    best = rep.best_candidate()
    assert not check_collisions(ur5_scene(), best).collides.any()
    clear = ~rep.collision
    j = int(np.argmax(np.where(clear, rep.margins, -np.inf)))
    np.testing.assert_array_equal(np.asarray(best.q[0]), np.asarray(rep.candidates.q[0])[j : j + 1])


def _colliding_board_on_table(scene):
    """The shipped dual Panda with every geom colliding, the scene's supports and fixtures as
    world boxes, the board a mocap box and the base plane z = 0: MuJoCo's own model of what
    check_collisions checks for a scene with an environment."""
    with open(default_dual_arm_path()) as f:
        xml = f.read()
    xml = xml.replace('<geom contype="0" conaffinity="0"', '<geom contype="1" conaffinity="1"')
    env = scene.environment
    boxes = "".join(
        f'<geom name="env_{s.name}" type="box" pos="{" ".join(map(str, s.pos))}" '
        f'size="{" ".join(map(str, s.half_size))}"/>'
        for s in env.bodies
    )
    h = env.object_size / 2
    xml = xml.replace(
        '<geom name="floor"',
        f'{boxes}<body name="board" mocap="true"><geom name="board" type="box" '
        f'size="{h[0]} {h[1]} {h[2]}"/></body>'
        '<geom name="base_plane" type="plane" size="2 2 0.1"/><geom name="floor"',
    )
    return mujoco.MjModel.from_xml_string(xml)


def _placed_reference(m, d, env_names):
    """``{object, base_plane, environment}`` of the left arm from MuJoCo's contacts of the
    full model (check_collisions' rules: the hand not against the board, link0 left out, the
    right arm not in the scene)."""
    out = dict(object=False, base_plane=False, environment=False)
    gid = {k: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, k) for k in env_names}
    board = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "board")
    plane = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "base_plane")
    for c in d.contact[: d.ncon]:
        for x, other in ((int(c.geom1), int(c.geom2)), (int(c.geom2), int(c.geom1))):
            b = int(m.geom_bodyid[x])
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
            if not name.startswith("left") or name.endswith("link0"):
                continue
            anc, hand = b, False
            while anc:
                hand |= (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, anc) or "").endswith(
                    "link7"
                )
                anc = int(m.body_parentid[anc])
            if other == board and not hand:
                out["object"] = True
            elif other == plane:
                out["base_plane"] = True
            elif other in gid.values():
                out["environment"] = True
    return out


def test_environment_scene_places_the_object_and_checks_the_supports():
    from jaxstab.problems.environment_collision import support_geoms

    scene = jaxstab.scenes.board_on_table()
    cands = scene.sample_candidates(64, jax.random.PRNGKey(3), collisions="off")
    rng = np.random.default_rng(5)
    arm = scene.arms[0]
    lo, hi = arm.joint_limits
    n, k = 160, min(80, cands.n)  # k sampled candidates (their own placements), then random joints
    pick = np.concatenate([np.arange(k), rng.integers(0, cands.n, n - k)])
    q = np.concatenate([np.asarray(cands.q[0][:k]), rng.uniform(lo, hi, (n - k, 7))])
    obj_pos = np.asarray(cands.obj_pos)[pick]
    # the last few: the ready posture with the board placed around its elbow (an object hit)
    q[-8:] = READY
    obj_pos[-8:] = _world_anchors(arm, READY)[3] + rng.uniform(-0.02, 0.02, (8, 3))
    mixed = jaxstab.Candidates(
        q=(q,),
        grip_pos=np.asarray(cands.grip_pos)[pick],
        grip_rot=np.asarray(cands.grip_rot)[pick],
        obj_pos=obj_pos,
        obj_rot=np.asarray(cands.obj_rot)[pick],
    )
    r = check_collisions(scene, mixed)
    m = _colliding_board_on_table(scene)
    d = mujoco.MjData(m)
    names = ["table"] + [f"env_{s.name}" for s in scene.environment.bodies]
    seen = {k: 0 for k in ("object", "base_plane", "environment")}
    for c in range(n):
        d.qpos[:] = m.qpos0
        d.qpos[arm.qpos_indices] = q[c]
        d.mocap_pos[0] = mixed.obj_pos[c]
        mujoco.mju_mat2Quat(d.mocap_quat[0], np.asarray(mixed.obj_rot[c]).reshape(-1))
        mujoco.mj_forward(m, d)
        ref = _placed_reference(m, d, names)
        for k, v in ref.items():
            assert bool(getattr(r, k)[c]) == v, (c, k, ref)
            seen[k] += v
    assert all(v > 0 for v in seen.values()), seen
    assert (~r.collides).sum() > 0 and not r.placement.any() and not r.arms.any()
    # the placements on the table, sunk 1 cm into it
    on = mixed[: n - 8]
    sunk = dataclasses.replace(on, obj_pos=np.asarray(on.obj_pos) - [0.0, 0.0, 0.01])
    rs = check_collisions(scene, sunk)
    assert rs.placement.all() and rs.collides.all()
    assert np.allclose(rs.depth[~r.collides[: n - 8]], 0.01, atol=1e-9)
    assert "placed into a support" in rs.summary()
    assert len(support_geoms(scene.environment)) == 2
    bare = jaxstab.Candidates(q=(q,), grip_pos=mixed.grip_pos, grip_rot=mixed.grip_rot)
    with pytest.raises(ValueError, match="candidates: a scene with an environment"):
        check_collisions(scene, bare)


def test_environment_scene_samples_flag_and_drop():
    base = jaxstab.scenes.board_on_table()
    env = base.environment
    # a second support 1 cm short of the board's gripped end, under the hands that grip it
    # beyond x = 0.45 (their lower finger and the hand's box reach below its top)
    block = jaxstab.Support("box", [0.65, -0.33, 0.1], half_size=[0.2, 0.1, 0.1], name="block")
    scene = base.replace(environment=dataclasses.replace(env, supports=env.supports + (block,)))
    key = jax.random.PRNGKey(4)
    assert not check_collisions(base, base.sample_candidates(60, key)).collides.any()
    flagged = scene.sample_candidates(120, key)  # "flag" by default
    again = check_collisions(scene, flagged).collides
    assert 0 < again.sum() < flagged.n
    np.testing.assert_array_equal(np.asarray(flagged.collision), again)
    dropped = scene.sample_candidates(120, key, collisions="drop")
    assert dropped.n == flagged.n - int(again.sum())
    assert dropped.n_dropped_collision == int(again.sum())
    assert dropped.n_dropped_placement == flagged.n_dropped_placement
    assert not check_collisions(scene, dropped).collides.any()
    res = jaxstab.screen(scene, flagged, progress=False)
    np.testing.assert_array_equal(res.collision, again)
    assert jaxstab.screen(scene, flagged, progress=False, collisions=False).collision is None
    with pytest.raises(ValueError, match="collisions: expected one of"):
        scene.sample_candidates(4, key, collisions="yes")


@pytest.mark.parametrize("clearance", [0.0, 0.03])
def test_sphere_precheck_gives_mujocos_answers(clearance):
    """The bounding-volume pre-check hands MuJoCo only the candidates that may touch: the
    contacts found (geom pairs) and the depths are those of MuJoCo on every candidate, on
    random postures (many collide) and on sampled grasps (most do not), and MuJoCo is skipped
    for most sampled grasps."""
    from jaxstab.problems import collision as _collision

    scene = dual_arm_board()
    chk = _collision.checker(scene, LINK_RADIUS, clearance, True, (), None)
    rng = np.random.default_rng(4)
    rand = [rng.uniform(*a.joint_limits, (300, a.dof)) for a in scene.arms]
    cands = scene.sample_candidates(300, jax.random.PRNGKey(9), collisions="off")
    for qs in (rand, [np.asarray(q, np.float64) for q in cands.q]):
        qpos = chk.arm_qpos(qs)
        (h1, d1), (h2, d2) = chk.contacts(qpos), chk.sphere_clear(qpos)
        assert [h is None for h in h1] == [h is None for h in h2]
        np.testing.assert_array_equal(d1, d2)
        for a, b in zip(h1, h2):
            if a is not None:
                np.testing.assert_array_equal(a[2], b[2])
    skipped = np.mean(~chk.spheres.may_touch(qpos))
    assert skipped >= 0.3, skipped  # (sampled grasps; seen 0.37 with a 3 cm clearance)


# The pieces' poses of the batched numpy kinematics against MuJoCo's mj_kinematics, float64:
# the same recursion, in another order of operations [seen 4e-16 m]
POSE_ATOL = 1e-12


@pytest.mark.parametrize("which", ["panda", "ur5"])
def test_batched_piece_poses_equal_mujocos(which):
    from jaxstab.problems import collision as _collision

    scene = dual_arm_board() if which == "panda" else ur5_scene()
    chk = _collision.checker(scene, LINK_RADIUS, 0.0, True, (), None)
    rng = np.random.default_rng(1)
    qs = [rng.uniform(*np.clip(a.joint_limits, -3, 3), (200, a.dof)) for a in scene.arms]
    fast = chk.arm_qpos(qs).reshape(200, -1, 7)
    ref = chk.arm_qpos(qs, vectorized=False).reshape(200, -1, 7)
    np.testing.assert_allclose(fast[..., :3], ref[..., :3], rtol=0, atol=POSE_ATOL)
    # quaternions up to sign (the same rotation)
    dot = np.abs(np.sum(fast[..., 3:] * ref[..., 3:], axis=-1))
    np.testing.assert_allclose(dot, 1.0, rtol=0, atol=POSE_ATOL)
