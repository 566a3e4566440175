"""The parts every refinement shares: the grasp scenes' (:mod:`jaxstab.refinement`) and the
environment scenes' (:mod:`jaxstab.environment_refinement`).

Both run an optimizer on a smooth lower bound ``F`` of the margin, keep each candidate's best
accepted iterate, screen the kept iterates exactly and return, per candidate, the kept
iterate where its exact margin is not below the input's (the rule differs by scene: see the
callers), else the input. Shared here: the row selection of that choice
(:func:`where_rows`, :func:`improve`), the history of candidates that stopped early
(:func:`hold_last`), and the result's assembly with its timers (:func:`refine_result`).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from jaxstab.problems.scene_parts import Candidates
from jaxstab.results import RefineResult


def where_rows(mask, new, old, xp=np):
    """``new`` in the rows (leading axis) where ``mask`` is set, else ``old`` (``xp``:
    ``numpy`` or ``jax.numpy``)."""
    return xp.where(xp.asarray(mask).reshape((-1,) + (1,) * (xp.ndim(new) - 1)), new, old)


def improve(best, new, take):
    """The pytree ``best`` (host arrays, one row per candidate) with the rows ``take`` of
    ``new`` (an iterate's pytree of the same structure) in place of its own."""
    return jax.tree_util.tree_map(lambda a, b: where_rows(take, np.asarray(b), a), best, new)


def hold_last(history) -> None:
    """Fills, in place, the steps of ``history (steps + 1, n)`` that a candidate did not run
    (NaN: it stopped) with its last value."""
    for t in range(1, history.shape[0]):
        miss = np.isnan(history[t])
        history[t, miss] = history[t - 1, miss]


def refine_result(
    candidates: Candidates,
    kept,
    final_margin,
    initial_margin,
    history,
    best_objective,
    steps_taken,
    seconds: tuple,
    t_start: float,
) -> RefineResult:
    """The :class:`~jaxstab.RefineResult` of a refinement that keeps the refined iterate
    where ``kept`` (its margin ``final_margin``, its objective ``best_objective``) and the
    input elsewhere (``initial_margin``, ``history[0]``); ``candidates``: the chosen ones.
    ``seconds``: ``(initial_screen, optimize, final_screen)``; ``total`` runs to now from
    ``t_start``."""
    initial_screen, optimize, final_screen = seconds
    timings = dict(
        initial_screen=initial_screen,
        optimize=optimize,
        final_screen=final_screen,
        total=time.perf_counter() - t_start,
    )
    return RefineResult(
        candidates=candidates,
        margin=np.asarray(np.where(kept, final_margin, initial_margin), np.float64),
        initial_margin=np.asarray(initial_margin, np.float64),
        history=history,
        objective=np.asarray(np.where(kept, best_objective, history[0]), np.float64),
        improved=kept,
        steps_taken=steps_taken,
        timings=timings,
    )
