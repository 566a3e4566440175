"""The native CPU kernel (``backend="native"``) against the JAX kernel and two references.

References: scipy's HiGHS (``linprog``) on the margin LP as jaxstab.problems.grasp writes it, built (tests/_refs.py)
from the problem's arrays with nothing of jaxstab's normalization, with tight tolerances; and
jaxstab's JAX interior point (``backend="jax"``), whose verdicts must agree outside a band.

Tolerances (named once):

* ``EXACT_TOL`` 1e-8: the native kernel solves in float64 to a vertex, so its margin is the
  LP's to round-off; scipy's HiGHS with feasibility tolerances of 1e-10 on rows of order 100
  (N, N·m) is good to about 1e-9 in margin units, hence 1e-8 on every instance and 1e-9 for
  the median.
* ``F32_OUT_TOL`` 1e-6: the same margin returned in float32 (rounding, relative).
* ``JAX_F32_BAND`` 1e-3 / ``JAX_F32_TOL`` 1e-4: the JAX kernel in float32 promises a
  converged margin within ``10 * 1e-5 * (1 + |m|)``; verdicts are compared outside the band.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxstab import SolverOptions, Status, smooth_margin, solve_margin
from jaxstab.solvers.lp import native as _native
from jaxstab.solvers.reference.highs import highs_margin
from jaxstab.testing import random_grasp_problems

from _refs import _scipy_margin, _scipy_margins, compile_events  # noqa: F401  (shared reference)

EXACT_TOL = 1e-8
EXACT_MEDIAN_TOL = 1e-9
F32_OUT_TOL = 1e-6
JAX_F32_BAND = 1e-3
JAX_F32_TOL = 1e-4
FD_STEP = 1e-6
FD_TOL = 1e-5
#: one-sided differences of HiGHS's margin (step FD_STEP) agreeing to this: not at a kink. They
#: differ by about FD_STEP * |m''| on a smooth problem (margins of order 1, curvature of order
#: 1-10 here) plus HiGHS's round-off over the step (~1e-12 / 1e-6); at a kink by the jump.
FD_KINK_TOL = 1e-4

NATIVE = SolverOptions(backend="native")
JAX = SolverOptions(backend="jax")

# Held-out families: grips, arms (joints per arm), symmetric or not, torque offset or not.
FAMILIES = [
    (1, (6,), True, True),
    (2, (7, 7), False, True),
    (2, (6, 7), True, False),
    (3, (6, 7, 6), False, True),
]


def _family_id(f):
    k, dofs, sym, off = f
    return f"k{k}-{'x'.join(map(str, dofs))}-{'sym' if sym else 'asym'}-{'off' if off else 'nooff'}"


def _draw(seed, family, batch, dtype=np.float64):
    k, dofs, sym, off = family
    return random_grasp_problems(
        seed, batch, k, dofs, symmetric_limits=sym, torque_offset=off, dtype=dtype
    )


@pytest.mark.parametrize("family", FAMILIES, ids=[_family_id(f) for f in FAMILIES])
def test_native_float64_is_exact(family):
    p = _draw(1000 + len(family[1]), family, 300)
    with jax.enable_x64(True):
        sol = solve_margin(p, options=NATIVE)
    status = np.asarray(sol.status)
    assert np.all(status == Status.CONVERGED), np.bincount(status)
    ref = _scipy_margins(p, range(300))
    err = np.abs(np.asarray(sol.margin) - ref)
    assert np.median(err) <= EXACT_MEDIAN_TOL, np.median(err)
    assert np.max(err) <= EXACT_TOL, np.max(err)
    assert np.all((np.asarray(sol.margin) >= 0) == (ref >= 0))
    # the answers are a feasible, balanced point: G w + w_ext = 0, torques = J^T w + toff
    w = np.asarray(sol.wrenches)
    bal = np.einsum("bij,bj->bi", np.asarray(p.grasp_matrix), w) + np.asarray(p.external_wrench)
    assert np.max(np.abs(bal)) <= 1e-9 * (1 + np.max(np.abs(p.external_wrench)))
    toff = 0 if p.torque_offset is None else np.asarray(p.torque_offset)
    tq = np.einsum("bij,bj->bi", np.asarray(p.jacobian_t), w) + toff
    np.testing.assert_allclose(np.asarray(sol.torques), tq, atol=1e-9)


def _as_float32(p):
    return dataclasses.replace(
        p,
        **{
            f.name: None
            if getattr(p, f.name) is None
            else np.asarray(getattr(p, f.name), np.float32)
            for f in dataclasses.fields(p)
        },
    )


@pytest.mark.parametrize("family", FAMILIES, ids=[_family_id(f) for f in FAMILIES])
def test_native_float32_is_the_float64_margin_rounded(family):
    """float32 input is solved in float64 inside: its margin is the float64 one, rounded."""
    p32 = _as_float32(_draw(2000 + len(family[1]), family, 400))
    with jax.enable_x64(True):
        ref = np.asarray(solve_margin(p32, options=NATIVE).margin, np.float64)  # same data
    nat = solve_margin(p32, options=NATIVE)
    assert nat.margin.dtype == jnp.float32
    np.testing.assert_allclose(
        np.asarray(nat.margin, np.float64), ref, rtol=F32_OUT_TOL, atol=F32_OUT_TOL
    )


# The JAX kernel compiles for tens of seconds per shape on a CPU: one- and two-grip families.
@pytest.mark.parametrize("family", FAMILIES[:3], ids=[_family_id(f) for f in FAMILIES[:3]])
def test_jax_backend_agrees_with_native(family):
    """The JAX kernel in float32 agrees on every verdict outside its band and within its
    tolerance where it converged, and never reports a margin above the exact one."""
    p32 = _as_float32(_draw(2000 + len(family[1]), family, 400))
    with jax.enable_x64(True):
        ref = np.asarray(solve_margin(p32, options=NATIVE).margin, np.float64)
    jx = solve_margin(p32, options=JAX)
    m_jax = np.asarray(jx.margin, np.float64)
    conv = np.asarray(jx.status) == Status.CONVERGED
    assert np.mean(conv) >= 0.95
    assert np.max(np.abs(m_jax - ref)[conv] / (1 + np.abs(ref[conv]))) <= JAX_F32_TOL
    decided = np.abs(ref) > JAX_F32_BAND
    assert np.all(((m_jax >= 0) == (ref >= 0))[decided])
    # every JAX margin is a feasible point's, so never above the exact one beyond round-off
    assert np.all(m_jax <= ref + 10 * F32_OUT_TOL)


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["f32", "f64"])
def test_threads_are_bit_identical(dtype):
    p = _draw(31, FAMILIES[1], 1000, dtype)
    with jax.enable_x64(dtype == np.float64):
        one = solve_margin(p, options=SolverOptions(backend="native", threads=1))
        for threads in (2, 3, 7):
            many = solve_margin(p, options=SolverOptions(backend="native", threads=threads))
            for f in ("margin", "status", "wrenches", "torques", "iterations"):
                np.testing.assert_array_equal(
                    np.asarray(getattr(many, f)), np.asarray(getattr(one, f)), err_msg=f
                )


def test_traced_and_eager_agree_and_compose():
    """jit, vmap (one call over the whole batch), and the padded eager path give the same
    answers; jvp and grad run through the envelope-theorem rule."""
    p = _draw(41, FAMILIES[1], 24, np.float32)
    eager = solve_margin(p, options=NATIVE)
    pj = jax.tree_util.tree_map(jnp.asarray, p)
    jitted = jax.jit(lambda q: solve_margin(q, options=NATIVE).margin)(pj)
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(eager.margin))
    p3 = jax.tree_util.tree_map(lambda x: x.reshape((4, 6) + x.shape[1:]), pj)
    vm = jax.vmap(lambda q: solve_margin(q, options=NATIVE).margin)(p3)
    np.testing.assert_array_equal(np.asarray(vm).reshape(-1), np.asarray(eager.margin))
    g = jax.grad(lambda q: solve_margin(q, options=NATIVE).margin.sum())(pj)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))
    t = jax.tree_util.tree_map(jnp.ones_like, pj)
    _, dm = jax.jvp(lambda q: solve_margin(q, options=NATIVE).margin, (pj,), (t,))
    gdot = sum(
        jnp.sum(a * b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(t))
    )
    np.testing.assert_allclose(float(jnp.sum(dm)), float(gdot), rtol=1e-4)


@pytest.mark.parametrize(
    "field",
    [
        "grasp_matrix",
        "jacobian_t",
        "torque_hi",
        "torque_lo",
        "wrench_hi",
        "external_wrench",
        "torque_offset",
    ],
)
def test_gradient_matches_central_differences(field):
    """float64, problems whose optimum is unique (margins away from kinks): reverse mode
    against central differences of the native margin, entry by entry of one random
    direction per problem."""
    p = _draw(51, FAMILIES[1], 40)
    rng = np.random.default_rng(5)
    with jax.enable_x64(True):
        pj = jax.tree_util.tree_map(jnp.asarray, p)
        f = lambda q: solve_margin(q, options=NATIVE).margin
        g = np.asarray(getattr(jax.grad(lambda q: f(q).sum())(pj), field))
        base = np.asarray(getattr(p, field))
        d = rng.standard_normal(base.shape) * (np.abs(base) + 1e-2)
        plus = dataclasses.replace(p, **{field: base + FD_STEP * d})
        minus = dataclasses.replace(p, **{field: base - FD_STEP * d})
        fd = (np.asarray(f(plus)) - np.asarray(f(minus))) / (2 * FD_STEP)
    an = np.sum((g * d).reshape(g.shape[0], -1), axis=1)
    # A problem at a kink (a degenerate optimum) has one-sided derivatives that differ, and its
    # envelope gradient is one subgradient. Which problems sit at a kink is judged by HiGHS
    # (not the solver under test): its one-sided differences agree (to FD_KINK_TOL) on the
    # smooth ones, where the gradient must match, every one of them.
    h = lambda q: highs_margin(q, duals=False).margin  # noqa: E731
    h0 = h(p)
    fwd, bwd = (h(plus) - h0) / FD_STEP, (h0 - h(minus)) / FD_STEP
    smooth = np.abs(fwd - bwd) <= FD_KINK_TOL * (1 + np.abs(fwd))
    assert np.mean(smooth) >= 0.8, np.mean(smooth)  # the check is not vacuous
    ok = np.abs(fd - an) <= FD_TOL * (1 + np.abs(fd))
    assert ok[smooth].all(), (np.flatnonzero(smooth & ~ok), np.max(np.abs(fd - an)[smooth]))


def test_gradient_matches_jax_backend():
    """Where the optimum is unique, both backends' envelope gradients are the same."""
    p = _draw(61, FAMILIES[1], 60)
    with jax.enable_x64(True):
        pj = jax.tree_util.tree_map(jnp.asarray, p)
        gn = jax.grad(lambda q: solve_margin(q, options=NATIVE).margin.sum())(pj)
        gj = jax.grad(lambda q: solve_margin(q, options=JAX).margin.sum())(pj)
    a = np.asarray(gn.external_wrench)
    b = np.asarray(gj.external_wrench)
    close = np.all(np.abs(a - b) <= 1e-5 * (1 + np.abs(b)), axis=1)
    assert np.mean(close) >= 0.9, np.mean(close)


def test_status_codes_under_jit():
    """MAX_ITERATIONS (max_steps=1: a feasible point's margin, below the optimum),
    INVALID_INPUT (NaN inside jit), RANK_DEFICIENT (a grasp matrix of rank 3 whose external
    wrench is in its range) and INFEASIBLE (the same with an external torque it cannot
    balance), with their margin semantics."""
    p = _draw(71, FAMILIES[1], 8)
    with jax.enable_x64(True):
        pj = jax.tree_util.tree_map(jnp.asarray, p)
        full = jax.jit(lambda q: solve_margin(q, options=NATIVE))(pj)
        short = jax.jit(
            lambda q: solve_margin(q, options=SolverOptions(backend="native", max_steps=1))
        )(pj)
        assert np.all(np.asarray(short.status) == Status.MAX_ITERATIONS)
        assert np.all(np.asarray(short.margin) <= np.asarray(full.margin) + 1e-12)
        bad = dataclasses.replace(pj, torque_hi=pj.torque_hi.at[3, 0].set(jnp.nan))
        out = jax.jit(lambda q: solve_margin(q, options=NATIVE))(bad)
        st = np.asarray(out.status)
        assert st[3] == Status.INVALID_INPUT and np.all(st[np.arange(8) != 3] == Status.CONVERGED)
        for x in (out.margin, out.wrenches, out.torques):
            assert np.all(np.isfinite(np.asarray(x)))
        # rank 3: every column of G moves only forces (torque rows zero)
        G = np.array(p.grasp_matrix)
        G[:, 3:, :] = 0.0
        consistent = np.array(p.external_wrench)
        consistent[:, 3:] = 0.0
        rd = dataclasses.replace(p, grasp_matrix=G, external_wrench=consistent)
        unbalanced = consistent + np.array([0.0, 0.0, 0.0, 1.0, -2.0, 0.5])
        inc = dataclasses.replace(p, grasp_matrix=G, external_wrench=unbalanced)
        s_rd = np.asarray(
            jax.jit(lambda q: solve_margin(q, options=NATIVE).status)(
                jax.tree_util.tree_map(jnp.asarray, rd)
            )
        )
        s_in = jax.jit(lambda q: solve_margin(q, options=NATIVE))(
            jax.tree_util.tree_map(jnp.asarray, inc)
        )
    assert np.all(s_rd == Status.RANK_DEFICIENT)
    assert np.all(np.asarray(s_in.status) == Status.INFEASIBLE)
    assert np.all(np.asarray(s_in.margin) == np.finfo(np.float64).min)


def test_eager_batch_sizes_compile_no_program():
    """300 eager calls with batch sizes from 1 to 50,000 compile no XLA program at all (the
    eager path calls the kernel on the host arrays with ctypes), and each answers exactly as
    the jitted FFI call of the same kernel on its batch."""
    rng = np.random.default_rng(0)
    sizes = np.unique(np.exp(rng.uniform(0, np.log(50_000), 300)).astype(int))
    pool = _draw(81, FAMILIES[1], int(sizes.max()), np.float32)
    solve_margin(jax.tree_util.tree_map(lambda a: a[:1], pool), options=NATIVE)  # (imports)
    # no trace, lowering, XLA compile or persistent-cache hit (which emits no compile event)
    with compile_events() as events:
        for k in sizes:
            sub = jax.tree_util.tree_map(lambda a: a[:k], pool)
            sol = solve_margin(sub, options=NATIVE)
            assert sol.margin.shape == (k,)
    assert not events, dict(events)
    # the host call and the FFI handler (jit) run the same code: bit-identical answers
    for k in (1, 63, 1000):
        sub = jax.tree_util.tree_map(lambda a: a[:k], pool)
        eager = solve_margin(sub, options=NATIVE)
        jitted = jax.jit(lambda q: solve_margin(q, options=NATIVE))(
            jax.tree_util.tree_map(jnp.asarray, sub)
        )
        for f in ("margin", "wrenches", "torques", "status", "iterations"):
            np.testing.assert_array_equal(
                np.asarray(getattr(eager, f)), np.asarray(getattr(jitted, f)), err_msg=f
            )


def test_unavailable_backend_names_the_fix(monkeypatch):
    def missing():
        raise _native.NativeUnavailable("not built")

    monkeypatch.setattr(_native, "load_library", missing)
    with pytest.raises(_native.NativeUnavailable):
        solve_margin(_draw(1, FAMILIES[1], 2), options=NATIVE)
    with pytest.raises(ValueError, match="backend"):
        SolverOptions(backend="c++")


def test_smooth_margin_matches_jax_backend():
    """The smooth margin runs the same Newton method in both kernels: values and envelope
    gradients agree to float64 round-off amplified by the Newton stopping rule (1e-8)."""
    p = _draw(91, FAMILIES[1], 40)
    with jax.enable_x64(True):
        pj = jax.tree_util.tree_map(jnp.asarray, p)
        f = lambda opts: lambda q: smooth_margin(q, 0.01, options=opts).sum()
        vn, gn = jax.value_and_grad(f(NATIVE))(pj)
        vj, gj = jax.value_and_grad(f(JAX))(pj)
        lp = np.asarray(solve_margin(p, options=NATIVE).margin)
        sm = np.asarray(smooth_margin(p, 0.01, options=NATIVE))
    np.testing.assert_allclose(float(vn), float(vj), rtol=1e-8)
    for a, b in zip(jax.tree_util.tree_leaves(gn), jax.tree_util.tree_leaves(gj)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-8)
    # margin - T log(2p + 1) <= smooth <= margin (p = 26 limit rows here)
    assert np.all(sm <= lp + 1e-12)
    assert np.all(sm >= lp - 0.01 * np.log(2 * 26 + 1) - 1e-12)


def test_portable_and_avx2_builds_agree(tmp_path):
    """Both builds of the library (the portable one and, on x86-64, the AVX2 + FMA one loaded
    where the CPU has them) give the same answers to round-off; each process loads one, so
    the portable build runs in a child process."""
    import importlib.util
    import subprocess
    import sys

    spec = importlib.util.find_spec("jaxstab._native_lib")
    assert spec is not None and spec.origin, "the portable build is missing"
    p = _draw(95, FAMILIES[1], 200)
    np.savez(tmp_path / "p.npz", **{f.name: getattr(p, f.name) for f in dataclasses.fields(p)})
    script = (
        "import sys, numpy as np, jax\n"
        "jax.config.update('jax_enable_x64', True)\n"
        "from jaxstab import GraspProblem, SolverOptions, solve_margin\n"
        "from jaxstab.solvers.lp import native as _native\n"
        "d = np.load(sys.argv[1])\n"
        "sol = solve_margin(GraspProblem(**{k: d[k] for k in d.files}), "
        "options=SolverOptions(backend='native'))\n"
        "np.save(sys.argv[2], np.asarray(sol.margin))\n"
        "print(_native.library_path())\n"
    )
    env = dict(os.environ, JAXSTAB_NATIVE_LIB=spec.origin)
    out = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "p.npz"), str(tmp_path / "m.npy")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == spec.origin
    with jax.enable_x64(True):
        here = np.asarray(solve_margin(p, options=NATIVE).margin)
    np.testing.assert_allclose(np.load(tmp_path / "m.npy"), here, rtol=0, atol=1e-11)


UNITS = ("margin_lp", "lp_family", "lp_smooth", "ffi", "contact_socp", "contact_ffi", "ik_dls")


def test_each_library_holds_only_its_own_build():
    """Every translation unit of the portable library was compiled portable, and every unit
    of the AVX2 library for AVX2 + FMA (csrc/isa_probe.h): setup.py compiles the same
    sources twice, and a build that let one library link the other's objects (as
    setuptools' parallel build of extensions into one folder once did) gave an "AVX2"
    library running portable code 4-6x slower, or a portable one that needs AVX2, while
    every answer stayed right."""
    import ctypes
    import importlib.util
    import platform

    expected = {"jaxstab._native_lib": 0}
    if platform.machine().lower() in ("x86_64", "amd64"):
        expected["jaxstab._native_lib_avx2"] = 1
    for name, level in expected.items():
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin, f"{name} is not built"
        lib = ctypes.CDLL(spec.origin)  # loading runs no AVX2 code: fine on any x86-64
        got = {u: getattr(lib, f"jaxstab_isa_{u}")() for u in UNITS}
        assert got == {u: level for u in UNITS}, (name, got)
