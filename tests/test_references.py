"""The references themselves: the grasp-LP references (all HiGHS underneath) held against a
solver that is not HiGHS, and the vectorized contact-model builder of the benchmarks held
against the per-problem one."""

import numpy as np
import pytest

import jaxstab
from jaxstab.solvers.reference.clarabel import build, build_batch, reference_margin
from jaxstab.solvers.reference.highs import highs_margin
from jaxstab.testing import random_contact_problems, random_grasp_problems

from _refs import clarabel_grasp_margins, scipy_grasp_margins

# Clarabel (an interior point, tolerances 1e-10) against the simplex references on the same LPs:
# measured 2.6e-11 at most on 300 random dual-arm and three-grip problems (rows of order
# 10-100 N); 1e-8 leaves room for the interior point's last digits.
CLARABEL_LP_TOL = 1e-8


@pytest.mark.parametrize(
    "k,dofs,symmetric", [(2, (7, 7), True), (3, (6, 7, 6), False), (1, (7,), False)]
)
def test_grasp_references_agree_with_a_solver_that_is_not_highs(k, dofs, symmetric):
    p = random_grasp_problems(17 + k, 24, k, dofs, symmetric_limits=symmetric)
    h = highs_margin(p).margin
    s = scipy_grasp_margins(p)
    c = clarabel_grasp_margins(p)
    assert 0 < (s >= 0).sum() < len(s)  # both verdicts present
    np.testing.assert_allclose(h, s, rtol=0, atol=CLARABEL_LP_TOL)
    np.testing.assert_allclose(c, s, rtol=0, atol=CLARABEL_LP_TOL)
    clear = np.abs(s) > CLARABEL_LP_TOL
    np.testing.assert_array_equal(c[clear] >= 0, s[clear] >= 0)


def test_clarabel_grasp_reference_reports_infeasible():
    # A balance no grip can take (the grasp matrix zeroed): the LP is infeasible.
    p = random_grasp_problems(3, 2, 2, (7, 7))
    p = jaxstab.GraspProblem(
        grasp_matrix=np.zeros_like(np.asarray(p.grasp_matrix)),
        jacobian_t=p.jacobian_t,
        torque_lo=p.torque_lo,
        torque_hi=p.torque_hi,
        wrench_lo=p.wrench_lo,
        wrench_hi=p.wrench_hi,
        external_wrench=p.external_wrench,
        torque_offset=p.torque_offset,
    )
    assert np.all(clarabel_grasp_margins(p) == -np.inf)
    assert np.all(scipy_grasp_margins(p) == -np.inf)


@pytest.mark.parametrize(
    "kw",
    [dict(c=8, grips=2), dict(c=5, grips=1, fmax=True, torque_rows=4), dict(c=3)],
    ids=["8c2g", "5c1g_fmax_torques", "3c"],
)
@pytest.mark.parametrize("cone", ["exact", "pyramid"])
def test_contact_build_batch_is_build_stacked(kw, cone):
    # build_batch (the benchmarks' vectorized model building) writes build's program, row for
    # row, for every problem of the batch; the 3-D tangent-basis cones solve to the same margins.
    kw = random_contact_problems(np.random.default_rng(4), 12, **kw)
    p = {k: np.asarray(v, np.float64) for k, v in kw.items() if v is not None}
    bb = build_batch(p, cone, 8)
    for i in range(12):
        d = build({k: v[i] for k, v in p.items()}, cone, 8)
        A = np.vstack([d["A_eq"], d["A_in"]] + [a for a, _ in d["socs"]])
        b = np.concatenate([d["b_eq"], d["b_in"]] + [x for _, x in d["socs"]])
        np.testing.assert_array_equal(bb["A"][i], A)
        np.testing.assert_array_equal(bb["b"][i], b)
    if cone == "exact":
        import clarabel
        from scipy import sparse

        d3 = build_batch(p, cone, 8, soc_dim=3)
        ref = reference_margin(jaxstab.ContactProblem(**p), cone=cone).raw_margin
        nv = d3["nv"]
        q = np.eye(nv)[-1] * -1.0
        cones = [clarabel.ZeroConeT(6), clarabel.NonnegativeConeT(d3["n_in"])]
        cones += [clarabel.SecondOrderConeT(3)] * d3["n_soc"]
        st = clarabel.DefaultSettings()
        st.verbose = False
        for i in range(12):
            sol = clarabel.DefaultSolver(
                sparse.csc_matrix((nv, nv)), q, sparse.csc_matrix(d3["A"][i]), d3["b"][i], cones, st
            ).solve()
            assert str(sol.status) == "Solved"
            # default tolerances (1e-8) against the reference's 1e-10
            assert abs(sol.x[-1] - ref[i]) <= 1e-6, (i, sol.x[-1], ref[i])


def test_compile_events_count_what_a_compile_listener_misses(tmp_path):
    # The "compiles nothing" tests (test_solver, test_native) count with compile_events: a
    # trace that compiles nothing (eval_shape, or a retrace whose executable is reused) emits no
    # backend-compile event; a persistent-cache hit is counted as one by its own event too.
    import jax
    import jax.numpy as jnp

    from _refs import compile_events

    f = lambda x: jnp.sin(x) * 2.0 + 1.0  # noqa: E731
    jf = jax.jit(f)
    jf(jnp.ones(3))
    compiles = []

    def listener(name, *args, **kwargs):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        with compile_events() as events:
            jax.eval_shape(f, jnp.ones(3))
            jf(jnp.ones(3))  # cached: nothing
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == []  # the old count: nothing seen
    assert events["/jax/core/compile/jaxpr_trace_duration"] == 1, dict(events)
    with compile_events() as events:
        jf(jnp.ones(3))
    assert not events, dict(events)
    # a persistent-cache hit after the in-memory caches are cleared
    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
    before = {n: getattr(jax.config, n) for n in names}
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
        g = lambda x: jnp.cos(x) * 3.0  # noqa: E731
        jax.jit(g)(jnp.ones(4)).block_until_ready()
        jax.clear_caches()
        with compile_events() as events:
            jax.jit(g)(jnp.ones(4)).block_until_ready()
        assert events["/jax/compilation_cache/cache_hits"] >= 1, dict(events)
    finally:
        for n, v in before.items():
            jax.config.update(n, v)


def test_modules_leave_x64_off_for_the_process():
    # Each test module may share a process with the others: none may turn float64 on for all
    # (test_linalg once did, at import). Importing every test module leaves it off.
    import importlib
    import pathlib

    import jax

    for path in sorted(pathlib.Path(__file__).parent.glob("test_*.py")):
        importlib.import_module(path.stem)
        assert not jax.config.jax_enable_x64, path.name
