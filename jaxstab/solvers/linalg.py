"""Tiny dense linear algebra, unrolled and vectorized over a trailing batch axis.

Every array here is laid out *batch-last*: a vector of size ``d`` for ``B`` problems is an
array of shape ``(d, B)`` or a list of ``d`` arrays of shape ``(B,)``, a matrix ``(d, d, B)``
or nested lists. Each operation is then a handful of
elementwise loops over the batch that XLA fuses and vectorizes, instead of one call into
LAPACK per problem: the right shape of work for the 6-20 variable problems of this library.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def lead(x, like):
    """``x`` with leading unit axes up to the rank of ``like``: a per-problem value ``(B,)``
    made ready to meet per-row arrays ``(..., B)``. Broadcasting aligns trailing axes, so
    this is what implicit rank promotion would do, written out (the tests forbid the
    implicit form). Scalars and arrays of ``like``'s rank pass unchanged."""
    extra = jnp.ndim(like) - jnp.ndim(x)
    if jnp.ndim(x) == 0 or extra <= 0:
        return x
    return jnp.reshape(x, (1,) * extra + jnp.shape(x))


def computed_once(when, tree, otherwise):
    """``tree``, computed into memory once instead of inside each of its consumers (on a CPU).

    XLA's CPU fusion copies cheap elementwise producers into every consumer: a per-problem
    value of shape ``(B,)`` that feeds ``(p, B)`` expressions is then recomputed for each of
    the ``p`` rows of every consumer, and a ``(p, B)`` intermediate with several consumers
    is recomputed in each (``jax.lax.optimization_barrier`` does not prevent it there). A
    conditional is a boundary that fusion does not cross, so ``tree`` is returned through
    ``lax.cond(when, tree, otherwise)``. The caller passes a ``when`` that is true whenever the
    result is used but that the compiler cannot prove true (for instance "some problem is
    still running" inside a loop that only runs while one is), and an ``otherwise`` of the
    same structure that is harmless if it were ever taken. Measured on the grasp-margin
    interior point: 2.6 times fewer elementwise operations per iteration, 12-15% less
    time (``benchmarks/RESULTS.md``). On other backends, where a conditional costs a round
    trip to the host and fusion heuristics differ, ``tree`` is returned unchanged.
    """
    if jax.default_backend() != "cpu":
        return tree
    return jax.lax.cond(when, lambda: tree, lambda: otherwise)


def materialized(tree):
    """``tree``, computed into memory once, before any of its consumers runs (on a CPU).

    :func:`computed_once` for values outside a loop, where no runtime condition is at hand:
    the conditional's predicate is a constant hidden from the compiler behind an
    optimization barrier, so it is always true but cannot be folded away. Used where a
    fused consumer would otherwise recompute an expensive producer per element (measured:
    the LP's columns ``J^T N / sigma`` recomputed inside their concatenation took 26 ns per
    element, XLA's CPU loop emitter does not vectorize a concatenation of computed rows).
    """
    if jax.default_backend() != "cpu":
        return tree
    always = jax.lax.optimization_barrier(jnp.array(True))
    return jax.lax.cond(always, lambda: tree, lambda: jax.tree_util.tree_map(jnp.zeros_like, tree))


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


def cholesky(mat, floor, lift=None):
    """Cholesky factor of a small symmetric matrix given as nested lists of ``(B,)`` arrays.

    Unrolled over the matrix and vectorized over the batch. Pivots are floored at ``floor``
    (shape ``(B,)`` or scalar), so a semidefinite or slightly indefinite input (round-off)
    still gives a finite factor.

    Args:
      mat: ``mat[i][j]`` of shape ``(B,)``, symmetric (only the lower triangle is read).
      floor: smallest squared pivot.
      lift: if given, a squared pivot below ``floor`` is replaced by ``max(lift * mat[j][j],
        floor)`` instead of ``floor``: a pivot lost to cancellation then stiffens its direction
        instead of dividing the entries below it by almost nothing.

    Returns:
      The lower factor ``L`` as nested lists, ``L[i][j]`` for ``j <= i``.
    """
    d = len(mat)
    L = [[None] * d for _ in range(d)]
    for j in range(d):
        acc = mat[j][j]
        for k in range(j):
            acc = acc - L[j][k] * L[j][k]
        if lift is None:
            ljj = jnp.sqrt(jnp.maximum(acc, floor))
        else:
            ljj = jnp.sqrt(jnp.where(acc >= floor, acc, jnp.maximum(lift * mat[j][j], floor)))
        L[j][j] = ljj
        inv = 1.0 / ljj
        for i in range(j + 1, d):
            acc = mat[i][j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            L[i][j] = acc * inv
    return L


def gram_factor(cols, dot, floor, lift=None):
    """The lower factor ``L`` with ``L L' = C' C`` of the Gram matrix of the columns ``cols``,
    by modified Gram-Schmidt on the columns themselves (``L' = R`` of ``C = Q R``).

    The Cholesky factor of ``C' C`` formed first (:func:`cholesky`) inherits the round-off of
    the products, relative to the smallest eigenvalue: ``eps * cond(C)^2``, which in float32
    reaches one for ``cond(C)`` about 3e3. ``R`` of the columns is the exact factor of a
    matrix within ``eps`` of ``C`` column by column (Bjorck), so solves with it followed by
    one round of iterative refinement (the corrected semi-normal equations) are accurate to
    about ``eps * cond(C)``. Each squared pivot is a squared norm, never negative.

    Args:
      cols: ``d`` columns, each a pytree of arrays whose last axis is the batch.
      dot: ``dot(u, v)``, the ``(B,)`` inner products of two columns.
      floor: smallest squared pivot.
      lift: as in :func:`cholesky`: a squared pivot below ``floor`` becomes ``max(lift *
        |c_j|^2, floor)``.

    Returns:
      ``L`` as nested lists, ``L[i][j]`` for ``j <= i`` (shape ``(B,)`` each).
    """
    d = len(cols)
    L = [[None] * d for _ in range(d)]
    v = list(cols)
    for j in range(d):
        nn = dot(v[j], v[j])
        if lift is None:
            rjj = jnp.sqrt(jnp.maximum(nn, floor))
        else:
            n0 = dot(cols[j], cols[j])
            rjj = jnp.sqrt(jnp.where(nn >= floor, nn, jnp.maximum(lift * n0, floor)))
        L[j][j] = rjj
        inv = 1.0 / rjj
        q = jax.tree_util.tree_map(lambda a: a * lead(inv, a), v[j])
        for k in range(j + 1, d):
            r = dot(q, v[k])
            L[k][j] = r
            v[k] = jax.tree_util.tree_map(lambda a, b: a - lead(r, b) * b, v[k], q)
    return L


def cholesky_solve(L, b):
    """Solves ``L L^T x = b`` for the factor of :func:`cholesky`; ``b`` a list of ``(B,)``."""
    d = len(L)
    y = [None] * d
    for j in range(d):
        acc = b[j]
        for k in range(j):
            acc = acc - L[j][k] * y[k]
        y[j] = acc / L[j][j]
    x = [None] * d
    for j in reversed(range(d)):
        acc = y[j]
        for k in range(j + 1, d):
            acc = acc - L[k][j] * x[k]
        x[j] = acc / L[j][j]
    return x
