"""The JAX contact kernel's batch layouts (``backend="jax"``): packed rounds across chunks,
compaction, host threads, chunk sizes, ``jit``, ``vmap`` and ``grad`` through them. Every
layout must leave each problem's answer as it is (bit for bit where the arithmetic is the
same, to float32 round-off where the layout changes it). Apart from tests/test_contact.py so
that the two modules, each mostly XLA compilation of the kernel, run side by side."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jaxstab
from jaxstab import ContactProblem, solve_contact_margin
from jaxstab.testing import random_contact_problems as random_problems
from jaxstab.solvers.reference.clarabel import reference_margin
from jaxstab.solvers.socp import solve as _solve

from test_contact import EXACT_TOL_F32, JAX, _prob


#: the layouts below share one family and one chunk size, so that they compile few programs:
#: 24 problems with a grip in chunks of 5 (12 problems: three chunks, split by two host
#: threads into two parts of two chunks, the second padded)
OPTS5 = jaxstab.SolverOptions(backend="jax", chunk_size=5)


def _family():
    return _prob(random_problems(np.random.default_rng(4), 24, grips=1))


def _take(prob, sl, shape=(-1,)):
    """The problems ``sl`` of ``prob``, their batch reshaped to ``shape``."""
    return ContactProblem(
        **{
            k: None if v is None else np.asarray(v)[sl].reshape(shape + np.shape(v)[1:])
            for k, v in vars(prob).items()
        }
    )


def test_jit_vmap_and_batch_shapes():
    """Batch shapes, ``jit`` on arguments and on closed-over arrays, and packed rounds over
    chunks smaller than the batch against the native kernel (float64 inside)."""
    prob = _take(_family(), slice(0, 12), (3, 4))
    sol = solve_contact_margin(prob, options=OPTS5)
    assert sol.margin.shape == (3, 4) and sol.forces.shape == (3, 4, 6, 3)
    jitted = jax.jit(lambda p: solve_contact_margin(p, options=OPTS5).margin)(prob)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(sol.margin), atol=1e-6)
    native = solve_contact_margin(prob, options=jaxstab.SolverOptions(backend="native"))
    conv = np.asarray(sol.status) == jaxstab.Status.CONVERGED
    assert np.mean(conv) >= 0.9
    np.testing.assert_allclose(
        np.asarray(sol.margin)[conv], np.asarray(native.margin)[conv], atol=EXACT_TOL_F32
    )
    # inside jit, on concrete JAX arrays closed over: traced, not split, and it works
    pj = ContactProblem(**{k: None if v is None else jnp.asarray(v) for k, v in vars(prob).items()})
    traced = jax.jit(lambda: solve_contact_margin(pj, options=OPTS5).margin)()
    np.testing.assert_allclose(np.asarray(traced), np.asarray(sol.margin), atol=EXACT_TOL_F32)


def test_vmap_and_grad_through_the_packed_rounds():
    """``jax.vmap`` and ``jax.grad`` reach the packed rounds: vmap over two batches of 12 is
    bit-identical to a call on each, and the gradient of the packed rounds agrees with the
    native kernel's (float64 inside, no chunks) up to the float32 tolerance."""
    prob = _family()
    fields = [k for k, v in vars(prob).items() if v is not None]

    def margins(*arrays):
        sol = solve_contact_margin(ContactProblem(**dict(zip(fields, arrays))), options=OPTS5)
        return sol.margin, sol.status, sol.iterations

    stacked = [
        jnp.asarray(getattr(prob, k)).reshape((2, 12) + np.shape(getattr(prob, k))[1:])
        for k in fields
    ]
    vm = jax.vmap(margins)(*stacked)
    for i in range(2):
        one = solve_contact_margin(_take(prob, slice(12 * i, 12 * (i + 1))), options=OPTS5)
        # statuses and iterations equal; margins equal to float32 round-off: the certificate
        # (issue 25) keeps the best of several points, and a 1e-7 difference of layout
        # (vmapped chunks fuse differently) can pick another one (seen: 1-3 of 24, <= 1e-7)
        np.testing.assert_allclose(np.asarray(vm[0][i]), np.asarray(one.margin), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(vm[1][i]), np.asarray(one.status))
        np.testing.assert_array_equal(np.asarray(vm[2][i]), np.asarray(one.iterations))

    small = _take(prob, slice(0, 12), (3, 4))

    def total(w, options):
        p = ContactProblem(**dict(vars(small), external_wrench=w))
        return jnp.sum(solve_contact_margin(p, options=options).margin)

    w = jnp.asarray(small.external_wrench)
    g_packed = np.asarray(jax.grad(total)(w, OPTS5))
    g_native = np.asarray(jax.grad(total)(w, jaxstab.SolverOptions(backend="native")))
    assert np.all(np.isfinite(g_packed)) and np.max(np.abs(g_native)) > 0
    np.testing.assert_allclose(g_packed, g_native, atol=EXACT_TOL_F32)


def test_running_first_is_the_stable_partition():
    """The permutation that packs the running problems between rounds is numpy's stable
    argsort of ``~running`` (all running, none running, and random masks)."""
    from jaxstab.solvers.batching import running_first

    rng = np.random.default_rng(3)
    for running in (
        np.ones(7, bool),
        np.zeros(7, bool),
        rng.random(1000) < 0.3,
        rng.random(97) < 0.9,
    ):
        order = np.asarray(running_first(jnp.asarray(running)))
        np.testing.assert_array_equal(order, np.argsort(~running, kind="stable"))


def test_threads_keep_every_answer_bit_for_bit_across_rounds():
    """Host threads split the batch into parts, and each part packs its running problems
    into full chunks round by round, so a problem's chunk-mates differ with the thread count;
    its own arithmetic does not (20 problems in four chunks of 5: packed across the four in
    one thread, within two parts of two in two threads)."""
    prob = _take(_family(), slice(0, 20))
    sols = [
        solve_contact_margin(
            prob, options=jaxstab.SolverOptions(backend="jax", chunk_size=5, threads=t)
        )
        for t in (1, 2)
    ]
    it = np.asarray(sols[0].iterations)
    assert np.max(it) > np.median(it)  # a slow tail: the rounds had problems to pack
    for f in ("margin", "status", "forces", "wrenches", "iterations", "raw_margin"):
        np.testing.assert_array_equal(
            np.asarray(getattr(sols[1], f)), np.asarray(getattr(sols[0], f)), err_msg=f
        )


def test_compaction_keeps_the_answers():
    """Finishing the slow problems in gathered batches changes only the round-off: the
    problems converge as often as in the native kernel (float64 inside, no chunks) and to
    Clarabel's margins, both when the running problems of several chunks are packed into
    full chunks (the CPU default: chunks of 48, packed from the first iteration) and when one
    chunk shrinks to a quarter of itself (``compact_after`` in chunks above GATHER_MAX_CHUNK,
    an accelerator's: one chunk of the 190). The default layout has the shapes of
    tests/test_contact.py's float32 family with grips: placed last, this test can take that
    program from the compilation cache."""
    kw = random_problems(np.random.default_rng(11), 190, grips=2)
    big = 2 * _solve.GATHER_MAX_CHUNK
    options = [
        JAX,  # packed across chunks
        jaxstab.SolverOptions(backend="jax", chunk_size=big, compact_after=4),  # shrunk in one
    ]
    sols = [solve_contact_margin(_prob(kw), options=o) for o in options]
    native = solve_contact_margin(_prob(kw), options=jaxstab.SolverOptions(backend="native"))
    native_conv = np.mean(np.asarray(native.status) == jaxstab.Status.CONVERGED)
    ref = reference_margin(ContactProblem(**kw), cone="exact")
    away = np.abs(ref.margin) > EXACT_TOL_F32
    for s in sols:
        c = np.asarray(s.status) == jaxstab.Status.CONVERGED
        m = np.asarray(s.margin)
        assert abs(np.mean(c) - native_conv) <= 0.05, (np.mean(c), native_conv)
        assert np.max(np.abs(m - ref.margin)[c]) <= EXACT_TOL_F32
        assert np.all(m <= ref.margin + EXACT_TOL_F32)
        assert np.all(((m >= 0) == (ref.margin >= 0))[away])
    # the shrinking did happen: some problem needed more than compact_after iterations
    assert np.max(np.asarray(sols[1].iterations)) > 4
