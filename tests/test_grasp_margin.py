"""jaxstab.grasp_margin: gradients of every leaf against central differences (float64), exact
and smooth; float32 against float64; agreement with screen; batching, vmap; traced operations
in scene.grasp_problems; bad inputs.

Kept small: one torque-limited two-Panda scene, one configuration for the gradient checks (one
compiled gradient per mode and dtype), a batch of four for the rest.

Tolerances:
  FD_STEP = 1e-6, FD_RTOL = 1e-6: central differences in float64 along a random direction of
    each leaf. Their truncation error (h^2 |f'''|) and round-off (eps |f| / h) are ~1e-10;
    the IK's implicit-function JVP regularizes J J^T by 1e-10, a bias of about
    1e-10 / sigma_min(J)^2 ~ 1e-8 relative; the native LP solves to round-off. Observed
    differences are 1e-9..4e-8 on derivatives of order 0.01..5; a missing or wrong term (the
    null-space projection, the rotated gravity of a moved base, the lever arm of a moved
    object) is off by 1e-2 or more.
  F32_RTOL = 2e-2: float32 gradients against float64 ones, relative to the largest entry of
    the leaf's float64 gradient (float32 IK reaches ~1e-7 m, kinematics ~1e-6 relative).
  SCREEN_TOL = 1e-5: grasp_margin (float32) against jaxstab.screen on the same candidates
    (the same LPs; float32 round-off of the IK refresh and of the wrenches).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxstab
from jaxstab import ConicOperation, ForcefulOperation, GraspParams, Status, grasp_margin
from jaxstab.kinematics.robot import Robot, default_dual_arm_path
from jaxstab.kinematics.loading import load_model
from jaxstab.scenes import dual_arm_board

FD_STEP = 1e-6
FD_RTOL = 1e-6
F32_RTOL = 2e-2
SCREEN_TOL = 1e-5

CONIC = dict(point=[0.02, -0.05, 0.015], axis=[0.1, -0.2, -1.0], magnitude=50.0, half_angle=0.2)
IDEAL = dict(point=[0.02, -0.05, 0.015], force=[5.0, -10.0, -50.0])


@pytest.fixture(scope="module")
def scene():
    """Two Pandas holding the board, with torque limits at 30% of the model's and roomy grips,
    so that joint torques bind and the postures, bases and gravity all matter."""
    model, _ = load_model(default_dual_arm_path())
    t = 0.3 * np.array([87.0] * 4 + [12.0] * 3)
    arms = [
        Robot.from_mujoco(model, tool=n, torque_limits=(-t, t)) for n in ("left_tool", "right_tool")
    ]
    base = dual_arm_board()
    grip = jaxstab.Grip(force_max=[400.0, 400.0, 400.0], torque_max=[40.0, 40.0, 40.0])
    return jaxstab.Scene(
        arms, base.obj, (grip, grip), base.arm_faces, operation=base.default_operation()
    )


@pytest.fixture(scope="module")
def cands(scene):
    c = scene.sample_candidates(4, jax.random.PRNGKey(0))
    assert c.n == 4
    return c


def _one(scene, cands, j=1, dtype=jnp.float64):
    """Configuration ``j`` with every leaf present (zero twists), in ``dtype``."""
    p = GraspParams.from_candidates(scene, cands[j : j + 1])
    return GraspParams(
        grip=jnp.asarray(p.grip[0], dtype),
        q=tuple(jnp.asarray(q[0], dtype) for q in p.q),
        object_twist=jnp.zeros(6, dtype),
        base_twist=jnp.zeros((2, 6), dtype),
    )


def _fd_check(value_and_grad, args, seed):
    """Directional derivative of the value along a random direction of every leaf of ``args``
    against the gradient; ``value_and_grad(*args) -> ((value, info), grads)``, one compiled
    program for both. Returns the leaf names checked."""
    # every leaf a float64 array, so that moving one keeps the compiled signature
    args = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), args)
    (_, _), grads = value_and_grad(*args)
    leaves, tree = jax.tree_util.tree_flatten(args)
    names = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(args)[0]]
    gleaves = jax.tree_util.tree_leaves(grads)
    assert len(gleaves) == len(leaves)
    rng = np.random.default_rng(seed)
    for i, (x, g, name) in enumerate(zip(leaves, gleaves, names)):
        v = rng.normal(size=np.shape(x))

        def at(step):
            moved = list(leaves)
            moved[i] = jnp.asarray(np.asarray(x) + step * v, jnp.float64)
            return float(value_and_grad(*jax.tree_util.tree_unflatten(tree, moved))[0][0])

        fd = (at(FD_STEP) - at(-FD_STEP)) / (2 * FD_STEP)
        ad = float(np.sum(np.asarray(g) * v))
        assert abs(ad - fd) <= FD_RTOL * (1 + abs(fd)), (name, ad, fd)
        assert np.all(np.isfinite(np.asarray(g))), name
    return names


def _value_and_grad(scene, smooth=None):
    """``(params, operation) -> ((margin, info), (d params, d operation))``, jitted."""
    fun = lambda p, op: grasp_margin(scene, p, op, smooth=smooth, return_info=True)
    return jax.jit(jax.value_and_grad(fun, argnums=(0, 1), has_aux=True))


@pytest.fixture(scope="module")
def exact64(scene, cands):
    """float64 exact margin and its gradient with respect to every leaf (conic operation)."""
    with jax.enable_x64(True):
        # every leaf a float64 array (as _fd_check moves them): one compiled signature
        p, op = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x, jnp.float64), (_one(scene, cands), ConicOperation(**CONIC))
        )
        vg = _value_and_grad(scene)
        (m, info), grads = vg(p, op)
        return p, op, vg, m, info, grads


def test_exact_gradient_of_every_leaf_float64(exact64):
    p, op, vg, m, info, grads = exact64
    with jax.enable_x64(True):
        assert m.dtype == jnp.float64 and m.shape == ()
        assert bool(info.ok) and info.margins.shape == (9,) and info.status.shape == (9,)
        assert np.all(np.asarray(info.status) == Status.CONVERGED)
        assert float(m) == pytest.approx(float(np.min(info.margins)))
        gp, gop = grads
        # torques bind: the postures and the bases change the margin
        assert float(np.max(np.abs(gp.q[0]))) > 1e-4 and float(np.max(np.abs(gp.base_twist))) > 1e-3
        names = _fd_check(vg, (p, op), seed=0)
    assert {
        "[0].grip",
        "[0].q[0]",
        "[0].q[1]",
        "[0].object_twist",
        "[0].base_twist",
        "[1].point",
        "[1].axis",
        "[1].magnitude",
        "[1].half_angle",
    } <= set(names)


def test_smooth_gradient_float64(scene, cands, exact64):
    """The smooth margin's own part (its envelope gradient) through the grips, the postures
    and an idealized operation's leaves; the twists share the exact test's kinematics."""
    with jax.enable_x64(True):
        full = _one(scene, cands)
        p, op = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x, jnp.float64),
            (GraspParams(grip=full.grip, q=full.q), ForcefulOperation(**IDEAL)),
        )
        vg = _value_and_grad(scene, smooth=0.01)
        (m, info), _ = vg(p, op)
        assert info.status is None and bool(info.usable) and bool(info.ok)
        names = _fd_check(vg, (p, op), seed=1)
        # a lower bound of the exact margin (conic, smooth): within T log(2p + 1) of it
        # (p = 14 + 12 limit rows), checked on the exact test's configuration and operation
        conic = ConicOperation(**CONIC)
        sm = grasp_margin(scene, p, conic, smooth=0.01)
        _, _, _, exact, _, _ = exact64
        assert (
            float(exact) - 0.01 * np.log(53) - 0.01 * np.log(9) <= float(sm) <= float(exact) + 1e-9
        )
    assert {"[0].grip", "[0].q[0]", "[0].q[1]", "[1].point", "[1].force"} <= set(names)


def test_float32_gradient_matches_float64(scene, cands, exact64):
    _, _, _, m64, _, (gp64, _) = exact64
    full = _one(scene, cands, dtype=jnp.float32)
    p = GraspParams(grip=full.grip, q=full.q)
    op = ConicOperation(**CONIC)
    m, gp = jax.value_and_grad(lambda p: grasp_margin(scene, p, op))(p)
    assert m.dtype == jnp.float32 and gp.grip.dtype == jnp.float32
    assert float(m) == pytest.approx(float(m64), abs=1e-4)
    for a, b in ((gp.grip, gp64.grip), (gp.q[0], gp64.q[0]), (gp.q[1], gp64.q[1])):
        b = np.asarray(b)
        assert np.max(np.abs(np.asarray(a, np.float64) - b)) <= F32_RTOL * np.max(np.abs(b))


def test_batch_matches_screen_jit_vmap_and_invalid_operation(scene, cands):
    """The candidates under jit(vmap) with a traced magnitude: the screen's margins, and for an
    invalid (negative) magnitude a status and the lowest finite value, never NaN."""
    params = GraspParams.from_candidates(scene, cands)
    base = scene.default_operation()

    def one(params, m):
        op = ConicOperation(base.point, base.axis, m, base.half_angle)
        return grasp_margin(scene, params, op, return_info=True)

    run = jax.jit(jax.vmap(one, in_axes=(0, None)))
    m, info = run(params, base.magnitude)
    ref = jaxstab.screen(scene, cands, progress=False).margin
    assert m.shape == (4,) and info.margins.shape == (4, 9) and info.ik_error.shape == (4, 2)
    np.testing.assert_allclose(np.asarray(m), ref, atol=SCREEN_TOL)
    assert np.all(np.asarray(info.ok)) and np.all(np.asarray(info.on_face))
    back = info.to_candidates()
    np.testing.assert_allclose(
        jaxstab.screen(scene, back, progress=False).margin, ref, atol=SCREEN_TOL
    )
    bad, bad_info = run(params, -5.0)
    assert np.all(np.asarray(bad) == np.finfo(np.float32).min)
    assert not np.any(np.asarray(bad_info.usable)) and not np.any(np.asarray(bad_info.ok))
    assert np.all(np.asarray(bad_info.status)[:, :-1] == Status.INVALID_INPUT)
    # the eager batched call (batch shape (4,), no vmap) agrees
    np.testing.assert_allclose(np.asarray(grasp_margin(scene, params)), ref, atol=SCREEN_TOL)


def test_defaults_face_centre_and_cold_ik(scene):
    """No params at all: grips at the faces' centres, IK from the middle of the limits."""
    m, info = grasp_margin(scene, None, return_info=True)
    assert m.shape == () and np.isfinite(float(m))
    np.testing.assert_allclose(
        np.asarray(info.grip_pos), [[0.4, -0.3, 0.25], [0.4, 0.3, 0.25]], atol=1e-6
    )
    assert float(np.max(info.ik_error)) < 1e-4


def test_traced_operations_in_grasp_problems(scene, cands):
    """The issue's failure: scene.grasp_problems with a traced force (grad, jit, vmap)."""

    def margin_sum(force):
        op = ForcefulOperation(IDEAL["point"], force)
        return jnp.sum(jaxstab.solve_margin(scene.grasp_problems(cands, op)).margin)

    f0 = jnp.asarray(IDEAL["force"])
    g = jax.grad(margin_sum)(f0)
    assert g.shape == (3,) and np.all(np.isfinite(np.asarray(g)))
    # The LP margin is piecewise linear in the external wrench, hence in the force: central
    # differences of 0.1 N (eager, host path) are exact up to float32 round-off (~1e-6).
    for j in range(3):
        e = 0.1 * np.eye(3)[j]
        fd = (float(margin_sum(f0 + e)) - float(margin_sum(f0 - e))) / 0.2
        assert float(g[j]) == pytest.approx(fd, rel=1e-3, abs=1e-4)
    # jit(vmap) over conic magnitudes; the host path gives the same numbers
    base = scene.default_operation()
    total = lambda op: jnp.sum(jaxstab.solve_margin(scene.grasp_problems(cands, op)).margin)
    mv = jax.jit(
        jax.vmap(lambda m: total(ConicOperation(base.point, base.axis, m, base.half_angle)))
    )
    mv = mv(jnp.array([10.0, base.magnitude]))
    assert float(mv[1]) == pytest.approx(float(total(base)), abs=1e-5)
    assert float(mv[0]) > float(mv[1])  # a weaker drill leaves more margin


def test_operation_checks_eager_and_traced():
    with pytest.raises(ValueError, match="force: expected finite"):
        ForcefulOperation([0, 0, 0], [0, np.nan, 0])
    with pytest.raises(ValueError, match="magnitude: expected a value >= 0"):
        ConicOperation([0, 0, 0], [0, 0, 1], -1.0, 0.1)
    with pytest.raises(ValueError, match=r"force: expected shape \(3,\), got \(2,\)"):
        jax.jit(lambda f: ForcefulOperation([0, 0, 0], f).force)(jnp.zeros(2))
    with pytest.raises(ValueError, match=r"magnitude: expected shape \(\), got \(2,\)"):
        jax.jit(lambda m: ConicOperation([0, 0, 0], [0, 0, 1], m, 0.1).axis)(jnp.ones(2))
    # traced invalid values: NaN forces (which the solvers report as INVALID_INPUT)
    prims = jax.jit(lambda m: ConicOperation([0, 0, 0], [0, 0, 1], m, 0.1).forces())(-1.0)
    assert prims.shape == (8, 3) and np.all(np.isnan(np.asarray(prims)))
    ok = jax.jit(lambda m: ConicOperation([0, 0, 0], [0, 0, 2.0], m, 0.1).forces())(5.0)
    host = ConicOperation([0, 0, 0], [0, 0, 2.0], 5.0, 0.1).forces()
    np.testing.assert_allclose(np.asarray(ok), host, rtol=1e-6, atol=1e-6)
    # pytrees: leaves and static n_primitives
    op = ConicOperation([0, 0, 0], [0, 0, 1], 5.0, 0.1, n_primitives=5)
    leaves, tree = jax.tree_util.tree_flatten(op)
    assert len(leaves) == 4
    assert jax.tree_util.tree_unflatten(tree, leaves).n_primitives == 5


def test_bad_inputs(scene, cands):
    p = GraspParams.from_candidates(scene, cands)
    with pytest.raises(ValueError, match="scene: expected a jaxstab.Scene"):
        grasp_margin(object(), p)
    with pytest.raises(
        ValueError, match=r"params.grip: expected shape \(\.\.\., 2, 3\), got \(4, 3\)"
    ):
        grasp_margin(scene, GraspParams(grip=jnp.zeros((4, 3))))
    with pytest.raises(ValueError, match="params.q: expected a tuple of 2 arrays"):
        grasp_margin(scene, GraspParams(grip=p.grip, q=(p.q[0],)))
    with pytest.raises(
        ValueError, match=r"params.q\[1\]: expected shape \(\.\.\., 7\), got \(4, 6\)"
    ):
        grasp_margin(scene, GraspParams(grip=p.grip, q=(p.q[0], p.q[1][:, :6])))
    with pytest.raises(ValueError, match="params.grip: expected finite values"):
        grasp_margin(scene, GraspParams(grip=p.grip.at[0, 0, 0].set(jnp.nan)))
    with pytest.raises(ValueError, match="do not broadcast"):
        grasp_margin(scene, GraspParams(grip=p.grip, object_twist=jnp.zeros((3, 6))))
    with pytest.raises(ValueError, match="smooth: expected None or a positive"):
        grasp_margin(scene, p, smooth=-0.1)
    with pytest.raises(ValueError, match="ik_iterations: expected an integer >= 1"):
        grasp_margin(scene, p, ik_iterations=0)
    with pytest.raises(ValueError, match="operation: expected a ForcefulOperation"):
        grasp_margin(scene, p, "drill")


def test_clip_to_faces(scene):
    """Grips clipped into the faces' rectangles (half sizes 0.12 x 0) and roll ranges (+-45
    degrees); a field left None stays None."""
    grip = jnp.array([[0.5, 0.1, 2.0], [-0.05, 0.0, -0.2]])
    c = GraspParams(grip=grip).clip_to_faces(scene)
    np.testing.assert_allclose(
        np.asarray(c.grip), [[0.12, 0.0, np.pi / 4], [-0.05, 0.0, -0.2]], rtol=1e-6
    )
    assert c.q is None and GraspParams().clip_to_faces(scene).grip is None
