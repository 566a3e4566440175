"""Exact float64 references for the contact margin: Clarabel (exact cone) and HiGHS (pyramid).

Written in the *raw* variables (world-frame contact forces ``f_i``, grip wrenches ``w``, and
``s``), independently of the normalized cone coordinates of :mod:`jaxstab.solvers.socp`;
only the definitions of the load scale ``W`` and the length scale ``L`` (and, for the
pyramid's orientation, the tangent basis) are shared. With ``P_i = I - n_i n_i'``::

    maximize    s
    subject to  sum_i [f_i; (p_i - r) x f_i] + G w = -w_ext
                (mu_i (n_i.f_i - s W), P_i f_i)  in  Q^4          (exact), or
                (cos phi_j t1 + sin phi_j t2).f_i <= cos(pi/p) mu_i (n_i.f_i - s W)   (pyramid)
                n_i.f_i - s W >= 0
                n_i.f_i + s W <= fmax_i
                w_lo + s r_w <= w <= w_hi - s r_w,  tau_lo + s r_tau <= J^T w + tau_off <= ...
                s <= 1

One problem at a time, in a Python loop (for tests, certification and benchmarks).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxstab.problems.contact import FIELDS, check_problem, trailing_shapes
from jaxstab.solvers.reference.highs import (
    INFEASIBLE,
    OPTIMAL,
    OTHER,
    SKIPPED,
)  # (jaxstab.Status codes)


class ReferenceResult(NamedTuple):
    """Reference answers over the batch shape (numpy float64).

    Attributes:
      margin: ``phi(s*)`` (see :mod:`jaxstab.problems.contact`); ``-1`` where infeasible, NaN where
        not solved.
      raw_margin: ``s*``; ``-inf`` where infeasible.
      forces: Shape ``(..., c, 3)``.
      wrenches: Shape ``(..., 6k)``.
      status: :class:`jaxstab.Status` codes: ``CONVERGED`` (``OPTIMAL``), ``INFEASIBLE``,
        ``NUMERICAL_ERROR`` (``OTHER``: the solver gave no answer), ``SKIPPED``.
    """

    margin: np.ndarray
    raw_margin: np.ndarray
    forces: np.ndarray
    wrenches: np.ndarray
    status: np.ndarray


def _tangents(n):
    use_x = abs(n[2]) > 0.9
    a = np.array([1.0, 0, 0]) if use_x else np.array([0, 0, 1.0])
    t1 = np.cross(a, n)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(n, t1)


def _half_width(lo, hi):
    r = 0.5 * (hi - lo)
    mag = np.maximum(np.abs(lo), np.abs(hi))
    gmax = r.max() if r.size else 0.0
    return np.maximum(r, 1e-6 * np.maximum(mag, gmax) + 1e3 * np.finfo(np.float64).tiny)


def margin_phi(s):
    if s >= 0:
        return s
    if not np.isfinite(s):
        return -1.0
    return s / (1.0 - s)


def build(p, cone="exact", sides=8):
    """Dense data of one problem: returns dict(A_eq, b_eq, A_in, b_in, socs (list of (A, b))).

    ``p``: dict of float64 arrays of one problem (ContactProblem field names).
    """
    P = p["points"]
    N = p["normals"] / np.linalg.norm(p["normals"], axis=1, keepdims=True)
    mu = p["friction"]
    wext = p["external_wrench"]
    ref = p["reference_point"]
    c = len(mu)
    G = p.get("grasp_matrix")
    m = 0 if G is None else G.shape[1]
    nv = 3 * c + m + 1
    js = nv - 1
    cen = P.mean(0)
    L2 = np.mean(np.sum((P - cen) ** 2, axis=1))
    lfloor = _SPREAD_REL * np.finfo(np.float64).eps * np.max(np.abs(P))
    L = np.sqrt(L2) if L2 > 1e3 * np.finfo(np.float64).tiny and L2 > lfloor**2 else 1.0
    tau_c = wext[3:] + np.cross(ref - cen, wext[:3])
    W = np.sqrt(wext[:3] @ wext[:3] + tau_c @ tau_c / L**2)
    if not W > 1e3 * np.finfo(np.float64).tiny:
        W = 1.0
    A_eq = np.zeros((6, nv))
    for i in range(c):
        A_eq[:3, 3 * i : 3 * i + 3] = np.eye(3)
        d = P[i] - ref
        A_eq[3:, 3 * i : 3 * i + 3] = np.array(
            [[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]]
        )
    if m:
        A_eq[:, 3 * c : 3 * c + m] = G
    b_eq = -wext
    rows, rhs = [], []

    def row(coefs, b):
        r = np.zeros(nv)
        for idx, v in coefs:
            r[idx] += v
        rows.append(r)
        rhs.append(b)

    socs = []
    cp = np.cos(np.pi / sides) if cone == "pyramid" else 0.0
    for i in range(c):
        sl = slice(3 * i, 3 * i + 3)
        n = N[i]
        row([(sl, -n), (js, W)], 0.0)  # n.f - s W >= 0
        if p.get("max_normal_force") is not None:
            row([(sl, n), (js, W)], p["max_normal_force"][i])
        if cone == "exact":
            A = np.zeros((4, nv))
            A[0, sl] = -mu[i] * n
            A[0, js] = mu[i] * W
            A[1:, sl] = -(np.eye(3) - np.outer(n, n))
            socs.append((A, np.zeros(4)))
        else:
            t1, t2 = _tangents(n)
            for j in range(sides):
                ph = (2 * j + 1) * np.pi / sides
                a = np.cos(ph) * t1 + np.sin(ph) * t2
                row([(sl, a - cp * mu[i] * n), (js, cp * mu[i] * W)], 0.0)
    if m:
        wlo, whi = p["wrench_lo"], p["wrench_hi"]
        sig = _half_width(wlo, whi)
        for j in range(m):
            row([(3 * c + j, 1.0), (js, sig[j])], whi[j])
            row([(3 * c + j, -1.0), (js, sig[j])], -wlo[j])
        if p.get("jacobian_t") is not None and p["jacobian_t"].shape[0]:
            JT, tlo, thi = p["jacobian_t"], p["torque_lo"], p["torque_hi"]
            toff = p.get("torque_offset")
            toff = np.zeros_like(tlo) if toff is None else toff
            sgt = _half_width(tlo, thi)
            for r in range(JT.shape[0]):
                row([(slice(3 * c, 3 * c + m), JT[r]), (js, sgt[r])], thi[r] - toff[r])
                row([(slice(3 * c, 3 * c + m), -JT[r]), (js, sgt[r])], toff[r] - tlo[r])
    row([(js, 1.0)], 1.0)
    return dict(
        A_eq=A_eq, b_eq=b_eq, A_in=np.array(rows), b_in=np.array(rhs), socs=socs, nv=nv, c=c, m=m
    )


def build_batch(p, cone="exact", sides=8, soc_dim=4):
    """:func:`build`'s program for a whole batch at once, vectorized over the problems.

    ``p``: dict of float64 arrays with a leading batch axis ``B`` (ContactProblem field names,
    ``reference_point`` included). Returns dict(A, b, n_eq, n_in, n_soc, nv, c, m): ``A`` of
    shape ``(B, rows, nv)`` stacks the 6 balance rows, the ``n_in`` rows ``A_in x <= b_in``
    and, for ``cone="exact"``, the ``n_soc`` blocks of 4 rows of the second-order cones, in
    :func:`build`'s row order (so ``A[i]`` is the stacked ``build`` data of problem ``i``).
    For benchmarks: the per-problem Python of :func:`build` stays out of a timed solve.
    ``soc_dim=3`` writes each cone as ``(mu (n.f - s W), t1.f, t2.f) in Q^3`` in the tangent
    basis instead (the same set, ``P = t1 t1' + t2 t2'``; blocks of 3 rows).
    """
    P = p["points"]
    N = p["normals"] / np.linalg.norm(p["normals"], axis=-1, keepdims=True)
    mu, wext, ref = p["friction"], p["external_wrench"], p["reference_point"]
    B, c = mu.shape
    G = p.get("grasp_matrix")
    m = 0 if G is None else G.shape[-1]
    nv = 3 * c + m + 1
    W = _load_scale_batch(P, wext, ref)
    A_eq = _balance_rows_batch(P, ref, G, nv)
    rows, rhs, socs = _contact_rows_batch(
        N, mu, W, p.get("max_normal_force"), nv, cone, sides, soc_dim
    )
    if m:
        _limit_rows_batch(p, c, m, nv, rows, rhs)
    r = np.zeros((B, nv))
    r[:, nv - 1] = 1.0
    rows.append(r)
    rhs.append(np.ones(B))
    A = np.concatenate([A_eq, np.stack(rows, 1)] + socs, 1)
    b = np.concatenate([-wext, np.stack(rhs, 1), np.zeros((B, soc_dim * len(socs)))], 1)
    return dict(A=A, b=b, n_eq=6, n_in=len(rows), n_soc=len(socs), soc_dim=soc_dim, nv=nv, c=c, m=m)


def _load_scale_batch(P, wext, ref):
    """The load scale ``W (B,)`` of each problem, as :func:`build`'s: the external force and
    its torque about the contacts' centroid over their spread (1 where that is zero or NaN)."""
    tiny = 1e3 * np.finfo(np.float64).tiny
    cen = P.mean(1)
    L2 = np.mean(np.sum((P - cen[:, None]) ** 2, axis=-1), axis=-1)
    lfloor = _SPREAD_REL * np.finfo(np.float64).eps * np.max(np.abs(P), axis=(1, 2))
    okL = (L2 > tiny) & (L2 > lfloor**2)
    L = np.where(okL, np.sqrt(np.where(okL, L2, 1.0)), 1.0)
    tau_c = wext[:, 3:] + np.cross(ref - cen, wext[:, :3])
    W = np.sqrt(np.sum(wext[:, :3] ** 2, -1) + np.sum(tau_c**2, -1) / L**2)
    return np.where(W > tiny, W, 1.0)  # (NaN too, as build's `not W > tiny`)


def _balance_rows_batch(P, ref, G, nv: int):
    """The 6 wrench-balance rows ``(B, 6, nv)``: each contact force and its moment about the
    reference point, and the grasp matrix's columns for the grip wrenches."""
    B, c = P.shape[:2]
    A_eq = np.zeros((B, 6, nv))
    d = P - ref[:, None]
    zero = np.zeros(d.shape[:2])
    skew = np.stack(
        [
            np.stack([zero, -d[..., 2], d[..., 1]], -1),
            np.stack([d[..., 2], zero, -d[..., 0]], -1),
            np.stack([-d[..., 1], d[..., 0], zero], -1),
        ],
        -2,
    )  # (B, c, 3, 3)
    for i in range(c):
        A_eq[:, :3, 3 * i : 3 * i + 3] = np.eye(3)
        A_eq[:, 3:, 3 * i : 3 * i + 3] = skew[:, i]
    if G is not None and G.shape[-1]:
        A_eq[:, :, 3 * c : 3 * c + G.shape[-1]] = G
    return A_eq


def _contact_rows_batch(N, mu, W, fmax, nv: int, cone: str, sides: int, soc_dim: int):
    """``(rows, rhs, socs)``: per contact, in :func:`build`'s order, its rows ``A x <= b``
    (the normal force's margin, its cap with ``fmax``, the pyramid's faces) and, for
    ``cone="exact"``, its second-order cone block."""
    B, c = mu.shape
    js = nv - 1
    rows, rhs, socs = [], [], []
    cp = np.cos(np.pi / sides) if cone == "pyramid" else 0.0
    if cone == "pyramid" or soc_dim == 3:
        use_x = np.abs(N[..., 2]) > 0.9
        a = np.where(use_x[..., None], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0])
        t1 = np.cross(a, N)
        t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
        t2 = np.cross(N, t1)
    for i in range(c):
        sl = slice(3 * i, 3 * i + 3)
        n = N[:, i]
        r = np.zeros((B, nv))
        r[:, sl], r[:, js] = -n, W  # n.f - s W >= 0
        rows.append(r)
        rhs.append(np.zeros(B))
        if fmax is not None:
            r = np.zeros((B, nv))
            r[:, sl], r[:, js] = n, W
            rows.append(r)
            rhs.append(fmax[:, i])
        if cone == "exact":
            A = np.zeros((B, soc_dim, nv))
            A[:, 0, sl] = -mu[:, i, None] * n
            A[:, 0, js] = mu[:, i] * W
            if soc_dim == 3:
                A[:, 1, sl], A[:, 2, sl] = -t1[:, i], -t2[:, i]
            else:
                A[:, 1:, sl] = -(np.eye(3) - n[:, :, None] * n[:, None, :])
            socs.append(A)
        else:
            for j in range(sides):
                ph = (2 * j + 1) * np.pi / sides
                e = np.cos(ph) * t1[:, i] + np.sin(ph) * t2[:, i]
                r = np.zeros((B, nv))
                r[:, sl] = e - cp * mu[:, i, None] * n
                r[:, js] = cp * mu[:, i] * W
                rows.append(r)
                rhs.append(np.zeros(B))
    return rows, rhs, socs


def _limit_rows_batch(p, c: int, m: int, nv: int, rows: list, rhs: list) -> None:
    """Appends the rows of the grip-wrench boxes and (with ``jacobian_t``) of the joint-torque
    limits, each side scaled by its half width, to ``rows`` and ``rhs``."""
    B, js = p["wrench_lo"].shape[0], nv - 1
    wlo, whi = p["wrench_lo"], p["wrench_hi"]
    sig = _half_width_batch(wlo, whi)
    for j in range(m):
        for sign, b in ((1.0, whi[:, j]), (-1.0, -wlo[:, j])):
            r = np.zeros((B, nv))
            r[:, 3 * c + j], r[:, js] = sign, sig[:, j]
            rows.append(r)
            rhs.append(b)
    JT = p.get("jacobian_t")
    if JT is not None and JT.shape[1]:
        tlo, thi = p["torque_lo"], p["torque_hi"]
        toff = p.get("torque_offset")
        toff = np.zeros_like(tlo) if toff is None else toff
        sgt = _half_width_batch(tlo, thi)
        for k in range(JT.shape[1]):
            for sign, b in ((1.0, thi[:, k] - toff[:, k]), (-1.0, toff[:, k] - tlo[:, k])):
                r = np.zeros((B, nv))
                r[:, 3 * c : 3 * c + m], r[:, js] = sign * JT[:, k], sgt[:, k]
                rows.append(r)
                rhs.append(b)


def _half_width_batch(lo, hi):
    r = 0.5 * (hi - lo)
    mag = np.maximum(np.abs(lo), np.abs(hi))
    gmax = r.max(axis=-1, keepdims=True) if r.shape[-1] else np.zeros(r.shape[:-1] + (1,))
    return np.maximum(r, 1e-6 * np.maximum(mag, gmax) + 1e3 * np.finfo(np.float64).tiny)


def solve_clarabel(d):
    """Solves :func:`build`'s data with Clarabel; returns ``(s, x, status)``."""
    import clarabel
    from scipy import sparse

    blocks = [d["A_eq"], d["A_in"]] + [A for A, _ in d["socs"]]
    A = sparse.csc_matrix(np.vstack(blocks))
    b = np.concatenate([d["b_eq"], d["b_in"]] + [bb for _, bb in d["socs"]])
    cones = [clarabel.ZeroConeT(6), clarabel.NonnegativeConeT(len(d["b_in"]))]
    cones += [clarabel.SecondOrderConeT(4) for _ in d["socs"]]
    nv = d["nv"]
    q = np.zeros(nv)
    q[-1] = -1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(sparse.csc_matrix((nv, nv)), q, A, b, cones, settings)
    sol = solver.solve()
    st = str(sol.status)
    if st in ("Solved", "AlmostSolved"):
        x = np.asarray(sol.x)
        return x[-1], x, OPTIMAL
    if "Infeasible" in st:
        return -np.inf, None, INFEASIBLE
    return np.nan, None, OTHER


# contacts whose RMS spread is within this many epsilons of their largest coordinate sit at
# one point: L = 1 (the problem's definition, jaxstab.problems.contact)
_SPREAD_REL = 256.0

_HIGHS = None


def solve_highs(d):
    """Solves :func:`build`'s (LP) data with HiGHS; returns ``(s, x, status)``."""
    global _HIGHS
    import highspy

    if _HIGHS is None:
        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")
        h.setOptionValue("threads", 1)
        _HIGHS = h
    h = _HIGHS
    A = np.vstack([d["A_eq"], d["A_in"]])
    lo = np.concatenate([d["b_eq"], np.full(len(d["b_in"]), -np.inf)])
    hi = np.concatenate([d["b_eq"], d["b_in"]])
    nv = d["nv"]
    from scipy import sparse

    csc = sparse.csc_matrix(A)
    cost = np.zeros(nv)
    cost[-1] = 1.0
    inf = highspy.kHighsInf
    h.passModel(
        nv,
        A.shape[0],
        csc.nnz,
        highspy.MatrixFormat.kColwise.value,
        highspy.ObjSense.kMaximize.value,
        0.0,
        cost,
        np.full(nv, -inf),
        np.full(nv, inf),
        np.where(np.isfinite(lo), lo, -inf),
        hi,
        csc.indptr.astype(np.int32),
        csc.indices.astype(np.int32),
        csc.data,
        np.zeros(nv, np.int32),
    )
    h.run()
    ms = h.getModelStatus()
    if ms == highspy.HighsModelStatus.kOptimal:
        x = np.asarray(h.getSolution().col_value)
        return x[-1], x, OPTIMAL
    if ms in (
        highspy.HighsModelStatus.kInfeasible,
        highspy.HighsModelStatus.kUnboundedOrInfeasible,
    ):
        return -np.inf, None, INFEASIBLE
    return np.nan, None, OTHER


def reference_margin(problem, *, cone="exact", pyramid_sides=8, mask=None) -> ReferenceResult:
    """Reference margins of a :class:`~jaxstab.ContactProblem` batch (Python loop).

    Args:
      problem: the problem (numpy or JAX arrays).
      cone: ``"exact"`` (Clarabel) or ``"pyramid"`` (HiGHS).
      pyramid_sides: faces of each pyramid.
      mask: optional bool array over the batch shape; only True entries are solved.
    """
    batch, c, m, n = check_problem(problem)
    size = int(np.prod(batch)) if batch else 1
    trail = trailing_shapes(c, m, n)
    arr = {}
    for k in FIELDS:
        v = getattr(problem, k)
        if v is None:
            if k == "reference_point":
                v = np.zeros(3)
            else:
                continue
        arr[k] = np.broadcast_to(np.asarray(v, np.float64), batch + trail[k]).reshape(
            (size,) + trail[k]
        )
    mk = (
        np.ones(size, bool)
        if mask is None
        else np.broadcast_to(np.asarray(mask, bool), batch).reshape(size)
    )
    margin = np.full(size, np.nan)
    raw = np.full(size, np.nan)
    forces = np.full((size, c, 3), np.nan)
    wr = np.full((size, m), np.nan)
    status = np.full(size, SKIPPED, np.int32)
    solve = solve_clarabel if cone == "exact" else solve_highs
    for b in np.flatnonzero(mk):
        d = build({k: v[b] for k, v in arr.items()}, cone, pyramid_sides)
        s, x, st = solve(d)
        status[b] = st
        raw[b] = s
        margin[b] = margin_phi(s) if st != OTHER else np.nan
        if x is not None:
            forces[b] = x[: 3 * c].reshape(c, 3)
            wr[b] = x[3 * c : 3 * c + m]
    sh = lambda a, *t: a.reshape(batch + t)
    return ReferenceResult(sh(margin), sh(raw), sh(forces, c, 3), sh(wr, m), sh(status))
