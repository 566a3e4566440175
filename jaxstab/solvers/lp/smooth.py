"""The smooth (soft-min) margin of the grasp LP: damped Newton steps from the LP's solution."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.lp.ipm import interior_point
from jaxstab.solvers.lp.polish import equality_multipliers
from jaxstab.solvers.lp.setup import (
    ChunkAnswer,
    ChunkInputs,
    bty,
    b_times_z,
    limit_values,
    setup_lp,
)
from jaxstab.solvers.options import SolverOptions
from jaxstab.solvers.status import Status


Array = jax.Array


class SmoothPoint(NamedTuple):
    """A point of the smooth margin's maximization: ``z`` (``d`` arrays ``(B,)``), its soft
    minimum ``value (B,)`` and the softmax weights ``pu, pl (p, B)`` of the upper and lower
    rows."""

    z: list
    value: Array
    pu: Array
    pl: Array


class _NewtonCarry(NamedTuple):
    """The loop state of :func:`_smooth_newton`: the point, the damping ``lm (B,)``, the
    iteration count and the ``(B,)`` flags of the problems that stopped."""

    z: list
    f: Array
    pu: Array
    pl: Array
    lm: Array
    it: Array
    done: Array


def _smooth_newton(setup, z0, temperature, opts: SolverOptions, tol) -> SmoothPoint:
    """Maximizes the soft minimum ``-T log sum_j exp(-g_j / T)`` of the normalized slacks.

    The entries ``g_j`` are the upper and lower normalized slacks of every limit and the
    constant ``1`` (the cap ``s <= 1``). Newton's method with a small backtracking search over
    ``z``, started at the LP solution; returns the value and the softmax weights of the
    upper and lower rows, which play the part of the LP's multipliers in the gradient.
    """
    bcol, hu, hl = setup.bcol, setup.hu, setup.hl
    d = len(bcol)
    T = jnp.asarray(temperature, hu.dtype)
    barrier = jax.lax.optimization_barrier

    def value(z):
        bz = b_times_z(bcol, z)
        gu, gl = (hu - bz, hl + bz) if d else (hu, hl)
        gmin = jnp.minimum(jnp.minimum(jnp.min(gu, axis=0), jnp.min(gl, axis=0)), 1.0)
        eu, el = jnp.exp(-(gu - gmin[None]) / T), jnp.exp(-(gl - gmin[None]) / T)
        ec = jnp.exp(-(1.0 - gmin) / T)
        zsum = jnp.sum(eu, axis=0) + jnp.sum(el, axis=0) + ec
        return gmin - T * jnp.log(zsum), eu / zsum[None], el / zsum[None]

    if d == 0:
        return SmoothPoint(z0, *value(z0))

    def body(carry):
        z, f, pu, pl, lm, it, done = carry
        grad = bty(bcol, pl - pu)
        wsum = pu + pl
        mat = [[None] * d for _ in range(d)]
        for a in range(d):
            wa = bcol[a] * wsum
            for b in range(a, d):
                mat[a][b] = mat[b][a] = (jnp.sum(wa * bcol[b], axis=0) - grad[a] * grad[b]) / T
        diag_max = functools.reduce(jnp.maximum, [mat[i][i] for i in range(d)])
        floor = 1e-12 * diag_max + jnp.finfo(hu.dtype).tiny
        for a in range(d):  # Levenberg-Marquardt damping, adapted below
            mat[a][a] = mat[a][a] + lm * diag_max + floor
        dz = barrier(_linalg.cholesky_solve(_linalg.cholesky(mat, floor), grad))
        decrement = functools.reduce(jnp.add, [g * x for g, x in zip(grad, dz)])
        best = (z, f, pu, pl)
        for alpha in (1.0, 0.5, 0.25, 0.125):
            zt = [zi + alpha * di for zi, di in zip(z, dz)]
            ft, put, plt = value(zt)
            better = jnp.isfinite(ft) & (ft > best[1])
            best = jax.tree_util.tree_map(
                lambda new, old: jnp.where(better, new, old), (zt, ft, put, plt), best
            )
        improved = best[1] > f
        zn, fn, pun, pln = jax.tree_util.tree_map(
            lambda new, old: jnp.where(done, old, new), best, (z, f, pu, pl)
        )
        lm = jnp.where(improved, jnp.maximum(lm * 0.25, 1e-12), lm * 16.0)
        done = done | (decrement <= tol * (1.0 + jnp.abs(fn))) | (lm > 1e8)
        return _NewtonCarry(zn, fn, pun, pln, lm, it + 1, done)

    def cond(carry):
        return (carry.it < opts.newton_iterations) & ~jnp.all(carry.done)

    f0, pu0, pl0 = value(z0)
    nb = hu.shape[1]
    lm0 = jnp.full((nb,), 1e-6, hu.dtype)
    carry = _NewtonCarry(z0, f0, pu0, pl0, lm0, jnp.array(0, jnp.int32), jnp.zeros((nb,), bool))
    out = jax.lax.while_loop(cond, body, carry)
    return SmoothPoint(out.z, out.f, out.pu, out.pl)


def chunk_smooth(opts, tol, temperature, arrays) -> ChunkAnswer:
    """The smooth margin on one chunk: the 9 arrays of a :class:`~jaxstab.solvers.lp.setup.ChunkInputs` (batch-last) to
    a :class:`~jaxstab.solvers.lp.setup.ChunkAnswer` (the same outputs as the LP's chunk)."""
    inputs = ChunkInputs(*_linalg.materialized(arrays))
    invalid, G, JT = inputs.invalid, inputs.G, inputs.JT
    lo = jnp.concatenate([inputs.tlo, inputs.wlo], axis=0)
    hi = jnp.concatenate([inputs.thi, inputs.whi], axis=0)
    setup = setup_lp(G, JT, lo, hi, inputs.wext, inputs.toff)
    st, conv = interior_point(setup, opts, tol)
    z, value, pu, pl = _smooth_newton(setup, st.z, temperature, opts, tol)
    torques, w = limit_values(setup, b_times_z(setup.bcol, z))
    y = equality_multipliers(setup, G, JT, pu, pl)
    infeasible = setup.inconsistent & ~invalid
    unusable = invalid | infeasible
    status = jnp.where(setup.rank_deficient, Status.RANK_DEFICIENT, Status.CONVERGED)
    status = jnp.where(infeasible, Status.INFEASIBLE, status)
    status = jnp.where(invalid, Status.INVALID_INPUT, status).astype(jnp.int32)
    value = jnp.where(unusable, jnp.finfo(w.dtype).min, value)
    pu = jnp.where(unusable, 0.0, pu)
    pl = jnp.where(unusable, 0.0, pl)
    y = jnp.where(unusable, 0.0, y)
    return ChunkAnswer(value, w, torques, status, st.iters, pu, pl, y)
