"""Scenes: IK accuracy, LP data checked against MuJoCo C and hand-written statics, gravity,
a closed-form case, bad inputs, scenes as immutable values keyed by their contents."""

import dataclasses
import math
import pickle
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxstab
from jaxstab import ConicOperation, ForcefulOperation
from jaxstab.solvers.reference.highs import highs_margin
from jaxstab.kinematics.ik import pose_error
from jaxstab.problems.scene_parts import Face, Grip, HeldObject
from jaxstab.problems.scene import Scene
from jaxstab.scenes import dual_arm_board
from jaxstab.problems import scene as _scene

from _refs import _mujoco_statics, check_physics

# IK tolerance of the issue: tool pose equals grip pose to 1e-5 (m and rad).
IK_TOL = 1e-5
# float32 LP data against float64 MuJoCo: Jacobians of a ~1 m arm to ~1e-6, torques of tens of
# N·m to ~1e-4 relative.
KIN_TOL = 2e-5


@pytest.fixture(scope="module")
def board():
    scene = dual_arm_board()
    cands = scene.sample_candidates(64, jax.random.PRNGKey(3))
    return scene, cands


def test_ik_reaches_grip_poses(board):
    scene, c = board
    assert c.n_requested == 64 and c.n + c.n_dropped == 64
    assert c.n >= 48  # the default scene is reachable almost everywhere
    for i, arm in enumerate(scene.arms):
        q = np.asarray(c.q[i])
        lo, hi = arm.joint_limits
        assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
        pos, rot = arm.fk(c.q[i])
        _, pe, re = pose_error(pos, rot, c.grip_pos[:, i], c.grip_rot[:, i])
        assert float(np.max(pe)) < IK_TOL and float(np.max(re)) < IK_TOL
        # Independent check in float64 through MuJoCo C.
        d = mujoco.MjData(arm.model)
        sid = mujoco.mj_name2id(arm.model, mujoco.mjtObj.mjOBJ_SITE, arm.tool)
        for j in range(0, c.n, 16):
            d.qpos[arm.qpos_indices] = q[j]
            mujoco.mj_kinematics(arm.model, d)
            np.testing.assert_allclose(
                d.site_xpos[sid], np.asarray(c.grip_pos[j, i]), atol=2 * IK_TOL
            )
            np.testing.assert_allclose(
                d.site_xmat[sid].reshape(3, 3), np.asarray(c.grip_rot[j, i]), atol=2 * IK_TOL
            )


def test_ik_second_stage_continues(board, monkeypatch):
    """With a first stage too short for any instance (3 iterations from the middle of the
    limits), the instances continue from where they stopped: the attempt then reaches the
    targets as well, without random restarts (``restarts=0``), checked through MuJoCo C."""
    from jaxstab.kinematics import ik

    scene, c = board
    arm = scene.arms[1]
    tp, tr = np.asarray(c.grip_pos[:, 1], np.float64), np.asarray(c.grip_rot[:, 1], np.float64)
    key = jax.random.PRNGKey(0)
    monkeypatch.setattr(ik, "FIRST_STAGE", 3)
    _, pe3, re3, conv3 = ik.solve_ik(arm, tp, tr, key, iterations=3, restarts=0)
    assert not np.any(conv3)  # 3 iterations alone reach nothing
    q, pe, re, conv = ik.solve_ik(arm, tp, tr, key, iterations=40, restarts=0)
    assert np.all(conv)
    d = mujoco.MjData(arm.model)
    sid = mujoco.mj_name2id(arm.model, mujoco.mjtObj.mjOBJ_SITE, arm.tool)
    for j in range(c.n):
        d.qpos[arm.qpos_indices] = q[j]
        mujoco.mj_kinematics(arm.model, d)
        np.testing.assert_allclose(d.site_xpos[sid], tp[j], atol=2 * IK_TOL)
        np.testing.assert_allclose(d.site_xmat[sid].reshape(3, 3), tr[j], atol=2 * IK_TOL)


def test_grip_frames_on_faces(board):
    scene, c = board
    obj = scene.obj
    for i, fi in enumerate(scene.arm_faces):
        face = obj.faces[fi]
        local = (np.asarray(c.grip_pos[:, i]) - obj.pos) @ obj.rot
        off = local - face.centre
        assert np.allclose(off @ face.normal, 0, atol=1e-6)
        assert np.all(np.abs(off @ face.u) <= face.half_size[0] + 1e-6)
        z = np.asarray(c.grip_rot[:, i, :, 2])
        np.testing.assert_allclose(z, np.broadcast_to(-obj.rot @ face.normal, z.shape), atol=1e-6)


@pytest.mark.parametrize("gravity", [True, False])
def test_problems_are_physically_right(board, gravity):
    scene, c = board
    scene = scene.replace(gravity=gravity)
    op = scene.default_operation()
    prob = scene.grasp_problems(c, op)
    assert prob.batch_shape == (c.n, op.n_primitives)
    res = highs_margin(prob)
    assert np.all(res.status == 0)
    torques = np.einsum(
        "npij,npj->npi", np.asarray(prob.jacobian_t, np.float64), res.wrenches
    ) + np.asarray(prob.torque_offset, np.float64)
    check_physics(scene, c, op.forces(), op.point, res.wrenches, torques, range(0, c.n, 7))
    # The builder's J^T and gravity torque against MuJoCo C directly.
    for j in range(0, c.n, 13):
        row = 0
        for i, arm in enumerate(scene.arms):
            J, bias = _mujoco_statics(arm, np.asarray(c.q[i][j], np.float64))
            R = np.asarray(c.grip_rot[j, i], np.float64)
            want = np.concatenate([J[:3].T @ R, J[3:].T @ R], axis=1)
            got = np.asarray(prob.jacobian_t[j, 0, row : row + arm.dof, 6 * i : 6 * i + 6])
            np.testing.assert_allclose(got, want, atol=KIN_TOL)
            off = np.asarray(prob.torque_offset[j, 0, row : row + arm.dof])
            np.testing.assert_allclose(off, bias if gravity else 0.0, atol=1e-3, rtol=1e-4)
            row += arm.dof
    ext = np.asarray(prob.external_wrench[0, 0])
    if not gravity:
        f0 = op.forces()[0]
        np.testing.assert_allclose(ext[:3], scene.obj.rot @ f0, atol=1e-5)
    else:
        np.testing.assert_allclose(
            ext[:3],
            scene.obj.rot @ op.forces()[0] + scene.obj.mass * scene.gravity_vector,
            atol=1e-4,
        )


def test_idealized_operation_gives_one_problem(board):
    scene, c = board
    op = ForcefulOperation(point=[0.1, 0.05, 0.015], force=[0, 0, -30.0])
    prob = scene.grasp_problems(c[:5], op)
    assert prob.batch_shape == (5, 1)


# ----------------------------------------------------------------------------- closed form

CARTESIAN = """
<mujoco>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="bx">
      <joint name="x" type="slide" axis="1 0 0" range="-1 1"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
      <body name="by">
        <joint name="y" type="slide" axis="0 1 0" range="-1 1"/>
        <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
        <body name="bz">
          <joint name="z" type="slide" axis="0 0 1" range="-1 1"/>
          <inertial pos="0 0 0" mass="{mz}" diaginertia="0.01 0.01 0.01"/>
          <site name="tool" pos="0 0 0" quat="0 1 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" forcerange="-100 100"/>
    <motor joint="y" forcerange="-100 100"/>
    <motor joint="z" forcerange="-{tz} {tz}"/>
  </actuator>
</mujoco>
"""


def _cartesian_scene(gravity, mz=2.0, tz=80.0, fz=60.0, mass=1.5):
    model = mujoco.MjModel.from_xml_string(CARTESIAN.format(mz=mz, tz=tz))
    arm = jaxstab.Robot.from_mujoco(model, tool="tool")
    top = Face(
        centre=[0, 0, 0.05],
        normal=[0, 0, 1],
        u=[1, 0, 0],
        half_size=[0.0, 0.0],
        roll_range=(0.0, 0.0),
    )
    obj = HeldObject(
        pos=[0.3, 0.2, 0.4],
        rot=np.eye(3),
        mass=mass,
        com=[0, 0, 0],
        ref_point=[0, 0, 0.05],
        faces=(top,),
    )
    grip = Grip(force_max=[50.0, 50.0, fz], torque_max=[5.0, 5.0, 5.0])
    return Scene(arms=(arm,), obj=obj, grips=grip, arm_faces=(0,), gravity=gravity)


@pytest.mark.parametrize("gravity", [True, False])
def test_closed_form_single_cartesian_grip(gravity):
    # One grip holds the object: the balance fixes w, so the margin is the tightest slack.
    # The tool sits at the reference point pointing down, the force F presses down there:
    # grip force along the grip z is F_tot = F + m g, the z slide carries F_tot + M_z g, so
    #   margin = min(1 - F_tot / fz_max, 1 - (F_tot + M_z g) / tz_max).
    scene = _cartesian_scene(gravity)
    c = scene.sample_candidates(4, jax.random.PRNGKey(0))
    assert c.n == 4
    F = 20.0
    op = ConicOperation(
        point=[0, 0, 0.05], axis=[0, 0, -1], magnitude=F, half_angle=0.0, n_primitives=3
    )
    g = 9.81 if gravity else 0.0
    f_tot = F + 1.5 * g
    # Slide masses downstream of z only: M_z = 2 kg (x and y carry it but are horizontal).
    want = min(1 - f_tot / 60.0, 1 - (f_tot + 2.0 * g) / 80.0)
    res = jaxstab.screen(scene, c, op, progress=False, certify=True)
    np.testing.assert_allclose(res.margin, want, atol=1e-4)
    h = highs_margin(scene.grasp_problems(c, op)).margin
    np.testing.assert_allclose(h, want, atol=1e-5)


# ----------------------------------------------------------------------------- bad inputs


def test_bad_inputs_raise(board):
    scene, c = board
    with pytest.raises(ValueError, match="normal"):
        Face(centre=[0, 0, 0], normal=[0, 0, 0], u=[1, 0, 0], half_size=[1, 1])
    with pytest.raises(ValueError, match="half_size"):
        Face(centre=[0, 0, 0], normal=[0, 0, 1], u=[1, 0, 0], half_size=[1, -1])
    with pytest.raises(ValueError, match="force_max"):
        Grip(force_max=[1, 2], torque_max=[1, 1, 1])
    with pytest.raises(ValueError, match="rot"):
        HeldObject(
            pos=[0, 0, 0], rot=2 * np.eye(3), mass=1.0, com=[0, 0, 0], ref_point=[0, 0, 0], faces=()
        )
    with pytest.raises(ValueError, match="mass"):
        HeldObject(
            pos=[0, 0, 0], rot=np.eye(3), mass=-1.0, com=[0, 0, 0], ref_point=[0, 0, 0], faces=()
        )
    with pytest.raises(ValueError, match="arm_faces"):
        scene.replace(arm_faces=(0, 7))
    with pytest.raises(ValueError, match="grip_pos"):
        scene.grasp_problems(
            jaxstab.Candidates(q=c.q, grip_pos=c.grip_pos[:, :1], grip_rot=c.grip_rot),
            scene.default_operation(),
        )
    with pytest.raises(ValueError, match=r"q\[1\]"):
        scene.grasp_problems(
            jaxstab.Candidates(q=(c.q[0], c.q[1][:, :3]), grip_pos=c.grip_pos, grip_rot=c.grip_rot),
            scene.default_operation(),
        )
    with pytest.raises(ValueError, match="operation"):
        scene.grasp_problems(c, "drill")
    with pytest.raises(ValueError, match="n"):
        scene.sample_candidates(0, jax.random.PRNGKey(0))


# ------------------------------------------------------------------------------ input checks


def test_roll_range_in_degrees_is_refused():
    face = dict(centre=[0, 0, 0], normal=[0, 0, 1], u=[1, 0, 0], half_size=[0.1, 0.1])
    with pytest.raises(ValueError, match=r"roll_range: .*radians.*got \(-45\.0, 45\.0\)") as e:
        Face(**face, roll_range=(-45, 45))
    assert "-0.7854" in str(e.value)  # the radians the user probably meant
    with pytest.raises(ValueError, match="roll_range"):
        Face(**face, roll_range=(0.0, 7.0))  # more than a full turn
    # A full turn either way, and ranges off zero within a turn, are radians and accepted.
    assert Face(**face, roll_range=(-math.pi, math.pi)).roll_range == (-math.pi, math.pi)
    assert Face(**face, roll_range=(3.0, 6.0)).roll_range == (3.0, 6.0)


def test_nan_candidates_are_named_by_screen(board):
    scene, c = board
    q0 = np.array(c.q[0])
    q0[3, 2] = np.nan
    q0[5, 0] = np.inf
    bad = jaxstab.Candidates(q=(q0, c.q[1]), grip_pos=c.grip_pos, grip_rot=c.grip_rot)
    with pytest.raises(
        ValueError,
        match=r"candidates\.q\[0\]: .*2 of 64 candidates "
        r"\(indices 3, 5\)",
    ):
        jaxstab.screen(scene, bad, progress=False)
    gp = np.array(c.grip_pos)
    gp[7, 1, 0] = np.nan
    bad = jaxstab.Candidates(q=c.q, grip_pos=gp, grip_rot=c.grip_rot)
    with pytest.raises(ValueError, match=r"candidates\.grip_pos: .*\(indices 7\)"):
        jaxstab.screen(scene, bad, progress=False)


def test_nan_candidates_inside_jit_give_a_status_not_nan(board):
    """Traced candidates are not checked: the solver's INVALID_INPUT status marks them, with
    the dtype's lowest finite margin (never NaN, never a plausible margin), and the good
    candidates of the same batch are unaffected."""
    scene, c = board
    sub = c[np.arange(4)]
    q0 = np.array(sub.q[0])
    q0[1, 2] = np.nan
    op = ForcefulOperation([0, 0, 0.015], [0, 0, -20.0])

    @jax.jit
    def margins(q0, q1):
        cand = jaxstab.Candidates(q=(q0, q1), grip_pos=sub.grip_pos, grip_rot=sub.grip_rot)
        sol = jaxstab.solve_margin(scene.grasp_problems(cand, op))
        return sol.margin, sol.status, sol.stable, sol.wrenches, sol.torques

    m, st, stable, w, tau = (np.asarray(x) for x in margins(jnp.asarray(q0), sub.q[1]))
    m, st, stable = m.reshape(4), st.reshape(4), stable.reshape(4)
    assert st[1] == jaxstab.Status.INVALID_INPUT
    assert m[1] == np.finfo(m.dtype).min and not stable[1]
    assert np.all(np.isfinite(m)) and np.all(np.isfinite(w)) and np.all(np.isfinite(tau))
    good = jaxstab.solve_margin(scene.grasp_problems(sub[np.array([0, 2, 3])], op))
    np.testing.assert_allclose(m[[0, 2, 3]], np.asarray(good.margin).reshape(3), atol=1e-5)


def test_torque_limit_checks(board):
    scene, _ = board
    arm = scene.arms[0]
    lo, hi = arm.torque_limits
    nan_hi = hi.copy()
    nan_hi[2] = np.nan
    # NaN limits given to a robot are refused where they are given, naming the joints
    with pytest.raises(ValueError) as e:
        jaxstab.Robot.from_mujoco(arm.model, arm.tool, torque_limits=(lo, nan_hi))
    msg = str(e.value)
    assert msg.startswith("torque_limits:") and "NaN" in msg
    assert arm.joint_names[2] in msg and "gives no torque limits" not in msg
    # A range that excludes zero torque (lo < hi < 0, or 0 < lo < hi) is legal but suspicious.
    for a, b in ((-5.0, -1.0), (1.0, 5.0)):
        lo2, hi2 = lo.copy(), hi.copy()
        lo2[1], hi2[1] = a, b
        r = jaxstab.Robot.from_mujoco(arm.model, arm.tool, torque_limits=(lo2, hi2))
        with pytest.warns(UserWarning, match=rf"arms\[0\].*{arm.joint_names[1]}.*excludes zero"):
            scene.replace(arms=(r, scene.arms[1]))
    # Limits that include zero (even one-sided, lo = 0) give no warning.
    lo3 = lo.copy()
    lo3[1] = 0.0
    r = jaxstab.Robot.from_mujoco(arm.model, arm.tool, torque_limits=(lo3, hi))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene.replace(arms=(r, scene.arms[1]))


# ------------------------------------------------------------------------------ scene check


def _ry(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def test_check_default_scene_is_clean(board):
    scene, _ = board
    rep = jaxstab.check_scene(scene, n=8)
    assert isinstance(rep, jaxstab.SceneReport) and rep.ok and rep.warnings == ()
    text = str(rep)
    assert "no warnings" in text and "gravity: on" in text
    assert "torque limits from model file" in text
    for i in range(2):
        a = rep.arms[i]
        assert a["reached"] == 8 and a["approach"][1] == "+z"
        assert a["approach_angle_deg"] < 1.0 and a["torque_source"] == "model file"
    assert rep.candidates.n == 8 and rep.margins.shape == (8,)
    best = rep.best_candidate()
    assert best.n == 1 and float(np.max(rep.margins)) >= 0  # the default scene has stable grips


def test_check_finds_a_rotated_tool_frame(board):
    """The right hand's tool frame turned 90 degrees about its y axis (z now across the
    approach, as the Kinova j2s6s200_end_effector frame): a warning for that arm only, with
    the tool offset that turns it back (here: none)."""
    scene, _ = board
    right = jaxstab.Robot.from_mujoco(
        scene.arms[1].model, "right_tool", tool_offset=(np.zeros(3), _ry(90.0))
    )
    rep = jaxstab.check_scene(scene.replace(arms=(scene.arms[0], right)), n=8)
    # (a hand meeting the face sideways may also put a link into the board: that warning of
    # the collision check is left aside here)
    warns = [w for w in rep.warnings if "candidates collide" not in w]
    assert len(warns) == 1, rep.warnings
    w = warns[0]
    assert w.startswith("arms[1]: the tool frame 'right_tool' approaches along its -x axis")
    assert "rpy_deg = [0, 0, 0]" in w  # composed with the offset: the frame without it
    assert rep.arms[1]["approach"][1] == "-x" and rep.arms[1]["approach_angle_deg"] > 80
    assert rep.arms[0]["approach"][1] == "+z"
    # a frame turned the other way gets the matching fix
    left = jaxstab.Robot.from_mujoco(
        scene.arms[0].model, "left_tool", tool_offset=(np.zeros(3), _ry(-90.0))
    )
    w = jaxstab.check_scene(scene.replace(arms=(left, scene.arms[1])), n=8).warnings
    w = [x for x in w if "candidates collide" not in x]
    assert len(w) == 1 and "its +x axis" in w[0] and "arms[0]" in w[0]


def test_check_reach_gravity_and_torque_sources(board):
    scene, _ = board
    arm = scene.arms[0]
    lo, hi = arm.torque_limits
    given = jaxstab.Robot.from_mujoco(arm.model, arm.tool, torque_limits=(0.5 * lo, 0.5 * hi))
    far = scene.replace(
        arms=(given.with_base(np.array([0.0, -3.0, 0.0]), np.eye(3)), scene.arms[1]),
        gravity_vector=(0.0, 0.0, -9.0),
    )
    rep = jaxstab.check_scene(far, n=4, torque_sources=(None, "scene file (robot[1].torque_max)"))
    text = " ".join(rep.warnings)
    assert "arms[0] reaches none of the 4 sampled grips on face 'left_end'" in text
    assert "its model's gravity [0, 0, -9.81] m/s^2 differs from the scene's [0, 0, -9]" in text
    assert rep.arms[0]["torque_source"] == "given (torque_limits)"
    assert rep.arms[1]["torque_source"] == "scene file (robot[1].torque_max)"
    assert rep.candidates.n == 0 and rep.best_candidate() is None
    off = jaxstab.check_scene(scene.replace(gravity=False), n=4)
    assert "gravity: off" in str(off)
    with pytest.raises(ValueError, match="n: expected an integer >= 1"):
        jaxstab.check_scene(scene, n=0)
    with pytest.raises(ValueError, match="torque_sources: expected 2 labels"):
        jaxstab.check_scene(scene, n=4, torque_sources=("a",))


# ------------------------------------------------------------------------------ scene as a value


def _highs_min_margin(scene, cands, op):
    """Reference: HiGHS margins (float64) of every primitive and the apex, smallest per
    candidate: what ``grasp_margin`` and ``screen`` answer, from an independent solver."""
    prim = highs_margin(scene.grasp_problems(cands, op)).margin  # (n, P)
    apex = highs_margin(scene.apex_problems(cands)).margin  # (n,)
    return np.minimum(np.min(prim, axis=1), apex)


def test_scene_is_immutable(board):
    scene, _ = board
    with pytest.raises(dataclasses.FrozenInstanceError, match=r"immutable.*replace\(gravity"):
        scene.gravity = False
    with pytest.raises(AttributeError, match="immutable"):
        scene.grips = scene.grips[::-1]
    with pytest.raises(AttributeError, match="immutable"):
        del scene.obj
    with pytest.raises(AttributeError):
        scene.obj.mass = 3.0  # the parts are frozen too
    with pytest.raises(ValueError, match="read-only"):
        scene.obj.pos[0] = 1.0  # and so are their arrays
    with pytest.raises(ValueError, match="read-only"):
        scene.gravity_vector[2] = 0.0
    with pytest.raises(TypeError):
        scene.ik_options["tol"] = 1e-3
    # replace validates as the constructor does, and names an unknown argument
    with pytest.raises(ValueError, match="gravity_vector"):
        scene.replace(gravity_vector=[0.0, 0.0])
    with pytest.raises(ValueError, match="unknown scene arguments.*'gravty'"):
        scene.replace(gravty=False)
    assert scene.gravity and scene.replace(gravity=False).gravity is False


def test_changed_scene_never_reuses_a_compiled_program(board):
    # The stale-program bug: a scene passed to jit as a static argument by identity, changed
    # after a first call, silently kept the program compiled for its old contents (here the
    # gravity-on margins). Now scenes are keyed by contents: every call below is checked
    # against HiGHS on a scene built afresh.
    scene, c = board
    sub = c[:6]
    op = scene.default_operation()
    params = jaxstab.GraspParams.from_candidates(scene, sub)
    on = np.asarray(jaxstab.grasp_margin(scene, params, op), np.float64)  # compiled: gravity on
    on_screen = jaxstab.screen(scene, sub, op, progress=False).margin
    off_scene = scene.replace(gravity=False)
    off = np.asarray(jaxstab.grasp_margin(off_scene, params, op), np.float64)
    off_screen = jaxstab.screen(off_scene, sub, op, progress=False).margin
    want_on = _highs_min_margin(scene, sub, op)
    want_off = _highs_min_margin(dual_arm_board(gravity=False), sub, op)
    # float32 LP data and solver against float64 HiGHS; grasp_margin re-projects the grips by
    # 10 warm-started IK steps from postures already on them (a change far below this)
    tol = 2e-4
    np.testing.assert_allclose(on, want_on, atol=tol)
    np.testing.assert_allclose(on_screen, want_on, atol=tol)
    np.testing.assert_allclose(off, want_off, atol=tol)
    np.testing.assert_allclose(off_screen, want_off, atol=tol)
    assert np.min(np.abs(want_off - want_on)) > 10 * tol  # gravity matters for every one


def test_equal_scenes_are_equal_values(board):
    scene, c = board
    a, b = dual_arm_board(), dual_arm_board()  # robots loaded twice, parts built twice
    assert a is not b and a.arms[0] is not b.arms[0]
    assert a == b and hash(a) == hash(b)
    assert a == scene and a.replace() == a and pickle.loads(pickle.dumps(a)) == a
    assert a.obj == b.obj and a.grips[0] == b.grips[0] and a.arms[0] == b.arms[0]
    assert a.arms[0] != a.arms[1]  # same model, other tool
    changed = [
        a.replace(gravity=False),
        a.replace(gravity_vector=[0.0, 0.0, -9.8]),
        a.replace(arm_faces=(1, 0)),
        a.replace(ik_options={"iterations": 7}),
        a.replace(grips=Grip(force_max=[35.0, 70.0, 35.0], torque_max=[1.5, 1.0, 1.4])),
        a.replace(base_poses=(([0.0, 0.0, 1e-3], np.eye(3)), None)),
        a.replace(operation=a.default_operation(4)),
        dual_arm_board(mass=2.5 + 1e-9),
    ]
    for s in changed:
        assert s != a and hash(s) != hash(a)
    # equal scenes share their compiled programs: the second scene compiles nothing
    sub = c[:4]
    a.kinematics(sub)
    before = _scene.kinematics_jit._cache_size()
    kb = b.kinematics(sub)
    assert _scene.kinematics_jit._cache_size() == before
    np.testing.assert_array_equal(np.asarray(kb[0][0]), np.asarray(scene.kinematics(sub)[0][0]))
