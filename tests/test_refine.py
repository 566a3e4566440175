"""Tests of jaxstab.refine: consistency, faces, limits, monotone margin, a known optimum,
any optax optimizer, bad inputs.

Kept small (a few candidates, one chunk size so the refinement compiles once per scene).

Tolerances:
  POSE_TOL = 1e-5: the acceptance tolerance of the refinement's IK (m and rad); float32 DLS
    reaches it on the Panda (reach < 1 m, eps 1.2e-7).
  FACE_TOL = 1e-5: distance of a grip from its face's plane/rectangle (float32 poses).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxstab
from jaxstab._ik import pose_error
from jaxstab._refine import face_coordinates
from jaxstab.scenes import dual_arm_board

POSE_TOL = 1e-5
FACE_TOL = 1e-5
CHUNK = 8


@pytest.fixture(scope="module")
def scene():
    return dual_arm_board()


@pytest.fixture(scope="module")
def near_misses(scene):
    op = scene.default_operation()
    c = scene.sample_candidates(128, jax.random.PRNGKey(1))
    m = jaxstab.screen(scene, c, op, progress=False).margin
    idx = np.flatnonzero((m >= -0.3) & (m < 0))[:6]
    assert idx.size >= 4
    # one candidate that already holds comfortably, to check it is never made worse
    good = np.flatnonzero(m > 0.3)[:2]
    return c[np.concatenate([idx, good])]


@pytest.fixture(scope="module")
def refined(scene, near_misses):
    return jaxstab.refine(scene, near_misses, steps=15, progress=False, chunk_size=CHUNK)


def _pose_errors(scene, cand):
    errs = []
    for i, arm in enumerate(scene.arms):
        p, r = arm.fk(jnp.asarray(cand.q[i]))
        _, pe, re = pose_error(p, r, cand.grip_pos[:, i], cand.grip_rot[:, i])
        errs.append(np.maximum(np.asarray(pe), np.asarray(re)))
    return np.max(errs, axis=0)


def test_shapes_and_fields(scene, near_misses, refined):
    n = near_misses.n
    assert isinstance(refined, jaxstab.RefineResult)
    assert refined.margin.shape == refined.initial_margin.shape == (n,)
    assert refined.history.shape == (16, n)
    c = refined.candidates
    assert c.grip_pos.shape == near_misses.grip_pos.shape
    assert c.grip_rot.shape == near_misses.grip_rot.shape
    assert [q.shape for q in c.q] == [q.shape for q in near_misses.q]
    assert np.all(np.isfinite(refined.history))


def test_consistent_on_faces_within_limits(scene, refined):
    c = refined.candidates
    assert np.max(_pose_errors(scene, c)) < POSE_TOL
    _, off = face_coordinates(scene, c.grip_pos, c.grip_rot)
    assert np.max(off) < FACE_TOL
    for i, arm in enumerate(scene.arms):
        lo, hi = arm.joint_limits
        q = np.asarray(c.q[i])
        assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)


def test_margin_never_below_initial_and_matches_screen(scene, refined):
    assert np.all(refined.margin >= refined.initial_margin)
    again = jaxstab.screen(scene, refined.candidates, progress=False).margin
    np.testing.assert_allclose(refined.margin, again, atol=1e-5)
    # the near misses become stable, the good ones stay good
    assert refined.stable_fraction >= 0.75
    # F is a lower bound of the margin (both soft minima lie below the minima)
    assert np.all(refined.objective <= refined.margin + 1e-4)


def test_history_starts_at_input(scene, near_misses, refined):
    # row 0 is F of the input, a lower bound of its margin
    assert np.all(refined.history[0] <= refined.initial_margin + 1e-4)
    assert np.all(refined.history[0] >= refined.initial_margin - 0.2)


def test_any_optax_optimizer_and_target(scene, near_misses):
    r = jaxstab.refine(scene, near_misses, steps=6, optimizer=optax.sgd(0.05),
                       progress=False, chunk_size=CHUNK, target=0.0)
    assert np.all(r.margin >= r.initial_margin)
    assert np.max(_pose_errors(scene, r.candidates)) < POSE_TOL
    assert r.history.shape == (7, near_misses.n)
    # stopped candidates took fewer steps and hold their value
    assert np.all(r.steps_taken <= 6)
    assert np.any(r.steps_taken < 6)
    # steps=0: nothing moves
    r0 = jaxstab.refine(scene, near_misses, steps=0, progress=False, chunk_size=CHUNK)
    np.testing.assert_array_equal(np.asarray(r0.candidates.grip_pos),
                                  np.asarray(near_misses.grip_pos))
    np.testing.assert_array_equal(r0.margin, r0.initial_margin)


def test_symmetric_optimum_centred_grips(scene):
    """Known optimum by symmetry: the drill presses at the board's centre along -z, the
    weight acts at the centre, and the scene is (nearly: the arms' kinematics aside) mirror
    symmetric about the plane x = 0. Both grips placed at the same offset a0 across the width
    load each grip with a twist about its approach axis (the drill's lever arm a0), which
    centred grips (a = 0) do not feel. Start both at a0 and refinement must move both
    towards the centre line."""
    from jaxstab._ik import solve_ik

    a0 = 0.09
    params = jnp.asarray([[[a0, 0.0, 0.0], [a0, 0.0, 0.0]]])
    gp, gr = scene.grip_poses(params)
    qs = []
    for i, arm in enumerate(scene.arms):
        q, pe, re, conv = solve_ik(arm, gp[:, i], gr[:, i], jax.random.PRNGKey(i))
        assert conv.all()
        qs.append(jnp.asarray(q, gp.dtype))
    cand = jaxstab.Candidates(q=tuple(qs), grip_pos=gp, grip_rot=gr)
    r = jaxstab.refine(scene, cand, steps=30, progress=False, chunk_size=CHUNK)
    face, _ = face_coordinates(scene, r.candidates.grip_pos, r.candidates.grip_rot)
    assert r.margin[0] > r.initial_margin[0]
    assert np.all(np.abs(face[0, :, 0]) < 0.5 * a0), face[0]


def test_bad_inputs(scene, near_misses):
    with pytest.raises(ValueError, match="steps"):
        jaxstab.refine(scene, near_misses, steps=-1, progress=False)
    with pytest.raises(ValueError, match="temperature"):
        jaxstab.refine(scene, near_misses, temperature=0.0, progress=False)
    with pytest.raises(ValueError, match="optimizer"):
        jaxstab.refine(scene, near_misses, optimizer="adam", progress=False)
    with pytest.raises(ValueError, match="scene"):
        jaxstab.refine(None, near_misses, progress=False)
    off = jaxstab.Candidates(q=near_misses.q, grip_pos=near_misses.grip_pos + 0.05,
                             grip_rot=near_misses.grip_rot)
    with pytest.raises(ValueError, match="candidates"):
        jaxstab.refine(scene, off, progress=False)
    q1 = np.array(near_misses.q[1])
    q1[2, 4] = np.nan
    nan = jaxstab.Candidates(q=(near_misses.q[0], q1), grip_pos=near_misses.grip_pos,
                             grip_rot=near_misses.grip_rot)
    with pytest.raises(ValueError, match=r"candidates\.q\[1\]: .*NaN.*\(indices 2\)"):
        jaxstab.refine(scene, nan, progress=False)
