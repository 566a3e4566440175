"""Tiny dense linear algebra, unrolled and vectorized over a trailing batch axis.

Every array here is laid out *batch-last*: a vector of size ``d`` for ``B`` problems is an
array of shape ``(d, B)``, a matrix ``(d, d, B)``. Each operation is then a handful of
elementwise loops over the batch that XLA fuses and vectorizes, instead of one call into
LAPACK per problem: the right shape of work for the 6-20 variable problems of this library.
"""

from __future__ import annotations

import jax.numpy as jnp


def householder_qr(at):
    """QR of a tall matrix ``at = Q [R; 0]`` by Householder reflections.

    Args:
      at: Shape ``(m, c, B)`` with ``m >= c``.

    Returns:
      ``(q, r)``: ``q`` of shape ``(m, m, B)`` orthogonal, ``r`` of shape ``(c, c, B)`` upper
      triangular with ``at = q[:, :c] @ r`` for every problem of the batch.
    """
    m, c, nb = at.shape
    dtype = at.dtype
    q = jnp.broadcast_to(jnp.eye(m, dtype=dtype)[:, :, None], (m, m, nb))
    a = at
    rows = jnp.arange(m)[:, None]
    tiny = jnp.finfo(dtype).tiny
    for j in range(c):
        x = jnp.where(rows >= j, a[:, j, :], 0.0)  # (m, B)
        alpha = jnp.sqrt(jnp.sum(x * x, axis=0))  # (B,)
        sign = jnp.where(x[j] >= 0, 1.0, -1.0).astype(dtype)
        v = x.at[j].add(sign * alpha)
        vnorm2 = jnp.sum(v * v, axis=0)
        ok = vnorm2 > tiny
        scale = jnp.where(ok, 2.0 / jnp.where(ok, vnorm2, 1.0), 0.0)  # (B,)
        # a <- (I - scale v v^T) a ; q <- q (I - scale v v^T)
        va = jnp.sum(v[:, None, :] * a, axis=0)  # (c, B)
        a = a - scale * v[:, None, :] * va[None, :, :]
        qv = jnp.sum(q * v[None, :, :], axis=1)  # (m, B)
        q = q - scale * qv[:, None, :] * v[None, :, :]
    return q, a[:c]


def solve_upper_t(r, b, tol):
    """Solves ``r^T u = b`` with ``r`` upper triangular, treating tiny pivots as zero.

    A pivot with ``|r_jj| <= tol`` gives ``u_j = 0`` (the pseudo-inverse's choice for a
    rank-deficient ``r``) instead of a division by (nearly) zero.

    Args:
      r: Shape ``(c, c, B)``.
      b: Shape ``(c, B)``.
      tol: Shape ``(B,)`` or scalar.

    Returns:
      ``u`` of shape ``(c, B)``.
    """
    c = r.shape[0]
    u = []
    for j in range(c):
        acc = b[j]
        for i in range(j):
            acc = acc - r[i, j] * u[i]
        piv = r[j, j]
        good = jnp.abs(piv) > tol
        u.append(jnp.where(good, acc / jnp.where(good, piv, 1.0), 0.0))
    return jnp.stack(u) if u else jnp.zeros_like(b)


def solve_upper(r, b, tol):
    """Solves ``r u = b`` with ``r`` upper triangular; tiny pivots give zero components."""
    c = r.shape[0]
    u = [None] * c
    for j in reversed(range(c)):
        acc = b[j]
        for i in range(j + 1, c):
            acc = acc - r[j, i] * u[i]
        piv = r[j, j]
        good = jnp.abs(piv) > tol
        u[j] = jnp.where(good, acc / jnp.where(good, piv, 1.0), 0.0)
    return jnp.stack(u) if u else jnp.zeros_like(b)


def cholesky(mat, jitter):
    """Cholesky factor of symmetric positive (semi)definite matrices, unrolled.

    Pivots are floored at ``jitter`` times the matrix's largest diagonal entry, so a
    semidefinite or slightly indefinite input (round-off) still gives a finite factor.

    Args:
      mat: Shape ``(d, d, B)``.
      jitter: relative pivot floor (Python float).

    Returns:
      The lower factor as a list of columns: ``cols[j]`` has shape ``(d, B)`` and holds
      ``L[:, j]`` (zeros above the diagonal).
    """
    d = mat.shape[0]
    diag_max = jnp.max(jnp.abs(jnp.diagonal(mat, axis1=0, axis2=1)), axis=-1)  # (B,)
    floor = jitter * diag_max + jnp.finfo(mat.dtype).tiny
    cols = []
    rows = jnp.arange(d)[:, None]
    for j in range(d):
        col = mat[:, j]
        for k in range(j):
            col = col - cols[k] * cols[k][j]
        piv = jnp.sqrt(jnp.maximum(col[j], floor))
        col = jnp.where(rows >= j, col / piv, 0.0)
        cols.append(col)
    return cols


def cholesky_solve(cols, b):
    """Solves ``L L^T x = b`` for the factor of :func:`cholesky`. ``b``: shape ``(d, B)``."""
    d = len(cols)
    y = [None] * d
    for j in range(d):
        acc = b[j]
        for k in range(j):
            acc = acc - cols[k][j] * y[k]
        y[j] = acc / cols[j][j]
    x = [None] * d
    for j in reversed(range(d)):
        acc = y[j]
        for k in range(j + 1, d):
            acc = acc - cols[j][k] * x[k]
        x[j] = acc / cols[j][j]
    return jnp.stack(x)
