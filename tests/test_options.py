"""SolverOptions' method objects, the old keywords, and the solve front end's protocol pieces
(status priority, the grasp LP's preparation in NumPy and in JAX)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxstab
from jaxstab import ActiveSet, ExecutionOptions, InteriorPoint, SmoothNewton, SolverOptions
from jaxstab.solvers import pipeline
from jaxstab.solvers.lp import solve as lp_solve
from jaxstab.solvers.socp import solve as socp_solve
from jaxstab.solvers.status import Status, status_codes


def test_old_keywords_map_onto_the_method_objects():
    old = SolverOptions(max_iterations=7, max_steps=3, newton_iterations=9, chunk_size=16)
    new = SolverOptions(
        interior_point=InteriorPoint(max_iterations=7),
        active_set=ActiveSet(max_steps=3),
        smooth_newton=SmoothNewton(newton_iterations=9),
        execution=ExecutionOptions(chunk_size=16),
    )
    assert old == new and hash(old) == hash(new)
    assert (old.max_iterations, old.max_steps, old.newton_iterations) == (7, 3, 9)
    assert old.chunk_size == 16
    assert SolverOptions() == SolverOptions(max_iterations=40, max_steps=1000)


def test_each_method_has_only_its_own_fields():
    assert [f.name for f in dataclasses.fields(InteriorPoint)] == ["max_iterations"]
    assert [f.name for f in dataclasses.fields(ActiveSet)] == ["max_steps"]
    assert [f.name for f in dataclasses.fields(SmoothNewton)] == ["newton_iterations"]
    names = {f.name for f in dataclasses.fields(SolverOptions)}
    assert not names & {"max_iterations", "max_steps", "newton_iterations", "chunk_size"}


def test_threads_stay_out_of_the_identity_and_replace_works():
    a = SolverOptions(backend="native", threads=1)
    b = SolverOptions(backend="native", threads=2)
    assert a == b and hash(a) == hash(b)
    c = dataclasses.replace(a, tolerance=1e-6)
    assert c.tolerance == 1e-6 and c.threads == 1 and c.active_set == a.active_set
    assert a.with_execution(threads=3).threads == 3


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(max_steps=0), ValueError, "max_steps"),
        (dict(max_iterations=0), ValueError, "max_iterations"),
        (dict(active_set=ActiveSet(), max_steps=5), TypeError, "together"),
        (dict(interior_point=ActiveSet()), ValueError, "InteriorPoint"),
        (dict(execution=3), ValueError, "ExecutionOptions"),
        (dict(backend="gpu"), ValueError, "backend"),
        (dict(foo=1), TypeError, "foo"),
    ],
)
def test_bad_options_are_refused(kwargs, error, match):
    with pytest.raises(error, match=match):
        SolverOptions(**kwargs)


def test_execution_keywords_refine_a_given_execution():
    o = SolverOptions(execution=ExecutionOptions(chunk_size=8), threads=2)
    assert (o.chunk_size, o.threads) == (8, 2)


def test_status_priority():
    t, f = jnp.array([True]), jnp.array([False])
    code = lambda **kw: int(status_codes(**kw)[0])
    base = dict(infeasible=f, invalid=f)
    assert code(converged=t, numerical=t, **base) == Status.CONVERGED
    assert code(converged=f, numerical=f, **base) == Status.MAX_ITERATIONS
    assert code(converged=f, numerical=t, **base) == Status.NUMERICAL_ERROR
    assert code(converged=t, numerical=f, rank_deficient=t, **base) == Status.RANK_DEFICIENT
    assert code(converged=t, numerical=f, infeasible=t, invalid=f, rank_deficient=t) == 3
    assert code(converged=t, numerical=t, infeasible=t, invalid=t) == Status.INVALID_INPUT


def test_grasp_preparation_is_one_implementation_in_numpy_and_jax():
    p = jaxstab.testing.random_grasp_problems(3, 5, n_grips=2, dofs=(7, 7))
    batch_np, m, n, dt_np, flat_np = lp_solve.prepare(p, np)
    batch_j, m2, n2, dt_j, flat_j = lp_solve.prepare(p, jnp)
    assert (batch_np, m, n, dt_np) == (batch_j, m2, n2, dt_j)
    for a, b in zip(flat_np, flat_j):
        assert isinstance(a, np.ndarray)
        np.testing.assert_array_equal(a, np.asarray(b))


def test_kinds_are_hashable_static_arguments():
    assert hash(lp_solve.GraspKind()) == hash(lp_solve.GraspKind(None))
    assert socp_solve.ContactKind("pyramid", 6).sides == 6
    assert socp_solve.ContactKind("exact", 6).sides == 0
    prep = pipeline.Prepared((2, 3), np.dtype(np.float32), (), (1, 2))
    assert prep.total == 6
