"""``robust="exact"`` of :func:`jaxstab.screen` for a scene with an environment: the
branch and bound of :mod:`jaxstab.screening_certified` over the problems of each model
(``"grasp"``, ``"contacts"``, ``"hybrid"``), built for any force of the cone."""

from __future__ import annotations

import numpy as np

from jaxstab.problems.environment_models import contacts_problem, hybrid_problem
from jaxstab.problems.operations import ConicOperation, ForcefulOperation
from jaxstab.screening_certified import (
    PIECE,
    padded_rows,
    apply_bracket,
    certified_bracket,
    exact_without_cone,
    merge_brackets,
)


class EnvironmentEvaluator:
    """:class:`~jaxstab.screening_certified.Evaluator` of one model on candidates of an
    :class:`~jaxstab.EnvironmentScene`: the model's problems for per-candidate wrenches
    ``w_0 + M f`` (``w_0`` the weight, ``M`` the force's map, both about each candidate's
    reference point), and the load scale the contact solver normalizes by."""

    def __init__(self, scene, candidates, op: ConicOperation, model, cone, certify, options):
        self.model, self.cone = model, cone
        self.certify, self.options = certify, options
        self.scene = scene
        self.mapped = model != "grasp"
        self.concave = model == "grasp"
        n = candidates.n
        w = [
            scene.placed_wrenches(candidates, ForcefulOperation(op.point, e), apex=True)
            for e in np.eye(3)
        ]
        self.w0 = w[0][:, 1]  # (n, 6) the weight alone
        self.M = np.stack([wk[:, 0] - wk[:, 1] for wk in w], -1)  # (n, 6, 3)
        self.ref = scene.reference_points(candidates)
        self.group = np.zeros(n, int)
        self.local = np.zeros(n, int)
        self.groups = []
        if model != "grasp":
            for g, (idx, P, N, mu, fm) in enumerate(
                scene.contact_groups(candidates, pads=model == "contacts")
            ):
                self.group[idx], self.local[idx] = g, np.arange(len(idx))
                self.groups.append((P, N, mu, fm))
        self.arrays = None
        if model != "contacts":
            self.arrays = tuple(np.asarray(a, np.float64) for a in scene.placed_arrays(candidates))
        # load scale W = |D w|: D maps (f, tau about ref) to (f, tau about the centroid / L)
        self.D = np.tile(np.eye(6), (n, 1, 1))
        for g, (P, *_rest) in enumerate(self.groups):
            idx = np.flatnonzero(self.group == g)
            cen = P.mean(1)
            L2 = np.mean(np.sum((P - cen[:, None]) ** 2, -1), 1)
            L = np.where(L2 > 1e-300, np.sqrt(np.maximum(L2, 1e-300)), 1.0)
            arm = self.ref[idx] - cen  # tau_c = tau + (ref - cen) x f
            sk = np.zeros((len(idx), 3, 3))
            sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = -arm[:, 2], arm[:, 1], -arm[:, 0]
            sk[:, 1, 0], sk[:, 2, 0], sk[:, 2, 1] = arm[:, 2], -arm[:, 1], arm[:, 0]
            self.D[idx, 3:, :3] = sk / L[:, None, None]
            self.D[idx, 3:, 3:] = np.eye(3) / L[:, None, None]

    def wrenches(self, cand, forces):
        """External wrenches ``(..., 6)`` of candidates ``cand (...)`` under ``forces``."""
        return self.w0[cand] + np.einsum("...ij,...j->...i", self.M[cand], forces)

    def solve(self, cand, forces):
        b = cand.size
        mar, st = np.zeros(b), np.zeros(b, np.int32)
        wext = self.wrenches(cand, forces)
        for g in range(max(1, len(self.groups))):
            rows = np.flatnonzero(self.group[cand] == g)
            for p0 in range(0, rows.size, PIECE):
                part = rows[p0 : p0 + PIECE]
                take = np.concatenate([part, np.full(padded_rows(part.size) - part.size, part[-1])])
                m, s = self._solve_rows(g, cand[take], wext[take])
                mar[part], st[part] = m[: part.size], s[: part.size]
        return mar, st

    def _solve_rows(self, g, cand, wext):
        import jaxstab

        if self.model == "grasp":
            prob = self.scene.placed_grasp_problem(
                tuple(a[cand] for a in self.arrays), wext[:, None]
            )
            sol = jaxstab.solve_margin(prob, certify=self.certify, options=self.options)
        else:
            P, N, mu, fm = (x[self.local[cand]] for x in self.groups[g])
            if self.model == "contacts":
                prob = contacts_problem(P, N, mu, fm, wext, self.ref[cand])
            else:
                G, JT, off = (a[cand] for a in self.arrays)
                prob = hybrid_problem(
                    P, N, mu, fm, wext, self.ref[cand], G, JT, off, self.scene.limits()
                )
            sol = jaxstab.solve_contact_margin(
                prob, cone=self.cone, certify=self.certify, options=self.options
            )
        mar = np.asarray(sol.margin, np.float64).reshape(-1)
        return mar, np.asarray(sol.status).reshape(-1)

    def load(self, cand, forces):
        if not self.mapped:
            return np.ones(np.shape(forces)[:-1])
        cand = np.broadcast_to(cand, np.shape(forces)[:-1])
        dw = np.einsum("...ij,...j->...i", self.D[cand], self.wrenches(cand, forces))
        return np.linalg.norm(dw, axis=-1)

    def load_lower(self, cand, vertices):
        """``W(c) + grad W(c) . (v_j - c)`` at the vertices ``v_j``, ``c`` their centre:
        ``W = |A f + b|`` (``A = D M``) is convex, so its tangent plane is below it."""
        if not self.mapped:
            return np.ones(np.shape(vertices)[:-1])
        centre = vertices.mean(-2)
        cand = np.broadcast_to(cand, centre.shape[:-1])
        A = np.einsum("...ij,...jk->...ik", self.D[cand], self.M[cand])
        y = np.einsum("...ij,...j->...i", self.D[cand], self.wrenches(cand, centre))
        W = np.linalg.norm(y, axis=-1)
        grad = np.einsum("...ij,...i->...j", A, y) / np.maximum(W, 1e-300)[..., None]
        step = vertices - centre[..., None, :]
        return W[..., None] + np.einsum("...jk,...k->...j", step, grad)


def certified_environment(
    scene, candidates, op, res, model, cone, certify, options, tol, max_splits, chunk, progress
):
    """``res`` (the polyhedral screen of :func:`.screen_environment`) with the certified
    bracket of ``model``, ``chunk`` candidates at a time."""
    if res.n == 0:
        return exact_without_cone(res, op)
    parts = []
    for c0 in range(0, res.n, chunk):
        c1 = min(res.n, c0 + chunk)
        sub = candidates[np.arange(c0, c1)]
        ev = EnvironmentEvaluator(scene, sub, op, model, cone, certify, options)
        label = f"exact {model}, candidates {c0}-{c1}" if progress else ""
        sl = slice(c0, c1)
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
    out = merge_brackets(parts)
    return apply_bracket(res, out, out["n_lps"])


def environment_exact(
    scene, candidates, operation, res, *, model, cone, certify, options, tol, splits, chunk,
    progress, timings,
):  # fmt: skip
    """``robust="exact"`` of :func:`~jaxstab.environment_screening.screen_environment`: the
    certified bracket, or ``[margin, margin]`` without a cone (idealized, half angle 0)."""
    import time

    if not isinstance(operation, ConicOperation) or operation.half_angle == 0:
        return exact_without_cone(res, operation)
    t0 = time.perf_counter()
    res = certified_environment(
        scene, candidates, operation, res, model, cone, certify, options, tol, splits, chunk,
        progress,
    )  # fmt: skip
    timings["robust"] = time.perf_counter() - t0
    return res
