"""Many forces, one grasp: a candidate's margin LPs under several external wrenches, as one family.

A candidate's LPs under the primitive forces of an operation (and the apex), or under every
operation of a sequence, share the grasp matrix, the Jacobians, the limits and the torque
offset: only the external wrench differs, and it enters the normalized LP only through the
right-hand sides (the particular solution of the balance). The native kernel therefore sets
up each candidate once (row scales, the balance's QR, the LP rows) and solves its first wrench
cold, each further one by dual simplex steps from the previous optimal basis, which stays
dual feasible (``csrc/margin_lp.cc``, ``SolveFamily``; about one step instead of six on the
shipped scene). Every answer goes through the certificate of the cold solve, so ``CONVERGED``
means what it means for :func:`jaxstab.solve_margin`, and the margins are the cold solve's
to round-off.

The JAX twin (``backend="jax"``, or any case the family kernel does not take: possibly pinned
limits, sharding over several devices, the switch off) solves the same LPs cold with
:func:`jaxstab.solve_margin`: the same answers, no warm start.

The environment variable ``JAXSTAB_LP_FAMILY=0`` (read when a call is traced) turns the family
kernel off, for A/B comparisons.
"""

from __future__ import annotations

import os
from typing import Optional

import jax
import jax.numpy as jnp

from jaxstab.problems.grasp import problems_from_arrays
from jaxstab.solvers.lp import native as _native
from jaxstab.solvers.lp.solve import default_tolerance, solve_margin
from jaxstab.solvers.options import SolverOptions, backend_of


def family_kernel_on(options: Optional[SolverOptions], zero_width_limits: Optional[bool]) -> bool:
    """Whether :func:`solve_margin_family` takes the native family kernel for these options:
    the native backend, no elimination of zero-width limits needed (``zero_width_limits``
    false: the caller checked), one local device or no sharding (the cold solve spreads its
    batch over several), and the switch on."""
    opts = options if options is not None else SolverOptions()
    if os.environ.get("JAXSTAB_LP_FAMILY", "1") == "0":
        return False
    one_device = len(jax.local_devices()) == 1 or not opts.shard
    return backend_of(opts) == "native" and zero_width_limits is False and one_device


def solve_margin_family(
    arrays,
    external_wrench,
    limits,
    *,
    options: Optional[SolverOptions] = None,
    zero_width_limits: Optional[bool] = None,
):
    """``(margin, status)`` of every candidate under every wrench, each ``(C, Q)``.

    Args:
      arrays: ``(G (C, 6, m), J^T (C, n, m), tau_offset (C, n))`` (``Scene.candidate_arrays``).
      external_wrench: ``(Q, 6)``, the same wrenches for every candidate, or ``(C, Q, 6)``.
      limits: ``(tau_lo, tau_hi, w_lo, w_hi)`` of shapes ``(n,)``, ``(n,)``, ``(m,)``,
        ``(m,)`` (``Scene.limits()``), or with a leading ``C``.
      options: :class:`jaxstab.SolverOptions` (``None``: the defaults).
      zero_width_limits: as :func:`jaxstab.solve_margin`'s; the family kernel runs only where
        it is ``False`` (otherwise the LPs are solved cold, with the elimination).

    Traceable (``jit``); no derivative (the screen's margins need none; :func:`~jaxstab.solve_margin`
    gives gradients). Invalid input (NaN, infinite values, ``lo > hi``) gives status
    ``INVALID_INPUT`` for the LPs it touches, as in :func:`~jaxstab.solve_margin` under ``jit``.
    """
    G, JT, off = arrays
    dt = G.dtype
    wext = jnp.asarray(external_wrench, dt)
    C = G.shape[0]
    if not family_kernel_on(options, zero_width_limits):
        if wext.ndim == 3:  # one wrench per (candidate, force): broadcast the candidate's data
            Q = wext.shape[1]
            rep = tuple(jnp.repeat(a, Q, axis=0) for a in arrays)
            lims = tuple(_per_lp(jnp.asarray(x, dt), C, Q) for x in limits)
            flat = wext.reshape(C * Q, 6)
            problem = problems_from_arrays(rep, flat, lims, per_candidate=True)
        else:
            Q = wext.shape[0]
            problem = problems_from_arrays(arrays, wext, limits)
        sol = solve_margin(problem, options=options, zero_width_limits=zero_width_limits)
        return sol.margin.reshape(C, Q), sol.status.reshape(C, Q)
    opts = options if options is not None else SolverOptions()
    if wext.ndim == 2:
        wext = jnp.broadcast_to(wext, (C,) + wext.shape)
    m, n = G.shape[-1], JT.shape[-2]
    tlo, thi, wlo, whi = (
        jnp.broadcast_to(jnp.asarray(x, dt), (C, k)) for x, k in zip(limits, (n, n, m, m))
    )
    tol = opts.tolerance if opts.tolerance is not None else default_tolerance(dt)
    margin, status, _ = _native.margin_lp_family(
        G,
        JT,
        tlo,
        thi,
        wlo,
        whi,
        wext,
        off,
        max_steps=opts.max_steps,
        tol=tol,
        threads=opts.threads,
    )
    return margin, status


def _per_lp(x, C: int, Q: int):
    """A limit ``(k,)`` or ``(C, k)`` as one row per LP, ``(C Q, k)`` (candidate-major)."""
    if x.ndim == 1:
        return jnp.broadcast_to(x, (C * Q,) + x.shape)
    return jnp.repeat(x, Q, axis=0)
