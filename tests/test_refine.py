"""Tests of jaxstab.refine: consistency, faces, limits, the kept/returned candidate, a known
optimum, any optax optimizer, bad inputs, and the gradient it ascends (face parametrization,
IK projection, objective) against central differences.

Kept small (a few candidates, one chunk size so the refinement compiles once per scene; the
float32 objective check reuses the refinement's compiled evaluation).

Tolerances:
  POSE_TOL = 1e-5: the acceptance tolerance of the refinement's IK (m and rad); float32 DLS
    reaches it on the Panda (reach < 1 m, eps 1.2e-7).
  FACE_TOL = 1e-5: distance of a grip from its face's plane/rectangle (float32 poses).
  Gradient tolerances: see the block above the gradient tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxstab
from jaxstab.kinematics.ik import pose_error
from jaxstab.refinement import (
    Config,
    evaluate_step,
    face_specs,
    face_to_params,
    params_to_face,
    face_coordinates,
)
from jaxstab.kinematics.ik import joint_limit_arrays, project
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


def test_margins_are_the_screens_and_the_near_misses_improve(scene, near_misses, refined):
    """Both margins are recomputed by the screen (refine's ``margin >= initial_margin`` holds
    by construction, so it is not what is tested): the input's, and the returned
    candidates'. A candidate not improved comes back bit for bit; the near misses must
    actually improve (a refinement that never moves would fail here)."""
    again = jaxstab.screen(scene, refined.candidates, progress=False).margin
    np.testing.assert_allclose(refined.margin, again, atol=1e-5)
    before = jaxstab.screen(scene, near_misses, progress=False).margin
    np.testing.assert_allclose(refined.initial_margin, before, atol=1e-5)
    kept = ~refined.improved
    for a, b in zip(refined.candidates.q, near_misses.q):
        np.testing.assert_array_equal(np.asarray(a)[kept], np.asarray(b)[kept])
    np.testing.assert_array_equal(
        np.asarray(refined.candidates.grip_pos)[kept], np.asarray(near_misses.grip_pos)[kept]
    )
    # the near misses (all but the last two, which already held) gain margin and mostly hold
    near = before < 0
    assert near.sum() >= 4
    gained = refined.margin[near] - before[near]
    assert np.mean(gained > 1e-3) >= 0.75, gained
    assert refined.stable_fraction >= 0.75
    # F is a lower bound of the margin (both soft minima lie below the minima)
    assert np.all(refined.objective <= refined.margin + 1e-4)


def test_history_starts_at_input(scene, near_misses, refined):
    # row 0 is F of the input, a lower bound of its margin
    assert np.all(refined.history[0] <= refined.initial_margin + 1e-4)
    assert np.all(refined.history[0] >= refined.initial_margin - 0.2)


def test_any_optax_optimizer_and_target(scene, near_misses):
    r = jaxstab.refine(
        scene,
        near_misses,
        steps=6,
        optimizer=optax.sgd(0.05),
        progress=False,
        chunk_size=CHUNK,
        target=0.0,
    )
    assert np.max(_pose_errors(scene, r.candidates)) < POSE_TOL
    assert r.history.shape == (7, near_misses.n)
    # stopped candidates took fewer steps and hold their value
    assert np.all(r.steps_taken <= 6)
    stopped = r.steps_taken < 6
    assert np.any(stopped)
    # a candidate stops when its best F reached the target 0; F bounds the exact margin from
    # below, so every stopped candidate is stable by the screen's own margin
    assert np.all(np.max(r.history[:, stopped], axis=0) >= 0.0), r.history[:, stopped]
    again = jaxstab.screen(scene, r.candidates, progress=False).margin
    assert np.all(again[stopped] >= 0.0), again[stopped]
    np.testing.assert_allclose(r.margin, again, atol=1e-5)
    # steps=0: nothing moves
    r0 = jaxstab.refine(scene, near_misses, steps=0, progress=False, chunk_size=CHUNK)
    np.testing.assert_array_equal(
        np.asarray(r0.candidates.grip_pos), np.asarray(near_misses.grip_pos)
    )
    np.testing.assert_array_equal(r0.margin, r0.initial_margin)


def test_symmetric_optimum_centred_grips(scene):
    """Known optimum by symmetry: the drill presses at the board's centre along -z, the
    weight acts at the centre, and the scene is (nearly: the arms' kinematics aside) mirror
    symmetric about the plane x = 0. Both grips placed at the same offset a0 across the width
    load each grip with a twist about its approach axis (the drill's lever arm a0), which
    centred grips (a = 0) do not feel. Start both at a0 and refinement must move both
    towards the centre line."""
    from jaxstab.kinematics.ik import solve_ik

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
    off = jaxstab.Candidates(
        q=near_misses.q, grip_pos=near_misses.grip_pos + 0.05, grip_rot=near_misses.grip_rot
    )
    with pytest.raises(ValueError, match="candidates"):
        jaxstab.refine(scene, off, progress=False)
    q1 = np.array(near_misses.q[1])
    q1[2, 4] = np.nan
    nan = jaxstab.Candidates(
        q=(near_misses.q[0], q1), grip_pos=near_misses.grip_pos, grip_rot=near_misses.grip_rot
    )
    with pytest.raises(ValueError, match=r"candidates\.q\[1\]: .*NaN.*\(indices 2\)"):
        jaxstab.refine(scene, nan, progress=False)


# ---------------------------------------------------------------------------------------------
# The gradient refine ascends, piece by piece and whole, against central differences.
#
# Chain: u -> (a, b, roll) (tanh map into the face) -> grip poses (Scene.grip_poses) ->
# joints Pi(q0; grip) (warm-started DLS IK, implicit-function JVP) -> smooth margins ->
# F (soft minimum over the forces). Tolerances:
#
#   FACE_F64_TOL 1e-9 / FACE_F32_TOL 1e-5: the face map and the grip poses are a few
#     trigonometric functions of order-one values; central differences (step 1e-5) in float64
#     are good to ~1e-10; float32 forward mode against the float64 closed form to its
#     round-off (~1e-7 on lengths of 0.5 m, 1e-5 leaves room).
#   IK: the projection's JVP uses J^+ = J^T (J J^T + mu^2 I)^-1 (jaxstab.kinematics.ik.project's
#     docstring: mu^2 = 1e-10 in float64, 1e-6 in float32), which biases it against the exact
#     derivative of the converged IK by at most mu^2 / sigma_min(J)^2 relative, per singular
#     direction: that bound (computed per configuration from the Jacobian's singular values)
#     is allowed on top of IK_F64_TOL 1e-7 / IK_F32_TOL 2e-3, relative to |dq|. Seen: float64
#     JVP vs the exact derivative 3.4e-8 (the bias), central differences (step 1e-5) vs it
#     2e-9; float32 JVP 9.5e-5, float32 differences (step 3e-3) 2e-4.
#   Objective F: the smooth margins are solved to their tolerance (1e-10 in float64), so a
#     central difference carries ~1e-10 / h of noise: step OBJ_STEP 1e-4 in float64 (seen
#     7.6e-7 along u, 3.4e-10 along q; 3e-6 at step 1e-3, 8e-6 at 1e-5), OBJ_F64_TOL 1e-5
#     (1 + |dF|). float32: step 3e-3, OBJ_F32_TOL 3e-3 (1 + |dF|) (seen 4.8e-4 along u,
#     8e-5 along q), and the float32 gradient within OBJ_F32_VS_F64 1e-2 of the float64
#     one, relative to its largest entry (seen 3.2e-4 for u, 2.7e-3 for q). J g_q = 0 (the
#     q-gradient is pure self-motion) within the same tolerances (seen 4e-8 and 1e-4).

FACE_F64_TOL, FACE_F32_TOL = 1e-9, 1e-5
IK_MU2 = {np.float64: 1e-10, np.float32: 1e-6}
IK_F64_TOL, IK_F32_TOL = 1e-7, 2e-3
OBJ_F64_TOL, OBJ_F32_TOL, OBJ_F32_VS_F64 = 1e-5, 3e-3, 1e-2
STEP = {np.float64: 1e-5, np.float32: 3e-3}
OBJ_STEP = {np.float64: 1e-4, np.float32: 3e-3}


def _x64(dtype):
    return jax.enable_x64(dtype == np.float64)


def _skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _rotate(w, rots):
    """``exp([w_b]_x) R_b`` (Rodrigues), float64."""
    out = []
    for wb, r in zip(w, rots):
        th = np.linalg.norm(wb)
        K = _skew(wb / th) if th > 0 else np.zeros((3, 3))
        out.append((np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K) @ r)
    return np.array(out)


def _face_pose_closed_form(scene, params):
    """Grip poses and their derivatives by (a, b, roll), written from Face's docstring:
    pos = p_o + R_o (c + a u + b v), rot = R_o [x, z x x, z], x = cos(roll) u - sin(roll) v,
    z = -n. Returns pos (n, k, 3), rot (n, k, 3, 3), dpos (n, k, 3, 3), drot (n, k, 3, 3, 3)
    (last axis: a, b, roll)."""
    o = scene.obj
    n, k = params.shape[:2]
    pos, rot = np.zeros((n, k, 3)), np.zeros((n, k, 3, 3))
    dpos, drot = np.zeros((n, k, 3, 3)), np.zeros((n, k, 3, 3, 3))
    for i, fi in enumerate(scene.arm_faces):
        f = o.faces[fi]
        u, v, z = f.u, np.cross(f.normal, f.u), -f.normal
        for b in range(n):
            a_, b_, r_ = params[b, i]
            x = np.cos(r_) * u - np.sin(r_) * v
            dx = -np.sin(r_) * u - np.cos(r_) * v
            pos[b, i] = o.pos + o.rot @ (f.centre + a_ * u + b_ * v)
            rot[b, i] = o.rot @ np.stack([x, np.cross(z, x), z], -1)
            dpos[b, i, :, 0], dpos[b, i, :, 1] = o.rot @ u, o.rot @ v
            drot[b, i, :, :, 2] = o.rot @ np.stack([dx, np.cross(z, dx), np.zeros(3)], -1)
    return pos, rot, dpos, drot


@pytest.mark.parametrize("dtype", [np.float64, np.float32], ids=["f64", "f32"])
def test_face_parametrization_gradient(scene, dtype):
    """Grip pose as a function of the position on a face and the roll (Scene.grip_poses),
    and of refine's unconstrained parameters u (the tanh map): forward mode against the
    closed form (float64 and float32) and against central differences (float64)."""
    rng = np.random.default_rng(1)
    specs = face_specs(scene)
    lim = np.array([[ha, hb, rh] for ha, hb, rc, rh, free in specs])
    params = rng.uniform(-0.9, 0.9, (6, scene.k, 3)) * lim
    params[..., 2] += np.array([rc for ha, hb, rc, rh, free in specs])
    pos, rot, dpos, drot = _face_pose_closed_form(scene, params)
    with _x64(dtype):
        p = jnp.asarray(params, dtype)
        gp, gr = scene.grip_poses(p)
        jp, jr = jax.jacfwd(scene.grip_poses)(p)  # (n, k, 3, n, k, 3), ...
        eye = (
            np.eye(params.shape[0])[:, None, None, :, None, None]
            * np.eye(scene.k)[None, :, None, None, :, None]
        )
        tol = FACE_F64_TOL if dtype == np.float64 else FACE_F32_TOL
        np.testing.assert_allclose(np.asarray(gp), pos, atol=tol)
        np.testing.assert_allclose(np.asarray(gr), rot, atol=tol)
        # no pose depends on another grip's or another candidate's parameters
        np.testing.assert_array_equal(np.asarray(jp) * (1 - eye), 0.0)
        jp_d = np.einsum("nkinkj->nkij", np.asarray(jp, np.float64))
        jr_d = np.einsum("nkimnkj->nkimj", np.asarray(jr, np.float64))
        np.testing.assert_allclose(jp_d, dpos, atol=tol)
        np.testing.assert_allclose(jr_d, drot, atol=tol)
        # refine's u: a = h_a tanh(u_a), ..., through the inverse map and back
        u = face_to_params(specs, params)
        np.testing.assert_allclose(
            np.asarray(params_to_face(specs, jnp.asarray(u, dtype))), params, atol=tol
        )
        du = jax.jacfwd(lambda x: params_to_face(specs, x))(jnp.asarray(u, dtype))
        du = np.einsum("nkinkj->nkij", np.asarray(du, np.float64))
        want = np.zeros_like(du)
        for i, (ha, hb, _rc, rh, free) in enumerate(specs):
            sech2 = 1.0 - np.tanh(u[:, i]) ** 2
            want[:, i, 0, 0], want[:, i, 1, 1] = ha * sech2[:, 0], hb * sech2[:, 1]
            want[:, i, 2, 2] = 1.0 if free else rh * sech2[:, 2]
        np.testing.assert_allclose(du, want, atol=tol)
        if dtype == np.float64:  # the composite u -> pose against central differences
            h = STEP[dtype]
            d = rng.normal(size=u.shape)
            comp = lambda x: scene.grip_poses(params_to_face(specs, jnp.asarray(x)))
            _, (tp, tr) = jax.jvp(comp, (jnp.asarray(u),), (jnp.asarray(d),))
            (pp, rp), (pm, rm) = comp(u + h * d), comp(u - h * d)
            np.testing.assert_allclose(
                np.asarray(tp), (np.asarray(pp) - np.asarray(pm)) / (2 * h), atol=tol * 10
            )
            np.testing.assert_allclose(
                np.asarray(tr), (np.asarray(rp) - np.asarray(rm)) / (2 * h), atol=tol * 10
            )


def _on_grips(scene, cands, dtype, rounds=5):
    """The candidates' joints projected onto their grips in ``dtype`` (DLS to round-off; in
    rounds of refine's 6 iterations, so that no other iteration count is compiled)."""
    gp = jnp.asarray(cands.grip_pos, dtype)
    gr = jnp.asarray(cands.grip_rot, dtype)
    qs = []
    for i, arm in enumerate(scene.arms):
        q = jnp.asarray(cands.q[i], dtype)
        for _ in range(rounds):
            q, pe, re = project(arm, 6, q, gp[:, i], gr[:, i])
        assert float(jnp.max(jnp.maximum(pe, re))) < (1e-12 if dtype == np.float64 else 1e-6)
        lo, hi = joint_limit_arrays(arm, dtype)
        gap = np.minimum(np.asarray(q - lo[None]), np.asarray(hi[None] - q))
        assert gap.min() > 1e-3, "a joint at its limit: the projection is clipped there"
        qs.append(q)
    return tuple(qs), gp, gr


@pytest.mark.parametrize("dtype", [np.float64, np.float32], ids=["f64", "f32"])
def test_ik_projection_implicit_gradient(scene, near_misses, dtype):
    """d Pi = N dq0 + J^+ [dp*; omega] at converged IK: the JVP of refine's projection against
    central differences of the projection itself (float64) and the exact-pseudo-inverse
    derivative, written here with numpy's pinv (the differences agree with it to 1e-9)."""
    rng = np.random.default_rng(2)
    with _x64(dtype):
        qs, gp, gr = _on_grips(scene, near_misses, dtype)
        for i, arm in enumerate(scene.arms):
            q, tp, tr = qs[i], gp[:, i], gr[:, i]
            n = q.shape[0]
            dq0 = rng.normal(size=q.shape)
            dtp = 0.1 * rng.normal(size=(n, 3))
            om = rng.normal(size=(n, 3))
            tr64 = np.asarray(tr, np.float64)
            dtr = np.einsum("bij,bjk->bik", np.stack([_skew(w) for w in om]), tr64)
            proj = lambda a, b, c: project(arm, 6, a, b, c)[0]
            _, jv = jax.jvp(
                proj, (q, tp, tr), tuple(jnp.asarray(x, dtype) for x in (dq0, dtp, dtr))
            )
            jv = np.asarray(jv, np.float64)
            J = np.asarray(arm.jacobian(q), np.float64)
            exact, bias = np.zeros_like(jv), np.zeros(n)
            for b in range(n):
                Jp = np.linalg.pinv(J[b])
                x = np.concatenate([dtp[b], om[b]])
                exact[b] = (np.eye(arm.dof) - Jp @ J[b]) @ dq0[b] + Jp @ x
                smin = np.linalg.svd(J[b], compute_uv=False).min()
                rel = IK_MU2[dtype] / smin**2
                bias[b] = rel * (np.linalg.norm(dq0[b]) + np.linalg.norm(x) / smin)
            size = np.linalg.norm(exact, axis=1)
            tol = IK_F64_TOL if dtype == np.float64 else IK_F32_TOL
            err = np.linalg.norm(jv - exact, axis=1)
            assert np.all(err <= bias + tol * size), (arm.tool, err, bias, size)
            h = STEP[dtype]
            q64, tp64 = np.asarray(q, np.float64), np.asarray(tp, np.float64)
            args = lambda sgn: (
                jnp.asarray(q64 + sgn * h * dq0, dtype),
                jnp.asarray(tp64 + sgn * h * dtp, dtype),
                jnp.asarray(_rotate(sgn * h * om, tr64), dtype),
            )
            fd = (
                np.asarray(proj(*args(1)), np.float64) - np.asarray(proj(*args(-1)), np.float64)
            ) / (2 * h)
            err_fd = np.linalg.norm(fd - exact, axis=1)
            assert np.all(err_fd <= tol * size), (arm.tool, err_fd / size)


def _objective_inputs(scene, cands, dtype):
    """refine's evaluate_step arguments for ``cands`` (exactly CHUNK of them, as refine(...,
    chunk_size=CHUNK) builds them, so the float32 program is the refinement's own)."""
    from jaxstab import ConicOperation, SolverOptions

    op = scene.default_operation()
    wall = scene.external_wrenches(op)
    if isinstance(op, ConicOperation):
        wall = np.concatenate([wall, scene.weight_wrench()[None]])
    specs = face_specs(scene)
    cfg = Config(
        specs=specs,
        temperature=0.01,
        ik_iterations=6,
        options=SolverOptions(chunk_size=CHUNK * wall.shape[0]),
    )
    face, _ = face_coordinates(scene, cands.grip_pos, cands.grip_rot)
    u = face_to_params(specs, face)
    qs, _, _ = _on_grips(scene, cands, dtype)
    return cfg, jnp.asarray(wall, dtype), u, qs


def test_refine_objective_gradient_matches_central_differences(scene, near_misses, refined):
    """dF/du and dF/dq of the objective refine ascends (jaxstab.refinement.evaluate_step: F and
    its gradient as refine computes them), along a random direction per candidate, against
    central differences of F: float64, then float32 at its tolerance and against the float64
    gradient. (``refined`` first: the float32 evaluation is then already compiled.)"""
    cands = near_misses[np.arange(CHUNK) % near_misses.n]
    rng = np.random.default_rng(3)
    grads = {}
    for dtype in (np.float64, np.float32):
        with _x64(dtype):
            cfg, wall, u, qs = _objective_inputs(scene, cands, dtype)
            f, *_, g = evaluate_step(scene, cfg, wall, jnp.asarray(u, dtype), qs)
            assert np.all(np.isfinite(np.asarray(f)))
            gu = -np.asarray(g[0], np.float64)  # evaluate_step hands optax -dF
            gq = [-np.asarray(x, np.float64) for x in g[1]]
            grads[dtype] = (gu, gq)
            du = rng.normal(size=u.shape)
            dq = [rng.normal(size=x.shape) for x in qs]
            an_u = np.sum((gu * du).reshape(CHUNK, -1), axis=1)
            an_q = sum(np.sum((a * d).reshape(CHUNK, -1), axis=1) for a, d in zip(gq, dq))
            h = OBJ_STEP[dtype]
            F = lambda uu, qq: np.asarray(
                evaluate_step(
                    scene,
                    cfg,
                    wall,
                    jnp.asarray(uu, dtype),
                    tuple(jnp.asarray(x, dtype) for x in qq),
                )[0],
                np.float64,
            )
            q64 = [np.asarray(x, np.float64) for x in qs]
            fd_u = (F(u + h * du, q64) - F(u - h * du, q64)) / (2 * h)
            fd_q = (
                F(u, [x + h * d for x, d in zip(q64, dq)])
                - F(u, [x - h * d for x, d in zip(q64, dq)])
            ) / (2 * h)
            tol = OBJ_F64_TOL if dtype == np.float64 else OBJ_F32_TOL
            assert np.all(np.abs(fd_u - an_u) <= tol * (1 + np.abs(fd_u))), (fd_u, an_u)
            assert np.all(np.abs(fd_q - an_q) <= tol * (1 + np.abs(fd_q))), (fd_q, an_q)
            # the q-gradient is the null-space part only (self-motion, which keeps the
            # tool on the grip): J g_q = 0, up to the projection's damping
            assert np.max(np.abs(an_q)) > 1e-4  # not vacuous: self-motion does change F
            for arm, q, gqi in zip(scene.arms, qs, gq):
                Jg = np.einsum("bij,bj->bi", np.asarray(arm.jacobian(q), np.float64), gqi)
                assert np.max(np.abs(Jg)) <= tol * np.max(np.abs(gqi)), np.max(np.abs(Jg))
    (gu64, gq64), (gu32, gq32) = grads[np.float64], grads[np.float32]
    assert np.max(np.abs(gu32 - gu64)) <= OBJ_F32_VS_F64 * np.max(np.abs(gu64))
    for a, b in zip(gq32, gq64):
        assert np.max(np.abs(a - b)) <= OBJ_F32_VS_F64 * np.max(np.abs(b))
