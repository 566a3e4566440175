"""Certification: the answers a fast solver cannot vouch for, re-solved exactly on the host."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.problems.grasp import GraspProblem
from jaxstab.solvers.socp.normalize import INF_MARGIN
from jaxstab.solvers.status import Status


def certify_indices(margin, status, tolerance) -> np.ndarray:
    """Flat indices of the answers that ``certify=True`` re-solves with HiGHS (host side).

    A margin ``>= tolerance`` is a feasible point whatever the status (the solver returns exact
    primal values), so its stable verdict needs no re-solve; every other problem that is
    borderline (``|margin| < tolerance``) or not certified optimal goes to HiGHS.
    """
    m_np = np.asarray(margin).reshape(-1)
    converged = np.asarray(status).reshape(-1) == Status.CONVERGED
    return np.flatnonzero((np.abs(m_np) < tolerance) | (~converged & (m_np < tolerance)))


def highs_answers(sub):
    """HiGHS on flat float64 problems (the 8 arrays of :func:`jaxstab.solvers.lp.solve.prepare`, batch ``(b,)``).

    Returns ``(ok, infeasible, margin, wrenches)``: ``ok`` where HiGHS found the optimum (its
    margin and wrenches then replace the solver's), ``infeasible`` where it proved the LP
    infeasible (margin ``-inf`` in spirit: the dtype's lowest value).
    """
    from jaxstab.solvers.reference.highs import highs_margin

    res = highs_margin(GraspProblem(*sub))
    hm = np.asarray(res.margin, np.float64)
    hw = np.asarray(res.wrenches, np.float64)
    ok = np.isfinite(hm)
    infeasible = np.asarray(res.status) == int(Status.INFEASIBLE)  # HiGHS proved it
    return ok, infeasible, hm, hw


def certify_grasp_answers(problem, arrays, margin, w, torques, status, opts):
    """Replaces borderline or unconverged answers with HiGHS's exact ones (host side)."""
    for x in (margin, status):
        if isinstance(x, jax.core.Tracer):
            raise ValueError("certify=True needs concrete input: call solve_margin outside jit")
    idx = certify_indices(margin, status, opts.certify_tolerance)
    if idx.size == 0:
        return margin, w, torques, status
    # Only the problems to re-solve leave the device.
    flat_idx = jnp.asarray(idx)
    batch = margin.shape
    sub = [
        np.asarray(jnp.take(a.reshape((-1,) + a.shape[len(batch) :]), flat_idx, axis=0), np.float64)
        for a in arrays
    ]
    ok, infeasible, hm, hw = highs_answers(sub)
    floor = np.finfo(margin.dtype).min
    dtype = margin.dtype
    i_ok, i_inf = jnp.asarray(idx[ok]), jnp.asarray(idx[infeasible])
    hq = np.einsum("bij,bj->bi", sub[1][ok], hw[ok]) + sub[7][ok]

    def put(x, rows, values):  # scatter on the device, where the answers already are
        flat = x.reshape((-1,) + x.shape[len(batch) :])
        return flat.at[rows].set(jnp.asarray(values, x.dtype)).reshape(x.shape)

    new_m = put(put(margin, i_ok, hm[ok]), i_inf, np.full(i_inf.shape, floor))
    new_s = put(
        put(status, i_ok, np.full(i_ok.shape, int(Status.CERTIFIED))),
        i_inf,
        np.full(i_inf.shape, int(Status.INFEASIBLE)),
    )
    new_w = put(w, i_ok, hw[ok])
    new_t = put(torques, i_ok, hq)
    return new_m.astype(dtype), new_w, new_t, new_s.astype(jnp.int32)


def certify_contact_answers(problem, cone, sides, margin, s, f, wr, status, opts):
    """Replaces borderline or unconverged contact answers with Clarabel's (exact cone) or
    HiGHS's (pyramid) float64 ones (host side)."""
    from jaxstab.solvers.reference.clarabel import reference_margin  # (looked up per call)

    for v in (margin, status):
        if isinstance(v, jax.core.Tracer):
            raise ValueError(
                "certify=True needs concrete input: call solve_contact_margin outside jit"
            )
    m_np, st_np = np.asarray(margin), np.asarray(status)
    mask = (np.abs(m_np) < opts.certify_tolerance) | (st_np != Status.CONVERGED)
    mask &= st_np != Status.INVALID_INPUT
    if not mask.any():
        return margin, s, f, wr, status
    ref = reference_margin(problem, cone=cone, pyramid_sides=sides, mask=mask)
    ok = mask & np.isfinite(ref.raw_margin)
    inf = mask & (ref.status == int(Status.INFEASIBLE))
    new_s = np.where(ok, ref.raw_margin, np.asarray(s))
    new_s = np.where(inf, INF_MARGIN, new_s)
    new_m = np.where(ok, ref.margin, m_np)
    new_m = np.where(inf, -1.0, new_m)
    new_f = np.where(ok[..., None, None], np.nan_to_num(ref.forces), np.asarray(f))
    new_w = np.where(ok[..., None], np.nan_to_num(ref.wrenches), np.asarray(wr))
    new_st = np.where(ok, Status.CERTIFIED, st_np)
    new_st = np.where(inf, Status.INFEASIBLE, new_st)
    d = margin.dtype
    return (
        jnp.asarray(new_m, d),
        jnp.asarray(new_s, d),
        jnp.asarray(new_f, d),
        jnp.asarray(new_w, d),
        jnp.asarray(new_st, jnp.int32),
    )
