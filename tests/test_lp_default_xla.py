"""The JAX interior point of the grasp-margin LP compiled with XLA's default flags.

The other modules compile with the tests' quick flags (``tests/conftest.py``); ``make test``
runs this one with ``JAXSTAB_TEST_XLA=default`` (``tools/run_test_modules.py``,
``DEFAULT_XLA``), as a user's program is built. Reference: scipy's HiGHS on its own model
(``tests/_refs.py``).

Tolerances: a CONVERGED margin is within ``10 * tolerance * (1 + |m|)`` of the exact one
(``jaxstab.Status``; tolerance 1e-5 in float32, 1e-10 in float64), plus the rounding of
float32 data (~1e-6 here): F32_TOL 2e-4, F64_TOL 1e-8 (both relative to ``1 + |m|``).
"""

from __future__ import annotations

import os
import sys

import jax
import numpy as np
import pytest

from jaxstab import SolverOptions, Status, solve_margin
from jaxstab.testing import random_grasp_problems

from _refs import scipy_grasp_margins

F32_TOL = 2e-4
F64_TOL = 1e-8
JAX = SolverOptions(backend="jax")


def test_make_test_runs_this_module_with_default_flags():
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    try:
        import run_test_modules
    finally:
        sys.path.pop(0)
    assert os.path.basename(__file__) in run_test_modules.DEFAULT_XLA


# float32 (the accelerators' default) in the default run; float64 under -m slow (each dtype
# compiles its program with XLA's default flags: about 1.5 min on two busy cores)
@pytest.mark.parametrize(
    "dtype",
    [np.float32, pytest.param(np.float64, marks=pytest.mark.slow)],
    ids=["f32", "f64"],
)
def test_jax_interior_point_against_reference(dtype):
    p = random_grasp_problems(61, 48, 2, (7, 7), symmetric_limits=False, dtype=dtype)
    ref = scipy_grasp_margins(p)
    with jax.enable_x64(dtype == np.float64):
        sol = solve_margin(p, options=JAX)
    m = np.asarray(sol.margin, np.float64)
    status = np.asarray(sol.status)
    tol = F32_TOL if dtype == np.float32 else F64_TOL
    conv = status == Status.CONVERGED
    assert np.mean(conv) >= 0.9, np.unique(status, return_counts=True)
    np.testing.assert_array_less(np.abs(m - ref)[conv], tol * (1 + np.abs(ref[conv])))
    # every margin is an attained value (a lower bound), and verdicts agree away from 0
    assert np.all(m <= ref + tol * (1 + np.abs(ref)))
    away = np.abs(ref) > tol
    np.testing.assert_array_equal(np.asarray(sol.stable)[away], ref[away] >= 0)
