"""Tests of the batch-last building blocks: ``_linalg`` against numpy's LAPACK solvers, and
``_batching.iterate_shrinking`` against running every problem in the full batch.

Tolerances: LINALG_TOL, relative error of a solve of a well-conditioned float64 system
(condition number below 1e3 by construction) against ``numpy.linalg.solve``: 1e-10 [seen 1e-14];
VERTEX_TOL, below.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxstab.solvers import batching as _batching
from jaxstab.solvers import linalg as _linalg


@pytest.fixture(autouse=True)
def _x64():
    """float64 for each test of this module only (not for the whole process: the other
    modules' tests may share one)."""
    with jax.enable_x64(True):
        yield


LINALG_TOL = 1e-10
# The crossover vertex's margin against HiGHS (float64, default tolerances) [seen 1e-14].
VERTEX_TOL = 1e-9


def _nested(a):
    """(B, d, d) -> nested lists of (B,) arrays."""
    return [[jnp.asarray(a[:, i, j]) for j in range(a.shape[2])] for i in range(a.shape[1])]


def _well_conditioned(rng, batch, dim):
    # random orthogonal times singular values in [1, 1e3] times orthogonal
    q1, _ = np.linalg.qr(rng.normal(size=(batch, dim, dim)))
    q2, _ = np.linalg.qr(rng.normal(size=(batch, dim, dim)))
    sv = 10.0 ** rng.uniform(0, 3, size=(batch, dim))
    return np.einsum("bij,bj,bjk->bik", q1, sv, q2)


@pytest.mark.parametrize("iterations", [6, 12])
def test_vertex_crossover_is_optimal_where_it_passes(iterations):
    """The polish's crossover (``lp.polish.crossover_vertex``): from an interior point stopped early,
    the vertex of the rows with the largest multipliers, solved by one LU per problem. Where
    it passes its KKT check it is the optimum: its margin equals HiGHS's to VERTEX_TOL; every
    finite vertex is a primal point, so its margin never exceeds HiGHS's by more than that."""
    from jaxstab import SolverOptions
    from jaxstab.solvers.lp import polish, solve
    from jaxstab.solvers.reference.highs import highs_margin
    from jaxstab.testing import random_grasp_problems

    p = random_grasp_problems(21, 256, 2, (7, 7), dtype=np.float64)
    arrays = solve.sanitize(*solve.prepare_jax(p)[4])
    kernel = solve.jax_kernel(SolverOptions(backend="jax", chunk_size=256), 1e-10)
    setup, data, st = jax.jit(kernel.init)(arrays)
    step = jax.jit(lambda d, s: kernel.step(d)(s))
    for _ in range(iterations):
        st = step(data, st)
    guess = polish.VertexGuess(z=[], s=st.s, lu=st.lu, ll=st.ll, lc=st.lc)
    zv, sv, ok, better = jax.jit(lambda g: polish.crossover_vertex(data, g, 1e-10))(guess)
    sv, ok = np.asarray(sv), np.asarray(ok)
    h = np.asarray(highs_margin(p).margin)
    assert ok.mean() >= (0.3 if iterations == 6 else 0.9), ok.mean()  # not vacuous
    np.testing.assert_allclose(sv[ok], h[ok], atol=VERTEX_TOL, rtol=0)
    finite = np.isfinite(sv)
    assert np.all(sv[finite] <= h[finite] + VERTEX_TOL)


def test_cholesky_solve_matches_numpy():
    rng = np.random.default_rng(0)
    m = _well_conditioned(rng, 32, 5)
    spd = np.einsum("bij,bkj->bik", m, m)
    b = rng.normal(size=(32, 5))
    L = _linalg.cholesky(_nested(spd), 0.0)
    x = np.stack(_linalg.cholesky_solve(L, [jnp.asarray(b[:, i]) for i in range(5)]), 1)
    ref = np.linalg.solve(spd, b[..., None])[..., 0]
    err = np.max(np.abs(x - ref), axis=1) / np.max(np.abs(ref), axis=1)
    assert np.max(err) <= 1e3 * LINALG_TOL  # cond(spd) = cond(m)^2, up to 1e6


def _countdown(work):
    """A toy batch: each problem needs work[i] iterations; the state records how many it ran,
    and accumulates a value that depends on the batch data (so that a mix-up of problems
    between batches shows)."""
    data = {"w": jnp.asarray(work, jnp.int32), "x": jnp.arange(len(work), dtype=jnp.float64)}
    state = {
        "left": jnp.asarray(work, jnp.int32),
        "ran": jnp.zeros(len(work), jnp.int32),
        "acc": jnp.zeros(len(work), jnp.float64),
    }

    def make_step(data):
        def step(st):
            go = st["left"] > 0
            step = go.astype(jnp.int32)
            return {
                "left": st["left"] - step,
                "ran": st["ran"] + step,
                "acc": st["acc"] + jnp.where(go, data["x"], 0.0),
            }

        return step

    return make_step, (lambda st: st["left"] > 0), data, state


@pytest.mark.parametrize("first", [0, 3, 100])
@pytest.mark.parametrize("batch", [1, 7, 64, 1000])
def test_iterate_shrinking_runs_each_problem_its_own_iterations(batch, first):
    rng = np.random.default_rng(batch)
    # a long tail: most need 4-6 iterations, a few up to 40
    work = np.where(
        rng.random(batch) < 0.05, rng.integers(10, 41, batch), rng.integers(4, 7, batch)
    )
    make_step, running, data, state = _countdown(work)
    out = jax.jit(lambda d, s: _batching.iterate_shrinking(make_step, running, d, s, first=first))(
        data, state
    )
    np.testing.assert_array_equal(out["ran"], work)
    np.testing.assert_array_equal(out["left"], 0)
    np.testing.assert_array_equal(out["acc"], work * np.arange(batch, dtype=float))


def test_iterate_shrinking_with_nothing_to_do():
    make_step, running, data, state = _countdown(np.zeros(16, int))
    out = _batching.iterate_shrinking(make_step, running, data, state)
    np.testing.assert_array_equal(out["ran"], 0)
