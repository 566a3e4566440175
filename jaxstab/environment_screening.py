"""Screening candidates of a scene with an environment under the three models
(:func:`jaxstab.screen` with ``model=``; the models: :mod:`jaxstab.problems.environment_models`).

For every candidate, the problems of the chosen model are solved for every force the operation
asks to check (and the conic model's apex, the weight alone); the candidate's margin is their
minimum, as in the grasp screen. ``"grasp"`` solves grasp LPs (:func:`jaxstab.solve_margin`),
``"contacts"`` and ``"hybrid"`` contact programs (:func:`jaxstab.solve_contact_margin`, exact
cones or inscribed pyramids, ``cone=``); ``certify=True`` re-solves borderline answers with
HiGHS (LPs, pyramids) or Clarabel (exact cones).

With ``early_stop=True`` a candidate is not solved for further forces once one failed: the
problems of a chunk are solved force by force, each candidate taking next the force it has
left that failed most often so far in the screen (:func:`_solve_early`), in batches of every
candidate still alive (padded to the solver's buckets, so few compilations). The verdicts are
those of the full screen; a failing candidate's margin is the smallest of the forces solved
before it stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import numpy as np

from jaxstab.problems.contact import trailing_shapes
from jaxstab.problems.environment_models import MODELS
from jaxstab.problems.environment_scene import EnvironmentScene
from jaxstab.problems.operations import ConicOperation, check_operation
from jaxstab.results import ScreenResult
from jaxstab.solvers.lp.solve import solve_margin
from jaxstab.solvers.socp.solve import CONES, solve_contact_margin
from jaxstab.screening_parts import (
    EarlyStopRows,
    FailureRates,
    assemble_result,
    check_chunk_size,
    check_collisions_flag,
    chunk_line,
    collision_flags,
    first_bad_status,
    new_timings,
)

#: Trailing (per-problem) dimensions of every field of a grasp or contact problem (the two
#: share their fields' names): the leading ones are the batch.
_TRAILING = {k: len(v) for k, v in trailing_shapes(1, 6, 1).items()}


def default_chunk(forces: int) -> int:
    """Candidates per chunk: about 2048, as many as fill the native solver's padded batch
    (a power of two, :func:`~jaxstab.solvers.socp.native.native_bucket`) with their
    ``forces`` problems each (2048 candidates of 9 forces, 18432 problems, padded to 32768,
    copied the data of 14336 unsolved problems per call; 1820 fill 16384)."""
    return max(1, (1 << (2048 * forces).bit_length() - 1) // forces)


def take_pairs(problem, batch: tuple, rows, cols):
    """The problems ``(rows[i], cols[i])`` of a problem of batch ``(m, Q)``, as a flat batch
    ``(len(rows),)`` (host arrays; fields without a batch stay shared)."""
    changes = {}
    for f in dataclasses.fields(problem):
        v = getattr(problem, f.name)
        if v is None:
            continue
        a = np.asarray(v)
        t = _TRAILING[f.name]
        if a.ndim > t:
            changes[f.name] = np.broadcast_to(a, batch + a.shape[a.ndim - t :])[rows, cols]
    return dataclasses.replace(problem, **changes)


def _solve_early(problem, solve, rates: FailureRates):
    """Early stopping over one problem of batch ``(m, Q)`` (module docstring).

    Round by round, every candidate that has neither failed nor run out of forces solves the
    force it has left with the highest failure rate (``rates``, counts over the screen,
    updated in place; ties by index); a negative margin or an unusable status fails it.
    Returns ``(margins (m, Q), NaN where skipped; first status (m,) that is not exact, in
    solve order, else 0; problems solved)``.
    """
    m, Q = (int(x) for x in np.shape(problem.external_wrench)[:2])
    per = np.full((m, Q), np.nan)
    first_bad = np.zeros(m, np.int32)
    rows = EarlyStopRows(m, Q)
    n_solved = 0
    while (todo := rows.todo()).size:
        nxt = np.argmin(np.where(rows.done[todo], np.inf, -rates.rate()[None, :]), axis=1)
        sol = solve(take_pairs(problem, (m, Q), todo, nxt))
        mar, st = np.asarray(sol.margin, np.float64), np.asarray(sol.status)
        rows.record(todo, nxt, mar, st, per, first_bad, todo, rates)
        n_solved += todo.size
    return per, first_bad, n_solved


def default_model(scene) -> str:
    """``"hybrid"`` for a scene with an environment, else ``"grasp"``."""
    return "hybrid" if isinstance(scene, EnvironmentScene) else "grasp"


def screen_environment(
    scene: EnvironmentScene,
    candidates,
    operation,
    *,
    model=None,
    cone: str = "exact",
    robust: str = "polyhedral",
    early_stop: bool = False,
    certify: bool = False,
    chunk_size=None,
    check_apex=None,
    options=None,
    progress: bool = True,
    exact_tol: float = 1e-3,
    exact_splits: int = 64,
    collisions=None,
) -> ScreenResult:
    """:func:`jaxstab.screen` of an :class:`~jaxstab.EnvironmentScene` (its docstring).

    Raises:
      ValueError: an unknown ``model`` or ``cone``, bad candidates (naming the field).
    """
    t_start = time.perf_counter()
    model = _check_arguments(scene, model, cone, robust, early_stop, collisions)
    if operation is None:
        operation = scene.default_operation()
    check_operation(operation)
    n = scene.check_candidates(candidates)
    apex = isinstance(operation, ConicOperation) if check_apex is None else bool(check_apex)
    Q = operation.n_forces + int(apex)
    chunk_size = check_chunk_size(default_chunk(Q) if chunk_size is None else chunk_size)
    per, status = np.full((n, Q), np.nan), np.zeros(n, np.int32)
    t = new_timings()
    solve = functools.partial(_solve_model, model, cone, certify, options)
    n_lps = 0
    rates = FailureRates(Q)  # early stopping's failure rates per force
    for c0 in range(0, n, chunk_size):
        c1 = min(n, c0 + chunk_size)
        t0 = time.perf_counter()
        problems = scene.model_problems(candidates[np.arange(c0, c1)], operation, model, apex)
        t1 = time.perf_counter()
        t["build"] += t1 - t0
        for idx, prob in problems:
            n_lps += _solve_rows(prob, solve, c0 + idx, per, status, rates if early_stop else None)
        t["solve"] += time.perf_counter() - t1
        if progress:
            chunk_line(f"screen ({model})", c1, n, t_start, per, percent=False)
    flags = collision_flags(scene, candidates, collisions, t)
    res = assemble_result(
        per, status, operation.n_forces, apex, t, n_lps, bool(early_stop), "polyhedral"
    )
    res = dataclasses.replace(res, collision=flags)
    if robust == "exact":  # the certified bracket (jaxstab.environment_certified)
        from jaxstab.environment_certified import environment_exact

        res = environment_exact(
            scene, candidates, operation, res, model=model, cone=cone, certify=certify,
            options=options, tol=exact_tol, splits=exact_splits, chunk=chunk_size,
            progress=progress, timings=t,
        )  # fmt: skip
    t["total"] = time.perf_counter() - t_start
    return res


def _check_arguments(scene, model, cone, robust, early_stop, collisions) -> str:
    """The model (``"hybrid"`` for ``None``), or a ``ValueError`` naming the argument that a
    screen of a scene with an environment does not take."""
    if getattr(scene, "environment", None) is None:
        raise ValueError(f"model: {model!r} needs a scene with an environment (supports)")
    if robust not in ("polyhedral", "exact") or (robust == "exact" and early_stop):
        raise ValueError(
            "robust, early_stop: a scene with an environment takes robust='polyhedral' (with "
            "or without early_stop) or 'exact' (without: the bracket starts from every "
            f"force's margin), got robust={robust!r}, early_stop={early_stop!r}"
        )
    check_collisions_flag(collisions)
    model = "hybrid" if model is None else model
    if model not in MODELS:
        raise ValueError(f"model: expected one of {MODELS}, got {model!r}")
    if cone not in CONES:
        raise ValueError(f"cone: expected one of {CONES}, got {cone!r}")
    return model


def _solve_model(model: str, cone: str, certify: bool, options, prob):
    """The solution of a model's problem: a grasp LP (:func:`jaxstab.solve_margin`) for
    ``"grasp"``, else a contact program (:func:`jaxstab.solve_contact_margin`)."""
    if model == "grasp":
        return solve_margin(prob, certify=certify, options=options)
    return solve_contact_margin(prob, cone=cone, certify=certify, options=options)


def _solve_rows(prob, solve, rows, per, status, rates) -> int:
    """Solves the problem ``prob`` of batch ``(len(rows), Q)`` (the candidates ``rows`` of a
    chunk that share a contact layout) and writes their rows of ``per`` and ``status``; with
    ``rates`` (early stopping), force by force (:func:`_solve_early`). Returns the number of
    problems solved."""
    if rates is not None:
        per[rows], status[rows], solved = _solve_early(prob, solve, rates)
        return solved
    sol: Any = solve(prob)
    mar, st = np.asarray(sol.margin, np.float64), np.asarray(sol.status)
    per[rows] = mar
    status[rows] = first_bad_status(st)
    return mar.size
