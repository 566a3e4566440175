r"""``robust="exact"`` of :func:`jaxstab.screen`: a certified bracket of the worst margin over a
conic operation's whole admissible set, by branch and bound over sub-cones.

For the grasp model the margin ``V`` is concave in the force (the optimal value of an LP in
its right-hand side, which is affine in the force). Over one cell of the cap
(:mod:`jaxstab.problems.cone_cells`) the admissible forces lie in a polytope ``conv(0, q_j)``,
so ``min V`` there is at least ``min(V(0), V(q_j))`` and at most the margin of any admissible
force of the cell (the *upper* end). The lower end is tightened by :func:`affine_lower`: on each
simplex of the cell's pyramid ``V`` is above the affine function that matches it at the
vertices, whose minimum over the cell's forces is in closed form, and exact where the LP's
optimal basis does not change over the cell (its value is piecewise linear). The screen's
own polyhedral check gives the start for free: the ``n`` sectors between consecutive
primitives are cells whose tips are two primitives and the nominal force. The cell with the
smallest lower end (the largest gap to the best upper end) is split in two, its halves
bounded, until ``upper - lower <= tol`` or the budget of splits runs out.

The contact models (``"contacts"``, ``"hybrid"``) shrink their friction cones by ``s W``, ``W``
the load scale of the external wrench (:mod:`jaxstab.problems.contact`), so their raw margin
``s`` is not concave in the force; it still has a bound of the same kind. Write
``f = sum_j l_j v_j`` over the polytope's vertices (``l`` convex weights) and take the optimal
solutions ``x_j`` at the vertices (raw margins ``s_j``, load scales ``W_j``). Their mixture
``sum_j l_j x_j`` balances ``f`` (the balance and the hybrid model's offset ``w_0`` are linear
in the wrench), reserves at least ``sum_j l_j s_j W_j`` of every contact (the reserve is
concave in the contact force) and ``sum_j l_j s_j`` of every robot limit. So ``s(f)`` is at
least ``min(sum l_j s_j, sum l_j s_j W_j / W(f))``. When every ``s_j >= 0`` both are at least
``min_j s_j`` (``W(f) <= sum l_j W_j``, as ``W`` is a norm of an affine map; the mediant of the
ratios). Otherwise, where the numerator ``N = sum l_j s_j W_j`` is negative, ``W(f)`` may be
replaced by any smaller positive value: by the tangent plane ``T`` of ``W`` at the vertices'
centre (``W`` is convex), which is affine in ``l``; a ratio of affine functions of ``l`` takes
its minimum over the simplex at a vertex, so the second term is at least
``min(0, min_j s_j W_j / T_j)`` where every ``T_j > 0`` (``-inf`` else). That is
:func:`cell_lower` (with ``W = T = 1`` it is the concave bound of the grasp model); it tends
to ``s`` as the cell shrinks (the affine bound needs concavity: not used). The reported margin
is the increasing map of ``s`` (``s / (1 - s)`` below zero), applied to both ends.

The bracket holds to the solver's tolerance: a ``CONVERGED`` margin is within
``SolverOptions.tolerance`` of the exact one (``certify=True`` re-solves borderline answers
exactly); an unconverged one is a lower bound, used for the lower end only.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Protocol

import numpy as np

from jaxstab.problems import cone_cells
from jaxstab.problems.operations import ConicOperation
from jaxstab.solvers.status import EXACT

#: ``bracket_status`` codes of :class:`jaxstab.ScreenResult`.
BRACKET_CLOSED = 0
BRACKET_BUDGET = 1


class Evaluator(Protocol):
    """What the branch and bound asks of a model: margins of (candidate, force) pairs."""

    #: Whether the margin is the contact models' map of ``s`` (``s / (1 - s)`` below zero).
    mapped: bool
    #: Whether the margin is concave in the force (the grasp model), so the affine bound holds.
    concave: bool

    def solve(self, cand: np.ndarray, forces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(margin, status)`` ``(b,)`` of candidates ``cand (b,)`` under forces ``(b, 3)``."""
        ...

    def load(self, cand: np.ndarray, forces: np.ndarray) -> np.ndarray:
        """The load scale ``W`` ``(...)`` of forces ``(..., 3)`` (ones for the grasp model)."""
        ...

    def load_lower(self, cand: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """``T_j`` ``(..., J)``: an affine minorant of ``W`` (its tangent plane at a point)
        evaluated at the ``vertices (..., J, 3)`` (ones for the grasp model)."""
        ...


def raw_of(margin, mapped: bool):
    """The raw margin ``s`` of reported margins (the inverse of :func:`margin_of`)."""
    margin = np.asarray(margin, np.float64)
    if not mapped:
        return margin
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(margin >= 0, margin, margin / (1.0 + margin))
    return np.where(margin <= -1.0, -np.inf, s)


def margin_of(s, mapped: bool):
    """The reported margin of raw margins ``s``: ``s``, or ``s / (1 - s)`` below zero."""
    s = np.asarray(s, np.float64)
    if not mapped:
        return s
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.where(s >= 0, s, s / (1.0 - s))
    return np.where(s == -np.inf, -1.0, m)


def cell_lower(s: np.ndarray, load: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """Lower bound of the raw margin over ``conv(vertices)`` (module docstring) from the
    vertices' raw margins ``s (..., J)``, load scales ``(..., J)`` and the values of an
    affine minorant of the load scale there, ``tangent (..., J)``."""
    lo = np.min(s, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        num = s * load
        ratio = np.where(num < 0, num / np.where(tangent > 0, tangent, 1.0), 0.0)
        tail = np.where(np.all(tangent > 0, axis=-1), np.min(ratio, axis=-1), -np.inf)
    tail = np.where(np.all(num >= 0, axis=-1), np.inf, np.minimum(tail, 0.0))
    return np.minimum(lo, tail)


#: The two simplices ``conv(0, q_i, q_j, q_k)`` of a cell's pyramid (tips in
#: :func:`~jaxstab.problems.cone_cells.polygon` order: inner0, inner1, outer0, outer1); a triangle has only the
#: second (its first two tips are one).
_SIMPLICES = ((0, 1, 3), (0, 3, 2))


def affine_lower(fr, cells, magnitude, tips, s_tips, s_apex):
    """The concave model's tighter bound over the cells, and where it is attained.

    On a simplex ``conv(0, q_i, q_j, q_k)`` a concave margin is at least the affine function
    ``l(f) = V(0) + g.f`` that matches it at the four vertices (``V(sum l_v v) >= sum l_v
    V(v)``). The cell's admissible forces lie in the union of its pyramid's simplices, so the
    margin's minimum over them is at least the smallest, over the simplices, of ``l``'s
    minimum over the whole piece ``{t d : d in the cell, 0 <= t <= m}``, which is
    ``V(0) + min(0, m min_d g.d)`` (:func:`~jaxstab.problems.cone_cells.min_linear`, exact). Where the margin is
    affine over the pyramid (one LP basis) this is its exact minimum: unlike the vertices'
    minimum it does not pay for the tips' overshoot of the sphere.

    Args:
      cells: ``(..., 4)``; tips: ``(..., 4, 3)``; s_tips: ``(..., 4)`` margins at the tips;
        s_apex: ``(...)`` at zero force.

    Returns:
      ``(lower (...), force (..., 3))``: ``-inf`` where not finite; the admissible force
      of the cell where the smallest ``l`` is attained.
    """
    lower = np.full(cells.shape[:-1], np.inf)
    force = np.zeros(cells.shape[:-1] + (3,))
    for n_s, (i, j, k) in enumerate(_SIMPLICES):
        qi, qj, qk = tips[..., i, :], tips[..., j, :], tips[..., k, :]
        ri, rj, rk = (s_tips[..., t] - s_apex for t in (i, j, k))
        # Cramer's rule: g solves [qi; qj; qk] g = [ri, rj, rk]
        cjk, cki, cij = np.cross(qj, qk), np.cross(qk, qi), np.cross(qi, qj)
        det = np.sum(qi * cjk, -1)
        usable = (cells[..., 0] > 0) if n_s == 0 else np.ones(cells.shape[:-1], bool)
        usable &= np.abs(det) > 1e-12 * magnitude**3
        usable &= np.isfinite(ri) & np.isfinite(rj) & np.isfinite(rk)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            g = (ri[..., None] * cjk + rj[..., None] * cki + rk[..., None] * cij) / np.where(
                usable, det, 1.0
            )[..., None]
            g = np.where(usable[..., None], g, 0.0)
            mu, d = cone_cells.min_linear(fr, cells, g)
            val = s_apex + np.minimum(0.0, magnitude * mu)
        val = np.where(usable & np.isfinite(val), val, np.where(usable, -np.inf, np.inf))
        better = val < lower
        lower = np.where(better, val, lower)
        force = np.where(better[..., None], magnitude * d, force)
    return np.where(np.isfinite(lower), lower, -np.inf), force


@dataclasses.dataclass
class _State:
    """The branch and bound of a block of ``n`` candidates (raw margins throughout)."""

    cells: np.ndarray  # (n, K, 4) rho0, rho1 (units of R), phi0, phi1
    lower: np.ndarray  # (n, K); +inf where unused
    count: np.ndarray  # (n,) cells in use
    upper: np.ndarray  # (n,) best raw margin of an admissible force
    worst: np.ndarray  # (n, 3) that force
    pending: np.ndarray  # (n, 2, 3) corners to evaluate next round
    has_pending: np.ndarray  # (n, 2)
    splits: np.ndarray  # (n,)
    apex_raw: np.ndarray  # (n,) raw margin at zero operation force
    bad_status: np.ndarray  # (n,) first non-exact solver status seen, else 0
    n_lps: int = 0


def _first_per_candidate(cand, key):
    """Indices of the rows with the smallest ``key`` of each distinct candidate."""
    order = np.lexsort((key, cand))
    _, first = np.unique(cand[order], return_index=True)
    return order[first]


def _offer(state: _State, cand, forces, s, status):
    """Admissible forces with usable exact margins tighten the upper ends."""
    ok = np.flatnonzero(np.isin(status, EXACT))
    if not ok.size:
        return
    best = ok[_first_per_candidate(cand[ok], s[ok])]
    i = cand[best]
    better = s[best] < state.upper[i]
    state.upper[i[better]] = s[best][better]
    state.worst[i[better]] = forces[best][better]


def _note_status(state: _State, cand, status):
    """Keeps the first non-exact solver status of each candidate."""
    bad = np.flatnonzero(~np.isin(status, EXACT))
    if not bad.size:
        return
    first = bad[_first_per_candidate(cand[bad], np.zeros(bad.size))]
    i = cand[first]
    fresh = state.bad_status[i] == 0
    state.bad_status[i[fresh]] = status[first][fresh]


def _start(ev: Evaluator, op: ConicOperation, per_primitive, apex, apex_ok, max_splits) -> _State:
    """The root cells (sectors between primitives) from the polyhedral check, the nominal
    force and the rim point of each candidate's worst primitive."""
    n, P = per_primitive.shape
    fr = cone_cells.frame(op)
    a, _, _, R = fr
    m = op.magnitude
    cand = np.arange(n)
    prims = np.asarray(op.primitive_forces(), np.float64)
    worst = np.argmin(np.where(np.isnan(per_primitive), np.inf, per_primitive), axis=1)
    theta = 2 * np.pi * worst / P
    rim = m * cone_cells.directions(fr, R * np.cos(theta), R * np.sin(theta))
    forces = np.concatenate([np.tile(m * a, (n, 1)), rim])
    both = np.concatenate([cand, cand])
    mar, st = ev.solve(both, forces)
    s = raw_of(mar, ev.mapped)
    state = _State(
        cells=np.zeros((n, P + max_splits, 4)),
        lower=np.full((n, P + max_splits), np.inf),
        count=np.full(n, P),
        upper=np.full(n, np.inf),
        worst=np.zeros((n, 3)),
        pending=np.zeros((n, 2, 3)),
        has_pending=np.zeros((n, 2), bool),
        splits=np.zeros(n, int),
        apex_raw=raw_of(apex, ev.mapped),
        bad_status=np.zeros(n, np.int32),
        n_lps=2 * n,
    )
    s_apex = state.apex_raw
    state.upper = np.where(apex_ok & ~np.isnan(s_apex), s_apex, np.inf)
    _offer(state, both, forces, s, st)
    _note_status(state, both, st)
    # each root cell's vertices: the apex, the nominal force, primitives i and i + 1
    i1 = (np.arange(P) + 1) % P
    sp = raw_of(per_primitive, ev.mapped)
    verts = np.zeros((n, P, 4, 3))
    verts[:, :, 1] = m * a
    verts[:, :, 2] = prims[None]
    verts[:, :, 3] = prims[i1][None]
    sv = np.stack(
        [
            np.broadcast_to(s_apex[:, None], (n, P)),
            np.broadcast_to(s[:n, None], (n, P)),
            sp,
            sp[:, i1],
        ],
        -1,
    )
    load = ev.load(cand[:, None, None], verts)
    state.cells[:, :P] = cone_cells.root_cells(P)[None]
    lower = cell_lower(sv, load, ev.load_lower(cand[:, None], verts))
    if ev.concave:  # tips on the plane a.f = m: m a (twice), p_i, p_{i+1}
        tips = np.concatenate([verts[:, :, 1:2], verts[:, :, 1:]], 2)
        aff, point = affine_lower(fr, state.cells[:, :P], m, tips, sv[..., [1, 1, 2, 3]],
                                  sv[..., 0])  # fmt: skip
        lower = np.maximum(lower, aff)
        k = np.argmin(lower, axis=1)
        state.pending[:, 0] = point[cand, k]
        state.has_pending[:, 0] = True
    state.lower[:, :P] = lower
    return state


def _round(ev: Evaluator, op: ConicOperation, state: _State, active: np.ndarray, tol: float):
    """Splits the lowest cell of every ``active`` candidate and bounds both halves; the
    corners queued last round are evaluated in the same batch."""
    fr = cone_cells.frame(op)
    m = op.magnitude
    A = np.flatnonzero(active)
    k = np.argmin(state.lower[A], axis=1)
    parent, parent_lower = state.cells[A, k], state.lower[A, k]
    halves = np.stack(cone_cells.split_cells(parent, fr[3]), 1)  # (a, 2, 4)
    tips = cone_cells.tips(fr, halves, m, _centre(fr, halves, state.worst[A]))  # (a, 2, 4, 3)
    solve_tip = np.ones(tips.shape[:3], bool)
    solve_tip[:, :, 1] = halves[:, :, 0] > 0  # a triangle's apex vertex once
    tip_cand = np.broadcast_to(A[:, None, None], solve_tip.shape)
    pend = state.has_pending[A]
    cand = np.concatenate([tip_cand[solve_tip], np.broadcast_to(A[:, None], pend.shape)[pend]])
    forces = np.concatenate([tips[solve_tip], state.pending[A][pend]])
    mar, st = ev.solve(cand, forces)
    state.n_lps += cand.size
    s = raw_of(mar, ev.mapped)
    _note_status(state, cand, st)
    nt = int(solve_tip.sum())
    _offer(state, cand[nt:], forces[nt:], s[nt:], st[nt:])
    state.has_pending[A] = False
    st_tip = np.zeros(solve_tip.shape)
    st_tip[solve_tip] = s[:nt]
    st_tip[:, :, 1] = np.where(solve_tip[:, :, 1], st_tip[:, :, 1], st_tip[:, :, 0])
    # bounds of the halves over conv(0, tips)
    s_apex = state.apex_raw[A]
    sv = np.concatenate([np.broadcast_to(s_apex[:, None, None], (A.size, 2, 1)), st_tip], -1)
    verts = np.concatenate([np.zeros((A.size, 2, 1, 3)), tips], 2)
    load = ev.load(A[:, None, None], verts)
    lower = cell_lower(sv, load, ev.load_lower(A[:, None], verts))
    if ev.concave:
        aff, point = affine_lower(fr, halves, m, tips, st_tip, s_apex[:, None])
        lower = np.maximum(lower, aff)
    lower = np.maximum(lower, parent_lower[:, None])
    slot = state.count[A]
    state.cells[A, k], state.lower[A, k] = halves[:, 0], lower[:, 0]
    state.cells[A, slot], state.lower[A, slot] = halves[:, 1], lower[:, 1]
    state.count[A] += 1
    state.splits[A] += 1
    # next round: a force of each half that is still open: where the affine bound is
    # smallest (concave models), else the cap corner at the lowest tip
    if ev.concave:
        state.pending[A] = point
    else:
        j = np.argmin(st_tip, axis=2)  # (a, 2)
        cf = cone_cells.corner_forces(fr, halves, m)  # (a, 2, 4, 3)
        state.pending[A] = np.take_along_axis(cf, j[:, :, None, None], 2)[:, :, 0]
    up = margin_of(state.upper[A], ev.mapped)
    state.has_pending[A] = up[:, None] - margin_of(lower, ev.mapped) > tol


#: Put the tips' plane of a cell tangent to the sphere at the worst force found so far where
#: that force lies in the cell (where the minimum likely is: no overshoot there).
CENTRE_ON_WORST = True


def _centre(fr, halves, worst):
    """``(a, 2, 3)``: the direction of ``worst (a, 3)`` for the halves that contain it, NaN
    for the others (:func:`~jaxstab.problems.cone_cells.tips`)."""
    a, u, v, R = fr
    out = np.full(halves.shape[:2] + (3,), np.nan)
    along = worst @ a
    ok = along > 1e-12
    if not CENTRE_ON_WORST or not ok.any():
        return out
    x = np.stack([worst @ u, worst @ v], -1) / np.where(ok, along, 1.0)[:, None]
    inside = cone_cells.contains(halves, R, x[:, None, :]) & ok[:, None]
    d = worst / np.maximum(np.linalg.norm(worst, axis=-1, keepdims=True), 1e-300)
    return np.where(inside[..., None], d[:, None, :], out)


def certified_bracket(
    ev: Evaluator,
    op: ConicOperation,
    per_primitive: np.ndarray,
    apex: np.ndarray,
    status: np.ndarray,
    tol: float,
    max_splits: int,
    progress: str = "",
) -> dict:
    """The branch and bound for ``n`` candidates (module docstring).

    Args:
      ev: the model's :class:`Evaluator` (candidate indices ``0..n-1``).
      op: the conic operation (``half_angle > 0``).
      per_primitive: ``(n, P)`` margins at the operation's primitives (NaN: not solved).
      apex: ``(n,)`` margins at zero operation force (NaN: not solved).
      status: ``(n,)`` the screen's statuses (an apex margin counts as an upper end only
        where its candidate's solves were exact).
      tol: the bracket width to reach, in margin units.
      max_splits: splits per candidate at most.
      progress: a label: print a line per round to stderr when not empty.

    Returns:
      dict of ``lower``, ``upper`` ``(n,)`` (reported margins), ``worst_force (n, 3)``,
      ``bracket_status (n,)`` (``BRACKET_CLOSED``, ``BRACKET_BUDGET``), ``status``
      ``(n,)`` (the first non-exact solver status seen, else 0) and ``n_lps``.
    """
    n = per_primitive.shape[0]
    apex_ok = np.isin(status, EXACT) & ~np.isnan(apex)
    per_primitive, apex = _fill(ev, op, per_primitive, apex)
    state = _start(ev, op, per_primitive, apex, apex_ok, max_splits)
    rounds = 0
    while True:
        lo = margin_of(np.minimum(state.lower.min(1), state.upper), ev.mapped)
        gap = margin_of(state.upper, ev.mapped) - lo
        open_ = gap > tol
        active = open_ & (state.splits < max_splits)
        if progress:
            print(
                f"screen ({progress}): round {rounds}, {int(open_.sum())}/{n} brackets wider "
                f"than {tol:g}, {state.n_lps} LPs",
                file=sys.stderr,
                flush=True,
            )
        if not active.any():
            break
        _round(ev, op, state, active, tol)
        rounds += 1
    left = open_ & state.has_pending.any(1)
    if left.any():  # the corners queued by the last split
        A = np.flatnonzero(left)
        pend = state.has_pending[A]
        cand = np.broadcast_to(A[:, None], pend.shape)[pend]
        forces = state.pending[A][pend]
        mar, st = ev.solve(cand, forces)
        state.n_lps += cand.size
        _offer(state, cand, forces, raw_of(mar, ev.mapped), st)
    lower_raw = np.minimum(state.lower.min(1), state.upper)
    lower = margin_of(lower_raw, ev.mapped)
    upper = margin_of(state.upper, ev.mapped)
    return dict(
        lower=lower,
        upper=upper,
        worst_force=state.worst,
        bracket_status=np.where(upper - lower <= tol, BRACKET_CLOSED, BRACKET_BUDGET).astype(
            np.int8
        ),
        status=state.bad_status,
        n_lps=state.n_lps,
    )


def _fill(ev: Evaluator, op: ConicOperation, per_primitive, apex):
    """Solves the primitives and apex an early-stopped screen skipped (NaN)."""
    per_primitive = np.array(per_primitive, np.float64)
    apex = np.array(apex, np.float64)
    prims = np.asarray(op.primitive_forces(), np.float64)
    i, j = np.nonzero(np.isnan(per_primitive))
    k = np.flatnonzero(np.isnan(apex))
    if i.size or k.size:
        cand = np.concatenate([i, k])
        forces = np.concatenate([prims[j], np.zeros((k.size, 3))])
        mar, _ = ev.solve(cand, forces)
        per_primitive[i, j] = mar[: i.size]
        apex[k] = mar[i.size :]
    return per_primitive, apex


#: The LPs per solver call of the branch and bound. A batch is cut into pieces of the largest
#: size, the last padded to the smallest size that holds it. Three sizes: three compilations
#: per chunk size, made once (the rounds' batches shrink fast, so every size is met early).
_SIZES = (256, 1024, 4096)
PIECE = _SIZES[-1]


def padded_rows(b: int) -> int:
    return next(size for size in _SIZES if size >= min(b, PIECE))


class GraspEvaluator:
    """:class:`Evaluator` of the grasp model on one screen chunk (``arrays``, its first
    candidates real), through the screen's compiled solve ``solve``."""

    mapped = False
    concave = True

    def __init__(self, solve, scene, arrays, op: ConicOperation, certify, options):
        from jaxstab.problems.operations import ForcefulOperation

        # gathered on the host (numpy): an eager device gather compiles for every index shape
        self._solve, self._scene = solve, scene
        self._arrays = tuple(np.asarray(a) for a in arrays)
        self._certify, self._options = certify, options
        self._wcap = np.asarray(
            scene.external_wrenches(ForcefulOperation(op.point, np.zeros(3)))[0], np.float64
        )
        self._M = np.asarray(scene.force_to_wrench_matrix(op), np.float64)

    def solve(self, cand, forces):
        b = cand.size
        mar, st = np.zeros(b), np.zeros(b, np.int32)
        wext = self._wcap[None] + forces @ self._M.T
        for p0 in range(0, b, PIECE):
            p1 = min(b, p0 + PIECE)
            size = padded_rows(p1 - p0)
            take = np.concatenate([np.arange(p0, p1), np.full(size - (p1 - p0), p1 - 1)])
            arrays = tuple(a[cand[take]] for a in self._arrays)
            m, s = self._solve(
                self._scene, arrays, wext[take], self._certify, self._options, per_candidate=True
            )
            mar[p0:p1], st[p0:p1] = m[: p1 - p0], s[: p1 - p0]
        return mar, st

    def load(self, cand, forces):
        return np.ones(np.shape(forces)[:-1])

    def load_lower(self, cand, vertices):
        return np.ones(np.shape(vertices)[:-1])


def apply_bracket(res, out: dict, n_lps: int):
    """``res`` (a polyhedral :class:`~jaxstab.ScreenResult`) with the bracket ``out`` of
    :func:`certified_bracket`: ``margin`` its lower end, ``stable`` the certified verdict."""
    from jaxstab.solvers.status import verdict

    status = np.where(res.status != 0, res.status, out["status"]).astype(np.int32)
    return dataclasses.replace(
        res,
        margin=out["lower"],
        stable=verdict(out["lower"], status),
        status=status,
        margin_lower=out["lower"],
        margin_upper=out["upper"],
        worst_force=out["worst_force"],
        bracket_status=out["bracket_status"],
        polyhedral_margin=res.margin,
        n_lps=res.n_lps + n_lps,
        robust="exact",
    )


def merge_brackets(parts: list) -> dict:
    """One bracket dict from the dicts of consecutive blocks of candidates."""
    keys = ("lower", "upper", "worst_force", "bracket_status", "status")
    out: dict = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    out["n_lps"] = int(sum(p["n_lps"] for p in parts))
    return out


def certified_screen(
    solve, scene, op, res, chunks_data, certify, options, tol, max_splits, progress
):
    """``robust="exact"`` of the grasp screen: :func:`certified_bracket` chunk by chunk."""
    if res.n == 0:
        return exact_without_cone(res, op)
    parts, c0 = [], 0
    for arrays, m_real in chunks_data:
        sl = slice(c0, c0 + m_real)
        ev = GraspEvaluator(solve, scene, arrays, op, certify, options)
        label = f"exact, candidates {c0}-{c0 + m_real}" if progress else ""
        parts.append(
            certified_bracket(
                ev,
                op,
                res.per_primitive[sl],
                res.apex_margin[sl],
                res.status[sl],
                tol,
                max_splits,
                label,
            )
        )
        c0 += m_real
    out = merge_brackets(parts)
    return apply_bracket(res, out, out["n_lps"])


def check_exact_arguments(exact_tol, exact_splits) -> None:
    """``ValueError`` naming ``exact_tol`` or ``exact_splits`` when out of range."""
    if isinstance(exact_tol, bool) or not isinstance(exact_tol, (int, float, np.floating)):
        raise ValueError(f"exact_tol: expected a number > 0, got {exact_tol!r}")
    if not (np.isfinite(exact_tol) and exact_tol > 0):
        raise ValueError(f"exact_tol: expected a finite number > 0, got {exact_tol!r}")
    if (
        isinstance(exact_splits, bool)
        or not isinstance(exact_splits, (int, np.integer))
        or exact_splits < 0
    ):
        raise ValueError(f"exact_splits: expected an integer >= 0, got {exact_splits!r}")


def exact_without_cone(res, op):
    """``robust="exact"`` of an idealized operation or a cone of half angle 0: the checked
    forces are the whole admissible set (with the apex, the segment to it: concave), so the
    polyhedral margin is the worst case, ``[margin, margin]``. Where ``early_stop`` skipped a
    force the lower end is ``-inf`` (``bracket_status`` 1)."""
    forces = np.asarray(op.forces(), np.float64)
    checked = res.per_primitive
    if not np.all(np.isnan(res.apex_margin)):
        checked = np.concatenate([checked, res.apex_margin[:, None]], 1)
    complete = ~np.isnan(checked).any(1)
    with np.errstate(invalid="ignore"):
        filled = np.where(np.isnan(res.per_primitive), np.inf, res.per_primitive)
        j = np.argmin(filled, axis=1) if res.n else np.zeros(0, int)
        at_apex = res.apex_margin <= np.min(filled, axis=1, initial=np.inf)
    worst = np.where(at_apex[:, None], 0.0, forces[j])
    return dataclasses.replace(
        res,
        margin_lower=np.where(complete, res.margin, -np.inf),
        margin_upper=res.margin,
        worst_force=worst,
        bracket_status=np.where(complete, BRACKET_CLOSED, BRACKET_BUDGET).astype(np.int8),
        polyhedral_margin=res.margin,
    )
