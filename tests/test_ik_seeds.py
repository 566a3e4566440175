"""The IK's seed tables (``jaxstab.problems.ik_seeds``) and its early stop: the sampled grips
reached against the plain IK on the same draws, their residuals through MuJoCo C, the table's
lookup against closed forms, the JAX twin's table and answers against the native ones."""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest

from jaxstab.kinematics import ik
from jaxstab.kinematics import native as _native
from jaxstab.problems import ik_seeds
from jaxstab.problems import sampling
from jaxstab.scenes import dual_arm_board

# IK tolerance of the scene (m and rad).
IK_TOL = 1e-5
# The float64 IK's own residuals of a reached grip: the default stop tolerance (1e-14) or
# what the last of its steps reached [seen max 1.0e-14 on 50,000 seeded grips].
F64_RESIDUAL = 1e-13
# Tool poses of the returned joint angles through MuJoCo C in float64: the tolerance, plus the
# rounding of the angles to float32 (the default dtype; ~1e-7 rad, lever arms ~1 m).
MUJOCO_RESIDUAL = IK_TOL + 2e-6
# Native against the JAX twin in float64: the table's joint angles (same grid solved by the
# same iteration, LU against Cholesky) and the sampled answers (seeded from those tables).
TWIN_ATOL = 1e-7
N = 3000


def _plain(scene):
    return scene.replace(ik_options=dict(scene.ik_options, seed_table=False))


def _mujoco_residuals(arm, q, gp, gr):
    d = mujoco.MjData(arm.model)
    sid = mujoco.mj_name2id(arm.model, mujoco.mjtObj.mjOBJ_SITE, arm.tool)
    pe, re = np.empty(len(q)), np.empty(len(q))
    for j in range(len(q)):
        d.qpos[arm.qpos_indices] = q[j]
        mujoco.mj_kinematics(arm.model, d)
        pe[j] = np.linalg.norm(d.site_xpos[sid] - gp[j])
        r = d.site_xmat[sid].reshape(3, 3)
        # sin of the angle (well conditioned near zero, unlike the arccos of the trace)
        re[j] = np.linalg.norm(0.5 * np.sum(np.cross(r.T, gr[j].T), axis=0))
    return pe, re


@pytest.fixture(scope="module")
def draws():
    """The same draws (one detailed round) with and without the seed tables."""
    scene = dual_arm_board()
    kp, ki = jax.random.split(jax.random.PRNGKey(7))
    out = {}
    for name, s in (("seeded", scene), ("plain", _plain(scene))):
        opts = dict(s.ik_options)
        out[name] = sampling.sample_once(s, N, kp, ki, IK_TOL, opts, detail=True)
    return scene, out


def test_seeded_ik_reaches_every_grip_the_plain_ik_reaches(draws):
    scene, out = draws
    for i in range(scene.k):
        seeded, plain = out["seeded"][1][i], out["plain"][1][i]
        # the plain IK's successes are a subset: the seeded attempt's misses get the plain IK
        assert np.all(seeded["converged"] | ~plain["converged"]), i
        assert seeded["converged"].mean() >= plain["converged"].mean()
    assert out["seeded"][0].n >= out["plain"][0].n


def test_seeded_residuals_within_tolerance_through_mujoco(draws):
    scene, out = draws
    cands = out["seeded"][0]
    for i, arm in enumerate(scene.arms):
        a = out["seeded"][1][i]
        ok = a["converged"]
        assert np.max(a["pos_err"][ok]) <= F64_RESIDUAL and np.max(a["rot_err"][ok]) <= F64_RESIDUAL
        pe, re = _mujoco_residuals(
            arm, np.asarray(cands.q[i], np.float64), np.asarray(cands.grip_pos[:, i], np.float64),
            np.asarray(cands.grip_rot[:, i], np.float64),
        )  # fmt: skip
        assert pe.max() < MUJOCO_RESIDUAL and re.max() < MUJOCO_RESIDUAL, (pe.max(), re.max())


def test_table_lookup_interpolates_and_falls_back():
    # A table whose joint angles are an affine function of the parameters: the multilinear
    # interpolation is then exact inside every cell.
    lo, step, shape = np.array([-0.1, 0.0, -0.5]), np.array([0.02, 0.0, 0.1]), (11, 1, 11)
    axes = [lo[d] + step[d] * np.arange(shape[d]) for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    A = np.random.default_rng(0).normal(size=(3, 7)) * 0.3
    table = ik_seeds.SeedTable(lo, step, shape, grid @ A, np.ones(len(grid), bool))
    p = np.random.default_rng(1).uniform([-0.1, 0.0, -0.5], [0.1, 0.0, 0.5], (200, 3))
    q0, has = table.lookup(p)
    assert has.all()
    np.testing.assert_allclose(q0, p @ A, atol=1e-12)
    # a failed corner: its cells take their nearest reached corner, exactly a grid answer
    ok = np.ones(len(grid), bool)
    ok[5 * 11 + 5] = False  # (a, roll) index (5, 5)
    t2 = dataclasses.replace(table, ok=ok)
    near = np.array([[lo[0] + 5.2 * step[0], 0.0, lo[2] + 5.3 * step[2]]])
    q0, has = t2.lookup(near)
    assert has.all()
    np.testing.assert_allclose(q0[0], grid[5 * 11 + 5] @ A + (np.array([0, 0, 1]) * step) @ A)
    # no reached corner: no seed
    t3 = dataclasses.replace(table, ok=np.zeros(len(grid), bool))
    assert not t3.lookup(near)[1].any()
    # corners on different branches (a joint jumps): the nearest corner, not the mean
    q = grid @ A
    q[5 * 11 + 6, 0] += 2 * ik_seeds.SPREAD
    t4 = dataclasses.replace(table, q=q)
    q0, _ = t4.lookup(near)
    np.testing.assert_allclose(q0[0], q[5 * 11 + 5])


def test_grid_spacing_and_size():
    scene = dual_arm_board()
    face = scene.obj.faces[scene.arm_faces[0]]
    lo, step, shape = ik_seeds.grid_params(face)
    assert shape[1] == 1 and step[1] == 0.0  # the end face is a line across its width
    assert step[0] <= ik_seeds.GRID_POSITION and step[2] <= ik_seeds.GRID_ROLL
    top = [f for f in scene.obj.faces if f.name == "top"][0]
    assert np.prod(ik_seeds.grid_params(top)[2]) <= ik_seeds.MAX_GRID
    # the table's grip poses (numpy, float64) are the scene's
    params = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 2, 3))
    with jax.enable_x64(True):
        gp, gr = scene.grip_poses(params)
    for i in range(scene.k):
        p, r = ik_seeds.world_grip_poses(scene, i, params[:, i])
        np.testing.assert_allclose(p, np.asarray(gp)[:, i], rtol=0, atol=1e-15)
        np.testing.assert_allclose(r, np.asarray(gr)[:, i], rtol=0, atol=1e-15)


@pytest.mark.skipif(not _native.available(), reason="the native library is not built")
def test_jax_twin_same_seeds_and_answers():
    """The table and the sampled answers of the JAX backend (float64) against the native."""
    with jax.enable_x64(True):
        scene = dual_arm_board()
        twin = scene.replace(ik_options=dict(scene.ik_options, backend="jax"))
        native = scene.replace(ik_options=dict(scene.ik_options, backend="native"))
        for i in range(scene.k):
            tn = ik_seeds.seed_table(native, i, IK_TOL, (("backend", "native"),), True)
            tj = ik_seeds.seed_table(twin, i, IK_TOL, (("backend", "jax"),), True)
            np.testing.assert_array_equal(tn.ok, tj.ok)
            np.testing.assert_allclose(tn.q[tn.ok], tj.q[tj.ok], atol=TWIN_ATOL)
        key = jax.random.PRNGKey(3)
        a = native.sample_candidates(400, key, collisions="off")
        b = twin.sample_candidates(400, key, collisions="off")
    assert (a.n, a.n_dropped_ik) == (b.n, b.n_dropped_ik)
    for i in range(scene.k):
        np.testing.assert_allclose(np.asarray(a.q[i]), np.asarray(b.q[i]), atol=TWIN_ATOL)
    np.testing.assert_array_equal(np.asarray(a.grip_pos), np.asarray(b.grip_pos))


def test_early_stop_keeps_the_answers_of_converged_instances():
    """``stop_tol``: the instances stop where both errors are below it; those of the full run
    converged too, to round-off."""
    scene = dual_arm_board()
    arm = scene.arms[0]
    gp, gr = (np.asarray(x)[:, 0] for x in scene.grip_poses(
        np.asarray(scene.sample_grip_params(500, jax.random.PRNGKey(0)))))  # fmt: skip
    key = jax.random.PRNGKey(1)
    full = ik.solve_ik(arm, gp, gr, key, stop_tol=0.0)
    early = ik.solve_ik(arm, gp, gr, key)
    np.testing.assert_array_equal(full[3], early[3])
    ok = early[3]
    assert np.max(early[1][ok]) <= F64_RESIDUAL and np.max(early[2][ok]) <= F64_RESIDUAL
    with pytest.raises(ValueError, match="stop_tol"):
        ik.solve_ik(arm, gp[:2], gr[:2], key, stop_tol=-1.0)
