"""The status codes every solver and reference of jaxstab returns, and the verdict they allow.

One vocabulary: the batched solvers (grasp LP, contact SOCP, both backends), the exact
references (:mod:`jaxstab.solvers.reference`: HiGHS, Clarabel) and certification all report a
:class:`Status` code per problem, and every stable verdict is formed by :func:`verdict`.
"""

from __future__ import annotations

import enum

import jax.numpy as jnp


class Status(enum.IntEnum):
    """Status codes of a solution (``sol.status``), one per problem.

    Attributes:
      CONVERGED: the solver certified its answer: for the batched solvers, a weak-duality
        bound within the tolerance of the returned margin (so the margin is within the
        tolerance of the exact one, and never above it by more than round-off); for a
        reference, its solver reported the optimum.
      MAX_ITERATIONS: the iteration limit was reached first; ``margin`` is the last primal
        feasible iterate, a lower bound of the exact margin.
      RANK_DEFICIENT: the grasp matrix has rank < 6 but the balance is consistent; the solver
        optimized over the null space of the rank-6 part it found, so ``margin`` is a lower
        bound. ``certify=True`` re-solves those whose margin is below its tolerance.
      INFEASIBLE: no wrench distribution balances the external wrench (rank-deficient and
        inconsistent ``G``). ``margin`` is the most negative finite number of the dtype (the
        grasp LP), ``-1`` (contacts), ``-inf`` (a reference).
      INVALID_INPUT: the problem held NaN or infinite values, or ``lo > hi`` (only reachable
        inside ``jit``; called eagerly, such input raises ``ValueError``). ``margin`` as for
        ``INFEASIBLE``.
      NUMERICAL_ERROR: a non-finite value appeared during the iterations; the last finite
        iterate is returned and ``margin`` is a lower bound. For a reference: its solver
        stopped without an answer (a limit or numerical trouble); ``margin`` is NaN.
      CERTIFIED: ``certify=True`` replaced this problem's answer with the exact reference's.
      SKIPPED: a reference masked this problem out (``mask``); its outputs are NaN.
    """

    CONVERGED = 0
    MAX_ITERATIONS = 1
    RANK_DEFICIENT = 2
    INFEASIBLE = 3
    INVALID_INPUT = 4
    NUMERICAL_ERROR = 5
    CERTIFIED = 6
    SKIPPED = -1

    @property
    def message(self) -> str:
        """One line that says what a margin with this status is worth."""
        return _MESSAGES[self]


_MESSAGES = {
    Status.CONVERGED: "certified optimal within the tolerance",
    Status.MAX_ITERATIONS: "iteration limit reached; the margin is a lower bound",
    Status.RANK_DEFICIENT: "grasp matrix of rank < 6; the margin is a lower bound",
    Status.INFEASIBLE: "no forces balance the load; never stable",
    Status.INVALID_INPUT: "NaN, infinite or inconsistent input; no answer",
    Status.NUMERICAL_ERROR: "numerical trouble; the margin is a lower bound (NaN from a reference)",
    Status.CERTIFIED: "re-solved exactly by the reference (certify=True)",
    Status.SKIPPED: "not solved (masked out)",
}


def usable(status):
    """Where a margin is an answer at all: neither ``INVALID_INPUT`` nor ``INFEASIBLE``
    (``status`` a NumPy or JAX integer array)."""
    return (status != int(Status.INVALID_INPUT)) & (status != int(Status.INFEASIBLE))


def verdict(margin, status):
    """The stable verdict of margins and their statuses: ``margin >= 0`` and :func:`usable`.

    Every ``stable`` field of jaxstab is this. A nonnegative margin of a usable problem is
    attained by a feasible point whatever the status (the solvers return primal-feasible
    answers), so a ``True`` verdict is exact; a negative margin of an uncertified status is a
    lower bound, and ``certify=True`` settles it.
    """
    return (margin >= 0) & usable(status)


def status_codes(converged, numerical, *, infeasible, invalid, rank_deficient=None):
    """The ``(B,)`` int32 status codes of a batched solver's answers, from its flags.

    One priority for every problem kind (a later flag overrides an earlier one):
    ``CONVERGED`` where ``converged`` else ``MAX_ITERATIONS``; ``NUMERICAL_ERROR`` where
    ``numerical`` and not converged; ``RANK_DEFICIENT`` (kinds that report it); then
    ``INFEASIBLE``; then ``INVALID_INPUT``. Traceable (JAX arrays).
    """
    status = jnp.where(converged, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(numerical & ~converged, Status.NUMERICAL_ERROR, status)
    if rank_deficient is not None:
        status = jnp.where(rank_deficient, Status.RANK_DEFICIENT, status)
    status = jnp.where(infeasible, Status.INFEASIBLE, status)
    return jnp.where(invalid, Status.INVALID_INPUT, status).astype(jnp.int32)


# The statuses whose margin is exact to the tolerance (the rest are lower bounds or no answer).
EXACT = (Status.CONVERGED, Status.CERTIFIED)


def name(code) -> str:
    """The status name of an integer code (the number itself for another number)."""
    try:
        return Status(int(code)).name
    except ValueError:
        return str(int(code))
