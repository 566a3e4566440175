"""The fused GPU interior point (jaxstab.solvers.lp.fused) against the XLA interior point.

The kernel's arithmetic (row lists, one lane per problem) runs here as plain JAX on the CPU
(``mode="xla"``) on dual-arm problems, and through Pallas' interpreter (``mode="interpret"``)
on small ones, padding included: on a GPU the same body is compiled by Triton
(``benchmarks/gpu_fused.py`` compares it there).
"""

import jax
import numpy as np
import pytest

import jaxstab
from jaxstab.solvers.lp import fused, ipm
from jaxstab.solvers.lp import solve as lp_solve
from jaxstab.solvers.options import SolverOptions

OPTS = SolverOptions(backend="jax")


def _setup(problem):
    _, _, _, _, arrays = lp_solve.prepare_jax(problem)
    return lp_solve.chunk_setup(lp_solve.to_batch_last(lp_solve.sanitize(*arrays)))[1]


def _both(problem, tol, mode, config=None):
    @jax.jit
    def run(problem):
        setup = _setup(problem)
        a, ca = ipm.interior_point(setup, OPTS, tol)
        b, cb = fused.fused_ipm(setup, OPTS, tol, config=config, mode=mode)
        return (a.s, ca, a.iters, a.bad), (b.s, cb, b.iters, b.bad)

    return [[np.asarray(x) for x in out] for out in run(problem)]


@pytest.mark.parametrize(
    "dtype,tol,margin_tol", [(np.float32, 1e-5, 2e-6), (np.float64, 1e-10, 1e-12)]
)
def test_row_lists_match_the_xla_interior_point(dtype, tol, margin_tol):
    with jax.enable_x64(dtype == np.float64):
        # dual arm (26 limit rows) in float32; smaller arms in float64, for the suite's time
        dofs = (7, 7) if dtype == np.float32 else (2, 3)
        problem = jaxstab.testing.random_grasp_problems(3, 96, dofs=dofs, dtype=dtype)
        (s0, c0, i0, b0), (s1, c1, i1, b1) = _both(problem, tol, "xla")
    assert s1.dtype == dtype
    # the same iterations, up to the association of sums over rows
    np.testing.assert_allclose(s1, s0, rtol=0, atol=margin_tol)
    assert np.mean(i0 == i1) >= 0.95, (i0, i1)
    assert np.mean(c0 == c1) >= 0.95
    assert not b1.any()


def test_pallas_interpreter_pads_and_matches():
    # 2 grips, one joint each: a small kernel for the interpreter; 20 problems in blocks of 8
    problem = jaxstab.testing.random_grasp_problems(5, 20, dofs=(1, 1), dtype=np.float32)
    config = fused.FusedConfig(block=8, num_warps=1, reload=True)
    (s0, c0, i0, _), (s1, c1, i1, _) = _both(problem, 1e-5, "interpret", config)
    assert s1.shape == (20,)
    np.testing.assert_allclose(s1, s0, rtol=0, atol=2e-6)
    assert np.mean(i0 == i1) >= 0.9
    assert np.mean(c0 == c1) >= 0.9


def test_block_must_be_a_power_of_two():
    problem = jaxstab.testing.random_grasp_problems(0, 4, dofs=(1, 1), dtype=np.float32)
    with pytest.raises(ValueError, match="power of two"):
        _both(problem, 1e-5, "interpret", fused.FusedConfig(block=12))
    with pytest.raises(ValueError, match="mode"):
        fused.fused_iterations(
            _setup(problem), None, max_it=1, tol=1e-5, floor_rel=1e-7, dual_feedback=False,
            mode="gpu",
        )  # fmt: skip
