"""Robustness (issue 10): fuzzing against HiGHS, unit and rigid-motion invariance, determinism.

What ``tests/test_solver.py`` already covers (HiGHS agreement on plausible instances, NaN / inf /
``lo > hi`` / wrong shapes raising eagerly and giving ``INVALID_INPUT`` under ``jit``, empty and
single batches, zero-width limits, rank-deficient ``G``) is not repeated here. This file throws
adversarial mixtures at the solver, the contact solver and the screen:

* near-degenerate grasp matrices: the second grip moved to (almost) the first grip's pose and
  turned to (almost) its axes, or an exact duplicate of it;
* zero-width (``lo == hi``) and one-sided (``lo = 0`` or ``hi = 0``) limits;
* external wrenches from 1e-6 N to 1e6 N, and every force quantity scaled together over the
  same range;
* for contacts: zero friction, (nearly) parallel normals;
* float32 and float64, batches of one.

Every fuzzed batch has a fixed shape (``FUZZ_BATCH`` problems of one configuration), so the
solver compiles once per dtype and the hypothesis examples only run it. Each instance of a
batch gets its own random mixture of the perturbations the example switched on.

Properties and tolerances (measured on this file's instances, numbers in brackets):

  Finite: every margin, wrench and torque is finite; ``margin <= 1``; ``INFEASIBLE`` and
    ``INVALID_INPUT`` margins are exactly ``finfo(dtype).min`` (the solver's convention).
  ABOVE_TOL: the solver returns exact primal values, so its margin is a lower bound of the exact
    LP's up to round-off: ``margin <= HiGHS + ABOVE_TOL[dtype] * (1 + |HiGHS|)``, with HiGHS
    solving the very data the solver saw, cast to float64. 1e-7 in float64 (HiGHS's own
    optimality tolerance) [max seen 1.3e-8 over the 120 examples of the long fuzz, default
    backend; it was 1e-5 here, looser than this line, until issue 23], 1e-4 in float32 [max
    seen 3e-6]; zero-width limits (``lo == hi``) are eliminated before the kernels see them
    and follow the same bound.
  Verdicts: with ``certify=True`` the solver's ``stable`` equals ``HiGHS margin >= 0`` on every
    instance (no band).
  UNIT_TOL: margins after a change of units (N -> kN, m -> mm, both) agree with the original
    ones to ``UNIT_TOL[dtype] * (1 + |margin|)``: 1e-8 in float64 [seen 1e-12], 2e-4 in float32
    (two certificates of ``10 * tol`` each) [seen 5e-7]. In float32 this holds for every
    margin, converged or not: the solver works in units of the limits' half-widths, so the
    iterations see the same numbers up to the rounding of the rescaled data.
  MOTION_TOL: screen margins after a rigid motion of the whole scene agree to 2e-3 (float32
    kinematics and LPs) [seen 5e-4]; verdicts with ``certify=True`` are equal wherever the
    original margin is outside +-MOTION_TOL (a rigid motion changes the float32 data by
    round-off, so an instance within round-off of the boundary may flip; none seen).
  Determinism: bit-identical outputs from run to run and in a fresh process; the same verdicts
    and, where both runs converged, margins within CHUNK_TOL (2e-4 float32: two certificates of
    ``10 * tol``) whatever the chunk size or number of devices; a problem can converge in one
    run and stop with a lower bound in another (see ``_same_answers``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxstab
from jaxstab import (
    Candidates,
    ConicOperation,
    ForcefulOperation,
    GraspProblem,
    Scene,
    SolverOptions,
    Status,
    scenes,
    screen,
    solve_margin,
)
from jaxstab.solvers.reference.highs import INFEASIBLE as H_INFEASIBLE
from jaxstab.solvers.reference.highs import OPTIMAL as H_OPTIMAL
from jaxstab.solvers.reference.highs import highs_margin
from jaxstab.testing import random_grasp_problems

ABOVE_TOL = {np.float64: 1e-7, np.float32: 1e-4}
EQ_TOL = {np.float64: 1e-12, np.float32: 2e-5}
SLACK_TOL = {np.float64: 1e-9, np.float32: 1e-4}
UNIT_TOL = {np.float64: 1e-8, np.float32: 2e-4}
MOTION_TOL = 2e-3
CHUNK_TOL = 2e-4
CONVERGED_TOL = {np.float64: 1e-8, np.float32: 1e-4}
CONTACT_ROUNDOFF = {np.float64: 1e-6, np.float32: 2e-3}

FUZZ_BATCH = 32
DTYPES = [np.float32, np.float64]
FIELDS = [f.name for f in dataclasses.fields(GraspProblem)]
KINDS = (
    "near_pose",
    "parallel_axes",
    "duplicate",
    "zero_width",
    "one_sided",
    "wrench_scale",
    "all_scale",
)
BAD_STATUS = (int(Status.INFEASIBLE), int(Status.INVALID_INPUT))

FAST = settings(
    max_examples=2,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
SLOW = settings(
    max_examples=120,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


def _x64(dtype):
    return jax.enable_x64(np.dtype(dtype) == np.float64)


def _map(p: GraspProblem, fn) -> GraspProblem:
    return GraspProblem(**{n: None if getattr(p, n) is None else fn(getattr(p, n)) for n in FIELDS})


def _np(p, dtype=np.float64):
    return _map(p, lambda a: np.array(a, dtype))


# ---------------------------------------------------------------------------------------------
# Adversarial grasp problems.


def _skew(v):
    x, y, z = v
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0.0]])


def _small_rotation(rng, angle):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    K = _skew(axis)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _tiny(rng):
    """0 (exact coincidence) or 1e-12 .. 1e-3 (log-uniform)."""
    return 0.0 if rng.random() < 0.25 else 10.0 ** rng.uniform(-12, -3)


def fuzz_problems(seed: int, kinds, dtype, batch: int = FUZZ_BATCH) -> GraspProblem:
    """``batch`` two-grip, 7+7-joint problems, each with a random mixture of ``kinds``."""
    rng = np.random.default_rng(seed)
    p = _np(random_grasp_problems(rng, batch, 2, (7, 7), symmetric_limits=bool(seed % 2)))
    G, JT = p.grasp_matrix, p.jacobian_t
    tlo, thi, wlo, whi = p.torque_lo, p.torque_hi, p.wrench_lo, p.wrench_hi
    wext, off = p.external_wrench, p.torque_offset
    for b in range(batch):
        on = [k for k in kinds if rng.random() < 0.5] or list(kinds[:1])
        R1, R2 = G[b, :3, 0:3], G[b, :3, 6:9]
        S1 = G[b, 3:, 0:3] @ R1.T  # skew(p1 - ref)
        S2 = G[b, 3:, 6:9] @ R2.T
        if "duplicate" in on:  # grip 2 exactly at grip 1's pose
            R2n, S2n = R1.copy(), S1.copy()
        else:
            R2n, S2n = R2, S2
            if "parallel_axes" in on:  # grip 2's axes almost grip 1's
                R2n = R1 @ _small_rotation(rng, _tiny(rng))
            if "near_pose" in on:  # and its point almost grip 1's
                p1 = np.array([S1[2, 1], S1[0, 2], S1[1, 0]])
                S2n = _skew(p1 + _tiny(rng) * rng.normal(size=3))
        if R2n is not R2 or S2n is not S2:
            # Move grip 2 consistently: G and J^T both act on grip-frame wrenches, so turning
            # the grip frame by M = R2^T R2n right-multiplies both by blockdiag(M, M).
            M = R2.T @ R2n
            BM = np.zeros((6, 6))
            BM[:3, :3] = BM[3:, 3:] = M
            JT[b, :, 6:12] = JT[b, :, 6:12] @ BM
            G[b, :3, 6:9] = R2n
            G[b, :3, 9:12] = 0.0
            G[b, 3:, 6:9] = S2n @ R2n
            G[b, 3:, 9:12] = R2n
        for lo, hi in ((tlo, thi), (wlo, whi)):
            nr = lo.shape[1]
            if "zero_width" in on:  # lo == hi: at 0, or inside the range
                rows = rng.random(nr) < 0.2
                at = np.where(rng.random(nr) < 0.5, 0.0, lo[b] + rng.random(nr) * (hi[b] - lo[b]))
                lo[b, rows] = hi[b, rows] = at[rows]
            if "one_sided" in on:  # lo = 0 or hi = 0 (lo <= hi kept)
                rows = rng.random(nr) < 0.3
                up = rng.random(nr) < 0.5
                set_lo = rows & up & (hi[b] >= 0)
                set_hi = rows & ~up & (lo[b] <= 0)
                lo[b, set_lo] = 0.0
                hi[b, set_hi] = 0.0
        if "wrench_scale" in on:  # |f_ext| from 1e-6 N to 1e6 N
            wext[b] *= 10.0 ** rng.uniform(-6, 6) / max(np.linalg.norm(wext[b, :3]), 1e-300)
        if "all_scale" in on:  # every force quantity together
            s = 10.0 ** rng.uniform(-6, 6)
            for a in (tlo, thi, wlo, whi, wext, off):
                a[b] *= s
    p = GraspProblem(G, JT, tlo, thi, wlo, whi, wext, off)
    for lo, hi in ((tlo, thi), (wlo, whi)):
        assert np.all(lo <= hi)
    return _np(p, dtype)


def _check_finite(sol, dtype, batch):
    m = np.asarray(sol.margin)
    stt = np.asarray(sol.status)
    assert m.dtype == np.dtype(dtype) and m.shape == batch
    assert np.all(np.isfinite(m)), f"non-finite margins at {np.argwhere(~np.isfinite(m))}"
    assert np.all(np.isfinite(np.asarray(sol.wrenches)))
    assert np.all(np.isfinite(np.asarray(sol.torques)))
    assert np.all(np.isin(stt, [int(s) for s in Status]))
    assert np.all(m <= 1.0)
    bad = np.isin(stt, BAD_STATUS)
    assert np.all(m[bad] == np.finfo(dtype).min)
    assert not np.any(np.asarray(sol.stable)[bad])
    np.testing.assert_array_equal(np.asarray(sol.stable), (m >= 0) & ~bad)


def _power_of_two_normalized(P: GraspProblem) -> GraspProblem:
    """Every force quantity of each instance times the power of two that brings its largest
    limit near 1. HiGHS's tolerances are absolute: on limits of 1e6 N it misses the optimum
    by 0.1 in margin (seen), on 1e-6 N it calls noise feasible. The margin does not change
    when every force quantity is scaled together (the units tests), and a power of two
    scales the float64 data exactly."""
    lim = np.maximum(
        np.abs(np.concatenate([P.torque_lo, P.torque_hi, P.wrench_lo, P.wrench_hi], -1)).max(-1),
        1e-300,
    )
    c = np.exp2(-np.round(np.log2(lim)))[..., None]
    return GraspProblem(
        P.grasp_matrix,
        P.jacobian_t,
        c * P.torque_lo,
        c * P.torque_hi,
        c * P.wrench_lo,
        c * P.wrench_hi,
        c * P.external_wrench,
        c * P.torque_offset,
    )


def _highs_verdicts(p: GraspProblem):
    """HiGHS on the float64 cast of the very data the solver saw (every force quantity scaled
    exactly by a power of two, see :func:`_power_of_two_normalized`): ``(margin, stable)``.

    Where ``highs_margin`` gives up (status ``OTHER``: seen on a few zero-width, near-degenerate
    instances), scipy's HiGHS interface decides instead.
    """
    from jaxstab.solvers.reference.highs import scipy_margin

    P = _power_of_two_normalized(_np(p))
    ref = highs_margin(P, duals=False)
    hs = np.asarray(ref.status)
    hm = np.where(hs == H_OPTIMAL, ref.margin, -np.inf)
    for b in np.flatnonzero(~np.isin(hs, [H_OPTIMAL, H_INFEASIBLE])):
        sm, sst = scipy_margin(_map(P, lambda a: a[b : b + 1]))
        # Neither interface decides (seen once with every force scaled to 1e-6): no reference.
        hm[b] = sm[0] if int(sst[0]) == 0 else (-np.inf if int(sst[0]) == 1 else np.nan)
        _STATS.setdefault("no_reference", []).append(int(sst[0]) not in (0, 1))
    return hm, hm >= 0


def _check_attained(p: GraspProblem, sol, dtype, mask):
    """The margin is attained by the returned wrenches (numpy float64): they balance the
    external wrench to round-off and their smallest normalized slack is the margin, so the
    margin is a lower bound of the exact LP's independently of HiGHS's tolerances."""
    P = _np(p)
    w = np.asarray(sol.wrenches, np.float64)
    st_ = np.asarray(sol.status)
    use = mask & ~np.isin(st_, BAD_STATUS)
    res = np.einsum("bij,bj->bi", P.grasp_matrix, w) + P.external_wrench
    scale = np.abs(P.external_wrench).max(-1) + np.einsum(
        "bij,bj->bi", np.abs(P.grasp_matrix), np.abs(w)
    ).max(-1)
    rel = np.abs(res).max(-1) / scale
    assert np.all(rel[use] <= EQ_TOL[dtype]), rel[use].max()
    tau = np.einsum("bnm,bm->bn", P.jacobian_t, w) + P.torque_offset
    v = np.concatenate([tau, w], -1)
    lo = np.concatenate([P.torque_lo, P.wrench_lo], -1)
    hi = np.concatenate([P.torque_hi, P.wrench_hi], -1)
    r = (hi - lo) / 2
    # A zero-width limit (r = 0) pins its value and does not limit the margin: its value is
    # checked, its slack left out.
    pin = r == 0
    vscale = 1 + np.abs(v).max(-1, keepdims=True)
    pin_err = np.where(pin & use[:, None], np.abs(v - lo) / vscale, 0.0)
    assert pin_err.max() <= 1e3 * EQ_TOL[dtype], pin_err.max()
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(pin, np.inf, np.minimum(hi - v, v - lo) / np.where(pin, 1.0, r))
    slack = np.minimum(1.0, np.min(ratio, -1))
    m = np.asarray(sol.margin, np.float64)
    err = np.abs(slack - m) / (1 + np.abs(m))
    assert np.all(err[use] <= SLACK_TOL[dtype]), (
        np.flatnonzero(use)[np.argmax(err[use])],
        err[use].max(),
    )
    _STATS.setdefault(("slack_err", dtype), []).append(float(err[use].max()) if use.any() else 0)


_jit_solve = jax.jit(solve_margin)
_jit_solve_uncompacted = jax.jit(
    functools.partial(
        solve_margin, options=SolverOptions(compact_after=SolverOptions().max_iterations)
    )
)
_STATS = {}  # measured maxima, printed by test_zz_print_stats (pytest -s)


def _fuzz_solver(seed, kinds, dtype):
    kinds = tuple(k for k in KINDS if k in kinds)
    dtype = np.dtype(dtype).type
    with _x64(dtype):
        p = fuzz_problems(seed, kinds, dtype)
        hm, hstable = _highs_verdicts(p)
        plain = solve_margin(p)
        _check_finite(plain, dtype, (FUZZ_BATCH,))
        m = np.asarray(plain.margin, np.float64)
        ok = np.isfinite(hm)
        known = ~np.isnan(hm)
        _check_attained(p, plain, dtype, np.ones(FUZZ_BATCH, bool))
        # The solver's LP is DESIGN.md's (zero-width limits too): never above HiGHS.
        chk = ok
        above = m[chk] - hm[chk] - ABOVE_TOL[dtype] * (1 + np.abs(hm[chk]))
        assert np.all(above <= 0), (
            f"margin above HiGHS: seed {seed}, kinds {kinds}, instance "
            f"{np.flatnonzero(chk)[np.argmax(above)]}: got {m[chk][np.argmax(above)]}, HiGHS "
            f"{hm[chk][np.argmax(above)]}"
        )
        _STATS.setdefault(("above_max", dtype), []).append(
            float((m[chk] - hm[chk]).max()) if chk.any() else -1.0
        )
        # A problem HiGHS finds infeasible is never called stable, certified or not.
        assert not np.any(np.asarray(plain.stable)[known & ~ok])

        cert = solve_margin(p, certify=True)
        _check_finite(cert, dtype, (FUZZ_BATCH,))
        diff = np.flatnonzero(known & (np.asarray(cert.stable) != hstable))
        assert diff.size == 0, (
            f"certified verdicts differ from HiGHS: seed {seed}, kinds {kinds}, instances "
            f"{diff.tolist()}: margin {np.asarray(cert.margin)[diff]}, status "
            f"{np.asarray(cert.status)[diff]}, HiGHS {hm[diff]}"
        )

        # Inside jit: same data, nothing raises, same verdicts; a batch of one likewise.
        jitted = _jit_solve(p)
        _check_finite(jitted, dtype, (FUZZ_BATCH,))
        np.testing.assert_array_equal(np.asarray(jitted.stable), np.asarray(plain.stable))
        # A batch of one: converged answers agree within the solver's tolerance (unconverged
        # ones are lower bounds whose value depends on round-off, checked against HiGHS above).
        for b in (0, FUZZ_BATCH - 1):
            one = solve_margin(_map(p, lambda a: a[b : b + 1]))
            _check_finite(one, dtype, (1,))
            m1 = float(np.asarray(one.margin)[0])
            if ok[b]:
                assert m1 <= hm[b] + ABOVE_TOL[dtype] * (1 + abs(hm[b]))
            if int(one.status[0]) == int(plain.status[b]) == Status.CONVERGED:
                assert abs(m1 - m[b]) <= CONVERGED_TOL[dtype] * (1 + abs(m[b])), (m1, m[b])


def _fuzz_jit_poison(seed, dtype):
    """Under jit, poisoned instances (NaN, inf, lo > hi) are flagged, the others unharmed."""
    dtype = np.dtype(dtype).type
    rng = np.random.default_rng(seed)
    with _x64(dtype):
        p = fuzz_problems(seed, KINDS, dtype)
        clean = _jit_solve(p)
        arrs = {n: np.array(getattr(p, n)) for n in FIELDS}
        bad = rng.random(FUZZ_BATCH) < 0.3
        bad[0] = True
        for b in np.flatnonzero(bad):
            how = rng.integers(3)
            name = FIELDS[rng.integers(len(FIELDS))]
            a = arrs[name]
            idx = (b,) + tuple(rng.integers(s) for s in a.shape[1:])
            if how == 0:
                a[idx] = np.nan
            elif how == 1:
                a[idx] = np.inf * rng.choice([-1, 1])
            else:  # lo > hi in a random limit pair
                lo, hi = [("torque_lo", "torque_hi"), ("wrench_lo", "wrench_hi")][rng.integers(2)]
                j = rng.integers(arrs[lo].shape[1])
                arrs[lo][b, j] = arrs[hi][b, j] + 1.0
        poisoned = GraspProblem(**arrs)
        sol = _jit_solve(poisoned)
        _check_finite(sol, dtype, (FUZZ_BATCH,))
        stt = np.asarray(sol.status)
        assert np.all(stt[bad] == Status.INVALID_INPUT), stt[bad]
        # Every instance is solved on its own: without the compaction, the poisoned
        # neighbours change nothing, bit for bit.
        off_clean, off_sol = _jit_solve_uncompacted(p), _jit_solve_uncompacted(poisoned)
        np.testing.assert_array_equal(
            np.asarray(off_sol.margin)[~bad], np.asarray(off_clean.margin)[~bad]
        )
        np.testing.assert_array_equal(
            np.asarray(off_sol.status)[~bad], np.asarray(off_clean.status)[~bad]
        )
        # With it (the default), the neighbours decide which problems are still running when
        # the slow ones are gathered, so a slow problem can sit in another lane of the smaller
        # batch, with other float32 round-off (see _same_answers); on these fuzzed scales
        # (data up to 1e6) that moves a margin by ulps of its normalized slacks.
        m_on, m_ref = (
            np.asarray(sol.margin, np.float64)[~bad],
            np.asarray(clean.margin, np.float64)[~bad],
        )
        conv = (stt[~bad] == Status.CONVERGED) & (
            np.asarray(clean.status)[~bad] == Status.CONVERGED
        )
        np.testing.assert_array_less(
            np.abs(m_on - m_ref)[conv], CHUNK_TOL * (1 + np.abs(m_ref[conv]))
        )


KIND_SETS = st.sets(st.sampled_from(KINDS), min_size=1)


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@FAST
@given(seed=st.integers(0, 2**31 - 1), kinds=KIND_SETS)
def test_fuzz_solve_margin(dtype, seed, kinds):
    _fuzz_solver(seed, kinds, dtype)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@SLOW
@given(seed=st.integers(0, 2**31 - 1), kinds=KIND_SETS)
def test_fuzz_solve_margin_long(dtype, seed, kinds):
    _fuzz_solver(seed, kinds, dtype)


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@settings(FAST, max_examples=2)
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_poisoned_under_jit(dtype, seed):
    _fuzz_jit_poison(seed, dtype)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@settings(SLOW, max_examples=40)
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_poisoned_under_jit_long(dtype, seed):
    _fuzz_jit_poison(seed, dtype)


# ---------------------------------------------------------------------------------------------
# Contact margin (only if the contact solver exists).


def _contact_problems(seed, dtype, batch=FUZZ_BATCH, c=4):
    """Boxes on a table: (nearly) parallel normals, some zero friction, wrenches 1e-6..1e6 N."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.2, 0.2, (batch, c, 3))
    pts[..., 2] = 0.0
    tilt = np.where(
        rng.random((batch, 1, 1)) < 0.5, 0.0, 10.0 ** rng.uniform(-9, -1, (batch, 1, 1))
    )
    nrm = np.array([0, 0, 1.0]) + tilt * rng.normal(size=(batch, c, 3))
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    mu = rng.uniform(0.05, 1.0, (batch, c))
    mu[rng.random((batch, c)) < 0.3] = 0.0
    mu[rng.random(batch) < 0.2] = 0.0  # frictionless everywhere
    f = rng.normal(size=(batch, 3)) * rng.uniform(0, 1, (batch, 1))
    f[:, 2] -= rng.uniform(0, 2, batch)
    q = rng.uniform(-0.2, 0.2, (batch, 3))
    w = np.concatenate([f, np.cross(q, f)], -1)
    w *= (10.0 ** rng.uniform(-6, 6, batch) / np.maximum(np.linalg.norm(f, axis=-1), 1e-300))[
        :, None
    ]
    kw = dict(
        points=pts,
        normals=nrm,
        friction=mu,
        external_wrench=w,
        reference_point=rng.uniform(-0.1, 0.1, (batch, 3)),
    )
    return {k: np.asarray(v, dtype) for k, v in kw.items()}


def _fuzz_contact(seed, dtype, cone):
    from jaxstab.solvers.reference.clarabel import reference_margin

    dtype = np.dtype(dtype).type
    with _x64(dtype):
        kw = _contact_problems(seed, dtype)
        prob = jaxstab.ContactProblem(**kw)
        sol = jaxstab.solve_contact_margin(prob, cone=cone)
        m = np.asarray(sol.margin)
        assert np.all(np.isfinite(m)) and np.all((m >= -1) & (m <= 1)), m
        assert np.all(np.isfinite(np.asarray(sol.forces)))
        jitted = jax.jit(lambda p: jaxstab.solve_contact_margin(p, cone=cone))(prob)
        assert np.all(np.isfinite(np.asarray(jitted.margin)))
        cert = jaxstab.solve_contact_margin(prob, cone=cone, certify=True)
        # The reference solvers (Clarabel, HiGHS) use absolute tolerances: on loads of 1e5 N
        # they miss the optimum by up to 3e-2 in margin (the contact solver, which normalizes,
        # does not). The contact margin is unit-invariant (module docstring of _contact), so
        # the reference solves the same problem with forces rescaled to |f_ext| = 1.
        k64 = {k: np.asarray(v, np.float64) for k, v in kw.items()}
        fn = np.linalg.norm(k64["external_wrench"][:, :3], axis=-1)
        k64["external_wrench"] = k64["external_wrench"] / np.where(fn > 0, fn, 1.0)[:, None]
        ref = reference_margin(jaxstab.ContactProblem(**k64), cone=cone)
        rm = np.asarray(ref.margin)
        # Margins are attained values: never above the reference beyond round-off.
        ok = np.isfinite(rm)
        assert np.all(m[ok] <= rm[ok] + CONTACT_ROUNDOFF[dtype]), (
            f"contact margin above reference: seed {seed} {cone}: "
            f"{np.flatnonzero(ok & (m > rm + CONTACT_ROUNDOFF[dtype]))}"
        )
        diff = np.flatnonzero(np.asarray(cert.stable) != (rm >= 0))
        assert diff.size == 0, (
            f"certified contact verdicts differ from the reference: seed {seed}, {cone}, "
            f"instances {diff.tolist()}: margin {np.asarray(cert.margin)[diff]}, status "
            f"{np.asarray(cert.status)[diff]}, reference {rm[diff]}"
        )


@pytest.mark.parametrize("cone", ["exact", "pyramid"])
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@settings(FAST, max_examples=2)
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_contact_margin(dtype, cone, seed):
    _fuzz_contact(seed, dtype, cone)


@pytest.mark.slow
@pytest.mark.parametrize("cone", ["exact", "pyramid"])
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@settings(SLOW, max_examples=40)
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_contact_margin_long(dtype, cone, seed):
    _fuzz_contact(seed, dtype, cone)


# ---------------------------------------------------------------------------------------------
# Units.


def _rescale(p: GraspProblem, force: float, length: float) -> GraspProblem:
    """The same physical problem with forces in units of ``1/force`` N, lengths ``1/length`` m.

    A value in the new units is the old one times the unit's factor: a force times ``force``,
    a torque (N·m) times ``force * length``. Every joint here is revolute, so every joint torque
    is a torque. Writing ``D_k = diag(force I_3, force length I_3)`` per grip, ``D`` for the
    object wrench and ``T = force length`` for joint torques: ``G' = D G D_k^{-1}``,
    ``J^T' = T J^T D_k^{-1}`` (a Jacobian's linear rows are lengths), limits and offsets scale by
    their units, ``w_ext' = D w_ext``. Every limit row and its limits scale by the same positive
    factor, so every normalized slack, and the margin, is unchanged.
    """
    m = p.grasp_matrix.shape[-1]
    d6 = np.array([force] * 3 + [force * length] * 3)
    dm = np.tile(d6, m // 6)
    T = force * length
    return GraspProblem(
        grasp_matrix=d6[:, None] * p.grasp_matrix / dm,
        jacobian_t=T * p.jacobian_t / dm,
        torque_lo=T * p.torque_lo,
        torque_hi=T * p.torque_hi,
        wrench_lo=dm * p.wrench_lo,
        wrench_hi=dm * p.wrench_hi,
        external_wrench=d6 * p.external_wrench,
        torque_offset=T * p.torque_offset,
    )


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@pytest.mark.parametrize(
    "force,length",
    [(1e-3, 1.0), (1.0, 1e3), (1e-3, 1e3), (1e3, 1e-2)],
    ids=["kN", "mm", "kN_mm", "mN_cm"],
)
def test_units_leave_margins_unchanged(dtype, force, length):
    with _x64(dtype):
        p64 = _np(random_grasp_problems(3, 256, 2, (7, 7), symmetric_limits=False))
        base = solve_margin(_np(p64, dtype))
        scaled = solve_margin(_np(_rescale(p64, force, length), dtype))
        m0, m1 = np.asarray(base.margin, np.float64), np.asarray(scaled.margin, np.float64)
        conv = (np.asarray(base.status) == Status.CONVERGED) & (
            np.asarray(scaled.status) == Status.CONVERGED
        )
        np.testing.assert_array_less(
            np.abs(m1 - m0)[conv], UNIT_TOL[dtype] * (1 + np.abs(m0))[conv]
        )
        # Verdicts agree wherever the margin is not within the tolerance of 0.
        clear = np.abs(m0) > UNIT_TOL[dtype]
        np.testing.assert_array_equal(
            np.asarray(scaled.stable)[clear], np.asarray(base.stable)[clear]
        )
        # The returned wrenches balance the rescaled wrench (the optimum may be non-unique,
        # so they need not be the original ones in the new units).
        q64 = _rescale(p64, force, length)
        w1 = np.asarray(scaled.wrenches, np.float64)
        res = np.einsum("bij,bj->bi", q64.grasp_matrix, w1) + q64.external_wrench
        scale = np.abs(q64.external_wrench).max(-1) + np.einsum(
            "bij,bj->bi", np.abs(q64.grasp_matrix), np.abs(w1)
        ).max(-1)
        assert np.all(np.abs(res).max(-1) <= (1e-12 if dtype == np.float64 else 2e-5) * scale)


@pytest.mark.parametrize(
    "force,length", [(1e-3, 1.0), (1.0, 1e3), (1e3, 1e-2)], ids=["kN", "mm", "mN_cm"]
)
def test_units_every_margin_unchanged_float32(force, length):
    """Float32 margins are unchanged by a change of units: the solver works in units of the
    limits' half-widths (module docstring of ``_solver``), so the iterations see the same
    numbers up to the rounding of the rescaled data. That rounding can still decide whether a
    badly conditioned problem certifies: seen once in 768 (N vs kN, problem 206: CONVERGED at
    -0.968815 = HiGHS, and in kN a MAX_ITERATIONS lower bound -0.969308, the float32 drift of
    z from the carried slacks). So: every margin within UNIT_TOL, except at most 1% where one
    of the two runs has no certificate and its margin is a lower bound of the other's."""
    p64 = _np(random_grasp_problems(3, 256, 2, (7, 7), symmetric_limits=False))
    s0 = solve_margin(_np(p64, np.float32))
    m0 = np.asarray(s0.margin, np.float64)
    s1 = solve_margin(_np(_rescale(p64, force, length), np.float32))
    m1 = np.asarray(s1.margin, np.float64)
    far = np.abs(m1 - m0) >= UNIT_TOL[np.float32] * (1 + np.abs(m0))
    c0, c1 = (np.asarray(s.status) == Status.CONVERGED for s in (s0, s1))
    assert far.mean() <= 0.01, far.mean()
    assert not np.any(far & c0 & c1), np.flatnonzero(far & c0 & c1)
    slack = UNIT_TOL[np.float32] * (1 + np.abs(m0))
    assert np.all(np.where(c0 & ~c1, m1 <= m0 + slack, True)[far])
    assert np.all(np.where(c1 & ~c0, m0 <= m1 + slack, True)[far])


def test_units_power_of_two_scaling_is_bit_identical():
    """Scaling every force by 2^-10 (exact in binary) gives bit-identical margins."""
    p = _np(random_grasp_problems(4, 128, 2, (7, 7)), np.float32)
    s = np.float32(2.0**-10)
    q = GraspProblem(
        p.grasp_matrix,
        p.jacobian_t,
        s * p.torque_lo,
        s * p.torque_hi,
        s * p.wrench_lo,
        s * p.wrench_hi,
        s * p.external_wrench,
        s * p.torque_offset,
    )
    a, b = solve_margin(p), solve_margin(q)
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    np.testing.assert_array_equal(np.asarray(a.margin), np.asarray(b.margin))


# ---------------------------------------------------------------------------------------------
# Screens: tiny candidate sets, rigid motions, determinism.

POOL = 64


@pytest.fixture(scope="module")
def board():
    scene = scenes.dual_arm_board()
    cands = scene.sample_candidates(POOL, jax.random.PRNGKey(7), fill=True)
    assert cands.n == POOL
    return scene, cands


def _highs_screen_verdicts(scene, cands, op):
    """HiGHS verdicts on exactly the LPs the screen solves (same padded chunk, same jit)."""
    n = cands.n
    pad = max(64, n)
    take = np.concatenate([np.arange(n), np.full(pad - n, n - 1)])
    arrays = scene.candidate_arrays(cands[take])
    wext = scene.external_wrenches(op)
    if isinstance(op, ConicOperation):
        if op.half_angle == 0.0:
            wext = wext[:1]
        wext = np.concatenate([wext, scene.weight_wrench()[None]])
    prob = scene.problems_from_arrays(arrays, wext)
    hm, _ = _highs_verdicts(_map(prob, lambda a: np.asarray(a)[:n]))
    return hm.min(axis=1)


def _fuzz_screen(board, data):
    scene, pool = board
    idx = np.array(data.draw(st.lists(st.integers(0, POOL - 1), min_size=1, max_size=8)))
    cands = pool[idx]  # repeats allowed: duplicated candidates
    t = scenes.BOARD_SIZE[2] / 2
    point = [data.draw(st.floats(-0.15, 0.15)), data.draw(st.floats(-0.3, 0.3)), t]
    mag = 10.0 ** data.draw(st.floats(-6, 6))
    if data.draw(st.booleans()):
        d = np.array([data.draw(st.floats(-1, 1)) for _ in range(3)]) + [0, 0, -1.5]
        op = ForcefulOperation(point=point, force=mag * d / np.linalg.norm(d))
    else:
        half = data.draw(st.sampled_from([0.0, 1e-6, 0.2, 1.0]))
        op = ConicOperation(
            point=point, axis=[0, 0, -1], magnitude=mag, half_angle=half, n_primitives=4
        )
    res = screen(scene, cands, op, certify=True, progress=False)
    assert np.all(np.isfinite(res.margin)), res.margin
    assert np.all(np.isfinite(res.per_primitive))
    assert np.all(res.margin <= 1)
    ref = _highs_screen_verdicts(scene, cands, op)
    diff = np.flatnonzero(res.stable != (ref >= 0))
    assert diff.size == 0, (
        f"screen verdicts differ from HiGHS: {op}, candidates {idx[diff]}: "
        f"margin {res.margin[diff]}, status {res.status[diff]}, HiGHS {ref[diff]}"
    )


@settings(FAST, max_examples=3)
@given(data=st.data())
def test_fuzz_screen_tiny_sets(board, data):
    _fuzz_screen(board, data)


@pytest.mark.slow
@settings(SLOW, max_examples=60)
@given(data=st.data())
def test_fuzz_screen_tiny_sets_long(board, data):
    _fuzz_screen(board, data)


def _rotz(th):
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _moved(scene: Scene, cands: Candidates, R, p, *, rotate_gravity=False):
    """The scene and candidates after the rigid motion ``x -> R x + p`` of the whole world."""
    arms = tuple(a.with_base(p, R) for a in scene.arms)
    if rotate_gravity:  # Robot has no public setter: with_base keeps gravity world-fixed
        arms = tuple(a._replace(_gravity=R @ a._gravity) for a in arms)
    o = scene.obj
    obj = dataclasses.replace(o, pos=R @ o.pos + p, rot=R @ o.rot)
    moved = Scene(
        arms,
        obj,
        scene.grips,
        scene.arm_faces,
        gravity=scene.gravity,
        gravity_vector=R @ scene.gravity_vector,
        ik_options=scene.ik_options,
        operation=scene.default_operation(),
    )
    gp = np.asarray(cands.grip_pos, np.float64) @ R.T + p
    gr = np.einsum("ij,nkjl->nkil", R, np.asarray(cands.grip_rot, np.float64))
    dt = np.asarray(cands.grip_pos).dtype
    return moved, Candidates(q=cands.q, grip_pos=jnp.asarray(gp, dt), grip_rot=jnp.asarray(gr, dt))


@pytest.mark.parametrize(
    "motion", ["translate_rotz_gravity", "rotate_no_gravity", "rotate_gravity_rotated"]
)
def test_rigid_motion_leaves_screen_unchanged(board, motion):
    scene, cands = board
    rng = np.random.default_rng(11)
    p = np.array([1.7, -2.3, 0.6])
    if motion == "translate_rotz_gravity":
        R = _rotz(0.9)  # about gravity: the physics is unchanged
    else:
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.sign(np.linalg.det(R))
    if motion == "rotate_no_gravity":
        scene = scene.replace(gravity=False)
    moved, mc = _moved(scene, cands, R, p, rotate_gravity=motion == "rotate_gravity_rotated")
    a = screen(scene, cands, certify=True, progress=False)
    b = screen(moved, mc, certify=True, progress=False)
    np.testing.assert_array_less(np.abs(b.margin - a.margin), MOTION_TOL * (1 + np.abs(a.margin)))
    clear = np.abs(a.margin) > MOTION_TOL
    np.testing.assert_array_equal(b.stable[clear], a.stable[clear])


# ----------------------------------------------------------------------------- determinism

_SCRIPT = textwrap.dedent("""
    import json, os, sys
    import numpy as np
    import jax
    events, compiles = [], []
    jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: compiles.append(name)
        if name == "/jax/core/compile/backend_compile_duration" else None)
    from jaxstab import Candidates, SolverOptions, scenes, screen, solve_margin
    from jaxstab.testing import random_grasp_problems
    out = {"devices": jax.local_device_count()}
    p = random_grasp_problems(5, 1000, 2, (7, 7), dtype=np.float32)
    for cs in (64, 1000):
        sol = solve_margin(p, options=SolverOptions(chunk_size=cs))
        out[f"solve_{cs}"] = [np.asarray(sol.margin).tobytes().hex(),
                              np.asarray(sol.status).tolist(),
                              np.asarray(sol.wrenches).tobytes().hex()]
    from jaxstab import ContactProblem, solve_contact_margin
    rng = np.random.default_rng(9)
    pts = rng.uniform(-0.2, 0.2, (200, 4, 3))
    pts[..., 2] = 0.0
    nrm = np.tile([0.0, 0.0, 1.0], (200, 4, 1))
    f = rng.normal(size=(200, 3))
    f[:, 2] -= 1.5
    w = np.concatenate([f, np.cross(rng.uniform(-0.1, 0.1, (200, 3)), f)], -1)
    cp = ContactProblem(points=pts.astype(np.float32), normals=nrm.astype(np.float32),
                        friction=rng.uniform(0.1, 1.0, (200, 4)).astype(np.float32),
                        external_wrench=w.astype(np.float32))
    for cone in ("exact", "pyramid"):
        sol = solve_contact_margin(cp, cone=cone, options=SolverOptions(chunk_size=64))
        out[f"contact_{cone}"] = [np.asarray(sol.margin).tobytes().hex(),
                                  np.asarray(sol.status).tolist()]
    z = np.load(sys.argv[1])
    k = int(z["k"])
    c = Candidates(q=tuple(z[f"q{i}"] for i in range(k)), grip_pos=z["gp"], grip_rot=z["gr"])
    scene = scenes.dual_arm_board()
    for cs in (16, 64):
        r = screen(scene, c, progress=False, chunk_size=cs)
        out[f"screen_{cs}"] = [r.margin.tobytes().hex(), r.stable.tolist(), r.status.tolist()]
    out["cache"] = dict(dir=jax.config.jax_compilation_cache_dir,
                        enabled=bool(jax.config.jax_enable_compilation_cache),
                        hits=events.count("/jax/compilation_cache/cache_hits"),
                        used=events.count("/jax/compilation_cache/tasks_using_cache"),
                        compiles=len(compiles), no_cache=os.environ.get("JAXSTAB_NO_CACHE"))
    print("RESULT" + json.dumps(out))
""")


def _run_script(npz, devices):
    """The script in a fresh process that compiles everything itself: jaxstab's cache switch
    off, JAX's persistent compilation cache unset and disabled (a cache inherited from the
    environment would hand it the executables compiled by an earlier run)."""
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    env["JAXSTAB_NO_CACHE"] = "1"
    # the XLA flags this process compiles with (tests/conftest.py), its own device count
    flags = [
        f
        for f in os.environ.get("XLA_FLAGS", "").split()
        if not f.startswith("--xla_force_host_platform_device_count")
    ]
    if devices > 1:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAX_PLATFORMS"] = "cpu"
    return subprocess.Popen(
        [sys.executable, "-c", _SCRIPT, str(npz)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _result(proc):
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    line = [ln for ln in out.splitlines() if ln.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT") :])


def _margins(key, hexs):
    """solve_margin and contact margins are float32 here; screen margins are float64 (numpy)."""
    return np.frombuffer(
        bytes.fromhex(hexs), np.float64 if key.startswith("screen") else np.float32
    )


def _same_answers(m_a, st_a, stable_a, m_b, st_b, stable_b):
    """Same verdicts; where both runs converged (or were certified), margins within CHUNK_TOL.

    Different chunk shapes compile to differently vectorized code, whose float32 round-off
    can steer an ill-conditioned problem's late iterations elsewhere: one run then stops with
    MAX_ITERATIONS and a lower bound while the other converges (seen: 4 of 1000 problems,
    bounds within 7e-4 of the optimum, all far from 0)."""
    m_a, m_b = np.asarray(m_a, np.float64), np.asarray(m_b, np.float64)
    np.testing.assert_array_equal(np.asarray(stable_a), np.asarray(stable_b))
    both = np.isin(np.asarray(st_a), (0, 6)) & np.isin(np.asarray(st_b), (0, 6))
    assert both.mean() > 0.5, both.mean()  # not vacuous (float32 contacts: ~80% converge)
    np.testing.assert_array_less(np.abs(m_a - m_b)[both], CHUNK_TOL * (1 + np.abs(m_b[both])))


def test_determinism_runs_chunks_processes_devices(board, tmp_path):
    """Bit-identical from run to run and in a fresh process; same verdicts whatever the chunk
    size or the number of devices (see ``_same_answers``)."""
    scene, cands = board
    npz = tmp_path / "cands.npz"
    np.savez(
        npz,
        k=len(cands.q),
        gp=np.asarray(cands.grip_pos),
        gr=np.asarray(cands.grip_rot),
        **{f"q{i}": np.asarray(q) for i, q in enumerate(cands.q)},
    )
    procs = {1: _run_script(npz, 1), 2: _run_script(npz, 2)}

    # In this process: two identical calls, bit for bit.
    p = random_grasp_problems(5, 1000, 2, (7, 7), dtype=np.float32)
    here = {}
    for cs in (64, 1000):
        opts = SolverOptions(chunk_size=cs)
        s1, s2 = solve_margin(p, options=opts), solve_margin(p, options=opts)
        for f in ("margin", "status", "wrenches", "torques", "iterations"):
            np.testing.assert_array_equal(np.asarray(getattr(s1, f)), np.asarray(getattr(s2, f)))
        here[cs] = s1
    r1 = screen(scene, cands, progress=False, chunk_size=16)
    r2 = screen(scene, cands, progress=False, chunk_size=16)
    np.testing.assert_array_equal(r1.margin, r2.margin)
    np.testing.assert_array_equal(r1.per_primitive, r2.per_primitive)

    # Chunk sizes: same verdicts, converged margins within CHUNK_TOL.
    ref = here[1000]
    for cs in (64,):
        _same_answers(
            here[cs].margin, here[cs].status, here[cs].stable, ref.margin, ref.status, ref.stable
        )
    r64 = screen(scene, cands, progress=False, chunk_size=64)
    _same_answers(r64.margin, r64.status, r64.stable, r1.margin, r1.status, r1.stable)

    one, two = _result(procs[1]), _result(procs[2])
    assert one["devices"] == 1 and two["devices"] == 2
    # both processes compiled every program themselves: no persistent cache was set, enabled,
    # used or hit, and the backend compiled
    for res in (one, two):
        cache = res.pop("cache")
        assert not cache["dir"] and not cache["enabled"], cache
        assert cache["used"] == 0 and cache["hits"] == 0, cache
        assert cache["no_cache"] == "1" and cache["compiles"] >= 5, cache
    # A fresh process: bit-identical to this one.
    for cs in (64, 1000):
        assert one[f"solve_{cs}"][0] == np.asarray(here[cs].margin).tobytes().hex()
        assert one[f"solve_{cs}"][1] == np.asarray(here[cs].status).tolist()
        assert one[f"solve_{cs}"][2] == np.asarray(here[cs].wrenches).tobytes().hex()
    assert one["screen_16"][0] == r1.margin.tobytes().hex()
    assert one["screen_64"][0] == r64.margin.tobytes().hex()
    # Two devices: the same verdicts, converged margins within CHUNK_TOL.
    for key in one:
        if key == "devices":
            continue
        m1, m2 = _margins(key, one[key][0]), _margins(key, two[key][0])
        if key.startswith("screen"):
            _same_answers(m2, two[key][2], two[key][1], m1, one[key][2], one[key][1])
        else:
            _same_answers(m2, two[key][1], m2 >= 0, m1, one[key][1], m1 >= 0)


def test_zz_print_stats():
    """Prints the maxima measured by the fuzz tests of this run (``pytest -s`` to see them)."""
    for k, v in sorted(_STATS.items(), key=str):
        print(k, max(v))
