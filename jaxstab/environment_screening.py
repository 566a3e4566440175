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
import sys
import time
from typing import Any

import numpy as np

from jaxstab.problems.collision import check_collisions
from jaxstab.problems.contact import trailing_shapes
from jaxstab.problems.environment_models import MODELS
from jaxstab.problems.environment_scene import EnvironmentScene
from jaxstab.problems.operations import ConicOperation, check_operation
from jaxstab.results import ScreenResult
from jaxstab.solvers.lp.solve import solve_margin
from jaxstab.solvers.socp.solve import CONES, solve_contact_margin
from jaxstab.solvers.status import EXACT, usable, verdict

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


def _solve_early(problem, solve, tried, failed):
    """Early stopping over one problem of batch ``(m, Q)`` (module docstring).

    Round by round, every candidate that has neither failed nor run out of forces solves the
    force it has left with the highest failure rate ``failed / tried`` (counts over the
    screen, updated in place; ties by index); a negative margin or an unusable status fails
    it. Returns ``(margins (m, Q), NaN where skipped; first status (m,) that is not exact, in
    solve order, else 0; problems solved)``.
    """
    m, Q = (int(x) for x in np.shape(problem.external_wrench)[:2])
    per = np.full((m, Q), np.nan)
    first_bad = np.zeros(m, np.int32)
    done = np.zeros((m, Q), bool)
    alive = np.ones(m, bool)
    n_solved = 0
    while True:
        todo = np.flatnonzero(alive & ~done.all(1))
        if not todo.size:
            return per, first_bad, n_solved
        rate = failed / np.maximum(tried, 1)
        nxt = np.argmin(np.where(done[todo], np.inf, -rate[None, :]), axis=1)
        sol = solve(take_pairs(problem, (m, Q), todo, nxt))
        mar, st = np.asarray(sol.margin, np.float64), np.asarray(sol.status)
        per[todo, nxt] = mar
        done[todo, nxt] = True
        new_bad = ~np.isin(st, EXACT) & (first_bad[todo] == 0)
        first_bad[todo[new_bad]] = st[new_bad]
        fail = ~(mar >= 0) | ~usable(st)
        np.add.at(tried, nxt, 1)
        np.add.at(failed, nxt, fail)
        alive[todo[fail]] = False
        n_solved += todo.size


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
    if getattr(scene, "environment", None) is None:
        raise ValueError(f"model: {model!r} needs a scene with an environment (supports)")
    if robust not in ("polyhedral", "exact") or (robust == "exact" and early_stop):
        raise ValueError(
            "robust, early_stop: a scene with an environment takes robust='polyhedral' (with "
            "or without early_stop) or 'exact' (without: the bracket starts from every "
            f"force's margin), got robust={robust!r}, early_stop={early_stop!r}"
        )
    if collisions not in (None, True, False):
        raise ValueError(f"collisions: expected None, True or False, got {collisions!r}")
    model = "hybrid" if model is None else model
    if model not in MODELS:
        raise ValueError(f"model: expected one of {MODELS}, got {model!r}")
    if cone not in CONES:
        raise ValueError(f"cone: expected one of {CONES}, got {cone!r}")
    if operation is None:
        operation = scene.default_operation()
    check_operation(operation)
    n = scene.check_candidates(candidates)
    conic = isinstance(operation, ConicOperation)
    apex = conic if check_apex is None else bool(check_apex)
    P = operation.n_forces
    Q = P + int(apex)
    if chunk_size is None:
        chunk_size = default_chunk(Q)
    if (
        isinstance(chunk_size, bool)
        or not isinstance(chunk_size, (int, np.integer))
        or chunk_size < 1
    ):
        raise ValueError(f"chunk_size: expected an integer >= 1, got {chunk_size!r}")
    per = np.full((n, Q), np.nan)
    status = np.zeros(n, np.int32)
    t = dict(kinematics=0.0, build=0.0, solve=0.0, robust=0.0)
    n_lps = 0
    tried, failed = np.zeros(Q), np.zeros(Q)  # early stopping's failure rates per force

    def solve(prob):
        if model == "grasp":
            return solve_margin(prob, certify=certify, options=options)
        return solve_contact_margin(prob, cone=cone, certify=certify, options=options)

    for c0 in range(0, n, chunk_size):
        c1 = min(n, c0 + chunk_size)
        sub = candidates[np.arange(c0, c1)]
        t0 = time.perf_counter()
        problems = scene.model_problems(sub, operation, model, apex)
        t1 = time.perf_counter()
        t["build"] += t1 - t0
        for idx, prob in problems:
            rows = c0 + idx
            if early_stop:
                per[rows], status[rows], solved = _solve_early(prob, solve, tried, failed)
                n_lps += solved
                continue
            sol: Any = solve(prob)
            mar, st = np.asarray(sol.margin, np.float64), np.asarray(sol.status)
            per[rows] = mar
            bad = ~np.isin(st, EXACT)
            status[rows] = np.where(bad.any(1), st[np.arange(len(idx)), np.argmax(bad, 1)], 0)
            n_lps += mar.size
        t["solve"] += time.perf_counter() - t1
        if progress:
            frac = np.mean(np.nanmin(per[:c1], axis=1) >= 0)
            print(
                f"screen ({model}): {c1}/{n} candidates, {time.perf_counter() - t_start:.1f} s, "
                f"stable so far {100 * frac:.1f}%",
                file=sys.stderr,
                flush=True,
            )
    per_f = per[:, :P]
    apex_m = per[:, -1] if apex else np.full(n, np.nan)
    margin = np.nanmin(per, axis=1) if n else np.zeros(0)
    filled = np.where(np.isnan(per_f), np.inf, per_f)
    worst = np.argmin(filled, axis=1) if n else np.zeros(0, int)
    if apex:
        worst = np.where(apex_m < np.min(filled, axis=1), -1, worst)
    flags = candidates.collision
    if collisions:
        t0 = time.perf_counter()
        flags = check_collisions(scene, candidates).collides
        t["collision"] = time.perf_counter() - t0
    res = ScreenResult(
        margin=margin,
        stable=verdict(margin, status),
        per_primitive=per_f,
        worst_primitive=worst.astype(np.int64),
        apex_margin=apex_m,
        status=status,
        timings=t,
        n_lps=n_lps,
        early_stop=bool(early_stop),
        robust="polyhedral",
        collision=None if collisions is False or flags is None else np.asarray(flags, bool),
    )
    if robust == "exact":  # the certified bracket (jaxstab.environment_certified)
        from jaxstab.environment_certified import environment_exact

        res = environment_exact(
            scene, candidates, operation, res, model=model, cone=cone, certify=certify,
            options=options, tol=exact_tol, splits=exact_splits, chunk=chunk_size,
            progress=progress, timings=t,
        )  # fmt: skip
    t["total"] = time.perf_counter() - t_start
    return res
