"""The native IK (``csrc/ik_dls.cc``) against its JAX twin (``jaxstab.kinematics.ik.dls_steps``)
and against MuJoCo C: the same iteration on the dual Panda and on a chain with slide joints,
``solve_ik`` end to end on both backends, the root frame shared by two arms, bad input."""

import jax
import mujoco
import numpy as np
import pytest

from jaxstab.kinematics import ik
from jaxstab.kinematics import native as _native
from jaxstab.kinematics.robot import Robot, load_dual_arm

pytestmark = pytest.mark.skipif(not _native.available(), reason="the native library is not built")

# IK tolerance of the scenes (m and rad).
IK_TOL = 1e-5
# The two backends after the same iterations in float64 (JAX with x64): LU against Cholesky
# for the 6x6 step, so round-off apart. Up to 5 iterations every joint angle within this
# [seen 9.5e-15 on the Pandas, 3.4e-16 on the slide arm] ...
FEW_ITERATIONS_ATOL = 1e-13
# ... after 25, near-singular instances amplify the round-off: 99% of them within the first
# bound [seen p99 2.4e-12], all within the second [seen 3.7e-9], the errors within the third
# (which the joints' bound implies) [seen 3.4e-12 in the optimized build, 1.8e-10 in the
# sanitizer's -O1 build, whose round-off differs]
MANY_ITERATIONS_P99, MANY_ITERATIONS_MAX, MANY_ITERATIONS_ERR = 1e-10, 1e-7, 1e-7

# A planar arm with a slide joint between two hinges, a tool site off the last body.
SLIDE_XML = """
<mujoco>
  <worldbody>
    <body name="a" pos="0.1 0 0.2" quat="0.9 0.1 0.3 0.2">
      <joint name="j0" type="hinge" axis="0 0 1" range="-3 3"/>
      <geom type="capsule" size="0.02" fromto="0 0 0 0.3 0 0" mass="1"/>
      <body name="b" pos="0.3 0 0">
        <joint name="j1" type="slide" axis="1 0 0" range="-0.1 0.3"/>
        <joint name="j2" type="hinge" axis="0 1 0" pos="0.05 0 0" range="-2 2"/>
        <geom type="box" size="0.05 0.02 0.02" mass="0.5"/>
        <body name="c" pos="0.2 0 0.05" euler="0.3 0 0.2">
          <joint name="j3" type="hinge" axis="1 0 0" range="-3 3"/>
          <joint name="j4" type="hinge" axis="0 1 1" range="-3 3"/>
          <joint name="j5" type="hinge" axis="0 0 1" range="-3 3"/>
          <geom type="sphere" size="0.03" mass="0.2"/>
          <site name="tool" pos="0.05 0.01 0.08"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _slide_arm() -> Robot:
    return Robot.from_mujoco(mujoco.MjModel.from_xml_string(SLIDE_XML), tool="tool")


def _targets(arm, n, seed):
    """Reachable targets (the tool poses of random configurations inside the limits) and
    starts elsewhere inside the limits, float64, through MuJoCo C."""
    rng = np.random.default_rng(seed)
    lo, hi = arm.joint_limits
    goal = lo + (hi - lo) * rng.uniform(0.1, 0.9, (n, arm.dof))
    start = lo + (hi - lo) * rng.uniform(0.1, 0.9, (n, arm.dof))
    tp, tr = _mujoco_fk(arm, goal)
    return start, tp, tr


def _mujoco_fk(arm, q):
    d = mujoco.MjData(arm.model)
    sid = mujoco.mj_name2id(arm.model, mujoco.mjtObj.mjOBJ_SITE, arm.tool)
    pos, rot = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
    for j, qj in enumerate(q):
        d.qpos[arm.qpos_indices] = qj
        mujoco.mj_kinematics(arm.model, d)
        pos[j], rot[j] = d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3)
    return pos, rot


def _limits(arm):
    """The limits the IK clips to (unlimited joints at -+1e9), float64."""
    lo, hi = arm.joint_limits
    return np.where(np.isfinite(lo), lo, -1e9), np.where(np.isfinite(hi), hi, 1e9)


def _both(arm, start, tp, tr, iterations):
    """The same iterations on both backends, in the arm's root frame, float64."""
    chain, p0, r0 = _native.in_root_frame(arm)
    tp_r = (tp - p0[None]) @ r0
    tr_r = np.einsum("ji,njk->nik", r0, tr)
    lo, hi = _limits(arm)
    native = _native.dls(chain, start, tp_r, tr_r, lo, hi, iterations, 1e-4, 0.4)
    with jax.enable_x64(True):
        twin = ik.dls_steps(
            chain,
            jax.numpy.asarray(start),
            jax.numpy.asarray(tp_r),
            jax.numpy.asarray(tr_r),
            jax.numpy.asarray(lo),
            jax.numpy.asarray(hi),
            np.int32(iterations),
            jax.numpy.asarray(1e-4),
            jax.numpy.asarray(0.4),
        )
        twin = tuple(np.asarray(a) for a in twin)
    return native, twin


@pytest.mark.parametrize("which", ["left", "right", "slide"])
@pytest.mark.parametrize("iterations", [0, 1, 5, 25])
def test_native_iteration_equals_the_jax_twin(which, iterations):
    arm = _slide_arm() if which == "slide" else load_dual_arm()[which == "right"]
    start, tp, tr = _targets(arm, 200, seed=len(which) + iterations)
    (qn, pen, ren), (qj, pej, rej) = _both(arm, start, tp, tr, iterations)
    if iterations <= 5:
        for a, b in ((qn, qj), (pen, pej), (ren, rej)):
            np.testing.assert_allclose(a, b, rtol=0, atol=FEW_ITERATIONS_ATOL)
    else:
        d = np.max(np.abs(qn - qj), axis=1)
        assert np.quantile(d, 0.99) <= MANY_ITERATIONS_P99 and d.max() <= MANY_ITERATIONS_MAX
        np.testing.assert_allclose(pen, pej, rtol=0, atol=MANY_ITERATIONS_ERR)
        np.testing.assert_allclose(ren, rej, rtol=0, atol=MANY_ITERATIONS_ERR)
        # many converged (random starts far from the targets: seen 55% on the left arm), so
        # the comparison covers converged answers too
        assert np.mean(np.maximum(pen, ren) < IK_TOL) >= 0.4
    if iterations == 0:  # the errors at the start: against MuJoCo C's poses
        sp, sr = _mujoco_fk(arm, start)
        np.testing.assert_allclose(pen, np.linalg.norm(tp - sp, axis=-1), atol=1e-12)
        assert np.all(ren >= 0)


# The early stop of both backends (float64): instances stop before a step once both errors are
# below it, the remaining ones take every step.
STOP_TOL = 1e-9


@pytest.mark.parametrize("which", ["left", "slide"])
def test_early_stop_native_equals_the_jax_twin(which):
    arm = _slide_arm() if which == "slide" else load_dual_arm()[0]
    start, tp, tr = _targets(arm, 200, seed=3)
    chain, p0, r0 = _native.in_root_frame(arm)
    tp_r, tr_r = (tp - p0[None]) @ r0, np.einsum("ji,njk->nik", r0, tr)
    lo, hi = _limits(arm)
    steps = np.zeros(200, np.int32)
    qn, pen, ren = _native.dls(chain, start, tp_r, tr_r, lo, hi, 40, 1e-4, 0.4, STOP_TOL, steps)
    with jax.enable_x64(True):
        args = [jax.numpy.asarray(x) for x in (start, tp_r, tr_r, lo, hi)]
        qj, pej, rej = (np.asarray(a) for a in ik.dls_steps(
            chain, *args, np.int32(40), jax.numpy.asarray(1e-4), jax.numpy.asarray(0.4),
            jax.numpy.asarray(STOP_TOL)))  # fmt: skip
    stopped = steps < 40
    assert stopped.mean() >= 0.4  # (random starts: about half converge)
    # a stopped instance met the tolerance at its last pose, and took no step after it
    assert np.all(np.maximum(pen, ren)[stopped] < STOP_TOL)
    # without the stop every instance takes every step, and the stopped ones stay converged
    _, full_pe, full_re = _native.dls(chain, start, tp_r, tr_r, lo, hi, 40, 1e-4, 0.4)
    assert np.all(np.maximum(full_pe, full_re)[stopped] < STOP_TOL)
    # the twin stops at the same step: the same joints up to round-off
    d = np.max(np.abs(qn - qj), axis=1)
    assert np.quantile(d, 0.99) <= MANY_ITERATIONS_P99 and d.max() <= MANY_ITERATIONS_MAX
    np.testing.assert_allclose(pen, pej, rtol=0, atol=MANY_ITERATIONS_ERR)
    with pytest.raises(ValueError, match="steps_out"):
        _native.dls(chain, start, tp_r, tr_r, lo, hi, 2, 1e-4, 0.4, STOP_TOL, np.zeros(3, np.int32))
    with pytest.raises(RuntimeError, match="code 7"):
        _native.dls(chain, start, tp_r, tr_r, lo, hi, 2, 1e-4, 0.4, float("nan"))


@pytest.mark.parametrize("which", ["right", "slide"])
def test_solve_ik_native_reaches_the_targets_through_mujoco(which):
    """``solve_ik`` on the native backend converges where the JAX backend does, and every
    converged answer puts the tool on its target in MuJoCo C (float64, from float64
    targets), within the limits."""
    arm = _slide_arm() if which == "slide" else load_dual_arm()[1]
    _, tp, tr = _targets(arm, 300, seed=5)
    key = jax.random.PRNGKey(1)
    qn, pen, ren, cn = ik.solve_ik(arm, tp, tr, key, backend="native")
    qj, pej, rej, cj = ik.solve_ik(arm, tp, tr, key, backend="jax")
    assert np.mean(cn) >= 0.95 and np.mean(cj) >= 0.95  # reachable targets
    # float32 targets (jax_enable_x64 off): the JAX twin iterates in float32, the native
    # kernel in float64, so an instance near the tolerance may converge on one alone
    assert np.sum(cn != cj) <= 3
    lo, hi = arm.joint_limits
    assert np.all(qn >= lo - 1e-6) and np.all(qn <= hi + 1e-6)
    sp, sr = _mujoco_fk(arm, np.asarray(qn, np.float64)[cn])
    np.testing.assert_allclose(sp, tp[cn], atol=2 * IK_TOL)
    np.testing.assert_allclose(sr, tr[cn], atol=2 * IK_TOL)
    assert qn.dtype == qj.dtype == pen.dtype


def test_the_two_pandas_share_one_root_chain():
    """The two arms of the dual Panda differ only in where they stand: their root chains are
    equal (one compiled IK program for both), their root frames not."""
    left, right = load_dual_arm()
    cl, pl, rl = _native.in_root_frame(left)
    cr, pr, rr = _native.in_root_frame(right)
    assert cl == cr and hash(cl) == hash(cr)
    assert not np.allclose(pl, pr)
    assert _native.in_root_frame(_slide_arm())[0] != cl


def test_backend_argument_and_bad_chains():
    left = load_dual_arm()[0]
    tp, tr = _mujoco_fk(left, np.zeros((2, 7)))
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="backend: expected None, 'native' or 'jax'"):
        ik.solve_ik(left, tp, tr, key, backend="cuda")
    with pytest.raises(ValueError, match="backend='native': the robot's backend is 'mjx'"):
        ik.solve_ik(left.with_backend("mjx"), tp, tr, key, backend="native")
    # the kernel's own checks: a joint listed before the body of the joint ahead of it
    chain = _native.RootChain(_native.in_root_frame(left)[0].robot)  # a copy of its own
    body, joint_body, joint, tool = chain.arrays
    bad = joint_body.copy()
    bad[[0, 1]] = bad[[1, 0]]
    chain.__dict__["arrays"] = (body, bad, joint, tool)  # the cached property
    lo, hi = _limits(left)
    with pytest.raises(RuntimeError, match="code 4"):
        _native.dls(chain, np.zeros((2, 7)), tp, tr, lo, hi, 3, 1e-4, 0.4)


def test_non_finite_targets_give_nan_not_a_crash():
    """NaN targets run through the kernel (no undefined behaviour) and come out as NaN
    errors, so the instance never counts as converged, as on the JAX backend."""
    left = load_dual_arm()[0]
    tp, tr = _mujoco_fk(left, np.zeros((3, 7)))
    tp[1, 0] = np.nan
    q, pe, re, conv = ik.solve_ik(left, tp, tr, jax.random.PRNGKey(0), backend="native")
    assert not conv[1] and conv[0] and conv[2]
    assert np.isnan(pe[1])


# Native kinematics against the JAX chain in float64: pose, Jacobian, gravity torques of tens
# of N m [seen 2e-14 on the Pandas]
KIN_ATOL = 1e-11


def _moved(arm):
    """The arm on a tilted base (gravity then has a component along every root axis)."""
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]) @ np.array(
        [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    )
    return arm.with_base([0.3, -0.2, 0.5], rot)


@pytest.mark.parametrize("which", ["left", "right", "slide", "tilted"])
def test_native_kinematics_equals_the_jax_chain(which):
    if which == "slide":
        arm = _slide_arm()
    else:
        arm = load_dual_arm()[which == "right"]
        arm = _moved(arm) if which == "tilted" else arm
    start, _, _ = _targets(arm, 300, seed=11)
    native = _native.kinematics(arm, start)
    with jax.enable_x64(True):
        twin = [np.asarray(a) for a in arm.kinematics(jax.numpy.asarray(start))]
    for name, a, b in zip(("pos", "rot", "jac", "gravity"), native, twin):
        np.testing.assert_allclose(a, b, rtol=0, atol=KIN_ATOL, err_msg=name)
    without = _native.kinematics(arm, start, want_gravity=False)
    assert without[3] is None
    np.testing.assert_array_equal(without[2], native[2])


def test_native_kinematics_against_mujoco():
    """Jacobian (``mj_jacSite``) and gravity torques (``qfrc_bias`` at rest) of MuJoCo C."""
    arm = load_dual_arm()[0]
    start, _, _ = _targets(arm, 20, seed=2)
    _, _, jac, grav = _native.kinematics(arm, start)
    m = arm.model
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, arm.tool)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for j, q in enumerate(start):
        d.qpos[:] = m.qpos0
        d.qpos[arm.qpos_indices] = q
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        dofs = arm.dof_indices
        np.testing.assert_allclose(jac[j], np.vstack([jp[:, dofs], jr[:, dofs]]), atol=1e-10)
        np.testing.assert_allclose(grav[j], d.qfrc_bias[dofs], atol=1e-8)


def test_scene_kinematics_native_equals_the_jitted_chain():
    """A screen's candidate kinematics on the host (native) against the jitted JAX chain of
    the same scene, in the scene's float32 [seen 3e-6 on torques of tens of N m]."""
    from jaxstab.scenes import dual_arm_board

    scene = dual_arm_board()
    cands = scene.sample_candidates(64, jax.random.PRNGKey(4))
    native = scene.kinematics(cands)
    jitted = scene._kin_jit(tuple(jax.numpy.asarray(q) for q in cands.q))
    for (jn, gn), (jj, gj) in zip(native, jitted):
        assert jn.dtype == jj.dtype and gn.dtype == gj.dtype
        np.testing.assert_allclose(np.asarray(jn), np.asarray(jj), rtol=0, atol=1e-5)
        np.testing.assert_allclose(np.asarray(gn), np.asarray(gj), rtol=1e-5, atol=1e-4)
