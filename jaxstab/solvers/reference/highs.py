"""Exact reference for the grasp margin: HiGHS (highspy) simplex, float64, one LP at a time.

This is the certification back end of :func:`jaxstab.solve_margin` (``certify=True``) and the
reference of the tests and benchmarks. The LP of jaxstab.problems.grasp, with ``x = (w, s)``, ``m = 6k``
wrench columns and one margin column::

    maximize    s
    subject to  G w                      = -w_ext                  (6 rows)
                J^T w - r_tau s         >= tau_lo - tau_offset     (n rows)
                J^T w + r_tau s         <= tau_hi - tau_offset     (n rows)
                w     - r_w s           >= w_lo                    (m rows)
                w     + r_w s           <= w_hi                    (m rows)
                w free,  s <= 1

Speed: the column-wise sparsity pattern is built once per call (the union of the nonzeros of
``G`` and ``J^T`` over the batch, so block-diagonal ``J^T`` stays sparse), every instance's
values and row bounds are computed for the whole batch with numpy, and the Python loop only
re-passes the preallocated arrays with the array form of ``passModel`` to one reused
``highspy.Highs`` object with presolve off and primal simplex. Measured on the dual-arm LP this
was faster than ``changeCoeff``/``changeRowsBounds`` updates of a kept model.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from jaxstab.problems.grasp import GraspProblem, validate
from jaxstab.solvers.status import Status

__all__ = [
    "HighsResult",
    "highs_margin",
    "scipy_margin",
    "to_standard_form",
    "OPTIMAL",
    "INFEASIBLE",
    "OTHER",
    "SKIPPED",
]

#: Status codes of :class:`HighsResult`: jaxstab's one vocabulary (:class:`jaxstab.Status`),
#: under the names a reference's answers go by.
OPTIMAL = int(Status.CONVERGED)
INFEASIBLE = int(Status.INFEASIBLE)
OTHER = int(Status.NUMERICAL_ERROR)  # time or iteration limit, numerical trouble: margin is NaN
SKIPPED = int(Status.SKIPPED)  # masked out: margin is NaN

_INF = np.inf


class HighsResult(NamedTuple):
    """Exact margins of a batch, as numpy float64 arrays over the batch shape ``(...)``.

    Attributes:
      margin: Shape ``(...)``. Optimal ``s``; ``-inf`` where infeasible, NaN where not solved.
      wrenches: Shape ``(..., 6k)``. An optimal load distribution (NaN where not optimal).
      status: Shape ``(...)``, int, :class:`jaxstab.Status` codes: ``CONVERGED`` (``OPTIMAL``),
        ``INFEASIBLE``, ``NUMERICAL_ERROR`` (``OTHER``: HiGHS gave no answer), ``SKIPPED``.
      equality_dual: Shape ``(..., 6)``. ``dV/d(-w_ext)``: multipliers of ``G w = -w_ext``.
      torque_lo_dual: Shape ``(..., n)``, ``>= 0``: ``-dV/d(tau_lo)`` at fixed ``r``.
      torque_hi_dual: Shape ``(..., n)``, ``>= 0``: ``dV/d(tau_hi)`` at fixed ``r``.
      wrench_lo_dual: Shape ``(..., 6k)``, ``>= 0``: ``-dV/d(w_lo)`` at fixed ``r``.
      wrench_hi_dual: Shape ``(..., 6k)``, ``>= 0``: ``dV/d(w_hi)`` at fixed ``r``.
      iterations: Shape ``(...)``, int: simplex iterations.

    The duals are those of the Lagrangian
    ``L = s + y'(G w + w_ext) + l_lo'(J^T w + tau_offset - tau_lo - s r_tau)
    + l_hi'(tau_hi - s r_tau - J^T w - tau_offset) + u_lo'(w - w_lo - s r_w)
    + u_hi'(w_hi - s r_w - w) + (bound multiplier)(1 - s)``, so at the optimum the envelope
    theorem gives every derivative of the margin (remember ``r = (hi - lo) / 2`` also depends on
    the limits: ``dV/d(tau_hi) = l_hi - (l_lo + l_hi) s / 2``).
    """

    margin: np.ndarray
    wrenches: np.ndarray
    status: np.ndarray
    equality_dual: np.ndarray
    torque_lo_dual: np.ndarray
    torque_hi_dual: np.ndarray
    wrench_lo_dual: np.ndarray
    wrench_hi_dual: np.ndarray
    iterations: np.ndarray


def _flat_fields(problem: GraspProblem):
    """Validates and broadcasts every field to the full batch; returns flat float64 arrays."""
    batch, m, n = validate(problem)
    size = int(np.prod(batch, dtype=np.int64))

    def get(name, trailing):
        v = getattr(problem, name)
        if v is None:
            return np.zeros((size,) + trailing)
        a = np.asarray(v, dtype=np.float64)
        return np.broadcast_to(a, batch + trailing).reshape((size,) + trailing)

    return (
        batch,
        m,
        n,
        dict(
            G=get("grasp_matrix", (6, m)),
            JT=get("jacobian_t", (n, m)),
            tlo=get("torque_lo", (n,)),
            thi=get("torque_hi", (n,)),
            wlo=get("wrench_lo", (m,)),
            whi=get("wrench_hi", (m,)),
            wext=get("external_wrench", (6,)),
            off=get("torque_offset", (n,)),
        ),
    )


class Pattern:
    """Column-wise sparsity pattern of the margin LP for one ``(m, n)`` and nonzero pattern."""

    def __init__(self, m: int, n: int, g_mask: np.ndarray, jt_mask: np.ndarray):
        self.m, self.n = m, n
        self.num_col = m + 1
        self.num_row = 6 + 2 * n + 2 * m
        t_lo, t_hi, b_lo, b_hi = 6, 6 + n, 6 + 2 * n, 6 + 2 * n + m
        index: list[int] = []
        start = [0]
        # For every value slot, where it comes from: ("G", i, j), ("JT", i, j) twice,
        # box +1 twice; the last column holds -r_tau, +r_tau, -r_w, +r_w.
        g_slots, jt_lo_slots, jt_hi_slots, box_slots = [], [], [], []
        for j in range(m):
            for i in np.flatnonzero(g_mask[:, j]):
                g_slots.append((len(index), i, j))
                index.append(int(i))
            for i in np.flatnonzero(jt_mask[:, j]):
                jt_lo_slots.append((len(index), i, j))
                index.append(t_lo + int(i))
            for i in np.flatnonzero(jt_mask[:, j]):
                jt_hi_slots.append((len(index), i, j))
                index.append(t_hi + int(i))
            box_slots.append(len(index))
            index.append(b_lo + j)
            box_slots.append(len(index))
            index.append(b_hi + j)
            start.append(len(index))
        s_begin = len(index)
        index.extend(range(t_lo, t_lo + 2 * n + 2 * m))
        start.append(len(index))
        self.nnz = len(index)
        self.index = np.asarray(index, dtype=np.int32)
        self.start = np.asarray(start[:-1], dtype=np.int32)  # num_col entries
        self.s_begin = s_begin
        to = lambda sl: (
            tuple(np.asarray([x[k] for x in sl], dtype=np.int64) for k in range(3))
            if sl
            else (np.zeros(0, np.int64),) * 3
        )
        self.g_slots, self.jt_lo_slots, self.jt_hi_slots = (
            to(g_slots),
            to(jt_lo_slots),
            to(jt_hi_slots),
        )
        self.box_slots = np.asarray(box_slots, dtype=np.int64)
        self.col_cost = np.zeros(self.num_col)
        self.col_cost[-1] = 1.0
        self.col_lower = np.full(self.num_col, -_INF)
        self.col_upper = np.full(self.num_col, _INF)
        self.col_upper[-1] = 1.0
        self.integrality = np.zeros(self.num_col, dtype=np.int32)  # length num_col, always

    def values(self, f, idx):
        """Matrix values ``(len(idx), nnz)`` and row bounds ``(len(idx), num_row)`` x2."""
        B = len(idx)
        G, JT = f["G"][idx], f["JT"][idx]
        tlo, thi, wlo, whi = f["tlo"][idx], f["thi"][idx], f["wlo"][idx], f["whi"][idx]
        off, wext = f["off"][idx], f["wext"][idx]
        rt, rw = (thi - tlo) / 2, (whi - wlo) / 2
        val = np.empty((B, self.nnz))
        s, i, j = self.g_slots
        val[:, s] = G[:, i, j]
        s, i, j = self.jt_lo_slots
        val[:, s] = JT[:, i, j]
        s, i, j = self.jt_hi_slots
        val[:, s] = JT[:, i, j]
        val[:, self.box_slots] = 1.0
        val[:, self.s_begin :] = np.concatenate([-rt, rt, -rw, rw], -1)
        n, m = self.n, self.m
        lo = np.empty((B, self.num_row))
        hi = np.empty((B, self.num_row))
        lo[:, :6] = -wext
        hi[:, :6] = -wext
        lo[:, 6 : 6 + n] = tlo - off
        hi[:, 6 : 6 + n] = _INF
        lo[:, 6 + n : 6 + 2 * n] = -_INF
        hi[:, 6 + n : 6 + 2 * n] = thi - off
        lo[:, 6 + 2 * n : 6 + 2 * n + m] = wlo
        hi[:, 6 + 2 * n : 6 + 2 * n + m] = _INF
        lo[:, 6 + 2 * n + m :] = -_INF
        hi[:, 6 + 2 * n + m :] = whi
        return val, lo, hi


def to_standard_form(problem: GraspProblem, mask=None):
    """Sparse column-wise data of the margin LP of every (masked) instance, for other solvers.

    Returns:
      ``(pattern, values, row_lo, row_hi, index, batch)`` where ``pattern`` has ``num_col``,
      ``num_row``, ``start``, ``index`` (HiGHS CSC, ``start`` of length ``num_col``),
      ``col_lower``, ``col_upper``, ``col_cost`` (maximize); ``values`` is ``(B, nnz)``,
      ``row_lo``/``row_hi`` are ``(B, num_row)`` and ``index`` the flat batch indices solved.
    """
    batch, m, n, f = _flat_fields(problem)
    size = f["G"].shape[0]
    if mask is None:
        idx = np.arange(size)
    else:
        mk = np.asarray(mask)
        if mk.dtype != np.bool_:
            raise ValueError(f"mask: expected a bool array, got dtype {mk.dtype}")
        try:
            mk = np.broadcast_to(mk, batch)
        except ValueError:
            raise ValueError(
                f"mask: expected a bool array broadcastable to the batch shape "
                f"{batch}, got shape {mk.shape}"
            ) from None
        idx = np.flatnonzero(mk.reshape(-1))
    g_mask = np.any(f["G"][idx] != 0, axis=0) if len(idx) else np.ones((6, m), bool)
    jt_mask = np.any(f["JT"][idx] != 0, axis=0) if len(idx) else np.ones((n, m), bool)
    pat = Pattern(m, n, g_mask, jt_mask)
    val, lo, hi = pat.values(f, idx)
    return pat, val, lo, hi, idx, batch


_HIGHS = None


def shared_highs():
    """The one reused ``Highs`` object, with the fastest settings measured for this LP."""
    global _HIGHS
    if _HIGHS is None:
        import highspy

        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")
        h.setOptionValue("solver", "simplex")
        h.setOptionValue("simplex_strategy", 4)  # primal simplex: fastest here, see module doc
        h.setOptionValue("threads", 1)
        _HIGHS = h
    return _HIGHS


def highs_margin(
    problem: GraspProblem,
    mask=None,
    *,
    duals: bool = True,
    feasibility_tolerance: Optional[float] = None,
) -> HighsResult:
    """Solves the margin LP of every instance exactly with HiGHS (float64 simplex).

    Args:
      problem: a :class:`~jaxstab.GraspProblem` (numpy or JAX arrays, any batch shape).
      mask: optional bool array broadcastable to the batch shape; only instances where it is
        True are solved, the rest get status ``SKIPPED`` and NaN outputs.
      duals: also read the row duals (a few microseconds per LP).
      feasibility_tolerance: HiGHS's primal and dual feasibility tolerances for this call
        (``None``: HiGHS's defaults, 1e-7, which leave errors of about 1e-8 in margin units
        on these LPs; 1e-10 gives a reference good to about 1e-10).

    Returns:
      A :class:`HighsResult` over the problem's batch shape.

    Raises:
      ValueError: from :func:`jaxstab.problems.grasp.validate` for bad shapes or values, or naming
        ``mask``.
    """
    if feasibility_tolerance is None:
        return _highs_margin(problem, mask, duals)
    h = shared_highs()
    for name in ("primal_feasibility_tolerance", "dual_feasibility_tolerance"):
        h.setOptionValue(name, float(feasibility_tolerance))
    try:
        return _highs_margin(problem, mask, duals)
    finally:
        for name in ("primal_feasibility_tolerance", "dual_feasibility_tolerance"):
            h.setOptionValue(name, 1e-7)  # HiGHS's defaults


def _highs_margin(problem, mask, duals) -> HighsResult:
    import highspy

    pat, val, lo, hi, idx, batch = to_standard_form(problem, mask)
    m, n = pat.m, pat.n
    size = int(np.prod(batch, dtype=np.int64))
    margin = np.full(size, np.nan)
    wrenches = np.full((size, m), np.nan)
    status = np.full(size, SKIPPED, dtype=np.int32)
    iters = np.zeros(size, dtype=np.int64)
    rdual = np.full((size, pat.num_row), np.nan)

    h = shared_highs()
    ms = highspy.HighsModelStatus
    k_opt, k_inf, k_uinf = ms.kOptimal, ms.kInfeasible, ms.kUnboundedOrInfeasible
    maximize = highspy.ObjSense.kMaximize.value
    colwise = highspy.MatrixFormat.kColwise.value
    args = (
        pat.num_col,
        pat.num_row,
        pat.nnz,
        colwise,
        maximize,
        0.0,
        pat.col_cost,
        pat.col_lower,
        pat.col_upper,
    )
    start, index, integ = pat.start, pat.index, pat.integrality
    pass_model, run, get_status, get_solution, get_info = (
        h.passModel,
        h.run,
        h.getModelStatus,
        h.getSolution,
        h.getInfo,
    )
    for r, b in enumerate(idx):
        pass_model(*args, lo[r], hi[r], start, index, val[r], integ)
        run()
        st = get_status()
        if st == k_opt:
            sol = get_solution()
            x = sol.col_value
            margin[b] = x[-1]
            wrenches[b] = x[:-1]
            if duals:
                rdual[b] = sol.row_dual
            status[b] = OPTIMAL
            iters[b] = get_info().simplex_iteration_count
        elif st == k_inf or st == k_uinf:
            margin[b] = -np.inf
            status[b] = INFEASIBLE
        else:
            status[b] = OTHER
    # HiGHS reports row duals as d(objective)/d(row bound) for a maximization: the multiplier of
    # an active ">= lo" row is <= 0, of an active "<= hi" row >= 0.
    eq = rdual[:, :6]
    tl, th = -rdual[:, 6 : 6 + n], rdual[:, 6 + n : 6 + 2 * n]
    bl, bh = -rdual[:, 6 + 2 * n : 6 + 2 * n + m], rdual[:, 6 + 2 * n + m :]
    shp = lambda a, *t: a.reshape(batch + t)
    return HighsResult(
        margin=shp(margin),
        wrenches=shp(wrenches, m),
        status=shp(status),
        equality_dual=shp(eq, 6),
        torque_lo_dual=shp(tl, n),
        torque_hi_dual=shp(th, n),
        wrench_lo_dual=shp(bl, m),
        wrench_hi_dual=shp(bh, m),
        iterations=shp(iters),
    )


def scipy_margin(problem: GraspProblem) -> tuple[np.ndarray, np.ndarray]:
    """Independent second reference: ``scipy.optimize.linprog(method="highs")``, dense input.

    Builds the LP densely from the problem (no code shared with :func:`highs_margin` beyond
    validation), one call per instance. Slow (milliseconds per LP): for tests.

    Args:
      problem: a :class:`~jaxstab.GraspProblem`.

    Returns:
      ``(margin, status)`` over the batch shape: margin ``-inf`` where infeasible and NaN on
      other failures; status ``OPTIMAL``/``INFEASIBLE``/``OTHER`` as in :class:`HighsResult`.
    """
    from scipy.optimize import linprog

    batch, m, n, f = _flat_fields(problem)
    size = f["G"].shape[0]
    margin = np.full(size, np.nan)
    status = np.full(size, OTHER, dtype=np.int32)
    c = np.zeros(m + 1)
    c[-1] = -1.0  # minimize -s
    eye = np.eye(m)
    bounds = [(None, None)] * m + [(None, 1.0)]
    for b in range(size):
        JT = f["JT"][b]
        rt = (f["thi"][b] - f["tlo"][b]) / 2
        rw = (f["whi"][b] - f["wlo"][b]) / 2
        # J^T w + r s <= hi - off;  -J^T w + r s <= off - lo;  same for the box.
        A_ub = np.block(
            [[JT, rt[:, None]], [-JT, rt[:, None]], [eye, rw[:, None]], [-eye, rw[:, None]]]
        )
        b_ub = np.concatenate(
            [f["thi"][b] - f["off"][b], f["off"][b] - f["tlo"][b], f["whi"][b], -f["wlo"][b]]
        )
        A_eq = np.concatenate([f["G"][b], np.zeros((6, 1))], 1)
        res = linprog(
            c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=-f["wext"][b], bounds=bounds, method="highs"
        )
        if res.status == 0:
            margin[b] = -res.fun
            status[b] = OPTIMAL
        elif res.status == 2:
            margin[b] = -np.inf
            status[b] = INFEASIBLE
    return margin.reshape(batch), status.reshape(batch)
