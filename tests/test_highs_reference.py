"""The exact reference (HiGHS through highspy) held to independent checks.

Tolerances:
  AGREE_TOL: highspy wrapper vs scipy's dense linprog; both are exact simplex in float64 on
    margins of order 1, so they agree to round-off (seen: 3e-13); 1e-7 leaves room for
    degenerate vertices.
  FEAS_TOL: constraint residuals of the returned wrenches, relative to the limit sizes (up to
    hundreds of N or N·m); HiGHS's primal feasibility tolerance is 1e-7 absolute.
"""

import dataclasses

import numpy as np
import pytest

from jaxstab import GraspProblem
from jaxstab.solvers.reference.highs import INFEASIBLE, OPTIMAL, SKIPPED, highs_margin, scipy_margin
from jaxstab.testing import random_grasp_problems, random_rotations, skew

AGREE_TOL = 1e-7
FEAS_TOL = 1e-6

CONFIGS = [(1, (6,)), (1, (7,)), (2, (7, 7)), (2, (6, 7)), (3, (6, 6, 6)), (3, (7, 6, 7))]


def _take(p: GraspProblem, sl) -> GraspProblem:
    return dataclasses.replace(
        p,
        **{
            f.name: (None if getattr(p, f.name) is None else getattr(p, f.name)[sl])
            for f in dataclasses.fields(p)
        },
    )


@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("offset", [True, False])
@pytest.mark.parametrize("k,dofs", CONFIGS)
def test_highspy_matches_scipy(k, dofs, symmetric, offset):
    seed = hash((k, dofs, symmetric, offset)) % 2**32
    p = random_grasp_problems(seed, 12, k, dofs, symmetric_limits=symmetric, torque_offset=offset)
    ref, st_ref = scipy_margin(p)
    got = highs_margin(p)
    assert np.all(st_ref == OPTIMAL) and np.all(got.status == OPTIMAL)
    np.testing.assert_allclose(got.margin, ref, rtol=0, atol=AGREE_TOL)


def _residuals(p: GraspProblem, w: np.ndarray, s: np.ndarray):
    """Max violation of every constraint row of the margin LP at (w, s), normalized."""
    off = 0.0 if p.torque_offset is None else p.torque_offset
    tau = np.einsum("...nm,...m->...n", p.jacobian_t, w) + off
    rt = (p.torque_hi - p.torque_lo) / 2
    rw = (p.wrench_hi - p.wrench_lo) / 2
    s = s[..., None]
    eq = np.einsum("...im,...m->...i", p.grasp_matrix, w) + p.external_wrench
    scale = 1.0 + np.abs(p.external_wrench).max()
    return (
        np.abs(eq).max() / scale,
        np.max(np.maximum(p.torque_lo + s * rt - tau, tau - p.torque_hi + s * rt) / rt),
        np.max(np.maximum(p.wrench_lo + s * rw - w, w - p.wrench_hi + s * rw) / rw),
    )


@pytest.mark.parametrize("k,dofs", CONFIGS)
def test_wrenches_satisfy_constraints_at_margin(k, dofs):
    p = random_grasp_problems(7, 200, k, dofs, symmetric_limits=False)
    r = highs_margin(p)
    assert np.all(r.status == OPTIMAL)
    assert np.all(r.margin <= 1 + 1e-12)
    for res in _residuals(p, r.wrenches, r.margin):
        assert res <= FEAS_TOL


def test_duals_match_finite_differences():
    """dV/d(tau_hi) and dV/d(w_ext) from the duals (envelope theorem) vs central differences."""
    p = random_grasp_problems(3, 20, 2, (7, 7), symmetric_limits=False)
    r = highs_margin(p)
    assert np.all(r.status == OPTIMAL)
    h = 1e-6
    checked = 0
    for b in range(20):
        pb = _take(p, slice(b, b + 1))
        base = highs_margin(pb)
        # Skip degenerate vertices, where a one-sided derivative differs from the dual.
        i = int(np.argmax(base.torque_hi_dual[0] + base.torque_lo_dual[0]))
        e = np.zeros_like(p.external_wrench[b : b + 1])
        e[0, 2] = h
        up = highs_margin(dataclasses.replace(pb, external_wrench=pb.external_wrench + e)).margin
        dn = highs_margin(dataclasses.replace(pb, external_wrench=pb.external_wrench - e)).margin
        fd_ext = (up - dn)[0] / (2 * h)
        fwd = (up - base.margin)[0] / h
        bwd = (base.margin - dn)[0] / h
        if abs(fwd - bwd) > 1e-6 * (1 + abs(fwd)):
            continue  # a kink: no unique derivative
        # V depends on -w_ext through the equality rows: dV/dw_ext = -y.
        np.testing.assert_allclose(fd_ext, -base.equality_dual[0, 2], rtol=1e-5, atol=1e-9)
        # tau_hi also moves r_tau and the center: dV/dtau_hi = l_hi - (l_lo + l_hi) s / 2.
        t = np.zeros_like(p.torque_hi[b : b + 1])
        t[0, i] = h
        up = highs_margin(dataclasses.replace(pb, torque_hi=pb.torque_hi + t)).margin[0]
        dn = highs_margin(dataclasses.replace(pb, torque_hi=pb.torque_hi - t)).margin[0]
        lo_d, hi_d, s = base.torque_lo_dual[0, i], base.torque_hi_dual[0, i], base.margin[0]
        np.testing.assert_allclose(
            (up - dn) / (2 * h), hi_d - (lo_d + hi_d) * s / 2, rtol=1e-5, atol=1e-9
        )
        checked += 1
    assert checked >= 10


def _single_grip(rng, n=6, w_ext=None):
    R = random_rotations(rng, ())
    p = rng.normal(0, 0.2, 3)
    G = np.block([[R, np.zeros((3, 3))], [skew(p) @ R, R]])
    JT = rng.normal(size=(n, 6)) * 0.5
    thi = rng.uniform(20, 80, n)
    tlo = -rng.uniform(20, 80, n)
    whi = rng.uniform(50, 150, 6)
    wlo = -rng.uniform(50, 150, 6)
    off = rng.uniform(-5, 5, n)
    if w_ext is None:
        w_ext = rng.normal(0, 20, 6)
    return GraspProblem(G, JT, tlo, thi, wlo, whi, w_ext, off)


def test_single_grip_closed_form():
    """One grip: G is invertible, w = -G^{-1} w_ext, margin = min_i (r_i - |v_i - c_i|) / r_i."""
    rng = np.random.default_rng(11)
    for _ in range(30):
        p = _single_grip(rng)
        w = -np.linalg.solve(p.grasp_matrix, p.external_wrench)
        v = np.concatenate([p.jacobian_t @ w + p.torque_offset, w])
        lo = np.concatenate([p.torque_lo, p.wrench_lo])
        hi = np.concatenate([p.torque_hi, p.wrench_hi])
        r, c = (hi - lo) / 2, (hi + lo) / 2
        expect = min(np.min((r - np.abs(v - c)) / r), 1.0)
        got = highs_margin(p)
        assert got.status == OPTIMAL
        np.testing.assert_allclose(got.margin, expect, atol=AGREE_TOL)
        np.testing.assert_allclose(got.wrenches, w, atol=1e-6)


def test_symmetric_limits_no_load_margin_one():
    """Symmetric limits, no offset, no external wrench: w = 0 leaves every limit unused."""
    p = random_grasp_problems(5, 50, 2, (7, 7), torque_offset=False)
    p = dataclasses.replace(p, external_wrench=np.zeros_like(p.external_wrench))
    r = highs_margin(p)
    assert np.all(r.status == OPTIMAL)
    np.testing.assert_allclose(r.margin, 1.0, atol=1e-12)


def test_zero_width_limit_violated_is_infeasible():
    """A zero-width wrench limit that the balance contradicts: infeasible for every s."""
    rng = np.random.default_rng(2)
    p = _single_grip(rng)
    w = -np.linalg.solve(p.grasp_matrix, p.external_wrench)
    wlo, whi = p.wrench_lo.copy(), p.wrench_hi.copy()
    wlo[0] = whi[0] = w[0] + 1.0  # the one balancing w has w[0] elsewhere
    bad = dataclasses.replace(p, wrench_lo=wlo, wrench_hi=whi)
    r = highs_margin(bad)
    assert r.status == INFEASIBLE and r.margin == -np.inf
    _, st = scipy_margin(bad)
    assert st == INFEASIBLE
    # Zero width but consistent: feasible, and s is bounded only by the other rows.
    wlo[0] = whi[0] = w[0]
    ok = highs_margin(dataclasses.replace(p, wrench_lo=wlo, wrench_hi=whi))
    assert ok.status == OPTIMAL and np.isfinite(ok.margin)


def test_mask_and_batch_shapes():
    p = random_grasp_problems(9, 12, 2, (7, 7))
    full = highs_margin(p)
    p2 = dataclasses.replace(
        p,
        **{
            f.name: getattr(p, f.name).reshape((3, 4) + getattr(p, f.name).shape[1:])
            for f in dataclasses.fields(p)
        },
    )
    mask = np.zeros((3, 4), bool)
    mask[1, 2] = mask[0, 0] = True
    r = highs_margin(p2, mask)
    assert r.margin.shape == (3, 4) and r.wrenches.shape == (3, 4, 12)
    assert r.status[1, 2] == OPTIMAL and r.status[0, 1] == SKIPPED
    assert np.isnan(r.margin[0, 1])
    np.testing.assert_allclose(r.margin[mask], full.margin.reshape(3, 4)[mask], atol=1e-12)
    # A shared grasp matrix broadcasts against per-instance limits.
    shared = dataclasses.replace(p, grasp_matrix=p.grasp_matrix[0])
    assert highs_margin(shared).margin.shape == (12,)
    with pytest.raises(ValueError, match="mask"):
        highs_margin(p, np.ones(5, bool))


def test_generator_shapes_and_errors():
    for k, dofs in CONFIGS:
        p = random_grasp_problems(0, 3, k, dofs, dtype=np.float32)
        assert p.grasp_matrix.shape == (3, 6, 6 * k)
        assert p.jacobian_t.shape == (3, sum(dofs), 6 * k)
        assert p.torque_offset.dtype == np.float32
    assert random_grasp_problems(0, 2, torque_offset=False).torque_offset is None
    with pytest.raises(ValueError, match="dofs"):
        random_grasp_problems(0, 2, 3, (7, 7))
    with pytest.raises(ValueError, match="n_grips"):
        random_grasp_problems(0, 2, 4, 7)
    with pytest.raises(ValueError, match="batch"):
        random_grasp_problems(0, 0)


def test_generator_margin_spread():
    """The dual-arm instances spread over about [-1, 1] with about half stable."""
    r = highs_margin(random_grasp_problems(1, 1000))
    stable = np.mean(r.margin >= 0)
    assert 0.35 <= stable <= 0.65
    lo, hi = np.quantile(r.margin, [0.05, 0.95])
    assert -2.0 <= lo <= -0.3 and 0.3 <= hi <= 1.0
