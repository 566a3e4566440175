"""Robots and scenes as pytrees: their arrays are leaves, their structure is static.

(a) a changed joint or torque limit, base pose, gravity vector or grip box reuses the compiled
programs of ``grasp_margin`` and of the screen's kinematics and LP assembly (nothing traced or
compiled again); (b) ``jax.vmap`` over base poses equals a loop, for a robot's kinematics and
for the grasp margin; (c) ``jax.grad`` of the grasp margin with respect to a base pose, the
torque limits and a joint limit against central differences (float64); the pytree round trip.

Kept small: the torque-limited two-Panda scene of ``test_grasp_margin.py`` with both bases
moved (so that the bases are leaves), four candidates.

Tolerances:
  FD_STEP = 1e-6, FD_RTOL = 1e-6: central differences in float64, as ``test_grasp_margin.py``
    (the same error budget: IK regularization ~1e-8 relative, truncation and round-off
    ~1e-10).
  VMAP_TOL = 1e-5 (float32): a vmapped evaluation against one call per base pose; the same
    arithmetic batched, so they differ by float32 round-off of reordered reductions at most.
  KIN_TOL = 1e-12 (float64): a vmapped robot's kinematics against a loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _refs import compile_events

import jaxstab
from jaxstab import ConicOperation, GraspParams, grasp_margin
from jaxstab.kinematics.loading import load_model
from jaxstab.kinematics.robot import Robot, default_dual_arm_path
from jaxstab.scenes import dual_arm_board

FD_STEP = 1e-6
FD_RTOL = 1e-6
VMAP_TOL = 1e-5
KIN_TOL = 1e-12

CONIC = dict(point=[0.02, -0.05, 0.015], axis=[0.1, -0.2, -1.0], magnitude=50.0, half_angle=0.2)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def scene():
    """Two torque-limited Pandas holding the board, each base moved a little."""
    model, _ = load_model(default_dual_arm_path())
    t = 0.3 * np.array([87.0] * 4 + [12.0] * 3)
    arms = [
        Robot.from_mujoco(model, tool=n, torque_limits=(-t, t)) for n in ("left_tool", "right_tool")
    ]
    base = dual_arm_board()
    grip = jaxstab.Grip(force_max=[400.0, 400.0, 400.0], torque_max=[40.0, 40.0, 40.0])
    poses = (([0.01, -0.005, 0.0], _rot_z(0.02)), ([-0.005, 0.01, 0.002], _rot_z(-0.01)))
    return jaxstab.Scene(
        arms, base.obj, (grip, grip), base.arm_faces, base_poses=poses,
        operation=base.default_operation(),
    )  # fmt: skip


@pytest.fixture(scope="module")
def cands(scene):
    c = scene.sample_candidates(4, jax.random.PRNGKey(0))
    assert c.n == 4
    return c


def _arm(scene, i, **leaves):
    """``scene`` with arm ``i``'s leaves replaced (:meth:`Robot.with_leaves`)."""
    arms = list(scene.arms)
    arms[i] = arms[i].with_leaves(**leaves)
    return scene.with_leaves(arms=arms)


def test_pytree_round_trip(scene):
    leaves, tree = jax.tree_util.tree_flatten(scene)
    # the arms' limits and bases, the grips' boxes, the gravity vector
    assert len(leaves) == 2 * 6 + 2 * 2 + 1
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert back == scene and hash(back) == hash(scene)
    assert jax.tree_util.tree_structure(scene.replace(gravity_vector=(0, 0, -9.7))) == tree
    # a robot as loaded folds its base: the first move changes the structure, later ones not
    arm = scene.arms[0].without_base()
    assert not arm.base_is_leaf and scene.arms[0].base_is_leaf
    moved = arm.with_base(np.zeros(3), _rot_z(0.1))
    assert jax.tree_util.tree_structure(moved) != jax.tree_util.tree_structure(arm)
    again = moved.with_base(np.ones(3), np.eye(3))
    assert jax.tree_util.tree_structure(again) == jax.tree_util.tree_structure(moved)


def _variants(scene):
    """Scenes of ``scene``'s structure with one kind of leaf changed each."""
    a0 = scene.arms[0]
    tlo, thi = a0.torque_limits
    jlo, jhi = a0.joint_limits
    grip = jaxstab.Grip(force_max=[60.0, 60.0, 60.0], torque_max=[3.0, 3.0, 3.0])
    return {
        "torque limit": _arm(scene, 0, torque_limits=(0.9 * tlo, 0.9 * thi)),
        "joint limit": _arm(scene, 0, joint_limits=(jlo - 0.1, jhi + 0.1)),
        "base pose": scene.replace(base_poses=(([0.0, 0.003, 0.0], _rot_z(0.01)), None)),
        "gravity": scene.replace(gravity_vector=(0.0, 0.5, -9.7)),
        "grip box": scene.replace(grips=(grip, grip)),
    }


def test_changed_leaves_compile_nothing(scene, cands):
    op = scene.default_operation()
    params = GraspParams.from_candidates(scene, cands)
    m0 = np.asarray(grasp_margin(scene, params, op))
    arrays0 = [np.asarray(x) for x in scene.candidate_arrays(cands)]
    for name, changed in _variants(scene).items():
        with compile_events() as counts:
            m = np.asarray(grasp_margin(changed, params, op))
            arrays = [np.asarray(x) for x in changed.candidate_arrays(cands)]
        assert not counts, (name, counts)
        if name != "joint limit":  # (the IK stays inside the limits: the same margins)
            assert not np.array_equal(m, m0), name
        if name == "base pose":  # the Jacobians moved with the base
            assert not np.array_equal(arrays[1], arrays0[1])


def test_screen_reuses_its_programs(scene, cands):
    op = scene.default_operation()
    r0 = jaxstab.screen(scene, cands, op, progress=False)
    for name, changed in _variants(scene).items():
        with compile_events() as counts:
            r = jaxstab.screen(changed, cands, op, progress=False)
        assert not counts, (name, counts)
        assert r.margin.shape == r0.margin.shape


def test_vmap_over_base_poses_matches_a_loop(scene, cands):
    op = scene.default_operation()
    params = GraspParams.from_candidates(scene, cands[:2])
    pb, rb = scene.arms[0].base
    shifts = np.array([[0.0, 0.0, 0.0], [0.004, -0.002, 0.001], [-0.003, 0.002, 0.0]])

    def margin(shift):
        return grasp_margin(_arm(scene, 0, base=(pb + shift, rb)), params, op)

    batched = np.asarray(jax.vmap(margin)(jnp.asarray(shifts, jnp.float32)))
    looped = np.stack([np.asarray(margin(jnp.asarray(s, jnp.float32))) for s in shifts])
    np.testing.assert_allclose(batched, looped, atol=VMAP_TOL, rtol=0)
    assert not np.allclose(looped[0], looped[1])


def test_vmap_robot_kinematics_over_bases():
    with jax.enable_x64(True):
        model, _ = load_model(default_dual_arm_path())
        arm = Robot.from_mujoco(model, tool="left_tool").with_base(np.zeros(3), np.eye(3))
        q = jnp.asarray(arm.q_ref[None] + 0.1)
        ps = jnp.asarray([[0.0, 0.0, 0.0], [0.1, -0.2, 0.3]])
        rs = jnp.asarray(np.stack([np.eye(3), _rot_z(0.4)]))
        kin = lambda p, r: arm.with_leaves(base=(p, r)).kinematics(q)
        batched = jax.vmap(kin)(ps, rs)
        for i in range(2):
            one = arm.with_leaves(base=(ps[i], rs[i])).kinematics(q)
            for b, o in zip(batched, one):
                np.testing.assert_allclose(np.asarray(b[i]), np.asarray(o), atol=KIN_TOL, rtol=0)
        # the moved world: pose and Jacobian rows turn with the base, gravity torques stay
        p0, r0, j0, g0 = (np.asarray(x[0]) for x in batched)
        p1, r1, j1, g1 = (np.asarray(x[1]) for x in batched)
        R = _rot_z(0.4)
        np.testing.assert_allclose(p1, np.asarray(ps[1]) + p0 @ R.T, atol=KIN_TOL)
        np.testing.assert_allclose(j1[:, :3], R @ j0[:, :3], atol=KIN_TOL)


def _scene64(scene):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), scene)


def _directional(f, scene, move, grad_dir):
    """Central difference of ``f`` along ``move(scene, step)`` against the gradient's
    directional derivative ``grad_dir(jax.grad(f)(scene))``."""
    fd = (f(move(scene, FD_STEP)) - f(move(scene, -FD_STEP))) / (2 * FD_STEP)
    ad = grad_dir(jax.grad(f)(scene))
    return float(ad), float(fd)


def test_gradient_wrt_base_and_limits_float64(scene, cands):
    with jax.enable_x64(True):
        s64 = _scene64(scene)
        op = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), ConicOperation(**CONIC))
        p = GraspParams.from_candidates(scene, cands[1:2])
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), p)
        f = jax.jit(lambda s: grasp_margin(s, params, op).sum())
        rng = np.random.default_rng(3)
        checks = {}

        # the base position of arm 0
        v = rng.normal(size=3)
        pb, rb = s64.arms[0].base
        checks["base position"] = _directional(
            f, s64,
            lambda s, h: _arm(s, 0, base=(pb + h * v, rb)),
            lambda g: jnp.sum(g.arms[0].base[0] * v),
        )  # fmt: skip
        # the base rotation of arm 1, along a rotation: R -> exp(h [w]x) R
        w = rng.normal(size=3)
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        pb1, rb1 = s64.arms[1].base
        checks["base rotation"] = _directional(
            f, s64,
            lambda s, h: _arm(s, 1, base=(pb1, jax.scipy.linalg.expm(h * W) @ rb1)),
            lambda g: jnp.sum(g.arms[1].base[1] * (W @ rb1)),
        )  # fmt: skip
        # the torque limits of arm 0 (the envelope theorem's multipliers)
        tlo, thi = s64.arms[0].torque_limits
        u = rng.normal(size=(2, 7))
        checks["torque limits"] = _directional(
            f, s64,
            lambda s, h: _arm(s, 0, torque_limits=(tlo + h * u[0], thi + h * u[1])),
            lambda g: jnp.sum(g.arms[0].torque_limits[0] * u[0])
            + jnp.sum(g.arms[0].torque_limits[1] * u[1]),
        )  # fmt: skip
        # a joint limit of arm 1: the IK stays strictly inside, so both are zero
        jlo, jhi = s64.arms[1].joint_limits
        e = np.eye(7)[2]
        checks["joint limit"] = _directional(
            f, s64,
            lambda s, h: _arm(s, 1, joint_limits=(jlo + h * e, jhi)),
            lambda g: jnp.sum(g.arms[1].joint_limits[0] * e),
        )  # fmt: skip
        for name, (ad, fd) in checks.items():
            assert abs(ad - fd) <= FD_RTOL * (1 + abs(fd)), (name, ad, fd)
        assert abs(checks["base position"][1]) > 1e-3
        assert abs(checks["torque limits"][1]) > 1e-3
        assert checks["joint limit"] == (0.0, 0.0)
