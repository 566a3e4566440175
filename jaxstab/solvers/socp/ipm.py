"""Batched primal-dual interior point for the contact-margin SOCP / LP (batch-last, unrolled).

The problem (see :func:`jaxstab.solve_contact_margin` for its meaning) is written in
*normalized cone coordinates*. With ``W`` the load scale and ``L`` the length scale of
:mod:`~jaxstab.solvers.socp.normalize`, contact ``i``'s force is ``f_i = W (x_n n_i + mu_i (u_1 t_1 + u_2 t_2))``
and a grip's wrench is ``w = W w_hat``; then::

    minimize    -s                                   over x = (x_n, u, w_hat, s)
    subject to  sum_i A_i (x_n, u)_i + A_w w_hat = b          (6 rows: the balance)
                (x_n - s, u_1, u_2)_i  in  Q^3                 (exact cone), or
                cos(pi/p)(x_n - s) - (cos phi_j, sin phi_j) . u >= 0   (pyramid, j < p)
                fmax_i / W - x_n,i - s >= 0                    (optional)
                (w_hi - w) / sigma - s >= 0,  (w - w_lo) / sigma - s >= 0
                (tau_hi - tau) / sigma_tau - s >= 0, (tau - tau_lo) / sigma_tau - s >= 0
                1 - s >= 0

which is ``min c'x  s.t.  A x = b,  G x + z = h,  z in K`` with ``K`` a product of
non-negative orthants and 3-dimensional second-order cones. The cone ``(x_n - s, u) in Q^3``
has an interior for every friction coefficient, including ``mu = 0`` (then ``u`` does not
enter the balance), so no contact needs special treatment.

**Algorithm.** Mehrotra predictor-corrector with Nesterov-Todd scaling (the SOC formulas of
ECOS / CVXOPT), started from a strictly primal-feasible point (the least-norm balanced force
with ``s`` one below every slack) and a dual point that satisfies the ``s`` row of
stationarity. The Newton system is solved by *block elimination*: the scaled Hessian
``H = G' W^-2 G`` is block diagonal in the contacts (3x3 per contact) and in the grips
(``6k x 6k``), plus the column of ``s``, so each iteration whitens every block with its
Cholesky factor and forms the 6x6 Schur complement on the balance multipliers plus a scalar
for ``s``. Every per-contact quantity is a ``(c, B)`` array (contacts on the leading axis,
batch last) and every 3x3 or 6x6 operation is unrolled, so XLA fuses each iteration into a
few elementwise loops and no LAPACK call is made per problem.

**Certificate.** A problem is converged when two bounds meet, neither of which trusts the
iterate's residuals: below, the margin ``lo`` that balanced forces attain (forces corrected
to balance the load exactly, :func:`.balanced_point`, once by the least-norm correction and once
by a correction weighted by each contact's and grip variable's room above the margin, which
leaves the rows that set the margin in place); above, the weak-duality bound ``hi`` of
a dual point completed from balance multipliers alone (:func:`.dual_bound`). Each iteration
tries several points for each bound: the new iterate, the full (unclipped) Newton steps of
the predictor and the corrector, which aim at the optimum, and for the dual the multipliers
that fit the cone multipliers best; a dual point outside the dual cone is pulled back
towards the one that proved the bound so far (:func:`.repaired_dual_bound`). The best of each
bound over the iterations is kept, so an iterate spoiled by round-off late in the iterations
cannot spoil the answer; the returned margin is ``lo``. In float32 this certifies problems
whose iterates alone never reach the tolerance (benchmarks/RESULTS.md, Contacts).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxstab.solvers import batching as _batching
from jaxstab.solvers import linalg as _linalg
from jaxstab.solvers.socp.certificate import balanced_point, certified, primal_margin
from jaxstab.solvers.socp.cones import bwd, fwd, Maps, tree_where
from jaxstab.solvers.socp.kernels import State, iteration_kernels, iteration_config
from jaxstab.solvers.socp.newton import schur_plain
from jaxstab.solvers.socp.normalize import with_balance_of_s


def ipm_start(nd, cone, sides, max_iterations, tol, refine=None):
    """The starting state of the iteration on the batch ``nd`` (a dict of ``(..., B)`` arrays).

    The start is strictly primal feasible: the least-norm balanced force, with ``s`` one below
    the margin those forces allow; every multiplier is one. ``state.done`` is set for
    problems whose balance cannot be met (``state.inconsistent``).
    """
    nd = with_balance_of_s(nd)
    mp = Maps(nd, cone, sides)
    b = mp.b
    B = b.shape[1]
    c = mp.Ac[0][0].shape[0]
    h = mp.h()
    cfg = iteration_config(mp, h)
    dtype, tiny, floor_rel, lp_keys, has_soc = (
        cfg.dtype,
        cfg.tiny,
        cfg.floor_rel,
        cfg.lp_keys,
        cfg.has_soc,
    )
    grips = mp.grips

    # Least-norm balanced start (s = 0, identity weights): x_b = A_b' (A_b A_b')^{-1} b.
    zc = jnp.zeros((c, B), dtype)
    S0 = schur_plain(mp, grips)
    L0 = _linalg.cholesky(
        S0, floor_rel * functools.reduce(jnp.maximum, [S0[i][i] for i in range(6)]) + tiny
    )
    yy = jnp.stack(bwd(L0, fwd(L0, [b[r] for r in range(6)])))
    x0 = mp.AT(yy)._replace(s=jnp.zeros((B,), dtype))
    resid = mp.A(x0) - b
    res_norm = jnp.max(jnp.abs(resid), axis=0)
    inconsistent = res_norm > (1e-3 if dtype == jnp.float32 else 1e-8) * (
        1.0 + jnp.max(jnp.abs(b), axis=0)
    )
    # s0 one below the margin these forces allow; then xi = x_n - s0 keeps the forces.
    s0 = primal_margin(mp, h, x0, has_soc, lp_keys) - 1.0
    x0 = x0._replace(n=x0.n - s0[None], s=s0)
    gx = mp.G(x0)
    z0 = {k: h[k] - gx[k] for k in lp_keys}
    lam_scale = 1.0
    lam0 = {k: jnp.full_like(z0[k], lam_scale) for k in lp_keys}
    if has_soc:
        z0["soc"] = [-v for v in gx["soc"]]
        lam0["soc"] = [jnp.full((c, B), lam_scale, dtype), zc, zc]
    y0 = jnp.zeros((6, B), dtype)

    # the certificate: the best balanced forces and their margin `lo` (attained), and the
    # smallest upper bound `hi` that a dual point has proved, with that dual point
    xb, lo = balanced_point(mp, h, L0, x0, has_soc, lp_keys)
    # y = 0 (with every other multiplier zero but the cap's) proves s <= 1
    hi = jnp.ones((B,), dtype)
    conv = certified(lo, hi, tol) & ~inconsistent
    return State(
        x=x0,
        y=y0,
        z=z0,
        lam=lam0,
        done=inconsistent | conv,
        bad=jnp.zeros((B,), bool),
        iters=jnp.zeros((B,), jnp.int32),
        inconsistent=inconsistent,
        L0=L0,
        stale=jnp.zeros((B,), jnp.int32),
        lo=lo,
        hi=hi,
        y_hi=y0,
        best_x=xb,
        conv=conv,
        lift=jnp.zeros((B,), dtype),
    )


def ipm_run(nd, cone, sides, max_iterations, tol, st, *, first=0, leave=None, refine=None):
    """Iterates the state ``st`` of the batch ``nd``.

    With ``leave=None`` every problem is iterated until it stops (converged, stalled, or at
    ``max_iterations``): the whole batch at least ``first`` times, then, once the problems
    still running fit in a quarter of it, in a gathered batch of that size
    (:func:`jaxstab.solvers.batching.iterate_shrinking`; not below 8 problems: a batch under 32
    never shrinks). With ``leave=k`` the whole batch iterates (at least ``first`` times,
    while any problem runs) only until at most ``k`` of its problems are still running.
    """
    nd = with_balance_of_s(nd)
    running = lambda st: ~st.done
    if leave is None:
        return _batching.iterate_shrinking(
            lambda nd: iteration_kernels(nd, cone, sides, max_iterations, tol, refine).step,
            running,
            nd,
            st,
            first=first,
        )
    step = iteration_kernels(nd, cone, sides, max_iterations, tol, refine).step

    def cond(carry):
        st, k = carry
        left = jnp.sum(running(st).astype(jnp.int32))
        return (left > 0) & ((k < first) | (left > leave))

    return jax.lax.while_loop(
        cond, lambda carry: (step(carry[0]), carry[1] + 1), (st, jnp.array(0, jnp.int32))
    )[0]


class IpmResult(NamedTuple):
    """The answer of a final state (:func:`ipm_result`), batch-last: the best balanced point
    ``x`` (a dict like the state's), the multipliers ``y (6, B)`` and ``lam`` (a dict) of the
    derivative, its margin ``s_primal (B,)``, and ``(B,)`` flags and counts: ``converged``,
    ``bad`` (a non-finite step, not converged), ``iters``, ``inconsistent``."""

    x: dict
    y: jax.Array
    lam: dict
    s_primal: jax.Array
    converged: jax.Array
    bad: jax.Array
    iters: jax.Array
    inconsistent: jax.Array


def ipm_result(nd, cone, sides, tol, st) -> IpmResult:
    """``(x, y, lam, s_primal, converged, bad, iters, inconsistent)`` of a final state."""
    inconsistent = st.inconsistent
    conv = st.conv & ~inconsistent
    # the last iterate's balanced forces too (the certificate tries the points of each step,
    # not the point a problem stopped at)
    nd = with_balance_of_s(nd)
    mp = Maps(nd, cone, sides)
    h = mp.h()
    cfg = iteration_config(mp, h)
    x_last, lo_last = balanced_point(mp, h, st.L0, st.x, cfg.has_soc, cfg.lp_keys)
    last = lo_last > st.lo
    best_x = tree_where(last, x_last, st.best_x)
    lo = jnp.where(last, lo_last, st.lo)
    # the multipliers of the derivative: the last iterate's, the interior point's central
    # estimate (a dual point that proved `hi` can be any point of a non-unique dual optimum,
    # and the derivative depends on which: tests/test_contact.py, gradients)
    y, lam = st.y, st.lam
    return IpmResult(best_x, y, lam, lo, conv, st.bad & ~conv, st.iters, inconsistent)
