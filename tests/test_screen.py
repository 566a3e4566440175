"""The screen against HiGHS on the same problems, early stop, chunking, physics of every LP it
solves, the sampled robust mode, and bad inputs."""

import jax
import numpy as np
import pytest

import jaxstab
from jaxstab import ForcefulOperation
from jaxstab.solvers.reference.highs import highs_margin
from jaxstab.scenes import dual_arm_board

from _refs import check_physics, clarabel_grasp_margins, scipy_grasp_margins

# The solver against HiGHS in float64 on the same (float32-built) LPs, for answers with status
# CONVERGED: what that status promises in float32, 10 * tol * (1 + |m|) with tol = 1e-5
# (jaxstab.Status, SolverOptions.tolerance). Measured with the default (native, float64
# inside) backend on the 64 candidates here: 6e-8 (the float32 rounding of the output).
# certify=True makes verdicts exact.
MARGIN_TOL = 1e-4
# robust="sampled" searches the cap (samples, then a few descent steps) and returns the margin of
# the admissible force it found: an upper bound of the true worst case, which may sit a little
# above the margin of another sample of the cap (measured 1.8e-4 with 24 samples, 3 steps).
EXACT_SEARCH_SLACK = 2e-3


@pytest.fixture(scope="module")
def board():
    scene = dual_arm_board()
    cands = scene.sample_candidates(64, jax.random.PRNGKey(11))
    return scene, cands


@pytest.fixture(scope="module")
def highs_ref(board):
    scene, c = board
    op = scene.default_operation()
    per = highs_margin(scene.grasp_problems(c, op)).margin
    apex = highs_margin(scene.apex_problems(c)).margin
    return per, apex


@pytest.fixture(scope="module")
def scipy_ref(board):
    """The same LPs through scipy's HiGHS with its own model building (tests/_refs.py): a
    second reference, independent of the highs_margin that certify=True itself calls."""
    scene, c = board
    op = scene.default_operation()
    return (
        scipy_grasp_margins(scene.grasp_problems(c, op)),
        scipy_grasp_margins(scene.apex_problems(c)),
    )


def test_screen_matches_highs(board, highs_ref, scipy_ref):
    scene, c = board
    per, apex = highs_ref
    res = jaxstab.screen(scene, c, progress=False)
    assert res.per_primitive.shape == (c.n, 8)
    # the bound holds for CONVERGED answers: here every one is (a status change fails here)
    assert np.all(res.status == jaxstab.Status.CONVERGED), np.unique(res.status)
    np.testing.assert_allclose(res.per_primitive, per, rtol=MARGIN_TOL, atol=MARGIN_TOL)
    np.testing.assert_allclose(res.apex_margin, apex, rtol=MARGIN_TOL, atol=MARGIN_TOL)
    want = np.minimum(per.min(1), apex)
    np.testing.assert_allclose(res.margin, want, rtol=MARGIN_TOL, atol=MARGIN_TOL)
    assert 0.1 < res.stable_fraction < 0.9
    assert set(res.timings) >= {"kinematics", "build", "solve", "total"}
    assert res.n_lps == c.n * 9
    # certify=True: verdicts identical to the independent reference's (scipy's HiGHS on its
    # own model, not the highs_margin the certifier calls)
    sp, sa = scipy_ref
    cert = jaxstab.screen(scene, c, progress=False, certify=True)
    np.testing.assert_array_equal(cert.stable, np.minimum(sp.min(1), sa) >= 0)
    # Every solve is certified optimal, or re-solved by HiGHS, or (MAX_ITERATIONS) has a margin
    # above the certify tolerance, which is a feasible point, so its verdict is exact anyway.
    assert set(np.unique(cert.status).tolist()) <= {0, 1}
    assert cert.stable[cert.status == 1].all()
    worst = np.where(apex < per.min(1), -1, per.argmin(1))
    close = np.abs(np.sort(np.concatenate([per, apex[:, None]], 1), 1)[:, :2] @ [1, -1]) > 0.02
    np.testing.assert_array_equal(cert.worst_primitive[close], worst[close])


def test_certify_resolves_with_highs_at_the_right_lps(board, scipy_ref):
    # With a certify tolerance above every |margin|, every LP of the screen goes to HiGHS: the
    # screen's margins must then be the exact ones, LP by LP (float32 rounding), for the batch
    # of (candidate, force) pairs and for early stopping (batches of one or two forces a
    # candidate). The reference is scipy's HiGHS on its own model, not the certifier's.
    scene, c = board
    per, apex = scipy_ref
    opts = jaxstab.SolverOptions(certify_tolerance=1e3)
    res = jaxstab.screen(scene, c, progress=False, certify=True, options=opts)
    np.testing.assert_allclose(res.per_primitive, per, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(res.apex_margin, apex, rtol=1e-6, atol=1e-6)
    assert (res.status == 0).all()
    es = jaxstab.screen(scene, c, progress=False, certify=True, early_stop=True, options=opts)
    done = ~np.isnan(es.per_primitive)
    np.testing.assert_allclose(es.per_primitive[done], per[done], rtol=1e-6, atol=1e-6)


def test_early_stop_and_chunks_keep_verdicts(board, scipy_ref):
    scene, c = board
    per, apex = scipy_ref
    want = np.minimum(per.min(1), apex) >= 0
    es = jaxstab.screen(scene, c, progress=False, early_stop=True, certify=True)
    np.testing.assert_array_equal(es.stable, want)
    assert es.n_lps < c.n * 9
    # Stable candidates were solved for every force: their margins are complete.
    assert not np.isnan(es.per_primitive[es.stable]).any()
    ch = jaxstab.screen(scene, c, progress=False, chunk_size=24, certify=True)
    np.testing.assert_array_equal(ch.stable, want)


def test_threads_keep_the_screen_bit_for_bit(board):
    # Host threads split the candidates into parts of whole solver chunks (16 LPs here, so
    # parts of 16 candidates x 9 LPs), hence every LP is solved in the chunk it has without
    # threads: the same margins and statuses, bit for bit, with and without early stopping.
    scene, c = board
    for early in (False, True):
        one, two = (
            jaxstab.screen(
                scene,
                c,
                progress=False,
                early_stop=early,
                options=jaxstab.SolverOptions(chunk_size=16, threads=t),
            )
            for t in (1, 2)
        )
        np.testing.assert_array_equal(two.per_primitive, one.per_primitive)
        np.testing.assert_array_equal(two.apex_margin, one.apex_margin)
        np.testing.assert_array_equal(two.status, one.status)
    # One external wrench per candidate (the exact mode's refinement steps): same, bit for bit.
    from jaxstab.screening import margins_threaded

    arrays = scene.candidate_arrays(c)
    wext = scene.external_wrenches(scene.default_operation())
    per_cand = wext[np.arange(c.n) % wext.shape[0]]
    one, two = (
        margins_threaded(
            arrays, per_cand, scene.limits(), jaxstab.SolverOptions(chunk_size=16, threads=t), True
        )
        for t in (1, 2)
    )
    np.testing.assert_array_equal(np.asarray(two[0]), np.asarray(one[0]))
    np.testing.assert_array_equal(np.asarray(two[1]), np.asarray(one[1]))


def test_every_lp_of_the_screen_is_physically_right(board):
    # The screen solves scene.grasp_problems(c, op) plus the apex problems; take the solver's
    # optimal load distributions of exactly those and check statics independently.
    scene, c = board
    op = scene.default_operation()
    sol = jaxstab.solve_margin(scene.grasp_problems(c, op))
    apex = jaxstab.solve_margin(scene.apex_problems(c))
    forces = np.concatenate([op.forces(), np.zeros((1, 3))])
    w = np.concatenate([np.asarray(sol.wrenches), np.asarray(apex.wrenches)[:, None]], axis=1)
    tq = np.concatenate([np.asarray(sol.torques), np.asarray(apex.torques)[:, None]], axis=1)
    check_physics(scene, c, forces, op.point, w, tq, range(c.n), tol_force=2e-4, tol_torque=2e-4)
    # ... and the solutions respect their limits, shrunk by the margin they claim.
    tlo, thi = scene.torque_limits()
    s = np.minimum(np.asarray(sol.margin), 1.0)[..., None]
    r = (thi - tlo) / 2
    t = np.asarray(sol.torques)
    assert np.all(t <= thi - s * r + 1e-2) and np.all(t >= tlo + s * r - 1e-2)


@pytest.mark.parametrize("gravity", [True, False])
def test_gravity_on_off(board, gravity):
    scene, c = board
    scene = scene.replace(gravity=gravity)
    res = jaxstab.screen(scene, c[:16], progress=False, certify=True)
    h = scipy_grasp_margins(scene.grasp_problems(c[:16], scene.default_operation()))
    ap = scipy_grasp_margins(scene.apex_problems(c[:16]))
    np.testing.assert_array_equal(res.stable, np.minimum(h.min(1), ap) >= 0)
    # the apex LPs once more through Clarabel: a solver that is not HiGHS
    np.testing.assert_allclose(clarabel_grasp_margins(scene.apex_problems(c[:16])), ap, atol=1e-8)
    if not gravity:
        # Without gravity and operation force, w = 0 leaves every limit half unused: margin 1.
        np.testing.assert_allclose(res.apex_margin, 1.0, atol=1e-4)


def test_idealized_operation(board):
    scene, c = board
    op = ForcefulOperation(point=[0.0, 0.1, 0.015], force=[0.0, 0.0, -50.0])
    res = jaxstab.screen(scene, c[:16], op, progress=False, certify=True)
    assert res.per_primitive.shape == (16, 1) and np.isnan(res.apex_margin).all()
    h = scipy_grasp_margins(scene.grasp_problems(c[:16], op))[:, 0]
    np.testing.assert_array_equal(res.stable, h >= 0)


def test_sampled_mode_brackets_the_truth(board):
    scene, c = board
    sub = c[:16]
    op = scene.default_operation()
    ex = jaxstab.screen(
        scene, sub, op, robust="sampled", progress=False, exact_samples=24, exact_steps=3
    )
    assert ex.robust == "sampled" and ex.margin_lower is None
    # Polyhedral <= the sampled worst case (the primitives' hull contains the admissible set).
    assert np.all(ex.margin >= ex.polyhedral_margin - 2e-3)
    assert np.all(op.admissible(ex.worst_force, tol=1e-6))
    # The sampled worst case is at most the margin of any admissible force, within the
    # search's slack: check a few.
    caps = op.cap_forces(16, seed=5)
    wrench = (
        scene.external_wrenches(ForcefulOperation(op.point, [0, 0, 0]))[0]
        + caps @ scene.force_to_wrench_matrix(op).T
    )
    arrays = scene.candidate_arrays(sub)
    h = highs_margin(scene.problems_from_arrays(arrays, wrench)).margin
    assert np.all(ex.margin <= h.min(1) + EXACT_SEARCH_SLACK)


def test_bad_inputs_raise(board):
    scene, c = board
    with pytest.raises(ValueError, match="robust"):
        jaxstab.screen(scene, c, robust="box", progress=False)
    with pytest.raises(ValueError, match="chunk_size"):
        jaxstab.screen(scene, c, chunk_size=0, progress=False)
    with pytest.raises(ValueError, match="operation"):
        jaxstab.screen(scene, c, operation=3.0, progress=False)
    with pytest.raises(ValueError, match="grip_rot"):
        jaxstab.screen(
            scene,
            jaxstab.Candidates(q=c.q, grip_pos=c.grip_pos, grip_rot=c.grip_rot[:, :, :2]),
            progress=False,
        )
