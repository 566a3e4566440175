"""Tests of :func:`jaxstab.solve_margin`, held to the exact HiGHS reference (float64 simplex).

Every batch of random instances has the same shape (``BATCH`` problems of one of ``CONFIGS``)
so the solver compiles once per (configuration, dtype) and the hypothesis examples only run it.
HiGHS solves the very data the solver sees (float32 instances are cast to float64 for it).

Tolerances, each measured on this suite's instances (numbers in brackets) and set with room:

  F64_TOL: float64 |margin - HiGHS| <= F64_TOL (1 + |HiGHS|). The solver stops when its duality
    gap is below 1e-10 (1 + |margin|) [typical error 1e-11], but the reference is only as exact
    as HiGHS's optimality tolerance (1e-7, presolve off, primal simplex): on one k=3 instance
    HiGHS stopped 2.6e-8 below the optimum that both the solver and scipy's HiGHS found.
  F32_MEDIAN_TOL: float32 median |margin - HiGHS| per batch <= 1e-4, the goal of issue 3
    [median seen 2e-7 .. 5e-7].
  F32_BAND: float32 verdicts (margin >= 0) must equal HiGHS's wherever |HiGHS| > F32_BAND; sign
    errors are allowed only inside the band. [No disagreement outside 1e-3 in 6000 instances;
    but see test_float32_converged_is_accurate: single errors reach 2e-2.]
  F32_ABOVE_TOL: the returned margin is the smallest normalized slack of the returned wrenches,
    so it is never above the exact margin except by round-off: margin <= HiGHS + 1e-5 (1 + |m|)
    in float32 [max seen 1e-6], and F64_TOL in float64.
  F32_CONVERGED_TOL: what status CONVERGED promises in float32: the docstring says "within the
    tolerance" (2e-6 relative); float32 round-off alone costs about 1e-6 (one-grip instances,
    where no optimization happens, show 1e-6 at most), so 1e-4 (1 + |m|) is generous.
  EQ_TOL: relative balance residual |G w + w_ext|_inf / max_i(|w_ext_i| + sum_j |G_ij w_j|),
    checked in numpy float64: 1e-12 in float64 [seen 1e-15], 2e-5 in float32 [seen 1e-6].
  SLACK_TOL: |min(1, min normalized slack of w) - margin|: the returned wrenches attain the
    returned margin: 1e-9 in float64 [seen 1e-13], 1e-4 in float32 [seen 2e-6; slacks of torques
    of hundreds of N·m normalized by limits of ~10 N·m lose digits].
  GRAD_TOL: directional derivative of the margin (perturbation relative to each entry's size)
    vs a central difference of HiGHS's exact margin, step FD_STEP = 1e-6 in float64:
    |jvp - fd| <= 1e-5 (1 + |fd|) [seen 1e-8]; the central difference of a piecewise-linear
    value function is exact where it is locally linear, up to HiGHS round-off / step (~1e-7).
  FWD_REV_TOL: forward (jvp) and reverse (grad) mode compute the same envelope formula:
    1e-10 relative.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import jaxstab
from jaxstab import GraspProblem, SolverOptions, Status, solve_margin
from jaxstab.solvers.reference.highs import INFEASIBLE as H_INFEASIBLE
from jaxstab.solvers.reference.highs import OPTIMAL as H_OPTIMAL
from jaxstab.solvers.reference.highs import highs_margin
from jaxstab.solvers.certify import certify_indices
from jaxstab.testing import random_grasp_problems

from _refs import _scipy_margin, _scipy_margins

F64_TOL = 1e-7
F32_MEDIAN_TOL = 1e-4
F32_BAND = 1e-3
F32_ABOVE_TOL = 1e-5
F32_CONVERGED_TOL = 1e-4
EQ_TOL = {np.float64: 1e-12, np.float32: 2e-5}
SLACK_TOL = {np.float64: 1e-9, np.float32: 1e-4}
FD_STEP = 1e-6
GRAD_TOL = 1e-5
FWD_REV_TOL = 1e-10
NEAR_BOUNDARY = 1e-4  # |HiGHS margin| of the instances built to sit on the boundary

BATCH = 64  # one batch shape for every random test: compiled once per config
EXAMPLES = 9  # per (config, dtype), plus 2 explicit: 11 x 3 x 64 = 2112 per dtype
CONFIGS = [(1, (6,)), (2, (7, 7)), (3, (6, 7, 6))]  # 6- and 7-joint arms, 1 to 3 grips
DTYPES = [np.float32, np.float64]
FIELDS = [f.name for f in dataclasses.fields(GraspProblem)]

HYPOTHESIS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


# ---------------------------------------------------------------------------------------------
# Helpers (numpy, float64 unless said otherwise).


def _x64(dtype):
    """float64 tests run with x64 on, float32 tests with it off; nothing leaks out."""
    return jax.enable_x64(np.dtype(dtype) == np.float64)


def _map(p: GraspProblem, fn) -> GraspProblem:
    return GraspProblem(**{n: None if getattr(p, n) is None else fn(getattr(p, n)) for n in FIELDS})


def _np(p: GraspProblem, dtype=np.float64) -> GraspProblem:
    return _map(p, lambda a: np.asarray(a, dtype))


def _take(p: GraspProblem, idx) -> GraspProblem:
    return _map(p, lambda a: np.asarray(a)[idx])


def _concat(ps) -> GraspProblem:
    if any(p.torque_offset is None for p in ps) and not all(p.torque_offset is None for p in ps):
        ps = [
            p
            if p.torque_offset is not None
            else dataclasses.replace(p, torque_offset=np.zeros_like(p.torque_lo))
            for p in ps
        ]
    return GraspProblem(
        **{
            n: None if getattr(ps[0], n) is None else np.concatenate([getattr(p, n) for p in ps])
            for n in FIELDS
        }
    )


def _draw(seed, k, dofs, *, offset=True, dtype=np.float64, load=1.0, symmetric=None, batch=BATCH):
    """``batch`` instances: half with symmetric limits, half asymmetric (or all ``symmetric``)."""
    rng = np.random.default_rng(seed)
    if symmetric is None:
        parts = [
            random_grasp_problems(
                rng, batch // 2, k, dofs, symmetric_limits=True, torque_offset=offset
            ),
            random_grasp_problems(
                rng, batch - batch // 2, k, dofs, symmetric_limits=False, torque_offset=offset
            ),
        ]
        p = _concat(parts)
    else:
        p = random_grasp_problems(
            rng, batch, k, dofs, symmetric_limits=symmetric, torque_offset=offset
        )
    p = dataclasses.replace(p, external_wrench=p.external_wrench * load)
    return _np(p, dtype)


def _rows(p: GraspProblem, w):
    """``(v, lo, hi)`` of every limit row at wrenches ``w``: torques first, then wrenches."""
    P = _np(p)
    w = np.asarray(w, np.float64)
    off = 0.0 if P.torque_offset is None else P.torque_offset
    tau = np.einsum("...nm,...m->...n", P.jacobian_t, w) + off
    batch = tau.shape[:-1]
    bc = lambda a, n: np.broadcast_to(a, batch + (n,))
    n, m = tau.shape[-1], w.shape[-1]
    lo = np.concatenate([bc(P.torque_lo, n), bc(P.wrench_lo, m)], -1)
    hi = np.concatenate([bc(P.torque_hi, n), bc(P.wrench_hi, m)], -1)
    return np.concatenate([tau, w], -1), lo, hi, tau


def _slack_margin(p: GraspProblem, w):
    """``min(1, min_i g_i(w))``: the margin that the load distribution ``w`` attains."""
    v, lo, hi, _ = _rows(p, w)
    r = (hi - lo) / 2
    return np.minimum(1.0, np.minimum((hi - v) / r, (v - lo) / r).min(-1))


def _balance_residual(p: GraspProblem, w):
    P = _np(p)
    w = np.asarray(w, np.float64)
    Gw = np.einsum("...im,...m->...i", P.grasp_matrix, w)
    scale = np.abs(P.external_wrench) + np.einsum(
        "...im,...m->...i", np.abs(P.grasp_matrix), np.abs(w)
    )
    return np.max(np.abs(Gw + P.external_wrench), -1) / np.max(scale, -1)


def _check_solution(p: GraspProblem, sol, dtype):
    """The returned wrenches balance the object, respect every limit at the returned margin
    (they attain it), and the returned torques are theirs."""
    w = np.asarray(sol.wrenches, np.float64)
    margin = np.asarray(sol.margin, np.float64)
    assert np.all(np.isfinite(w))
    res = _balance_residual(p, w)
    assert res.max() <= EQ_TOL[dtype], f"balance residual {res.max():.2e}"
    attained = _slack_margin(p, w)
    err = np.abs(attained - margin)
    assert err.max() <= SLACK_TOL[dtype], (
        f"wrenches attain {attained[np.argmax(err)]} but margin is {margin[np.argmax(err)]}"
    )
    _, _, _, tau = _rows(p, w)
    tq = np.asarray(sol.torques, np.float64)
    scale = 1.0 + np.abs(tau).max(-1, keepdims=True)
    assert np.all(np.abs(tq - tau) <= 10 * SLACK_TOL[dtype] * scale)


def _verdict_mismatch(margin, ref, band):
    margin = np.asarray(margin, np.float64)
    return ((margin >= 0) != (ref >= 0)) & (np.abs(ref) > band)


def _scale_to_boundary(p: GraspProblem, targets, steps=30):
    """Scales each external wrench by ``t`` so that HiGHS's margin equals ``targets`` (bisection;
    the margin is concave in ``t``, so ``m(t) - target`` has one sign change on ``[0, t_hi]``).
    Returns the scaled problem and a mask of the instances where the bisection bracketed."""
    w0 = np.asarray(p.external_wrench, np.float64)
    f = lambda t: (
        highs_margin(dataclasses.replace(p, external_wrench=w0 * t[:, None]), duals=False).margin
    )
    n = w0.shape[0]
    lo, hi = np.zeros(n), np.full(n, 4.0)
    ok = (f(lo) > targets) & (f(hi) < targets)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        above = f(mid) > targets
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    return dataclasses.replace(p, external_wrench=w0 * (0.5 * (lo + hi))[:, None]), ok


def _margin_sum(q):
    return solve_margin(q).margin.sum()


def _margin(q):
    return solve_margin(q).margin


# Module-level transformed functions, so that tests sharing a shape share the compilation.
_GRAD_SUM = jax.jit(jax.grad(_margin_sum))
_JVP = jax.jit(lambda q, d: jax.jvp(_margin, (q,), (d,)))
_VMAP_GRAD = jax.jit(jax.vmap(jax.value_and_grad(_margin)))


def _config_id(c):
    return f"k{c[0]}-" + "x".join(map(str, c[1]))


# ---------------------------------------------------------------------------------------------
# 1. Against HiGHS on random instances (hypothesis), float32 and float64.


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@pytest.mark.parametrize("k,dofs", CONFIGS, ids=[_config_id(c) for c in CONFIGS])
@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), offset=st.booleans(), load=st.floats(0.5, 1.5))
@example(seed=0, offset=False, load=1.0)
@example(seed=1, offset=True, load=1.0)
def test_matches_highs(k, dofs, dtype, seed, offset, load):
    p = _draw(seed, k, dofs, offset=offset, dtype=dtype, load=load)
    ref = highs_margin(p)
    assert np.all(ref.status == H_OPTIMAL)
    h = ref.margin
    with _x64(dtype):
        sol = solve_margin(p)
        cert = solve_margin(p, certify=True)
    margin = np.asarray(sol.margin, np.float64)
    assert sol.margin.dtype == dtype and sol.wrenches.dtype == dtype
    assert sol.margin.shape == (BATCH,) and sol.wrenches.shape == (BATCH, 6 * k)
    assert sol.torques.shape == (BATCH, sum(dofs))
    status = np.asarray(sol.status)
    assert np.all((status == Status.CONVERGED) | (status == Status.MAX_ITERATIONS)), status
    assert np.all(np.asarray(sol.stable) == (margin >= 0))
    assert np.all(np.asarray(sol.iterations) >= 0)
    err = np.abs(margin - h)
    if dtype == np.float64:
        assert np.all(err <= F64_TOL * (1 + np.abs(h))), (
            f"instance {np.argmax(err)}: got {margin[np.argmax(err)]!r}, HiGHS {h[np.argmax(err)]!r}"
        )
    else:
        assert np.median(err) <= F32_MEDIAN_TOL
        above = margin - h
        assert np.all(above <= F32_ABOVE_TOL * (1 + np.abs(h))), (
            f"instance {np.argmax(above)}: got {margin[np.argmax(above)]!r} above "
            f"HiGHS {h[np.argmax(above)]!r}"
        )
        bad = _verdict_mismatch(margin, h, F32_BAND)
        assert not bad.any(), (
            f"verdicts differ outside the band at {np.flatnonzero(bad)}: got "
            f"{margin[bad]}, HiGHS {h[bad]}"
        )
        # every CONVERGED answer, one by one, within what the status promises
        conv = status == Status.CONVERGED
        rel = np.where(conv, err / (1 + np.abs(h)), 0.0)
        i = int(np.argmax(rel))
        assert rel[i] <= F32_CONVERGED_TOL, f"instance {i}: got {margin[i]!r}, HiGHS {h[i]!r}"
    _check_solution(p, sol, dtype)
    # certify=True: identical verdicts on every instance.
    assert np.array_equal(np.asarray(cert.stable), h >= 0)
    st_c = np.asarray(cert.status)
    assert np.all(np.isin(st_c, [Status.CONVERGED, Status.MAX_ITERATIONS, Status.CERTIFIED]))
    # the re-solved answers against a second reference: scipy's HiGHS on its own model
    # (the certifier calls highs_margin, the reference h above; CERT_TOL in the block of
    # test_certify_re_solves_exactly_what_certify_indices_names)
    certified = np.flatnonzero(st_c == Status.CERTIFIED)
    np.testing.assert_allclose(
        np.asarray(cert.margin, np.float64)[certified],
        _scipy_margins(p, certified),
        rtol=0,
        atol=CERT_TOL[dtype],
    )


# In float32 the interior point's normal equations lose precision near the optimum, and a
# few percent of problems end without a rigorous certificate (documented: status
# MAX_ITERATIONS, margin a lower bound); more with three grips, whose null space is larger.
# Float64 certifies every one. Measured on these 256 instances per configuration: k=1 100%,
# k=2 99.6%, k=3 99.2% (99.8% of 8192 random dual-arm problems); before the solver worked in
# units of the limits' half-widths, ~95% and ~77% (k=3).
F32_MIN_CONVERGED = {1: 0.98, 2: 0.97, 3: 0.95}


@pytest.mark.parametrize(
    "k,dofs,dtype",
    [
        pytest.param(
            k, dofs, dt, id=f"{_config_id((k, dofs))}-{'f32' if dt == np.float32 else 'f64'}"
        )
        for k, dofs in CONFIGS
        for dt in DTYPES
    ],
)
def test_status_converged(k, dofs, dtype):
    """Float64: every instance CONVERGED. Float32: at least F32_MIN_CONVERGED of them, and
    every other one MAX_ITERATIONS or NUMERICAL_ERROR (a step overflowed; both documented as
    returning a lower bound) with a margin that does not exceed HiGHS's."""
    bad, total, n_conv = [], 0, 0
    for seed, offset in ((1000, True), (1001, False), (1002, True), (1003, False)):
        p = _draw(seed, k, dofs, offset=offset, dtype=dtype)
        with _x64(dtype):
            sol = solve_margin(p)
        status = np.asarray(sol.status)
        total += status.size
        n_conv += int(np.sum(status == Status.CONVERGED))
        h = highs_margin(p).margin
        m = np.asarray(sol.margin, np.float64)
        for i in np.flatnonzero(status != Status.CONVERGED):
            lower_bound = (Status.MAX_ITERATIONS, Status.NUMERICAL_ERROR)
            if (
                dtype == np.float64
                or status[i] not in lower_bound
                or m[i] > h[i] + 1e-5 * (1 + abs(h[i]))
            ):
                bad.append(
                    (
                        seed,
                        offset,
                        int(i),
                        Status(int(status[i])).name,
                        int(np.asarray(sol.iterations)[i]),
                        m[i],
                        h[i],
                    )
                )
    assert not bad, f"(seed, offset, instance, status, iterations, margin, HiGHS): {bad}"
    if dtype == np.float32:
        assert n_conv / total >= F32_MIN_CONVERGED[k], f"{n_conv}/{total} converged"


# ---------------------------------------------------------------------------------------------
# 2. certify=True on instances built to sit on the boundary.


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@pytest.mark.parametrize("k,dofs", [(2, (7, 7)), (3, (6, 7, 6))], ids=["k2", "k3"])
@pytest.mark.parametrize("seed", [101, 202])
def test_certify_near_boundary(k, dofs, dtype, seed):
    rng = np.random.default_rng(seed)
    p = _draw(seed, k, dofs, offset=True, symmetric=False)
    targets = rng.uniform(-0.5 * NEAR_BOUNDARY, 0.5 * NEAR_BOUNDARY, BATCH)
    q, ok = _scale_to_boundary(p, targets)
    q = _np(q, dtype)
    h = highs_margin(q).margin
    near = ok & (np.abs(h) <= NEAR_BOUNDARY)
    assert near.sum() >= BATCH // 2, near.sum()
    assert 0 < (h[near] >= 0).sum() < near.sum()  # both sides of the boundary
    with _x64(dtype):
        sol = solve_margin(q, certify=True)
    stable = np.asarray(sol.stable)
    wrong = stable != (h >= 0)
    assert not wrong.any(), (
        f"certified verdicts differ at {np.flatnonzero(wrong)}: HiGHS {h[wrong]}, got margin "
        f"{np.asarray(sol.margin)[wrong]}, status {np.asarray(sol.status)[wrong]}"
    )
    assert np.all(np.asarray(sol.status)[near] == Status.CERTIFIED)


# Which problems certify=True re-solves (jaxstab.solvers.certify.certify_indices: |margin| below the
# certify tolerance, or not CONVERGED with a margin below it; a margin at or above the
# tolerance is a feasible point's, so its verdict is already exact), and what they come back
# with, held against scipy's HiGHS on its own model (tests/_refs.py), not the highs_margin
# that the certifier itself calls.
#   CERT_TOL: float64 |certified - scipy| <= 1e-8: two simplex codes at feasibility
#     tolerances 1e-7 (highs_margin) and 1e-10 (scipy) on rows of order 10-100 [seen 1e-12];
#     float32: the float64 answer rounded to float32 (margins below 1: 6e-8), 1e-6.
CERT_TOL = {np.float64: 1e-8, np.float32: 1e-6}


def test_certify_indices_semantics():
    """The rule itself, on hand-made answers (tolerance 1e-3), including its edges: the
    tolerance is a strict bound, and an unconverged margin at or above it stays."""
    C, M, R, I, N = (
        Status.CONVERGED,
        Status.MAX_ITERATIONS,
        Status.RANK_DEFICIENT,
        Status.INFEASIBLE,
        Status.NUMERICAL_ERROR,
    )
    floor = np.finfo(np.float32).min
    cases = [  # (margin, status, re-solved)
        (0.5, C, False),
        (5e-4, C, True),
        (-5e-4, C, True),
        (-0.5, C, False),
        (1e-3, C, False),
        (-1e-3, C, False),
        (0.0, C, True),
        (0.5, M, False),
        (1e-3, M, False),
        (5e-4, M, True),
        (-5e-4, M, True),
        (-0.5, M, True),
        (0.2, R, False),
        (0.0, R, True),
        (-0.3, R, True),
        (-2e-3, N, True),
        (2e-3, N, False),
        (floor, I, True),
    ]
    margin = np.array([c[0] for c in cases], np.float32)
    status = np.array([int(c[1]) for c in cases], np.int32)
    want = np.flatnonzero([c[2] for c in cases])
    np.testing.assert_array_equal(certify_indices(margin, status, 1e-3), want)
    # flat indices of any batch shape; a zero tolerance re-solves only what is not CONVERGED
    # and below zero
    got = certify_indices(margin[:12].reshape(3, 4), status[:12].reshape(3, 4), 1e-3)
    np.testing.assert_array_equal(got, want[want < 12])
    np.testing.assert_array_equal(
        certify_indices(margin, status, 0.0), np.flatnonzero((status != C) & (margin < 0))
    )


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@pytest.mark.parametrize("max_steps", [1000, 1], ids=["converged", "max_steps1"])
def test_certify_re_solves_exactly_what_certify_indices_names(dtype, max_steps, monkeypatch):
    """certify=True sends to HiGHS exactly the problems certify_indices names on the plain
    answers, marks exactly those CERTIFIED, leaves every other answer bit for bit, and the
    certified margins and wrenches are exact: scipy's margin, attained by wrenches that
    balance the object. ``max_steps=1`` stops every problem with a feasible point's margin
    (MAX_ITERATIONS), so unconverged problems above and below the tolerance are both there."""
    import jaxstab.solvers.certify as solver

    tol = 0.1  # wide, so that a good part of a random batch is borderline
    p = _draw(7100 + max_steps, 2, (7, 7), offset=True, dtype=dtype)
    opts = SolverOptions(certify_tolerance=tol, max_steps=max_steps)
    sent = []
    real = solver.highs_answers

    def spy(sub):
        sent.append([np.array(a) for a in sub])
        return real(sub)

    monkeypatch.setattr(solver, "highs_answers", spy)
    with _x64(dtype):
        plain = solve_margin(p, options=opts)
        assert not sent
        cert = solve_margin(p, certify=True, options=opts)
    m0, s0 = np.asarray(plain.margin), np.asarray(plain.status)
    idx = certify_indices(m0, s0, tol)
    if max_steps == 1:
        assert np.all(s0 == Status.MAX_ITERATIONS)
        assert 0 < np.sum(m0 >= tol) and 0 < np.sum(m0 < -tol)  # kept and re-solved ones
    else:
        assert np.all(s0 == Status.CONVERGED)
    assert 0 < idx.size < BATCH
    # exactly those problems, in that order, went to HiGHS (as float64 data)
    assert len(sent) == 1
    names = (
        "grasp_matrix",
        "jacobian_t",
        "torque_lo",
        "torque_hi",
        "wrench_lo",
        "wrench_hi",
        "external_wrench",
        "torque_offset",
    )
    for a, name in zip(sent[0], names):
        assert a.dtype == np.float64
        np.testing.assert_array_equal(
            a, np.asarray(getattr(p, name), np.float64)[idx], err_msg=name
        )
    st = np.asarray(cert.status)
    np.testing.assert_array_equal(np.flatnonzero(st == Status.CERTIFIED), idx)
    rest = np.setdiff1d(np.arange(BATCH), idx)
    for f in ("margin", "status", "wrenches", "torques"):
        np.testing.assert_array_equal(
            np.asarray(getattr(cert, f))[rest], np.asarray(getattr(plain, f))[rest], err_msg=f
        )
    # the certified answers: scipy's margin; wrenches that balance and attain it
    m = np.asarray(cert.margin, np.float64)[idx]
    np.testing.assert_allclose(m, _scipy_margins(p, idx), rtol=0, atol=CERT_TOL[dtype])
    sub = _take(p, idx)
    w = np.asarray(cert.wrenches, np.float64)[idx]
    assert _balance_residual(sub, w).max() <= EQ_TOL[dtype]
    np.testing.assert_allclose(_slack_margin(sub, w), m, rtol=0, atol=SLACK_TOL[dtype])
    _, _, _, tau = _rows(sub, w)
    np.testing.assert_allclose(
        np.asarray(cert.torques, np.float64)[idx],
        tau,
        rtol=0,
        atol=10 * SLACK_TOL[dtype] * (1 + np.abs(tau).max()),
    )
    np.testing.assert_array_equal(np.asarray(cert.stable), np.asarray(cert.margin) >= 0)


def _certify_regression_instance():
    """A float32 instance on the boundary (HiGHS margin 5e-5 >= 0) that the solver (597aeba)
    reported as CONVERGED with margin -1.15e-2, outside the certification band (1e-3), so
    certify=True did not re-solve it and its certified verdict was wrong. Embedded in a batch of BATCH
    (instances 256..319 of the seed-5 draw; the instance is number 5 of the batch)."""
    p = random_grasp_problems(5, 512, 2, (7, 7), symmetric_limits=False, torque_offset=True)
    p = _take(p, slice(256, 256 + BATCH))
    t = np.ones(BATCH)
    t[5] = 0.6918514
    q = dataclasses.replace(p, external_wrench=p.external_wrench * t[:, None])
    return _np(q, np.float32), 5


def test_certify_regression_float32_boundary():
    q, i = _certify_regression_instance()
    h = highs_margin(q).margin
    assert 0 <= h[i] <= NEAR_BOUNDARY
    with _x64(np.float32):
        sol = solve_margin(q, certify=True)
    assert bool(sol.stable[i]), (
        f"HiGHS {h[i]}, certified margin {float(sol.margin[i])}, status {int(sol.status[i])}"
    )
    assert np.array_equal(np.asarray(sol.stable), h >= 0)


def test_float32_converged_is_accurate():
    """Status CONVERGED promises a margin within the tolerance of the exact one. Instance 23 of
    this batch once came out (597aeba) as -1.813586 after 6 iterations, CONVERGED, where HiGHS
    says -1.793770."""
    p = _take(
        random_grasp_problems(
            2, 1024, 2, (7, 7), symmetric_limits=True, torque_offset=True, dtype=np.float32
        ),
        slice(0, BATCH),
    )
    h = highs_margin(p).margin
    with _x64(np.float32):
        sol = solve_margin(p)
    m = np.asarray(sol.margin, np.float64)
    conv = np.asarray(sol.status) == Status.CONVERGED
    err = np.where(conv, np.abs(m - h) / (1 + np.abs(h)), 0.0)
    i = int(np.argmax(err))
    assert err[i] <= F32_CONVERGED_TOL, f"instance {i}: got {m[i]!r}, HiGHS {h[i]!r}"


# ---------------------------------------------------------------------------------------------
# 3. Gradients (float64): finite differences, forward vs reverse, composition, compilation.


def _direction(p: GraspProblem, rng):
    """A random tangent: each entry perturbed relative to its size (zeros stay zero, so
    J^T keeps its block structure)."""
    return _map(p, lambda a: rng.normal(size=a.shape) * np.abs(a))


def _shift(p, d, h):
    return GraspProblem(
        **{n: None if getattr(p, n) is None else getattr(p, n) + h * getattr(d, n) for n in FIELDS}
    )


def _inner(g: GraspProblem, d: GraspProblem):
    """Per-instance inner product over all fields, batch (B,)."""
    total = 0.0
    for n in FIELDS:
        a, b = getattr(g, n), getattr(d, n)
        if a is None:
            continue
        prod = np.asarray(a, np.float64) * np.asarray(b, np.float64)
        total = total + prod.reshape(prod.shape[0], -1).sum(-1)
    return total


def _nondegenerate(p: GraspProblem, ref):
    """Instances whose HiGHS optimum is a unique, strictly complementary vertex: exactly
    6k - 5 limit rows active (the null space of G has 6k - 6 dimensions, plus s), each with a
    positive multiplier, every other row clearly slack, and the margin below its cap 1.

    On the others the optimal face is not a point, and the envelope derivative depends on
    which optimal wrenches are used (seen: on an instance with 6 active rows instead of 7 the
    solver's directional derivative was 0.1247, the two-sided difference 0.1295)."""
    v, lo, hi, _ = _rows(p, ref.wrenches)
    r = (hi - lo) / 2
    g = np.concatenate([(hi - v) / r, (v - lo) / r], -1) - ref.margin[:, None]
    dual = np.concatenate(
        [ref.torque_hi_dual, ref.wrench_hi_dual, ref.torque_lo_dual, ref.wrench_lo_dual], -1
    )
    active = np.abs(g) <= 1e-9
    m = ref.wrenches.shape[-1]
    return (
        (active.sum(-1) == m - 5)
        & np.all(~active | (dual > 1e-9), -1)
        & np.all(active | (g > 1e-6), -1)
        & (ref.margin < 1 - 1e-9)
    )


@pytest.mark.parametrize("seed", [7, 8])
def test_gradient_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    p = _draw(seed, 2, (7, 7), offset=True)
    d = _direction(p, rng)
    hm = lambda t: highs_margin(_shift(p, d, t), duals=False).margin
    m0 = hm(0.0)
    fd1 = (hm(FD_STEP) - hm(-FD_STEP)) / (2 * FD_STEP)
    fwd, bwd = (hm(FD_STEP) - m0) / FD_STEP, (m0 - hm(-FD_STEP)) / FD_STEP
    # A unique nondegenerate vertex, and no active-set change within a step on either side.
    smooth = _nondegenerate(p, highs_margin(p))
    smooth &= np.abs(fwd - bwd) <= 1e-4 * (1 + np.abs(fd1))
    assert smooth.mean() >= 0.75, smooth.mean()
    with jax.enable_x64(True):
        margin, jvp = _JVP(p, d)
        grad = _GRAD_SUM(p)
        # The solver's own central difference (its margins carry ~1e-10 error, so a larger step).
        h2 = 1e-4
        fd_own = (
            np.asarray(_margin(_shift(p, d, h2))) - np.asarray(_margin(_shift(p, d, -h2)))
        ) / (2 * h2)
    jvp = np.asarray(jvp)
    err = np.abs(jvp - fd1)
    assert np.all(err[smooth] <= GRAD_TOL * (1 + np.abs(fd1[smooth]))), (
        f"jvp {jvp[smooth][np.argmax(err[smooth])]} vs fd {fd1[smooth][np.argmax(err[smooth])]}"
    )
    # The margin is piecewise linear in t over [-h2, h2] only where no kink is that close.
    fd_h = (hm(h2) - hm(-h2)) / (2 * h2)
    smooth2 = smooth & (np.abs(fd_h - fd1) <= 1e-5 * (1 + np.abs(fd1)))
    assert np.all(np.abs(fd_own - fd1)[smooth2] <= 1e-4 * (1 + np.abs(fd1[smooth2])))
    # Reverse mode: a GraspProblem of gradients, one per array field, same shapes, finite.
    assert isinstance(grad, GraspProblem)
    for n in FIELDS:
        g = getattr(grad, n)
        assert g is not None, n
        assert g.shape == np.shape(getattr(p, n)) and g.dtype == jnp.float64, n
        assert np.all(np.isfinite(np.asarray(g))), n
    rev = _inner(grad, d)
    np.testing.assert_allclose(rev, jvp, rtol=FWD_REV_TOL, atol=FWD_REV_TOL)
    np.testing.assert_allclose(np.asarray(margin), highs_margin(p).margin, rtol=0, atol=F64_TOL * 2)


def test_gradient_matches_highs_duals():
    """Envelope theorem: dV/d(w_ext) = -y and dV/d(tau_hi) = l_hi - (l_lo + l_hi) s / 2 with
    HiGHS's duals, on instances whose HiGHS duals are unique (locally linear in both)."""
    p = _draw(9, 2, (7, 7), offset=True)
    ref = highs_margin(p)
    with jax.enable_x64(True):
        grad = _GRAD_SUM(p)
    s = ref.margin[:, None]
    expect_w = -ref.equality_dual
    expect_t = ref.torque_hi_dual - 0.5 * (ref.torque_lo_dual + ref.torque_hi_dual) * s
    # Keep instances where the derivative along the external wrench is two-sided (unique duals).
    rng = np.random.default_rng(9)
    d = np.zeros_like(p.external_wrench)
    d[:] = rng.normal(size=d.shape) * np.abs(p.external_wrench).max(-1, keepdims=True)
    hm = lambda t: (
        highs_margin(
            dataclasses.replace(p, external_wrench=p.external_wrench + t * d), duals=False
        ).margin
    )
    fd1 = (hm(FD_STEP) - hm(-FD_STEP)) / (2 * FD_STEP)
    fd2 = (hm(2 * FD_STEP) - hm(-2 * FD_STEP)) / (4 * FD_STEP)
    unique = np.abs(fd1 - fd2) <= 1e-6 * (1 + np.abs(fd1))
    unique &= np.abs((expect_w * d).sum(-1) - fd1) <= 1e-5 * (1 + np.abs(fd1))
    assert unique.mean() >= 0.75
    gw = np.asarray(grad.external_wrench)
    scale = 1 + np.abs(expect_w).max(-1, keepdims=True)
    assert np.all(np.abs(gw - expect_w)[unique] <= GRAD_TOL * scale[unique])
    gt = np.asarray(grad.torque_hi)
    scale = 1 + np.abs(expect_t).max(-1, keepdims=True)
    assert np.all(np.abs(gt - expect_t)[unique] <= GRAD_TOL * scale[unique])


def test_jit_vmap_grad_compose():
    p = _draw(10, 2, (7, 7), offset=True)
    with jax.enable_x64(True):
        batched = _GRAD_SUM(p)
        margins, per_instance = _VMAP_GRAD(p)  # vmap over problems, each of batch shape ()
    np.testing.assert_allclose(
        np.asarray(margins), highs_margin(p).margin, rtol=0, atol=2 * F64_TOL
    )
    for n in FIELDS:
        a, b = np.asarray(getattr(batched, n)), np.asarray(getattr(per_instance, n))
        assert a.shape == b.shape, n
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6 * (1 + np.abs(a).max()), err_msg=n)


def test_no_recompilation_same_shape():
    """A second and third batch of the same shape compile nothing (eager solve and jit(grad)),
    and a missing torque_offset (None) reuses the compiled solver too."""
    ps = [_draw(s, 2, (7, 7), offset=True) for s in (11, 12, 13)]
    no_off = dataclasses.replace(_draw(14, 2, (7, 7), offset=False), torque_offset=None)
    compiles = []

    def listener(name, *args, **kwargs):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    with jax.enable_x64(True):
        jax.block_until_ready((solve_margin(ps[0]), _GRAD_SUM(ps[0])))  # warm up
        jax.monitoring.register_event_duration_secs_listener(listener)
        try:
            for q in ps[1:]:
                jax.block_until_ready((solve_margin(q), _GRAD_SUM(q)))
            jax.block_until_ready(solve_margin(no_off))
        finally:
            jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == [], f"{len(compiles)} compilations for batches of an already seen shape"


# ---------------------------------------------------------------------------------------------
# 4. Edge cases.


def test_zero_external_wrench():
    p = _draw(20, 2, (7, 7), offset=True)
    p = dataclasses.replace(p, external_wrench=np.zeros_like(p.external_wrench))
    h = highs_margin(p).margin
    sym = _draw(21, 2, (7, 7), offset=False, symmetric=True)
    sym = dataclasses.replace(sym, external_wrench=np.zeros_like(sym.external_wrench))
    with jax.enable_x64(True):
        sol = solve_margin(p)
        sol_sym = solve_margin(sym)
    np.testing.assert_allclose(np.asarray(sol.margin), h, rtol=0, atol=F64_TOL * 2)
    assert np.all(np.asarray(sol.status) == Status.CONVERGED)
    _check_solution(p, sol, np.float64)
    # Symmetric limits, no offsets: w = 0 leaves every limit its whole half-range.
    np.testing.assert_allclose(np.asarray(sol_sym.margin), 1.0, rtol=0, atol=F64_TOL)
    assert np.all(np.asarray(sol_sym.stable))


@pytest.mark.parametrize("dofs", [(6,), (7,)])
def test_single_grip_closed_form(dofs):
    """One grip: G is square and invertible, w = -G^{-1} w_ext, and the margin is the tightest
    normalized slack of that w (or 1)."""
    p = _draw(30 + dofs[0], 1, dofs, offset=True)
    w = -np.linalg.solve(p.grasp_matrix, p.external_wrench[..., None])[..., 0]
    expect = _slack_margin(p, w)
    with jax.enable_x64(True):
        sol = solve_margin(p)
    m = np.asarray(sol.margin)
    np.testing.assert_allclose(m, expect, rtol=0, atol=F64_TOL * (1 + np.abs(expect)).max())
    np.testing.assert_allclose(np.asarray(sol.wrenches), w, rtol=1e-9, atol=1e-9 * np.abs(w).max())
    assert np.all(np.asarray(sol.status) == Status.CONVERGED)


def _rank_deficient(seed):
    """Two grips whose torque columns are zero: G has rank 5 (forces at two points cannot make
    a torque about the line through them). Even instances get a consistent external wrench
    (made by some wrenches), odd ones keep the random (inconsistent) one."""
    p = _draw(seed, 2, (7, 7), offset=True)
    G = p.grasp_matrix.copy()
    G[:, :, 3:6] = 0
    G[:, :, 9:12] = 0
    assert np.all(np.linalg.matrix_rank(G) == 5)
    w0 = highs_margin(p).wrenches
    w0[:, 3:6] = 0
    w0[:, 9:12] = 0
    consistent = np.arange(BATCH) % 2 == 0
    wext = np.where(consistent[:, None], -np.einsum("bij,bj->bi", G, w0), p.external_wrench)
    return dataclasses.replace(p, grasp_matrix=G, external_wrench=wext), consistent


def test_rank_deficient_grasp_matrix():
    p, consistent = _rank_deficient(40)
    ref = highs_margin(p)
    assert np.all(ref.status[consistent] == H_OPTIMAL)
    assert np.all(ref.status[~consistent] == H_INFEASIBLE)
    with jax.enable_x64(True):
        sol = solve_margin(p)
        cert = solve_margin(p, certify=True)
        grad = _GRAD_SUM(p)
    status = np.asarray(sol.status)
    margin = np.asarray(sol.margin)
    for a in (sol.margin, sol.wrenches, sol.torques):
        assert np.all(np.isfinite(np.asarray(a)))
    assert np.all(np.isin(status, [Status.RANK_DEFICIENT, Status.INFEASIBLE]))
    assert np.all(status[consistent] == Status.RANK_DEFICIENT)
    assert np.all(status[~consistent] == Status.INFEASIBLE)
    assert not np.asarray(sol.stable)[~consistent].any()
    # RANK_DEFICIENT: a lower bound of the exact margin, attained by the returned wrenches.
    assert np.all(margin[consistent] <= ref.margin[consistent] + F64_TOL)
    sub = _take(p, consistent)
    assert _balance_residual(sub, np.asarray(sol.wrenches)[consistent]).max() <= 1e-10
    np.testing.assert_allclose(
        _slack_margin(sub, np.asarray(sol.wrenches)[consistent]),
        margin[consistent],
        rtol=0,
        atol=SLACK_TOL[np.float64],
    )
    # certify: exact verdicts; whatever it re-solved carries the exact margin (scipy's HiGHS
    # on its own model: a second reference beside the certifier's highs_margin).
    assert np.array_equal(np.asarray(cert.stable), ref.margin >= 0)
    redone = np.flatnonzero(np.asarray(cert.status) == Status.CERTIFIED)
    assert redone.size > 0
    np.testing.assert_allclose(
        np.asarray(cert.margin)[redone],
        _scipy_margins(p, redone),
        rtol=0,
        atol=CERT_TOL[np.float64],
    )
    assert np.all(np.asarray(cert.status)[~consistent] == Status.INFEASIBLE)
    for n in FIELDS:
        assert np.all(np.isfinite(np.asarray(getattr(grad, n)))), n


@pytest.mark.parametrize("shape", [(), (3,), (2, 5)], ids=["scalar", "3", "2x5"])
def test_batch_shapes(shape):
    size = int(np.prod(shape))
    flat = random_grasp_problems(60 + size, size, 1, (6,), symmetric_limits=False, dtype=np.float32)
    p = _map(flat, lambda a: a.reshape(shape + a.shape[1:]))
    with _x64(np.float32):
        sol = solve_margin(p)
    assert sol.margin.shape == shape and sol.stable.shape == shape
    assert sol.status.shape == shape and sol.iterations.shape == shape
    assert sol.wrenches.shape == shape + (6,) and sol.torques.shape == shape + (6,)
    h = highs_margin(flat).margin.reshape(shape)
    np.testing.assert_allclose(np.asarray(sol.margin, np.float64), h, rtol=0, atol=1e-5)


def test_broadcasting_one_grasp_many_limits():
    """One G, J^T, w_ext and offset (no batch axes) against a (2, 5) batch of limit sets."""
    base = random_grasp_problems(70, 1, 1, (6,), symmetric_limits=False, dtype=np.float32)
    one = _take(base, 0)
    rng = np.random.default_rng(70)
    scale = rng.uniform(0.5, 1.5, (2, 5, 1)).astype(np.float32)
    p = dataclasses.replace(
        one,
        torque_lo=one.torque_lo * scale,
        torque_hi=one.torque_hi * scale,
        wrench_lo=np.broadcast_to(one.wrench_lo, (2, 5, 6)),
    )
    assert p.batch_shape == (2, 5)
    with _x64(np.float32):
        sol = solve_margin(p)
    assert sol.margin.shape == (2, 5) and sol.wrenches.shape == (2, 5, 6)
    h = highs_margin(p).margin
    assert h.shape == (2, 5)
    np.testing.assert_allclose(np.asarray(sol.margin, np.float64), h, rtol=0, atol=1e-5)
    # Every limit set gives its own margin: the batch is not collapsed.
    assert len(np.unique(np.asarray(sol.margin))) > 1


def test_empty_batch():
    p = _take(random_grasp_problems(80, 2, 2, (7, 7)), slice(0, 0))
    sol = solve_margin(p)
    assert sol.margin.shape == (0,) and sol.stable.shape == (0,) and sol.status.shape == (0,)
    assert sol.wrenches.shape == (0, 12) and sol.torques.shape == (0, 14)
    assert sol.iterations.shape == (0,)
    sol = solve_margin(_map(p, lambda a: a.reshape((0, 3) + a.shape[1:])))
    assert sol.margin.shape == (0, 3) and sol.wrenches.shape == (0, 3, 12)


# ---------------------------------------------------------------------------------------------
# 5. Bad input: ValueError eagerly, INVALID_INPUT with finite outputs under jit.


def _small(dtype=np.float32, batch=8):
    return random_grasp_problems(90, batch, 1, (6,), symmetric_limits=False, dtype=dtype)


def _set(p, name, index, value):
    a = np.array(getattr(p, name))
    a[index] = value
    return dataclasses.replace(p, **{name: a})


@pytest.mark.parametrize("name", FIELDS)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_nonfinite_raises_naming_field(name, value):
    p = _set(
        _small(), name, (1, 0) if name not in ("grasp_matrix", "jacobian_t") else (1, 0, 0), value
    )
    with pytest.raises(ValueError, match=name):
        solve_margin(p)


@pytest.mark.parametrize("name", FIELDS)
def test_nonfinite_message_says_what_the_field_is(name):
    """Only the limit fields are called limits; a NaN wrench is called a wrench."""
    p = _set(
        _small(), name, (1, 0) if name not in ("grasp_matrix", "jacobian_t") else (1, 0, 0), np.nan
    )
    with pytest.raises(ValueError) as err:
        solve_margin(p)
    is_limit = name in ("torque_lo", "torque_hi", "wrench_lo", "wrench_hi")
    assert ("every limit must be finite" in str(err.value)) == is_limit, str(err.value)
    if name == "external_wrench":
        assert "finite wrench" in str(err.value)


def test_nonfinite_input_raises_under_eager_grad():
    """Differentiated without jit, NaN input raises like an eager call (no silent zero
    gradient); inside jit it gives INVALID_INPUT and a finite, zero gradient."""
    p = _small()
    w = np.array(p.external_wrench)
    w[1, 0] = np.nan
    f = lambda x: solve_margin(dataclasses.replace(p, external_wrench=x)).margin.sum()
    with pytest.raises(ValueError, match="external_wrench"):
        jax.grad(f)(jnp.asarray(w))
    g = jax.jit(jax.grad(f))(jnp.asarray(w))
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g)[1] == 0)


@pytest.mark.parametrize("lo,hi", [("torque_lo", "torque_hi"), ("wrench_lo", "wrench_hi")])
def test_lo_above_hi_raises(lo, hi):
    p = _small()
    p = _set(p, lo, (2, 3), getattr(p, hi)[2, 3] + 1.0)
    with pytest.raises(ValueError, match=lo):
        solve_margin(p)


@pytest.mark.parametrize(
    "name,shape",
    [
        ("grasp_matrix", (8, 5, 6)),
        ("grasp_matrix", (8, 6, 7)),
        ("jacobian_t", (8, 6, 12)),
        ("torque_lo", (8, 7)),
        ("torque_hi", (8, 5)),
        ("wrench_lo", (8, 12)),
        ("wrench_hi", (8, 5)),
        ("external_wrench", (8, 3)),
        ("torque_offset", (8, 7)),
    ],
)
def test_wrong_shape_raises_naming_field(name, shape):
    p = dataclasses.replace(_small(), **{name: np.zeros(shape, np.float32)})
    with pytest.raises(ValueError, match=name):
        solve_margin(p)


def test_batch_shapes_that_do_not_broadcast_raise():
    p = _small()
    p = dataclasses.replace(p, torque_lo=np.broadcast_to(p.torque_lo[:1], (3, 6)).copy())
    with pytest.raises(ValueError):
        solve_margin(p)


def _invalid_batch():
    """Instance b of 8 is broken in its own way (b = 7 stays valid)."""
    p = _small()
    p = _set(p, "grasp_matrix", (0, 1, 2), np.nan)
    p = _set(p, "jacobian_t", (1, 3, 4), np.inf)
    p = _set(p, "torque_hi", (2, 0), np.nan)
    p = _set(p, "wrench_lo", (3, 5), -np.inf)
    p = _set(p, "external_wrench", (4, 2), np.nan)
    p = _set(p, "torque_offset", (5, 1), np.inf)
    p = _set(p, "torque_lo", (6, 2), p.torque_hi[6, 2] + 1.0)
    return p


_JIT_SOLVE = jax.jit(solve_margin)


def test_invalid_input_under_jit():
    p = _invalid_batch()
    clean = _take(_small(), slice(7, 8))
    with _x64(np.float32):
        sol = _JIT_SOLVE(p)
        wlo_hi = _JIT_SOLVE(_set(_small(), "wrench_lo", (0, 1), _small().wrench_hi[0, 1] + 1.0))
        ref = solve_margin(clean)
    status = np.asarray(sol.status)
    assert np.all(status[:7] == Status.INVALID_INPUT), status
    assert status[7] == Status.CONVERGED
    assert np.asarray(wlo_hi.status)[0] == Status.INVALID_INPUT
    for a in (sol.margin, sol.wrenches, sol.torques):
        assert np.all(np.isfinite(np.asarray(a)))
    assert not np.asarray(sol.stable)[:7].any()
    np.testing.assert_allclose(
        np.asarray(sol.margin)[7], np.asarray(ref.margin)[0], rtol=0, atol=1e-6
    )


def test_invalid_input_gradient_is_finite():
    p = _invalid_batch()
    with _x64(np.float32):
        grad = jax.jit(jax.grad(_margin_sum))(p)
    bad = {
        n: np.flatnonzero(
            ~np.isfinite(np.asarray(getattr(grad, n))).reshape(8, -1).all(-1)
        ).tolist()
        for n in FIELDS
    }
    assert all(not v for v in bad.values()), f"non-finite gradient rows per field: {bad}"


def _status_batch():
    """Eight float32 two-grip problems, one kind of answer each (native test_native's mirror
    for the JAX kernel): 0, 1, 7 ordinary; 2, 3 a grasp matrix of rank 3 (every column moves
    forces only) with an external wrench in its range (RANK_DEFICIENT); 4, 5 the same with an
    external torque it cannot balance (INFEASIBLE); 6 an external wrench of 1e20 N (finite in
    float32, limits of order 10-100): the interior point's products of slacks and multipliers
    overflow float32 (|.| > 3.4e38) in its first step (NUMERICAL_ERROR). That is the honest way
    to reach the status: the solver works in units of the limits, so no ordinary data
    overflows; only data whose normalized slacks exceed ~1e19 do."""
    p = random_grasp_problems(
        71, 8, 2, (7, 7), symmetric_limits=False, torque_offset=True, dtype=np.float32
    )
    G, w = np.array(p.grasp_matrix), np.array(p.external_wrench)
    for i in (2, 3, 4, 5):
        G[i, 3:, :] = 0.0
        w[i, 3:] = 0.0
    w[4:6, 3:] = [1.0, -2.0, 0.5]
    w[6] *= np.float32(1e20) / np.abs(w[6]).max()
    return dataclasses.replace(p, grasp_matrix=G, external_wrench=w.astype(np.float32))


_JAX = SolverOptions(backend="jax")
_JIT_JAX = jax.jit(functools.partial(solve_margin, options=_JAX))
_JIT_JAX_1 = jax.jit(
    functools.partial(solve_margin, options=SolverOptions(backend="jax", max_iterations=1))
)


def _status_references(p):
    """Exact margins of the status batch where they exist: scipy's HiGHS on its own model for
    the ordinary and rank-3 problems; for the 1e20 N one the native kernel (float64 inside, in
    units of the limits), since scipy's absolute tolerances cannot solve it (margin ~ -1e18).
    HiGHS proves 4 and 5 infeasible."""
    exact = {i: _scipy_margin(p, i) for i in (0, 1, 2, 3, 7)}
    assert np.all(highs_margin(p).status[[4, 5]] == H_INFEASIBLE)
    with jax.enable_x64(True):
        exact[6] = float(
            solve_margin(_np(_take(p, [6])), options=SolverOptions(backend="native")).margin[0]
        )
    assert exact[6] < -1e17
    return exact


def _check_status_batch(p, sol, first, exact):
    """Statuses ``[first, first, R, R, I, I, N, first]``; finite outputs; INFEASIBLE margins
    the dtype's lowest value and never stable; every bound below the exact margin and
    attained by the returned (balanced) wrenches."""
    R, I, N = Status.RANK_DEFICIENT, Status.INFEASIBLE, Status.NUMERICAL_ERROR
    st = np.asarray(sol.status)
    m = np.asarray(sol.margin, np.float64)
    np.testing.assert_array_equal(st, [first, first, R, R, I, I, N, first])
    for a in (sol.margin, sol.wrenches, sol.torques):
        assert np.all(np.isfinite(np.asarray(a)))
    assert np.all(m[[4, 5]] == np.finfo(np.float32).min)
    np.testing.assert_array_equal(np.asarray(sol.stable), (m >= 0) & (st != I))
    bounded = [0, 1, 7, 2, 3] if first == Status.MAX_ITERATIONS else [2, 3]
    for i in bounded:  # lower bounds, up to float32 round-off
        assert m[i] <= exact[i] + F32_ABOVE_TOL * (1 + abs(exact[i])), (i, m[i], exact[i])
    assert m[6] <= exact[6] * (1 - 1e-6)  # (both negative)
    sub = _take(p, bounded)
    w = np.asarray(sol.wrenches, np.float64)[bounded]
    assert _balance_residual(sub, w).max() <= EQ_TOL[np.float32]
    np.testing.assert_allclose(
        _slack_margin(sub, w), m[bounded], rtol=0, atol=SLACK_TOL[np.float32]
    )
    return m


def test_jax_backend_status_codes_under_jit():
    """CONVERGED, RANK_DEFICIENT, INFEASIBLE and NUMERICAL_ERROR from the JAX interior point
    inside jit, with their margin semantics: CONVERGED within its promise of the exact margin
    (scipy's HiGHS, own model); RANK_DEFICIENT and NUMERICAL_ERROR lower bounds of it,
    attained by finite wrenches; INFEASIBLE the dtype's lowest value, never stable.
    (INVALID_INPUT under jit: test_invalid_input_under_jit.)"""
    p = _status_batch()
    exact = _status_references(p)
    with _x64(np.float32):
        sol = _JIT_JAX(jax.tree_util.tree_map(jnp.asarray, p))
    m = _check_status_batch(p, sol, Status.CONVERGED, exact)
    for i in (0, 1, 7):
        assert abs(m[i] - exact[i]) <= F32_CONVERGED_TOL * (1 + abs(exact[i])), (i, m[i], exact[i])


def test_jax_backend_max_iterations_under_jit():
    """max_iterations=1 inside jit: the ordinary problems stop with MAX_ITERATIONS and a
    feasible point's margin (a lower bound, attained, below the converged answer: the limit
    did bite), the others keep their status (RANK_DEFICIENT, INFEASIBLE, NUMERICAL_ERROR
    take precedence)."""
    p = _status_batch()
    exact = _status_references(p)
    with _x64(np.float32):
        sol = _JIT_JAX_1(jax.tree_util.tree_map(jnp.asarray, p))
    m = _check_status_batch(p, sol, Status.MAX_ITERATIONS, exact)
    for i in (0, 1, 7):
        assert m[i] < exact[i] - 1e-3, (i, m[i], exact[i])


# ---------------------------------------------------------------------------------------------
# 6. A large batch runs to completion (PEERS.md: vmapped solvers hung for batches >= 1500).


@pytest.mark.timeout(180, method="thread")
def test_large_batch_float32_completes():
    n = 20_000
    p = random_grasp_problems(100, n, 2, (7, 7), symmetric_limits=False, dtype=np.float32)
    with _x64(np.float32):  # a hang shows as the timeout above; speed is benchmarked, not asserted
        sol = solve_margin(p)
        jax.block_until_ready(sol)
    assert sol.margin.shape == (n,)
    assert np.all(np.isfinite(np.asarray(sol.margin)))
    status = np.asarray(sol.status)
    # every answer is usable: certified, or (iteration limit; a step that overflowed, rare in
    # float32) the exact margin of the last feasible iterate, a lower bound of the optimum
    lower_bound = (status == Status.MAX_ITERATIONS) | (status == Status.NUMERICAL_ERROR)
    assert np.all((status == Status.CONVERGED) | lower_bound)
    assert np.mean(status == Status.NUMERICAL_ERROR) <= 1e-3
    sub = np.union1d(np.arange(0, n, 20), np.flatnonzero(lower_bound))
    h = highs_margin(_take(p, sub)).margin
    m = np.asarray(sol.margin, np.float64)[sub]
    assert np.median(np.abs(m - h)) <= F32_MEDIAN_TOL
    assert not _verdict_mismatch(m, h, F32_BAND).any()
    assert np.all(m[lower_bound[sub]] <= h[lower_bound[sub]] + F32_ABOVE_TOL)


def test_compaction_keeps_the_answers():
    """Packing the slow problems of the four chunks together (``compact_after``) changes only
    the round-off: against HiGHS, both layouts converge as often and as accurately."""
    n = 2000
    p = random_grasp_problems(7, n, 2, (7, 7), symmetric_limits=False, dtype=np.float32)
    with _x64(np.float32):
        sols = [
            solve_margin(p, options=SolverOptions(backend="jax", chunk_size=512, compact_after=k))
            for k in (0, 40)
        ]  # shrinking from the first iteration; off
    h = highs_margin(p).margin
    conv = [np.asarray(s.status) == Status.CONVERGED for s in sols]
    assert abs(np.mean(conv[0]) - np.mean(conv[1])) <= 0.01, [np.mean(c) for c in conv]
    for s, c in zip(sols, conv):
        m = np.asarray(s.margin, np.float64)
        assert np.max(np.abs(m - h)[c] / (1 + np.abs(h[c]))) <= F32_CONVERGED_TOL
        assert not _verdict_mismatch(m, h, F32_BAND).any()
    # the iterations each problem ran do not depend on the layout (except through round-off)
    its = [np.asarray(s.iterations) for s in sols]
    assert np.mean(its[0] == its[1]) >= 0.98
    assert np.max(its[0]) > np.median(its[0])  # there was a tail to compact


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_threads_keep_every_answer_bit_for_bit(dtype):
    """Parts of the batch solved in host threads (``SolverOptions.threads``): every problem
    starts in the chunk it has in one call, and the slow ones, packed with those of their
    part instead of the whole batch, compute exactly as there, so all outputs are identical,
    bit for bit, for any number of threads (513 problems in chunks of 256: three chunks, the
    last one padded; the shapes of test_threads_odd_chunk_counts_and_traced_calls, so that
    the two share their programs). In float64 this also checks that the worker threads
    inherit ``jax.enable_x64``, which is thread-local."""
    p = random_grasp_problems(11, 2 * 256 + 1, 2, (7, 7), dtype=dtype)
    with _x64(dtype):
        one = solve_margin(p, options=SolverOptions(backend="jax", chunk_size=256, threads=1))
        for threads in (2, 3):  # parts of 2 chunks each: 2 + 1 padded (never an empty part)
            many = solve_margin(
                p, options=SolverOptions(backend="jax", chunk_size=256, threads=threads)
            )
            for f in ("margin", "status", "wrenches", "torques", "iterations"):
                np.testing.assert_array_equal(
                    np.asarray(getattr(many, f)), np.asarray(getattr(one, f)), err_msg=f
                )
            assert many.margin.dtype == dtype
    h = highs_margin(p).margin  # and the answers are right
    tol = F32_MEDIAN_TOL if dtype == np.float32 else F64_TOL
    assert np.median(np.abs(np.asarray(one.margin, np.float64) - h)) <= tol


def test_threads_odd_chunk_counts_and_traced_calls():
    """Three chunks on three threads: parts of two chunks (the second padded), never one
    chunk alone (compiled without the ``lax.map`` over chunks, which XLA rounds differently);
    bit-identical to one thread. Inside ``jit``, on a problem closed over as concrete JAX
    arrays, nothing is split (the operations there are traced) and the call works."""
    p = random_grasp_problems(3, 2 * 256 + 1, 2, (7, 7), dtype=np.float32)
    one = solve_margin(p, options=SolverOptions(backend="jax", chunk_size=256, threads=1))
    three = solve_margin(p, options=SolverOptions(backend="jax", chunk_size=256, threads=3))
    for f in ("margin", "status", "wrenches", "torques", "iterations"):
        np.testing.assert_array_equal(
            np.asarray(getattr(three, f)), np.asarray(getattr(one, f)), err_msg=f
        )
    pj = GraspProblem(
        **{
            f.name: jnp.asarray(getattr(p, f.name))
            for f in dataclasses.fields(p)
            if getattr(p, f.name) is not None
        }
    )
    traced = jax.jit(
        lambda: solve_margin(pj, options=SolverOptions(backend="jax", chunk_size=256)).margin
    )()
    conv = np.asarray(one.status) == Status.CONVERGED
    np.testing.assert_allclose(
        np.asarray(traced)[conv], np.asarray(one.margin)[conv], atol=F32_CONVERGED_TOL
    )


@pytest.mark.parametrize("threads", [0, -1, 1.5, True, "2"])
def test_bad_threads_raise(threads):
    with pytest.raises(ValueError, match="threads"):
        SolverOptions(threads=threads)


# ---------------------------------------------------------------------------------------------
# smooth_margin.

SMOOTH_T = 1e-2


def _smooth(p, temperature):
    return jaxstab.smooth_margin(p, temperature)


def test_smooth_margin_bounds_and_limit():
    """margin - T log(2p + 1) <= smooth <= margin (p limit rows), so smooth -> margin as T -> 0."""
    p = _draw(110, 2, (7, 7), offset=True)
    rows = 2 * (14 + 12) + 1
    with jax.enable_x64(True):
        exact = np.asarray(solve_margin(p).margin)
        gaps = {}
        for t in (SMOOTH_T, 1e-3):
            v = np.asarray(_smooth(p, t))
            assert v.shape == exact.shape and np.all(np.isfinite(v)), t
            gaps[t] = exact - v
            assert np.all(gaps[t] >= -F64_TOL), (t, gaps[t].min())  # a lower bound
            assert np.all(gaps[t] <= t * np.log(rows) + F64_TOL), (t, gaps[t].max())
    assert gaps[1e-3].max() < gaps[SMOOTH_T].max()


def test_smooth_margin_gradient():
    """Reverse mode (under jit) vs central differences; finite; informative at kinks."""
    p = _draw(110, 2, (7, 7), offset=True)
    d = _direction(p, np.random.default_rng(111))
    f = lambda q: _smooth(q, SMOOTH_T)
    with jax.enable_x64(True):
        grad = jax.jit(jax.grad(lambda q: f(q).sum()))(p)
        h = 1e-6
        fd = (np.asarray(f(_shift(p, d, h))) - np.asarray(f(_shift(p, d, -h)))) / (2 * h)
    for n in FIELDS:
        g = np.asarray(getattr(grad, n))
        assert g.shape == np.shape(getattr(p, n)) and np.all(np.isfinite(g)), n
    # The smooth margin is smooth everywhere: no instance is skipped.
    np.testing.assert_allclose(_inner(grad, d), fd, rtol=1e-4, atol=1e-4)
    # Informative at kinks: the gradient blends several limits, where the exact margin's
    # gradient sees only the active ones.
    g_limits = np.concatenate(
        [
            np.asarray(grad.torque_hi),
            np.asarray(grad.torque_lo),
            np.asarray(grad.wrench_hi),
            np.asarray(grad.wrench_lo),
        ],
        -1,
    )
    assert np.median((np.abs(g_limits) > 1e-6).sum(-1)) >= 2


@pytest.mark.parametrize("backend", ["jax", "native"])
def test_smooth_margin_threads_are_bit_identical(backend, monkeypatch):
    """smooth_margin over several threads gives the same values, bit for bit, and they are the
    smooth margin's (between the exact margin and that minus T log(2p + 1)).

    ``backend="jax"``: the batch is split in host threads into parts of whole chunks, each
    problem in the chunk it has in one call (4 chunks of 16, the last one padded: one call of
    four chunks, or two parts of two); the split is recorded to show it happened.
    ``backend="native"``: the C++ kernel splits the batch over its own threads (that the
    count reaches it: test_native_smooth_margin_uses_the_requested_threads)."""
    import jaxstab.solvers.batching as batching

    p = random_grasp_problems(11, 4 * 16 - 5, 2, (7, 7), dtype=np.float32)
    splits = []
    real = batching.thread_parts

    def spy(*args, **kwargs):
        splits.append(real(*args, **kwargs))
        return splits[-1]

    monkeypatch.setattr(batching, "thread_parts", spy)
    counts = (1, 2, 3) if backend == "jax" else (1, 2, 3, 7)
    out = {}
    with _x64(np.float32):
        for t in counts:
            out[t] = np.asarray(
                jaxstab.smooth_margin(
                    p, SMOOTH_T, options=SolverOptions(backend=backend, chunk_size=16, threads=t)
                )
            )
    if backend == "jax":
        assert splits == [(1, 59), (2, 32), (2, 32)], splits
    else:
        assert splits == []
    for t in counts[1:]:
        np.testing.assert_array_equal(out[t], out[1], err_msg=f"threads={t}")
    exact = np.asarray(solve_margin(p).margin, np.float64)
    rows = 2 * (14 + 12) + 1
    v = out[1].astype(np.float64)
    assert np.all(v <= exact + F32_CONVERGED_TOL)
    assert np.all(v >= exact - SMOOTH_T * np.log(rows) - F32_CONVERGED_TOL)


def test_native_smooth_margin_uses_the_requested_threads(monkeypatch):
    """SolverOptions.threads is left out of the options' identity; the native kernel's thread
    count is compiled into its call, so every count must reach a call of its own (it once
    reused the first call's program for every later count)."""
    import jaxstab.solvers.lp.native as native

    p = random_grasp_problems(11, 59, 2, (7, 7), dtype=np.float32)
    seen = []
    real = native.margin_lp

    def spy(*args, **kwargs):
        seen.append(kwargs.get("threads"))
        return real(*args, **kwargs)

    monkeypatch.setattr(native, "margin_lp", spy)
    # a temperature no other test uses: the first call is traced here whatever ran before
    for t in (1, 2):
        jaxstab.smooth_margin(p, 0.0123, options=SolverOptions(backend="native", threads=t))
    assert seen == [1, 2], seen  # each call gets its own thread count
