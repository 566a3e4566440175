"""Screening benchmark of the second scenario: candidates of the shipped board-on-table scene
(``jaxstab/assets/board_on_table.toml``) under its drilling operation (conic, 8 primitives and
the apex), with the ``"hybrid"`` and ``"contacts"`` models, against a sequential MuJoCo +
Clarabel pipeline built as a user would.

Entries (``benchmarks/_timing.py``: first calls apart, interleaved rounds, medians):

* ``jaxstab_hybrid``, ``jaxstab_contacts``: ``jaxstab.screen(scene, cands, model=...)`` on all
  ``--n`` candidates (exact cones, default options: the native contact kernel over every core).
* ``mujoco_clarabel`` (over a pool of ``os.cpu_count()`` processes) and ``mujoco_clarabel_1core``:
  per candidate, MuJoCo C kinematics of the arm at its joints (``mj_kinematics``,
  ``mj_comPos``, ``mj_jacSite``, ``mj_rne`` at zero velocity for the gravity torques), the
  contact regions of its placement, and the dense data of the hybrid conic program of every
  force (phase ``build``, numpy float64); then one Clarabel solver, set up once with the
  dense pattern and updated with ``update(A=..., b=...)`` per problem, default tolerances
  (presolve off, as ``update`` needs), solving every force of the candidate (phase
  ``solve``). The program is the hybrid margin's definition written out
  (:mod:`jaxstab.problems.environment_models`), not jaxstab's reformulation of it.

Verdicts and margins of ``mujoco_clarabel`` are compared with ``jaxstab_hybrid``'s on the
first ``--seq-n`` candidates.

Usage::

    python benchmarks/environment_screen.py [--n 10000] [--seq-n 500] [--rounds 5]
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402
import jaxstab  # noqa: E402
from jaxstab.problems.environment import contact_regions  # noqa: E402
from jaxstab.problems.environment_models import HYBRID_RESERVE  # noqa: E402


def candidate_data(scene, cands, n):
    """The peer's input: joints, placements and grips of the first ``n`` candidates."""
    return dict(
        q=np.asarray(cands.q[0][:n], np.float64),
        obj_pos=np.asarray(cands.obj_pos[:n], np.float64),
        obj_rot=np.asarray(cands.obj_rot[:n], np.float64),
        grip_pos=np.asarray(cands.grip_pos[:n, 0], np.float64),
        grip_rot=np.asarray(cands.grip_rot[:n, 0], np.float64),
    )


class MujocoClarabel:
    """The sequential pipeline on a part of the candidates (see the module docstring)."""

    def __init__(self, part):
        import clarabel
        import mujoco

        self.part = part
        scene = jaxstab.scenes.board_on_table()
        self.scene = scene
        self.arm = scene.arms[0]
        self.model = self.arm.model
        self.data = mujoco.MjData(self.model)
        self.site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, self.arm.tool)
        self.qidx = np.asarray(self.arm.qpos_indices)
        self.didx = np.asarray(self.arm.dof_indices)
        op = scene.default_operation()
        self.forces, self.point = np.asarray(op.forces(), np.float64), np.asarray(op.point)
        self.tlo, self.thi = (np.asarray(x, np.float64) for x in self.arm.torque_limits)
        self.whi = scene.grips[0].wrench_hi
        self.mujoco = mujoco
        self.c = 8  # 4 table + 4 stop points for this scene's placements
        self.nv = 3 * self.c + 6 + 1
        self.n_in = 12 + 2 * len(self.tlo) + 1
        self.rows = 6 + self.n_in + 4 * self.c
        self.build()
        from scipy import sparse

        q = np.zeros(self.nv)
        q[-1] = -1.0
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.presolve_enable = False
        cones = [clarabel.ZeroConeT(6), clarabel.NonnegativeConeT(self.n_in)]
        cones += [clarabel.SecondOrderConeT(4)] * self.c
        A0 = sparse.csc_matrix(
            (self.values[0], self.indices, self.indptr), shape=(self.rows, self.nv)
        )  # the pattern of every problem of the part (build)
        self.solver = clarabel.DefaultSolver(
            sparse.csc_matrix((self.nv, self.nv)), q, A0, self.b[0], cones, st
        )

    def _one(self, j):
        mj, m, d = self.mujoco, self.model, self.data
        p = self.part
        d.qpos[self.qidx] = p["q"][j]
        d.qvel[:] = 0.0
        mj.mj_kinematics(m, d)
        mj.mj_comPos(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mj.mj_jacSite(m, d, jp, jr, self.site)
        J = np.concatenate([jp, jr])[:, self.didx]
        grav = np.zeros(m.nv)
        mj.mj_rne(m, d, 0, grav)
        toff = grav[self.didx]
        po, Ro, gp, gr = p["obj_pos"][j], p["obj_rot"][j], p["grip_pos"][j], p["grip_rot"][j]
        ref = po
        d_ = gp - ref
        sk = np.array([[0, -d_[2], d_[1]], [d_[2], 0, -d_[0]], [-d_[1], d_[0], 0]])
        G = np.block([[gr, np.zeros((3, 3))], [sk @ gr, gr]])
        JT = J.T @ np.block([[gr, np.zeros((3, 3))], [np.zeros((3, 3)), gr]])
        regs = contact_regions(self.scene.environment, po, Ro)
        P = np.concatenate([r["points"] for r in regs])
        N = np.concatenate([np.tile(r["normal"], (len(r["points"]), 1)) for r in regs])
        mu = np.concatenate([np.full(len(r["points"]), r["friction"]) for r in regs])
        mass, g = self.scene.obj.mass, self.scene.gravity_vector
        weight = np.concatenate([mass * g, np.zeros(3)])
        arm = Ro @ self.point  # (the reference point is the object origin)
        out = []
        for f in list(self.forces) + [np.zeros(3)]:
            fw = Ro @ f
            wext = weight + np.concatenate([fw, np.cross(arm, fw)])
            out.append(self._program(P, N, mu, wext, ref, G, JT, toff))
        return out

    def _program(self, P, N, mu, wext, ref, G, JT, toff):
        c, nv = self.c, self.nv
        cen = P.mean(0)
        L = math.sqrt(np.mean(np.sum((P - cen) ** 2, 1)))
        tau_c = wext[3:] + np.cross(ref - cen, wext[:3])
        W = math.sqrt(wext[:3] @ wext[:3] + tau_c @ tau_c / L**2)
        rho = HYBRID_RESERVE * W
        A = np.zeros((self.rows, nv))
        b = np.zeros(self.rows)
        for i in range(c):
            A[:3, 3 * i : 3 * i + 3] = np.eye(3)
            dd = P[i] - ref
            A[3:6, 3 * i : 3 * i + 3] = [[0, -dd[2], dd[1]], [dd[2], 0, -dd[0]], [-dd[1], dd[0], 0]]
        A[:6, 3 * c : 3 * c + 6] = G
        b[:6] = -wext
        r = 6
        for k in range(6):
            for sg in (1.0, -1.0):
                A[r, 3 * c + k], A[r, -1], b[r] = sg, self.whi[k], self.whi[k]
                r += 1
        rt = (self.thi - self.tlo) / 2
        for k in range(len(self.tlo)):
            A[r, 3 * c : 3 * c + 6], A[r, -1], b[r] = JT[k], rt[k], self.thi[k] - toff[k]
            A[r + 1, 3 * c : 3 * c + 6], A[r + 1, -1], b[r + 1] = (
                -JT[k],
                rt[k],
                toff[k] - self.tlo[k],
            )
            r += 2
        A[r, -1], b[r] = 1.0, 1.0
        r += 1
        for i in range(c):
            A[r, 3 * i : 3 * i + 3], A[r, -1] = -mu[i] * N[i], mu[i] * rho
            A[r + 1 : r + 4, 3 * i : 3 * i + 3] = -(np.eye(3) - np.outer(N[i], N[i]))
            r += 4
        return A, b

    def build(self):
        mats, bs = [], []
        for j in range(len(self.part["q"])):
            for A, b in self._one(j):
                mats.append(A)
                bs.append(b)
        A = np.stack(mats)
        # one sparsity pattern for the part: the entries nonzero in any of its problems
        # (Clarabel's update keeps the pattern; explicit zeros elsewhere upset it)
        mask = np.any(A != 0, axis=0).T  # (nv, rows): CSC column by column
        cols, rows = np.nonzero(mask)
        if not hasattr(self, "indices"):
            self.indices = rows.astype(np.int64)
            self.indptr = np.concatenate([[0], np.cumsum(mask.sum(1))]).astype(np.int64)
            self.mask = mask
        self.values = np.ascontiguousarray(np.swapaxes(A, 1, 2)[:, self.mask])
        self.b = np.stack(bs)

    def solve(self):
        s = np.full(len(self.b), np.nan)
        for k in range(len(self.b)):
            self.solver.update(A=self.values[k], b=self.b[k])
            sol = self.solver.solve()
            st = str(sol.status)
            if st in ("Solved", "AlmostSolved"):
                s[k] = sol.x[-1]
            elif "Infeasible" in st:
                s[k] = -np.inf
        m = np.where(s >= 0, s, np.where(np.isfinite(s), s / (1 - np.minimum(s, 0)), -1.0))
        return m.reshape(len(self.part["q"]), -1).min(1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--seq-n", type=int, default=500)
    _timing.add_common_args(ap, _timing.results_path("environment_screen.json"))
    args = ap.parse_args()
    scene = jaxstab.scenes.board_on_table()
    cands = scene.sample_candidates(args.n, jax.random.PRNGKey(0), fill=True)
    seq = min(args.seq_n, cands.n)
    bench = _timing.Bench(
        "board-on-table screen (hybrid, contacts)",
        unit="candidate",
        rounds=args.rounds,
        extra_dists=("clarabel",),
    )
    for model in ("hybrid", "contacts"):
        bench.add(
            f"jaxstab_{model}",
            lambda model=model: jaxstab.screen(scene, cands, model=model, progress=False).margin,
            n=cands.n,
            kind="jaxstab",
            cores=f"{os.cpu_count()} threads",
        )
    bench.add_loop_peer(
        "mujoco_clarabel",
        MujocoClarabel,
        candidate_data(scene, cands, seq),
        n=seq,
        take=lambda d, sl: {k: v[sl] for k, v in d.items()},
        combine=lambda outs: np.concatenate(outs),
        note="MuJoCo C kinematics + dense hybrid program (build), Clarabel updated (solve)",
    )
    bench.run()
    jm = np.asarray(bench.output("jaxstab_hybrid"))[:seq]
    pm = np.asarray(bench.output("mujoco_clarabel"))
    agree = dict(
        verdicts_equal=int(np.sum((jm >= 0) == (pm >= 0))),
        of=int(seq),
        margin_abs_diff_median=float(np.median(np.abs(jm - pm))),
        margin_abs_diff_max=float(np.max(np.abs(jm - pm))),
    )
    print("agreement with the sequential pipeline:", agree)
    bench.report(reference="jaxstab_hybrid", one_core_reference="jaxstab_hybrid")
    bench.write(args.json, extra=dict(agreement=agree, n=cands.n, seq_n=seq))
    bench.close()


if __name__ == "__main__":
    main()
