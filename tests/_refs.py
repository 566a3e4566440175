"""Independent references shared by the test modules.

Every reference here builds its own model from the raw arrays of a problem, as DESIGN.md
writes the program, and uses nothing of jaxstab's normalization, scales, bases or checks:
a bug shared by a jaxstab solver and its in-package reference cannot pass through them.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

from jaxstab import GraspProblem


def _scipy_margin(p: GraspProblem, i: int) -> float:
    """The margin LP of problem ``i`` (DESIGN.md), built from the raw arrays for linprog."""
    G = np.asarray(p.grasp_matrix, np.float64)[i]
    JT = np.asarray(p.jacobian_t, np.float64)[i]
    tlo, thi = (np.asarray(x, np.float64)[i] for x in (p.torque_lo, p.torque_hi))
    wlo, whi = (np.asarray(x, np.float64)[i] for x in (p.wrench_lo, p.wrench_hi))
    wext = np.asarray(p.external_wrench, np.float64)[i]
    toff = (np.zeros(JT.shape[0]) if p.torque_offset is None
            else np.asarray(p.torque_offset, np.float64)[i])
    n, m = JT.shape
    rt, rw = (thi - tlo) / 2, (whi - wlo) / 2
    rows, rhs = [], []
    for sign in (1.0, -1.0):   # J^T w + toff + s r <= hi ; -(J^T w + toff) + s r <= -lo
        rows.append(np.hstack([sign * JT, rt[:, None]]))
        rhs.append(thi - toff if sign > 0 else -(tlo - toff))
        rows.append(np.hstack([sign * np.eye(m), rw[:, None]]))
        rhs.append(whi if sign > 0 else -wlo)
    rows.append(np.hstack([np.zeros((1, m)), np.ones((1, 1))]))
    rhs.append(np.ones(1))
    c = np.zeros(m + 1)
    c[-1] = -1.0
    res = linprog(c, A_ub=np.vstack(rows), b_ub=np.concatenate(rhs),
                  A_eq=np.hstack([G, np.zeros((6, 1))]), b_eq=-wext,
                  bounds=[(None, None)] * (m + 1), method="highs",
                  options=dict(primal_feasibility_tolerance=1e-10,
                               dual_feasibility_tolerance=1e-10, presolve=False))
    assert res.status == 0, res.message
    return float(-res.fun)


def _scipy_margins(p: GraspProblem, idx) -> np.ndarray:
    return np.array([_scipy_margin(p, i) for i in idx])
