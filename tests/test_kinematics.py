"""Reference-answer tests of jaxstab.Robot against MuJoCo's C functions, MJX and
pytorch-kinematics, on real robots from example-robot-data and the shipped dual Panda."""

from __future__ import annotations

import copy
import functools
import importlib.metadata

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxstab
from jaxstab.kinematics.robot import Robot, default_dual_arm_path, load_dual_arm

# float64 runs the same arithmetic as MuJoCo in a different order: agreement is at round-off
# level (observed ~1e-14 on lengths of order 1 m and torques of order 100 N m), so 1e-9,
# scaled by the size of the reference quantity, leaves a wide margin yet catches any model
# error (a wrong offset shows at 1e-4 or more).
F64_TOL = 1e-9
# float32 has a unit round-off of 6e-8; a 7-joint chain accumulates a few tens of those.
# 1e-5 relative to the size of the quantity (max |ref|, at least 1) is the bound.
F32_RTOL = 1e-5
# pytorch-kinematics rounds the URDF's joint offsets to float32 while parsing, even when the
# chain is built and evaluated in float64 (observed errors 2e-8 to 1.4e-7): it is held to 1e-6,
# still far below any modelling error.
PK_TOL = 1e-6
N_CONFIGS = 100

ROBOTS = {
    # name: (file suffix in example-robot-data, tool)
    "panda": ("panda_description/urdf/panda.urdf", "panda_hand"),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", "ee_link"),
    "kinova": ("kinova_description/robots/kinova.urdf", "j2s6s200_end_effector"),
}


@functools.lru_cache(maxsize=None)
def erd_path(suffix: str) -> str:
    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files:
        if str(f).replace("\\", "/").endswith(suffix):
            return str(dist.locate_file(f))
    raise FileNotFoundError(suffix)


@functools.lru_cache(maxsize=None)
def robot_named(name: str) -> Robot:
    suffix, tool = ROBOTS[name]
    return Robot.from_file(erd_path(suffix), tool=tool)


def random_q(robot: Robot, n: int, seed: int = 0) -> np.ndarray:
    lo, hi = robot.joint_limits
    lo = np.maximum(lo, -np.pi)
    hi = np.minimum(hi, np.pi)
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, robot.dof))


def mujoco_reference(robot: Robot, qs: np.ndarray, model=None):
    """Tool pose, Jacobian (mj_jac at the tool point) and qfrc_bias at zero velocity."""
    m = robot.model if model is None else model
    d = mujoco.MjData(m)
    out = {"pos": [], "rot": [], "jac": [], "grav": [], "jac_frame": []}
    body = robot._tool_body
    site = robot._tool_site
    for q in qs:
        d.qpos[:] = m.qpos0
        d.qpos[robot.qpos_indices] = q
        d.qvel[:] = 0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        if site >= 0:
            p, r = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
        else:
            p, r = d.xpos[body].copy(), d.xmat[body].reshape(3, 3).copy()
        p = p + r @ robot._offset_pos
        r = r @ robot._offset_rot
        jp = np.zeros((3, m.nv))
        jr = np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, p, body)
        # mj_jacSite / mj_jacBody at the tool frame origin (no offset): the same numbers.
        fp = np.zeros((3, m.nv))
        fr = np.zeros((3, m.nv))
        if site >= 0:
            mujoco.mj_jacSite(m, d, fp, fr, site)
        else:
            mujoco.mj_jacBody(m, d, fp, fr, body)
        bias = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 0, bias)
        idx = robot.dof_indices
        out["pos"].append(p)
        out["rot"].append(r)
        out["jac"].append(np.vstack([jp, jr])[:, idx])
        out["jac_frame"].append(np.vstack([fp, fr])[:, idx])
        out["grav"].append(bias[idx])
    return {k: np.array(v) for k, v in out.items()}


def assert_close(got, want, tol, what):
    got = np.asarray(got, dtype=np.float64)
    want = np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape, (what, got.shape, want.shape)
    scale = max(1.0, float(np.abs(want).max()))
    err = float(np.abs(got - want).max())
    assert err <= tol * scale, f"{what}: max error {err:.3g} > {tol:g} * {scale:.3g}"


def check_all(outs, ref, tol, tag):
    pos, rot, jac, grav = outs
    assert_close(pos, ref["pos"], tol, f"{tag} pos")
    assert_close(rot, ref["rot"], tol, f"{tag} rot")
    assert_close(jac, ref["jac"], tol, f"{tag} jac")
    assert_close(grav, ref["grav"], tol, f"{tag} gravity")


# ------------------------------------------------------------------ against MuJoCo C


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_against_mujoco_c_float64(name):
    robot = robot_named(name)
    qs = random_q(robot, N_CONFIGS, seed=1)
    ref = mujoco_reference(robot, qs)
    assert_close(ref["jac_frame"], ref["jac"], 1e-12, "mj_jacBody vs mj_jac")
    with jax.enable_x64(True):
        outs = robot.kinematics(jnp.asarray(qs, dtype=jnp.float64))
        assert outs[0].dtype == jnp.float64
        check_all(outs, ref, F64_TOL, f"{name} f64")
        # The single-purpose entry points agree with the fused one.
        p, r = robot.fk(qs)
        assert_close(p, ref["pos"], F64_TOL, "fk")
        assert_close(robot.jacobian(qs), ref["jac"], F64_TOL, "jacobian")
        assert_close(robot.gravity_torque(qs), ref["grav"], F64_TOL, "gravity_torque")


@pytest.mark.parametrize("name", ["panda", "ur10"])
def test_against_mujoco_c_float32(name):
    robot = robot_named(name)
    qs = random_q(robot, N_CONFIGS, seed=2)
    ref = mujoco_reference(robot, qs)
    outs = jax.jit(robot.kinematics)(jnp.asarray(qs, dtype=jnp.float32))
    assert all(o.dtype == jnp.float32 for o in outs)
    check_all(outs, ref, F32_RTOL, f"{name} f32")


INLINE = """
<mujoco>
  <compiler angle="radian"/>
  <option gravity="0.3 -0.2 -9.6"/>
  <worldbody>
    <body name="base" pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
      <inertial pos="0 0 0.05" mass="2" diaginertia="0.01 0.01 0.01"/>
      <joint name="j1" type="hinge" axis="0.3 0.5 0.8" pos="0.01 0.02 0" ref="0.4"/>
      <body name="b2" pos="0.2 0 0.1" euler="0.3 0.2 0.1">
        <inertial pos="0.05 0 0" mass="1.5" diaginertia="0.01 0.01 0.01"/>
        <joint name="s2" type="slide" axis="1 0.2 0" ref="0.05"/>
        <joint name="j3" type="hinge" axis="0 1 0" pos="0 0 0.03"/>
        <body name="branch" pos="0 0.1 0">
          <inertial pos="0.02 0.03 0" mass="0.7" diaginertia="0.01 0.01 0.01"/>
          <joint name="off" type="hinge" axis="1 0 0" ref="0.2"/>
        </body>
        <body name="b4" pos="0.3 0 0">
          <inertial pos="0.1 0 0.01" mass="0.9" diaginertia="0.01 0.01 0.01"/>
          <joint name="j4" type="hinge" axis="0 0 1"/>
          <site name="tip" pos="0.15 0.01 0.02" euler="0.1 0.2 0.3"/>
          <body name="beyond" pos="0.2 0 0">
            <inertial pos="0 0 0" mass="0.4" diaginertia="0.01 0.01 0.01"/>
            <joint name="j5" type="hinge" axis="1 0 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_inline_slide_ref_offpath_site_offset():
    """Slide joints, non-zero qpos0, a mass on an off-path branch and one beyond the tool,
    a site tool with a tool_offset, and a non-vertical gravity."""
    model = mujoco.MjModel.from_xml_string(INLINE)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, 0.6, -0.8], [0.0, 0.8, 0.6]]
    )
    robot = Robot.from_mujoco(model, tool="tip", tool_offset=(np.array([0.01, -0.02, 0.05]), rot))
    assert robot.joint_names == ("j1", "s2", "j3", "j4")
    np.testing.assert_allclose(robot.q_ref, [0.4, 0.05, 0.0, 0.0])
    qs = np.random.default_rng(3).uniform(-2, 2, size=(N_CONFIGS, 4))
    ref = mujoco_reference(robot, qs)
    with jax.enable_x64(True):
        check_all(robot.kinematics(qs), ref, F64_TOL, "inline f64")
    with pytest.raises(ValueError, match="torque_limits"):
        _ = robot.torque_limits
    given = Robot.from_mujoco(model, tool="tip", torque_limits=(-5.0, [5, 6, 7, 8]))
    np.testing.assert_allclose(given.torque_limits[1], [5, 6, 7, 8])
    # A body tool in the middle of the chain: everything beyond it is lumped into it.
    mid = Robot.from_mujoco(model, tool="b2")
    assert mid.joint_names == ("j1", "s2", "j3")
    qs3 = qs[:, :3]
    ref = mujoco_reference(mid, qs3)
    with jax.enable_x64(True):
        check_all(mid.kinematics(qs3), ref, F64_TOL, "inline mid f64")


# ------------------------------------------------------------------ against MJX


def test_against_mjx_backend():
    robot = robot_named("panda")
    ref_robot = robot.with_backend("mjx")
    qs = jnp.asarray(random_q(robot, N_CONFIGS, seed=4), dtype=jnp.float32)
    mine = jax.jit(robot.kinematics)(qs)
    theirs = jax.jit(ref_robot.kinematics)(qs)
    for a, b, what in zip(mine, theirs, ("pos", "rot", "jac", "gravity")):
        assert_close(a, b, F32_RTOL, f"jax vs mjx {what}")
    # ... and MJX itself against MuJoCo C.
    check_all(theirs, mujoco_reference(robot, np.asarray(qs)), F32_RTOL, "mjx vs C")


def test_mjx_backend_dual_arm_with_base():
    left, _ = load_dual_arm()
    base_p = np.array([0.3, -0.2, 0.5])
    base_r = _rot(np.array([0.2, -0.5, 0.9]), 0.7)
    moved = left.with_base(base_p, base_r)
    qs = jnp.asarray(random_q(left, 16, seed=5), dtype=jnp.float32)
    a = jax.jit(moved.kinematics)(qs)
    b = jax.jit(moved.with_backend("mjx").kinematics)(qs)
    for x, y, what in zip(a, b, ("pos", "rot", "jac", "gravity")):
        assert_close(x, y, F32_RTOL, f"dual arm with_base jax vs mjx {what}")


# ------------------------------------------------------------------ against pytorch-kinematics


@pytest.mark.parametrize("name", ["panda", "ur10", "kinova"])
def test_against_pytorch_kinematics(name):
    # test extras ('.[test]'), imported here to keep torch's import time out of the other tests;
    # missing, the test fails rather than skips
    import pytorch_kinematics as pk
    import torch

    suffix, tool = ROBOTS[name]
    with open(erd_path(suffix), "rb") as f:
        chain = pk.build_serial_chain_from_urdf(f.read(), tool).to(dtype=torch.float64)
    robot = robot_named(name)
    assert tuple(chain.get_joint_parameter_names()) == robot.joint_names
    qs = random_q(robot, N_CONFIGS, seed=6)
    th = torch.tensor(qs, dtype=torch.float64)
    mat = chain.forward_kinematics(th).get_matrix().numpy()
    jac_pk = chain.jacobian(th).numpy()  # base frame, at the end link's origin
    with jax.enable_x64(True):
        pos, rot, jac, _ = robot.kinematics(qs)
        # Both are expressed in the URDF's root link frame (MuJoCo's world for a URDF); pk's
        # Jacobian is taken at the end link's origin, like ours without a tool_offset.
        assert_close(pos, mat[:, :3, 3], PK_TOL, f"{name} pk pos")
        assert_close(rot, mat[:, :3, :3], PK_TOL, f"{name} pk rot")
        assert_close(jac, jac_pk, PK_TOL, f"{name} pk jac")


# ------------------------------------------------------------------ autodiff and transforms


def _rot(axis, angle):
    out = np.zeros(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, float) / np.linalg.norm(axis), angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, out)
    return mat.reshape(3, 3)


def test_jacfwd_matches_jacobian():
    left, _ = load_dual_arm()
    with jax.enable_x64(True):
        for q in random_q(left, 5, seed=7):
            q = jnp.asarray(q)
            jac = left.jacobian(q)
            dpos = jax.jacfwd(lambda x: left.fk(x)[0])(q)
            np.testing.assert_allclose(dpos, jac[:3], atol=1e-12)
            # Angular rows: dR/dq_i R^T = [w_i]x.
            rot = left.fk(q)[1]
            drot = jax.jacfwd(lambda x: left.fk(x)[1])(q)  # (3, 3, dof)
            skew = jnp.einsum("ijk,lj->kil", drot, rot)  # (dof, 3, 3)
            w = jnp.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=0)
            np.testing.assert_allclose(w, jac[3:], atol=1e-12)
            # Reverse mode through the gravity torque: d/dq of sum(g) vs finite differences.
            grad = jax.grad(lambda x: left.gravity_torque(x).sum())(q)
            eps = 1e-6
            fd = np.array(
                [
                    (
                        left.gravity_torque(q.at[i].add(eps)).sum()
                        - left.gravity_torque(q.at[i].add(-eps)).sum()
                    )
                    / (2 * eps)
                    for i in range(left.dof)
                ]
            )
            np.testing.assert_allclose(grad, fd, atol=1e-6)


# dJ/dq: the derivative of the Jacobian with respect to the joints (the LP's J^T and the IK
# projection's pseudo-inverse depend on q, so every gradient through q uses it), forward mode
# against central differences, of jaxstab's Jacobian and of MuJoCo's mj_jac (independent).
# DJ_STEP 1e-6 in float64: truncation h^2 |d^3 J| / 6 ~ 1e-13, round-off 1e-16 / 1e-6 = 1e-10
# on entries of order 1 m, so DJ_F64_TOL 1e-8 (relative to max(1, max |dJ|)).
# float32: forward mode in float32 against the float64 derivative, F32_RTOL as for the
# Jacobian itself (the same operations, differentiated).
DJ_STEP = 1e-6
DJ_F64_TOL = 1e-8


def _inline_robot():
    model = mujoco.MjModel.from_xml_string(INLINE)
    return Robot.from_mujoco(
        model, tool="tip", tool_offset=(np.array([0.01, -0.02, 0.05]), np.eye(3))
    )


@pytest.mark.parametrize("name", ["panda", "inline"])
def test_jacobian_derivative_matches_central_differences(name):
    """The arm of the shipped scenes, and hinge and slide joints with a site tool and an
    offset (the inline model). (Any other URDF arm runs the same code path.)"""
    robot = _inline_robot() if name == "inline" else robot_named(name)
    qs = (
        np.random.default_rng(12).uniform(-2, 2, size=(6, robot.dof))
        if name == "inline"
        else random_q(robot, 6, seed=12)
    )
    dof = robot.dof
    steps = DJ_STEP * np.eye(dof)  # (dof, dof)
    plus = (qs[:, None] + steps).reshape(-1, dof)  # (b * dof, dof)
    minus = (qs[:, None] - steps).reshape(-1, dof)
    # (eager: jit of the unrolled chain's forward mode compiles for 20 s, eager runs in 4 s)
    with jax.enable_x64(True):
        djac = np.asarray(jax.vmap(jax.jacfwd(robot.jacobian))(jnp.asarray(qs)))
        assert djac.shape == (6, 6, dof, dof)  # (b, 6, dof, dof)
        jac = robot.jacobian
        fd = lambda a, b: np.moveaxis(((a - b) / (2 * DJ_STEP)).reshape(6, dof, 6, dof), 1, -1)
        own = fd(np.asarray(jac(jnp.asarray(plus))), np.asarray(jac(jnp.asarray(minus))))
        theirs = fd(mujoco_reference(robot, plus)["jac"], mujoco_reference(robot, minus)["jac"])
        assert_close(djac, own, DJ_F64_TOL, f"{name} dJ/dq vs central differences")
        assert_close(djac, theirs, DJ_F64_TOL, f"{name} dJ/dq vs MuJoCo's mj_jac differences")
        assert np.abs(djac).max() > 0.1  # not vacuous: the Jacobian does move with q
    d32 = jax.vmap(jax.jacfwd(robot.jacobian))(jnp.asarray(qs, jnp.float32))
    assert d32.dtype == jnp.float32
    assert_close(d32, djac, F32_RTOL, f"{name} dJ/dq float32")


def test_batch_shapes_jit_vmap():
    left, right = load_dual_arm()
    q = jnp.asarray(random_q(left, 12, seed=8).reshape(3, 4, 7), dtype=jnp.float32)
    pos, rot, jac, grav = jax.jit(left.kinematics)(q)
    assert pos.shape == (3, 4, 3) and rot.shape == (3, 4, 3, 3)
    assert jac.shape == (3, 4, 6, 7) and grav.shape == (3, 4, 7)
    vpos, _ = jax.vmap(jax.vmap(left.fk))(q)
    np.testing.assert_allclose(vpos, pos, atol=1e-6)
    # A Robot passes through jit as a (leafless) pytree argument.
    f = jax.jit(lambda robot, x: robot.fk(x)[0])
    np.testing.assert_allclose(f(right, q), right.fk(q)[0], atol=1e-6)
    # Large batches go through the chunked path (lax.map over padded chunks): same numbers.
    big = jnp.asarray(random_q(left, 2 * 1100, seed=11).reshape(2, 1100, 7), dtype=jnp.float32)
    chunked = jax.jit(left.kinematics)(big)
    direct = left._jax_chain(big, True, True)
    for a, b in zip(chunked, direct):
        assert a.shape == b.shape
        assert_close(a, b, F32_RTOL, "chunked vs direct")
    p1, _ = left.fk(np.zeros(7))
    assert p1.shape == (3,) and p1.dtype == jnp.float32


def test_with_base_by_hand():
    robot = robot_named("panda")
    base_p = np.array([0.4, -0.3, 0.8])
    base_r = _rot([0.3, -0.4, 0.5], 2.1)
    moved = robot.with_base(base_p, base_r)
    qs = random_q(robot, 20, seed=9)
    # Gravity: the same vector in the new world, i.e. base_r^T g in the model's frame.
    model = copy.deepcopy(robot.model)
    model.opt.gravity[:] = base_r.T @ robot.model.opt.gravity
    ref = mujoco_reference(robot, qs, model=model)
    with jax.enable_x64(True):
        pos, rot, jac, grav = moved.kinematics(qs)
        assert_close(pos, base_p + ref["pos"] @ base_r.T, F64_TOL, "with_base pos")
        assert_close(rot, np.einsum("ij,njk->nik", base_r, ref["rot"]), F64_TOL, "with_base rot")
        jref = np.concatenate(
            [
                np.einsum("ij,njk->nik", base_r, ref["jac"][:, :3]),
                np.einsum("ij,njk->nik", base_r, ref["jac"][:, 3:]),
            ],
            axis=1,
        )
        assert_close(jac, jref, F64_TOL, "with_base jac")
        assert_close(grav, ref["grav"], F64_TOL, "with_base gravity")
        # Composition: moving twice is moving once by the product.
        twice = robot.with_base(np.zeros(3), base_r).with_base(base_p, np.eye(3))
        assert_close(twice.fk(qs)[0], pos, F64_TOL, "with_base composed")


# ------------------------------------------------------------------ the shipped dual arm


def test_dual_arm_matches_panda_urdf():
    left, right = load_dual_arm()
    assert jaxstab.load_dual_arm is load_dual_arm
    assert default_dual_arm_path().endswith("dual_panda.xml")
    urdf = Robot.from_file(erd_path(ROBOTS["panda"][0]), tool="panda_hand_tcp")
    lo, hi = left.torque_limits
    np.testing.assert_allclose(hi, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_allclose(lo, -hi)
    np.testing.assert_allclose(left.joint_limits[0], urdf.joint_limits[0])
    np.testing.assert_allclose(right.joint_limits[1], urdf.joint_limits[1])
    np.testing.assert_allclose(urdf.torque_limits[1], hi)
    qs = random_q(left, N_CONFIGS, seed=10)
    model = left.model
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    with jax.enable_x64(True):
        up, ur, uj, ug = urdf.kinematics(qs)
        for arm, base in ((left, "left_link0"), (right, "right_link0")):
            b = model.body(base).id
            bp, br = d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()
            pos, rot, jac, grav = arm.kinematics(qs)
            # Into the arm's base frame.
            pos_b = (pos - bp[None]) @ br
            rot_b = np.einsum("ji,njk->nik", br, rot)
            jac_b = np.concatenate(
                [
                    np.einsum("ji,njk->nik", br, jac[:, :3]),
                    np.einsum("ji,njk->nik", br, jac[:, 3:]),
                ],
                axis=1,
            )
            assert_close(pos_b, up, F64_TOL, f"{base} pos")
            assert_close(rot_b, ur, F64_TOL, f"{base} rot")
            assert_close(jac_b, uj, F64_TOL, f"{base} jac")
            # The bases are only yawed, so gravity is the same vector in each base frame.
            assert_close(grav, ug, F64_TOL, f"{base} gravity")
    # Geometry of the scene: the arms face each other across y = 0.
    assert model.body("left_link0").pos[1] == pytest.approx(-0.6)
    assert model.body("right_link0").pos[1] == pytest.approx(0.6)


# ------------------------------------------------------------------ bad input


def _one_line(exc):
    msg = str(exc.value)
    assert "\n" not in msg, msg
    return msg


def test_unknown_tool():
    with pytest.raises(ValueError) as e:
        Robot.from_file(erd_path(ROBOTS["panda"][0]), tool="no_such_link")
    msg = _one_line(e)
    assert "tool" in msg and "no_such_link" in msg and "panda_hand" in msg


def test_wrong_q_size():
    left, _ = load_dual_arm()
    for bad in (np.zeros(6), np.zeros((4, 8)), np.float32(1.0)):
        with pytest.raises(ValueError) as e:
            left.kinematics(bad)
        msg = _one_line(e)
        assert "q" in msg and "7" in msg


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="does_not_exist.urdf"):
        Robot.from_file(tmp_path / "does_not_exist.urdf", tool="x")
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='r'><link name='a'>")
    with pytest.raises(ValueError) as e:
        Robot.from_file(bad, tool="a")
    assert "broken.urdf" in _one_line(e)
    bad_mjcf = tmp_path / "broken.xml"
    bad_mjcf.write_text(
        "<mujoco><worldbody><body><joint type='nonsense'/></body></worldbody></mujoco>"
    )
    with pytest.raises(ValueError) as e:
        Robot.from_file(bad_mjcf, tool="a")
    assert "broken.xml" in _one_line(e)
    with pytest.raises(ValueError, match="backend"):
        Robot.from_file(default_dual_arm_path(), tool="left_tool", backend="torch")
