"""Limits of zero width: the rows they pin, eliminated before a kernel sees the problem.

A limit ``lo_i <= v_i <= hi_i`` with ``lo_i == hi_i`` has half-width ``r_i = 0``: in the margin
LP (``lo + s r <= v <= hi - s r``) it pins ``v_i`` to its value and does not limit ``s``. The
kernels divide every limit row by its half-width, so such a row cannot be given to them as it
is. Instead it is eliminated exactly, as one step of Gaussian elimination on the wrench
variables ``w``, with every array keeping its shape:

* a pinned **wrench component** ``w_j = c_j`` is substituted: its column of ``G`` and ``J^T``
  moves into ``w_ext`` and ``tau_offset``, and its box becomes a free, non-binding one (the
  variable no longer appears anywhere, so the solver leaves it at the box's centre);
* a pinned **joint torque** ``a_k^T w + tau_offset_k = c_k`` is solved for the wrench component
  ``w_j`` of largest ``|a_kj| r_j`` (the pivot, in units of the box half-widths), ``w_j`` is
  substituted into the balance and every other torque row, and the box row of ``w_j`` (now a
  general row of the other components, with the bounds ``w_lo_j, w_hi_j``) takes the torque
  row's slot, so the problem keeps ``n`` general rows and ``m`` box rows;
* a pinned torque row left with no pivot (its row is a combination of earlier pinned rows, or
  zero) is either redundant (its value already holds: the row is freed) or contradicts the
  others: the problem is ``INFEASIBLE``.

The reduced problem is an ordinary margin LP with the same optimum ``s``; its solution maps
back by substituting in reverse order (:func:`restore_wrenches`). Rows narrower than
``delta = 1e-6 max(|lo|, |hi|, the group's largest half-width)`` count as pinned (at their
midpoint): the reduced LP's feasible set then lies inside the exact one, so its margin is a
lower bound, exact when ``lo == hi``. Problems without a pinned row pass through bit for bit.

Every function takes the array module ``xp`` (``numpy`` for the eager native path,
``jax.numpy`` under ``jit``, where it is differentiable: the pivots are fixed by the data and
the envelope gradient of the reduced problem flows back through the substitution). Arrays are
batch-first: ``G (B, 6, m)``, ``JT (B, n, m)``, ``tlo, thi, toff (B, n)``, ``wlo, whi (B, m)``,
``wext (B, 6)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

# Relative width below which a limit counts as pinned (as the kernels' guard of zero widths).
PIN_RELATIVE_WIDTH = 1e-6


class Elimination(NamedTuple):
    """What :func:`reduce_pinned` did, for :func:`restore_wrenches` (batch-first).

    Attributes:
      any_pin: ``(B,)`` bool: the problem had a pinned limit.
      w_pin: ``(B, m)`` bool and ``w_value (B, m)``: pinned wrench components and their values.
      t_elim: ``(n, B)`` bool: torque row ``k`` was eliminated through a pivot.
      t_pivot: ``(n, B, m)`` one-hot: the pivot column of row ``k``.
      t_coef: ``(n, B, m)`` and ``t_rhs (n, B)``: ``w_j = t_rhs - t_coef . w`` for the pivot
        ``j`` (``t_coef`` is zero at ``j`` and at every column eliminated before).
      infeasible: ``(B,)`` bool: pinned torque rows that contradict each other.
    """

    any_pin: Any
    w_pin: Any
    w_value: Any
    t_elim: Any
    t_pivot: Any
    t_coef: Any
    t_rhs: Any
    infeasible: Any


def no_elimination(batch: int, n: int, m: int, dtype, xp) -> Elimination:
    """The :class:`Elimination` of ``batch`` problems with no pinned limit (``lax.cond``'s
    other branch)."""
    false_b = xp.zeros((batch,), bool)
    return Elimination(
        any_pin=false_b,
        w_pin=xp.zeros((batch, m), bool),
        w_value=xp.zeros((batch, m), dtype),
        t_elim=xp.zeros((n, batch), bool),
        t_pivot=xp.zeros((n, batch, m), bool),
        t_coef=xp.zeros((n, batch, m), dtype),
        t_rhs=xp.zeros((n, batch), dtype),
        infeasible=false_b,
    )


def _group_half_width(r, xp):
    """The largest half-width of each problem's rows of one group, ``(B, 1)``."""
    if r.shape[-1] == 0:
        return xp.zeros(r.shape[:-1] + (1,), r.dtype)
    return xp.max(r, axis=-1, keepdims=True)


def pinned_mask(lo, hi, xp):
    """``(B, p)`` bool: the rows of one group (torques, or wrench components) whose width is
    at most ``PIN_RELATIVE_WIDTH`` of their magnitude or of the group's largest half-width."""
    r = 0.5 * (hi - lo)
    mag = xp.maximum(xp.abs(lo), xp.abs(hi))
    gmax = _group_half_width(r, xp)
    tiny = 1e3 * xp.finfo(r.dtype).tiny
    # (lo > hi, NaN and infinite limits are left to the kernels' input check)
    return (r >= 0) & (r <= PIN_RELATIVE_WIDTH * xp.maximum(mag, gmax) + tiny)


def has_pinned(tlo, thi, wlo, whi, xp):
    """``(B,)`` bool: problems with at least one pinned limit."""
    out = xp.any(pinned_mask(wlo, whi, xp), axis=-1)
    if tlo.shape[-1]:
        out = out | xp.any(pinned_mask(tlo, thi, xp), axis=-1)
    return out


def _free_bound(r, xp):
    """A non-binding half-width for a freed row: the group's largest, or 1."""
    g = _group_half_width(r, xp)
    return xp.where(g > 0, g, 1.0)


def reduce_pinned(G, JT, tlo, thi, wlo, whi, wext, toff, xp):
    """The margin LP with every pinned limit eliminated (module docstring).

    Returns:
      ``(arrays, elim)``: the 8 arrays of the reduced problem (same shapes and dtype) and the
      :class:`Elimination` that :func:`restore_wrenches` needs.
    """
    original = (G, JT, tlo, thi, wlo, whi, wext, toff)
    valid = _valid(original, xp)
    (G, JT, tlo, thi, wlo, whi, wext, toff) = _cleaned(original, valid, xp)
    dtype = G.dtype
    eps = xp.finfo(dtype).eps
    tiny = xp.finfo(dtype).tiny
    n, m = JT.shape[-2], JT.shape[-1]
    rw = 0.5 * (whi - wlo)
    mid_t = 0.5 * (tlo + thi)
    size0 = (
        xp.sum(xp.abs(JT) * rw[:, None, :], axis=-1) + xp.abs(mid_t) + xp.abs(toff) + tiny
    )  # (B, n): each torque row's scale, in the units of the torque
    pin_w = pinned_mask(wlo, whi, xp) & valid[:, None]
    pin_t = (pinned_mask(tlo, thi, xp) if n else xp.zeros(tlo.shape, bool)) & valid[:, None]
    any_pin = xp.any(pin_w, axis=-1) | xp.any(pin_t, axis=-1)
    # 1. pinned wrench components: substituted at their midpoint
    c_w = xp.where(pin_w, 0.5 * (wlo + whi), 0.0)
    wext = xp.where(any_pin[:, None], wext + xp.einsum("bim,bm->bi", G, c_w), wext)
    toff = xp.where(any_pin[:, None], toff + xp.einsum("bnm,bm->bn", JT, c_w), toff)
    G = xp.where(pin_w[:, None, :], 0.0, G)
    JT = xp.where(pin_w[:, None, :], 0.0, JT)
    qw = _free_bound(rw, xp)
    free_lo, free_hi = -xp.broadcast_to(qw, wlo.shape), xp.broadcast_to(qw, whi.shape)
    box_lo = xp.where(pin_w, free_lo, wlo)
    box_hi = xp.where(pin_w, free_hi, whi)
    # column scales for the pivot choice: the original box half-widths (zero where pinned)
    sw = xp.where(pin_w, 0.0, rw)
    qt = _free_bound(0.5 * (thi - tlo), xp) if n else None
    cols = xp.arange(m)
    elim, pivots, coefs, rhss = [], [], [], []
    infeasible = xp.zeros(any_pin.shape, bool)
    for k in range(n):
        a = JT[:, k, :]  # (B, m): the row as it stands after the earlier eliminations
        c = 0.5 * (tlo[:, k] + thi[:, k]) - toff[:, k]
        score = xp.abs(a) * sw
        j = xp.argmax(score, axis=-1)
        onehot = cols[None, :] == j[:, None]
        best = xp.sum(xp.where(onehot, score, 0.0), axis=-1)
        # the row's own scale, from the original data (the reduced row's entries and value
        # shrink to round-off where it depends on the rows eliminated before it)
        size = size0[:, k]
        dependent = best <= 64 * eps * m * size
        pinned = pin_t[:, k]
        do = pinned & ~dependent
        piv = xp.sum(xp.where(onehot, a, 0.0), axis=-1)
        piv = xp.where(do, piv, 1.0)
        coef = xp.where(onehot | ~do[:, None], 0.0, a / piv[:, None])  # (B, m)
        rhs = xp.where(do, c / piv, 0.0)
        # w_j = rhs - coef . w, substituted into every torque row and the balance
        tj = xp.sum(xp.where(onehot[:, None, :], JT, 0.0), axis=-1)  # (B, n): column j of J^T
        gj = xp.sum(xp.where(onehot[:, None, :], G, 0.0), axis=-1)  # (B, 6)
        sub_JT = xp.where(onehot[:, None, :], 0.0, JT - tj[:, :, None] * coef[:, None, :])
        sub_G = xp.where(onehot[:, None, :], 0.0, G - gj[:, :, None] * coef[:, None, :])
        JT = xp.where(do[:, None, None], sub_JT, JT)
        G = xp.where(do[:, None, None], sub_G, G)
        toff = xp.where(do[:, None], toff + tj * rhs[:, None], toff)
        wext = xp.where(do[:, None], wext + gj * rhs[:, None], wext)
        # the box row of w_j moves into slot k; w_j's own box is freed
        lo_j = xp.sum(xp.where(onehot, box_lo, 0.0), axis=-1)
        hi_j = xp.sum(xp.where(onehot, box_hi, 0.0), axis=-1)
        slot = (xp.arange(n)[None, :] == k)[:, :, None]  # (1, n, 1)
        JT = xp.where(do[:, None, None] & slot, -coef[:, None, :], JT)
        toff = xp.where(do[:, None] & slot[:, :, 0], rhs[:, None], toff)
        new_lo = xp.where(do, lo_j, xp.where(pinned, -qt[:, 0], tlo[:, k]))
        new_hi = xp.where(do, hi_j, xp.where(pinned, qt[:, 0], thi[:, k]))
        tlo = xp.where(slot[:, :, 0], new_lo[:, None], tlo)
        thi = xp.where(slot[:, :, 0], new_hi[:, None], thi)
        box_lo = xp.where(do[:, None] & onehot, free_lo, box_lo)
        box_hi = xp.where(do[:, None] & onehot, free_hi, box_hi)
        sw = xp.where(do[:, None] & onehot, 0.0, sw)
        # a dependent pinned row: redundant where its value already holds, else infeasible
        tol_c = 1e3 * eps * size
        dep = pinned & dependent
        infeasible = infeasible | (dep & (xp.abs(c) > tol_c))
        JT = xp.where(dep[:, None, None] & slot, 0.0, JT)
        toff = xp.where(dep[:, None] & slot[:, :, 0], 0.0, toff)
        elim.append(do)
        pivots.append(onehot & do[:, None])
        coefs.append(coef)
        rhss.append(rhs)
    record = Elimination(
        any_pin=any_pin,
        w_pin=pin_w,
        w_value=c_w,
        t_elim=xp.stack(elim) if n else xp.zeros((0,) + any_pin.shape, bool),
        t_pivot=xp.stack(pivots) if n else xp.zeros((0,) + pin_w.shape, bool),
        t_coef=xp.stack(coefs) if n else xp.zeros((0,) + pin_w.shape, dtype),
        t_rhs=xp.stack(rhss) if n else xp.zeros((0,) + any_pin.shape, dtype),
        infeasible=infeasible,
    )
    reduced = (G, JT, tlo, thi, box_lo, box_hi, wext, toff)
    # invalid problems go to the kernel as they came (it flags them): nothing of them enters
    # the elimination, whose backward pass would turn their infinities into NaN
    reduced = tuple(
        xp.where(valid.reshape((-1,) + (1,) * (r.ndim - 1)), r, o)
        for r, o in zip(reduced, original)
    )
    return reduced, record


def _valid(arrays, xp):
    """``(B,)`` bool: problems whose values are all finite, with ``lo <= hi``."""
    G, JT, tlo, thi, wlo, whi, wext, toff = arrays
    ok = xp.all(xp.isfinite(G), axis=(-2, -1)) & xp.all(xp.isfinite(JT), axis=(-2, -1))
    for x in (tlo, thi, wlo, whi, wext, toff):
        ok = ok & xp.all(xp.isfinite(x), axis=-1)
    return ok & xp.all(tlo <= thi, axis=-1) & xp.all(wlo <= whi, axis=-1)


def _cleaned(arrays, valid, xp):
    """The arrays with every invalid problem replaced by a harmless one (unit boxes)."""
    out = []
    for i, x in enumerate(arrays):
        safe = -1.0 if i in (2, 4) else (1.0 if i in (3, 5) else 0.0)
        out.append(xp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, safe))
    return tuple(out)


def restore_wrenches(w, elim: Elimination, xp):
    """The wrenches of the original problem from those ``w (B, m)`` of the reduced one: the
    pinned components at their values, then each pivot in reverse order of elimination."""
    w = xp.where(elim.w_pin, elim.w_value, w)
    for k in reversed(range(elim.t_elim.shape[0])):
        wj = elim.t_rhs[k] - xp.sum(elim.t_coef[k] * w, axis=-1)
        w = xp.where(elim.t_pivot[k], wj[:, None], w)
    return w
