"""The parts every screen shares: the grasp scenes' (:mod:`jaxstab.screening`) and the
environment scenes' (:mod:`jaxstab.environment_screening`).

* argument checks (``chunk_size``, ``collisions``) with their messages;
* the timers of a result (:func:`new_timings`) and the per-chunk progress line
  (:func:`chunk_line`);
* early stopping's bookkeeping: the failure rate of every force over the screen
  (:class:`FailureRates`) and, per block of candidates, which (candidate, force) pairs are
  solved and which candidates have not failed (:class:`EarlyStopRows`);
* the rows' first non-exact status (:func:`first_bad_status`), the collision flags of a
  result (:func:`collision_flags`) and the assembly of a :class:`~jaxstab.ScreenResult` from
  the margins of every candidate under every force (:func:`assemble_result`).

Everything here works on whole chunks or batches (numpy), never per candidate.
"""

from __future__ import annotations

import sys
import time
from typing import Optional

import numpy as np

from jaxstab.problems.collision import check_collisions
from jaxstab.results import ScreenResult
from jaxstab.solvers.status import EXACT, usable, verdict


def check_chunk_size(chunk_size):
    """``chunk_size`` itself, or a ``ValueError`` unless it is an integer ``>= 1``."""
    if (
        isinstance(chunk_size, bool)
        or not isinstance(chunk_size, (int, np.integer))
        or chunk_size < 1
    ):
        raise ValueError(f"chunk_size: expected an integer >= 1, got {chunk_size!r}")
    return chunk_size


def check_collisions_flag(collisions) -> None:
    """A ``ValueError`` unless ``collisions`` is ``None``, ``True`` or ``False``."""
    if collisions not in (None, True, False):
        raise ValueError(f"collisions: expected None, True or False, got {collisions!r}")


def new_timings() -> dict:
    """A result's timers, all at zero: ``kinematics``, ``build``, ``solve``, ``robust`` (the
    screen adds ``collision`` and ``total`` as it goes)."""
    return dict(kinematics=0.0, build=0.0, solve=0.0, robust=0.0)


def chunk_line(label: str, done: int, n: int, t_start: float, per, *, percent: bool) -> None:
    """Prints the progress line of a screen after its first ``done`` of ``n`` candidates to
    stderr: the seconds since ``t_start`` and the share stable so far (``per (n, Q)``, the
    margins of every force; NaN where not solved), with the share done when ``percent``."""
    frac = np.mean(np.nanmin(per[:done], axis=1) >= 0)
    share = f" ({100 * done / n:.0f}%)" if percent else ""
    print(
        f"{label}: {done}/{n} candidates{share}, {time.perf_counter() - t_start:.1f} s, "
        f"stable so far {100 * frac:.1f}%",
        file=sys.stderr,
        flush=True,
    )


def first_bad_status(st) -> np.ndarray:
    """Shape ``(m,)``: the first status of each row of ``st (m, Q)`` that is not exact (not
    converged or certified), ``0`` where every one is."""
    bad = ~np.isin(st, EXACT)
    return np.where(bad.any(1), st[np.arange(st.shape[0]), np.argmax(bad, 1)], 0)


class FailureRates:
    """How often each of a screen's ``Q`` forces was solved (``tried``) and failed
    (``failed``) so far: early stopping tries the likeliest failure first."""

    def __init__(self, forces: int):
        self.tried = np.zeros(forces)
        self.failed = np.zeros(forces)

    @property
    def known(self) -> bool:
        """Whether any force was solved yet."""
        return bool(self.tried.any())

    def rate(self) -> np.ndarray:
        """Shape ``(Q,)``: ``failed / tried`` (0 where never tried)."""
        return self.failed / np.maximum(self.tried, 1)

    def count(self, force, fail) -> None:
        """Counts the solves of ``force (k,)`` (indices, repeats allowed), ``fail (k,)`` bool."""
        np.add.at(self.tried, force, 1)
        np.add.at(self.failed, force, fail)


class EarlyStopRows:
    """Early stopping's state over a block of ``m`` candidates and ``Q`` forces: which pairs
    are solved (``done (m, Q)``) and which candidates have not failed (``alive (m,)``)."""

    def __init__(self, m: int, forces: int):
        self.done = np.zeros((m, forces), bool)
        self.alive = np.ones(m, bool)

    def todo(self) -> np.ndarray:
        """The candidates (block indices) that have neither failed nor run out of forces."""
        return np.flatnonzero(self.alive & ~self.done.all(1))

    def record(self, local, force, mar, st, per, status, rows, rates: FailureRates) -> None:
        """Records the answers ``mar, st (k,)`` of the pairs ``(local[i], force[i])`` (block
        indices; a candidate may come more than once): their margins into ``per[rows,
        force]``, the first status of each candidate that is not exact (in the batch's order)
        into ``status[rows]`` where it is still 0, the counts into ``rates``. A margin ``>= 0``
        is a feasible point whatever the status: only a negative margin or an unusable status
        fails the candidate."""
        per[rows, force] = mar
        self.done[local, force] = True
        bad = ~np.isin(st, EXACT)
        first_rows, first = np.unique(rows[bad], return_index=True)
        new = status[first_rows] == 0
        status[first_rows[new]] = st[bad][first[new]]
        fail = ~(mar >= 0) | ~usable(st)
        rates.count(force, fail)
        self.alive[local[fail]] = False


def collision_flags(scene, candidates, collisions, timings: dict) -> Optional[np.ndarray]:
    """The result's ``collision``: ``None`` for ``collisions=False``; checked now for
    ``True`` (timed as ``timings["collision"]``); else the candidates' own flags, if any."""
    flags = candidates.collision
    if collisions is False or (collisions is None and flags is None):
        return None
    if collisions:
        t0 = time.perf_counter()
        flags = check_collisions(scene, candidates).collides
        timings["collision"] = time.perf_counter() - t0
    return np.asarray(flags, bool)


def assemble_result(
    per, status, forces: int, apex: bool, timings: dict, n_lps: int, early_stop, robust: str
) -> ScreenResult:
    """The :class:`~jaxstab.ScreenResult` of the margins ``per (n, Q)`` of every candidate
    under every force checked (the apex last when ``apex``; NaN where early stopping skipped
    one) and the first non-exact statuses ``status (n,)``. ``forces``: the operation's
    forces; fewer columns before the apex (a cone of half angle 0: every primitive is the
    same force) are repeated to that many."""
    n = per.shape[0]
    n_check = per.shape[1] - int(apex)
    with np.errstate(invalid="ignore"):
        per_f = per[:, :n_check]
        if n_check < forces:
            per_f = np.repeat(per_f, forces, axis=1)
        apex_m = per[:, -1] if apex else np.full(n, np.nan)
        margin = np.nanmin(per, axis=1) if n else np.zeros(0)
        filled = np.where(np.isnan(per_f), np.inf, per_f)
        worst = np.argmin(filled, axis=1) if n else np.zeros(0, int)
        if apex:
            worst = np.where(apex_m < np.min(filled, axis=1), -1, worst)
    # A margin >= 0 is a feasible point of the problem whatever the status (the solvers
    # return exact primal values), so it certifies stability; only unusable statuses fail.
    return ScreenResult(
        margin=margin,
        stable=verdict(margin, status),
        per_primitive=per_f,
        worst_primitive=worst.astype(np.int64),
        apex_margin=apex_m,
        status=status,
        timings=timings,
        n_lps=n_lps,
        early_stop=early_stop,
        robust=robust,
    )
