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


def test_compaction_keeps_the_answers():
    """Finishing the slow problems in gathered batches (``compact_after``) changes only the
    round-off: the same problems converge to the same margins as without compaction, both
    when the running problems of several chunks are packed into full chunks (4 chunks of
    64) and when one chunk shrinks to a quarter of itself (chunks above GATHER_MAX_CHUNK, an
    accelerator's: one chunk of the 200)."""
    kw = random_problems(np.random.default_rng(11), 200, grips=2)
    big = 2 * _solve.GATHER_MAX_CHUNK
    settings = [(64, 4), (big, 4), (64, 40)]  # packed across chunks; shrunk in one; off
    sols = [
        solve_contact_margin(
            _prob(kw), options=jaxstab.SolverOptions(backend="jax", chunk_size=ch, compact_after=k)
        )
        for ch, k in settings
    ]
    ref = reference_margin(ContactProblem(**kw), cone="exact")
    conv = [np.asarray(s.status) == jaxstab.Status.CONVERGED for s in sols]
    margins = [np.asarray(s.margin) for s in sols]
    away = np.abs(ref.margin) > EXACT_TOL_F32
    for c, m in zip(conv, margins):
        assert abs(np.mean(c) - np.mean(conv[-1])) <= 0.05, [np.mean(c) for c in conv]
        both = c & conv[-1]
        assert np.max(np.abs(m - margins[-1])[both]) <= EXACT_TOL_F32
        assert np.max(np.abs(m - ref.margin)[c]) <= EXACT_TOL_F32
        assert np.all(((m >= 0) == (ref.margin >= 0))[away])
    # compaction did happen: some problem needed more than compact_after iterations
    assert np.max(np.asarray(sols[0].iterations)) > 4


def test_jit_vmap_and_batch_shapes():
    rng = np.random.default_rng(4)
    kw = random_problems(rng, 12)
    prob = _prob({k: v.reshape((3, 4) + v.shape[1:]) for k, v in kw.items()})
    sol = solve_contact_margin(prob, options=JAX)
    assert sol.margin.shape == (3, 4) and sol.forces.shape == (3, 4, 6, 3)
    jitted = jax.jit(lambda p: solve_contact_margin(p, options=JAX).margin)(prob)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(sol.margin), atol=1e-6)
    g = jax.grad(
        lambda w: jnp.sum(
            solve_contact_margin(
                ContactProblem(prob.points, prob.normals, prob.friction, w, prob.reference_point),
                options=JAX,
            ).margin
        )
    )(jnp.asarray(prob.external_wrench))
    assert np.all(np.isfinite(np.asarray(g)))
    # chunks smaller than the batch give the same answers
    small = solve_contact_margin(prob, options=jaxstab.SolverOptions(backend="jax", chunk_size=5))
    np.testing.assert_allclose(np.asarray(small.margin), np.asarray(sol.margin), atol=EXACT_TOL_F32)
    # parts of whole chunks in host threads: bit-identical to one thread (no problem's
    # arithmetic involves its chunk-mates;
    # 12 problems in chunks of 5: three chunks, split 2 + 1 padded to 2)
    one = solve_contact_margin(
        prob, options=jaxstab.SolverOptions(backend="jax", chunk_size=5, threads=1)
    )
    two = solve_contact_margin(
        prob, options=jaxstab.SolverOptions(backend="jax", chunk_size=5, threads=2)
    )
    for f in ("margin", "status", "forces", "wrenches", "iterations", "raw_margin"):
        np.testing.assert_array_equal(
            np.asarray(getattr(two, f)), np.asarray(getattr(one, f)), err_msg=f
        )
    # inside jit, on concrete JAX arrays closed over: traced, not split, and it works
    pj = ContactProblem(**{k: jnp.asarray(v, jnp.float32) for k, v in kw.items()})
    traced = jax.jit(
        lambda: (
            solve_contact_margin(
                pj, options=jaxstab.SolverOptions(backend="jax", chunk_size=5)
            ).margin
        )
    )()
    np.testing.assert_allclose(
        np.asarray(traced).ravel(), np.asarray(one.margin).ravel(), atol=EXACT_TOL_F32
    )


def test_running_first_is_the_stable_partition():
    """The permutation that packs the running problems between rounds is numpy's stable
    argsort of ``~running`` (all running, none running, and random masks)."""
    from jaxstab.solvers.socp.solve import _running_first

    rng = np.random.default_rng(3)
    for running in (
        np.ones(7, bool),
        np.zeros(7, bool),
        rng.random(1000) < 0.3,
        rng.random(97) < 0.9,
    ):
        order = np.asarray(_running_first(jnp.asarray(running)))
        np.testing.assert_array_equal(order, np.argsort(~running, kind="stable"))


def test_threads_keep_every_answer_bit_for_bit_across_rounds():
    """Host threads split the batch into parts, and each part packs its running problems
    into full chunks round by round, so a problem's chunk-mates differ with the thread count;
    its own arithmetic does not (19 chunks of 16, several rounds)."""
    prob = _prob(random_problems(np.random.default_rng(5), 300, grips=2))
    sols = [
        solve_contact_margin(
            prob, options=jaxstab.SolverOptions(backend="jax", chunk_size=16, threads=t)
        )
        for t in (1, 2)
    ]
    it = np.asarray(sols[0].iterations)
    assert np.max(it) > np.median(it)  # a slow tail: the rounds had problems to pack
    for f in ("margin", "status", "forces", "wrenches", "iterations", "raw_margin"):
        np.testing.assert_array_equal(
            np.asarray(getattr(sols[1], f)), np.asarray(getattr(sols[0], f)), err_msg=f
        )


def test_vmap_and_grad_through_the_packed_rounds():
    """``jax.vmap`` and ``jax.grad`` reach the packed rounds (12 problems per call in chunks
    of 5: three chunks): vmap over two such batches is bit-identical to one call on all 24,
    and the gradient agrees with that of a single chunk (no packing) up to float32 round-off
    of the different layout (``EXACT_TOL_F32``)."""
    prob = _prob(random_problems(np.random.default_rng(4), 24, grips=1))
    fields = (
        "points",
        "normals",
        "friction",
        "external_wrench",
        "reference_point",
        "grasp_matrix",
        "wrench_lo",
        "wrench_hi",
    )
    opts5 = jaxstab.SolverOptions(backend="jax", chunk_size=5)

    def margins(*arrays):
        sol = solve_contact_margin(ContactProblem(**dict(zip(fields, arrays))), options=opts5)
        return sol.margin, sol.status, sol.iterations

    stacked = [
        jnp.asarray(getattr(prob, k)).reshape((2, 12) + getattr(prob, k).shape[1:]) for k in fields
    ]
    vm = [np.asarray(v).reshape(-1) for v in jax.vmap(margins)(*stacked)]
    plain = solve_contact_margin(prob, options=opts5)
    # statuses and iterations equal; margins equal to float32 round-off: since the certificate
    # (issue 25) keeps the best of several points, a 1e-7 difference of layout (vmapped chunks
    # fuse differently) can pick another point (seen: 1-3 of 24 margins, <= 1e-7 apart)
    np.testing.assert_allclose(vm[0], np.asarray(plain.margin), rtol=0, atol=1e-6)
    for v, p in zip(vm[1:], (plain.status, plain.iterations)):
        np.testing.assert_array_equal(v, np.asarray(p))

    def total(w, chunk):
        p = ContactProblem(
            **{k: (w if k == "external_wrench" else getattr(prob, k)) for k in fields}
        )
        return jnp.sum(
            solve_contact_margin(
                p, options=jaxstab.SolverOptions(backend="jax", chunk_size=chunk)
            ).margin
        )

    w = jnp.asarray(prob.external_wrench)
    g_packed, g_one = jax.grad(total)(w, 5), jax.grad(total)(w, 24)
    assert np.all(np.isfinite(np.asarray(g_packed))) and np.max(np.abs(np.asarray(g_one))) > 0
    np.testing.assert_allclose(np.asarray(g_packed), np.asarray(g_one), atol=EXACT_TOL_F32)
