"""Screening benchmark: 10,000 candidates of the default scene under the default drilling
operation (conic, 8 primitives), end to end (kinematics, problem building, solving).

Compared pipelines, on the same candidates, in the same run:

* ``jaxstab.screen`` (certify=True), with and without early stopping; compile (first call)
  timed separately from the steady state (second call).
* The seed's sequential pipeline: candidates one at a time -- MuJoCo C kinematics
  (``mj_kinematics``, ``mj_comPos``, ``mj_jacSite``, ``mj_rne`` at zero velocity), the LP data
  built with numpy in float64, then HiGHS (``jaxstab._highs``' fastest settings: one reused
  ``Highs`` object, presolve off, primal simplex, array ``passModel``; the sparsity pattern
  built once) solving the primitives and the apex one by one, stopping at the first failure.
  It runs on a subset (``--seq-n``) and is extrapolated linearly to all candidates (its cost
  per candidate does not depend on the batch).

Verdicts: jaxstab's certified verdicts against the sequential pipeline's on its subset, and
against batched exact HiGHS on every candidate.

Conservatism table: stable fraction with 4, 6, 8, 12, 16 primitives (polyhedral, certified)
against ``robust="exact"`` on the first ``--exact-n`` candidates.

Usage::

    python benchmarks/screening.py [--n 10000] [--seq-n 1000] [--exact-n 10000] [--repeats 3]

Writes ``benchmarks/results/screening.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import mujoco
import numpy as np

import jaxstab
from jaxstab import _batching, _highs
from jaxstab._highs import _Pattern, highs_margin
from jaxstab.scenes import dual_arm_board


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


class SequentialHighs:
    """The seed's pipeline: one candidate at a time, MuJoCo C + numpy + HiGHS, early exit."""

    def __init__(self, scene, operation):
        import highspy
        self.scene = scene
        self.arms = scene.arms
        self.data = [mujoco.MjData(a.model) for a in self.arms]
        self.sites = [mujoco.mj_name2id(a.model, mujoco.mjtObj.mjOBJ_SITE, a.tool)
                      for a in self.arms]
        self.wext = np.concatenate([scene.external_wrenches(operation),
                                    scene.weight_wrench()[None]])          # (Q, 6)
        self.Q = self.wext.shape[0]
        self.tlo, self.thi = scene.torque_limits()
        self.wlo, self.whi = scene.wrench_box()
        self.r = scene.obj.to_world(scene.obj.ref_point)
        k, n = scene.k, scene.n_torque
        m = 6 * k
        jt_mask = np.zeros((n, m), bool)
        row = 0
        for i, a in enumerate(self.arms):
            jt_mask[row:row + a.dof, 6 * i:6 * i + 6] = True
            row += a.dof
        self.pat = _Pattern(m, n, np.ones((6, m), bool), jt_mask)
        self.h = _highs._highs()
        self.k_opt = highspy.HighsModelStatus.kOptimal
        self.args = (self.pat.num_col, self.pat.num_row, self.pat.nnz,
                     highspy.MatrixFormat.kColwise.value, highspy.ObjSense.kMaximize.value, 0.0,
                     self.pat.col_cost, self.pat.col_lower, self.pat.col_upper)
        self.n_lps = 0

    def candidate(self, qs, grip_pos, grip_rot):
        """Verdict and the margins computed (NaN after the first failure) for one candidate."""
        k, n = self.scene.k, self.scene.n_torque
        G = np.zeros((6, 6 * k))
        JT = np.zeros((n, 6 * k))
        off = np.zeros(n)
        row = 0
        for i, (arm, d, sid) in enumerate(zip(self.arms, self.data, self.sites)):
            m = arm.model
            d.qpos[arm.qpos_indices] = qs[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, jr, sid)
            bias = np.zeros(m.nv)
            mujoco.mj_rne(m, d, 0, bias)
            dofs = arm.dof_indices
            R = grip_rot[i]
            G[:3, 6 * i:6 * i + 3] = R
            G[3:, 6 * i:6 * i + 3] = _skew(grip_pos[i] - self.r) @ R
            G[3:, 6 * i + 3:6 * i + 6] = R
            JT[row:row + arm.dof, 6 * i:6 * i + 3] = jp[:, dofs].T @ R
            JT[row:row + arm.dof, 6 * i + 3:6 * i + 6] = jr[:, dofs].T @ R
            if self.scene.gravity:
                off[row:row + arm.dof] = bias[dofs]
            row += arm.dof
        Q = self.Q
        f = dict(G=np.broadcast_to(G, (Q,) + G.shape), JT=np.broadcast_to(JT, (Q,) + JT.shape),
                 tlo=np.broadcast_to(self.tlo, (Q, n)), thi=np.broadcast_to(self.thi, (Q, n)),
                 wlo=np.broadcast_to(self.wlo, (Q, 6 * k)),
                 whi=np.broadcast_to(self.whi, (Q, 6 * k)),
                 wext=self.wext, off=np.broadcast_to(off, (Q, n)))
        val, lo, hi = self.pat.values(f, np.arange(Q))
        margins = np.full(Q, np.nan)
        h = self.h
        for j in range(Q):
            h.passModel(*self.args, lo[j], hi[j], self.pat.start, self.pat.index, val[j],
                        self.pat.integrality)
            h.run()
            self.n_lps += 1
            if h.getModelStatus() != self.k_opt:
                margins[j] = -np.inf
                return False, margins
            margins[j] = h.getSolution().col_value[-1]
            if margins[j] < 0:
                return False, margins
        return True, margins


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--seq-n", type=int, default=1000)
    ap.add_argument("--exact-n", type=int, default=10000)
    ap.add_argument("--repeats", type=int, default=3,
                    help="steady-state calls per configuration; the fastest is reported")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "screening.json"))
    args = ap.parse_args()

    scene = dual_arm_board()
    op = scene.default_operation()
    out = dict(versions=dict(jax=jax.__version__, mujoco=mujoco.__version__,
                             jaxstab=jaxstab.__version__, python=platform.python_version()),
               device=f"{jax.devices()[0].device_kind} x{jax.device_count()} "
                      f"({platform.machine()}, {os.cpu_count()} cores)",
               dtype=str(jax.numpy.result_type(float)), n=args.n, cpu_count=os.cpu_count(),
               threads=_batching.host_threads(None),
               operation=dict(kind="conic", magnitude=op.magnitude,
                              half_angle_deg=float(np.degrees(op.half_angle)),
                              n_primitives=op.n_primitives))

    t0 = time.perf_counter()
    cands = scene.sample_candidates(args.n, jax.random.PRNGKey(2026), fill=True)
    out["sampling"] = dict(seconds=time.perf_counter() - t0, kept=cands.n,
                           requested=cands.n_requested, dropped_ik=cands.n_dropped_ik,
                           dropped_limits=cands.n_dropped_limits)
    print(f"sampled {cands.n} candidates ({cands.n_dropped} of {cands.n_requested} dropped) "
          f"in {out['sampling']['seconds']:.1f} s", flush=True)

    # ---- jaxstab: compile run, then steady state, with and without early stopping.
    # Default options (on a multi-core CPU, parts of each chunk in one host thread per core),
    # and the same on one core (SolverOptions(threads=1)) as the in-run baseline.
    runs, one_core = {}, {}
    for es, threads in ((False, None), (True, None), (False, 1), (True, 1)):
        opts = jaxstab.SolverOptions(threads=threads)
        t0 = time.perf_counter()
        jaxstab.screen(scene, cands, op, certify=True, early_stop=es, progress=False, options=opts)
        first = time.perf_counter() - t0
        # steady state: the fastest of --repeats calls (this machine's speed drifts)
        reps = [jaxstab.screen(scene, cands, op, certify=True, early_stop=es, progress=False,
                               options=opts) for _ in range(args.repeats)]
        res = min(reps, key=lambda r: r.timings["total"])
        (runs if threads is None else one_core)[es] = res
        key = f"jaxstab_early_stop_{es}".lower() + ("" if threads is None else "_one_thread")
        out[key] = dict(
            first_call_seconds=first, steady_seconds=res.timings["total"],
            steady_seconds_all=[r.timings["total"] for r in reps],
            timings=res.timings, n_lps=res.n_lps, stable_fraction=res.stable_fraction,
            us_per_candidate=1e6 * res.timings["total"] / cands.n)
        print(f"jaxstab early_stop={es}{'' if threads is None else ', one thread'}: "
              f"{res.timings['total']:.2f} s steady (first call {first:.1f} s), {res.n_lps} LPs, "
              f"stable {100 * res.stable_fraction:.1f}%", flush=True)
    for es in (False, True):   # the threads change nothing, bit for bit
        assert np.array_equal(one_core[es].per_primitive, runs[es].per_primitive, equal_nan=True)
        assert np.array_equal(one_core[es].stable, runs[es].stable)
    best_es = min(runs, key=lambda e: runs[e].timings["total"])
    jx = runs[False]

    # ---- the seed's sequential pipeline on a subset.
    seq = SequentialHighs(scene, op)
    ns = min(args.seq_n, cands.n)
    qs = [np.asarray(q, np.float64) for q in cands.q]
    gp = np.asarray(cands.grip_pos, np.float64)
    gr = np.asarray(cands.grip_rot, np.float64)
    verdicts = np.zeros(ns, bool)
    t0 = time.perf_counter()
    for j in range(ns):
        verdicts[j], _ = seq.candidate([q[j] for q in qs], gp[j], gr[j])
    seq_s = time.perf_counter() - t0
    seq_full = seq_s * cands.n / ns
    out["sequential_highs"] = dict(candidates_timed=ns, seconds=seq_s,
                                   extrapolated_seconds=seq_full, n_lps=seq.n_lps,
                                   us_per_candidate=1e6 * seq_s / ns,
                                   us_per_lp=1e6 * seq_s / seq.n_lps,
                                   extrapolated=ns < cands.n)
    print(f"sequential HiGHS: {seq_s:.2f} s for {ns} candidates ({seq.n_lps} LPs), "
          f"extrapolated {seq_full:.1f} s for {cands.n}", flush=True)
    agree_seq = int(np.sum(verdicts == jx.stable[:ns]))
    # ---- batched exact HiGHS on every candidate (verdict reference).
    t0 = time.perf_counter()
    hp = highs_margin(scene.grasp_problems(cands, op), duals=False).margin
    ha = highs_margin(scene.apex_problems(cands), duals=False).margin
    exact_verdict = np.minimum(hp.min(1), ha) >= 0
    out["verdicts"] = dict(
        jaxstab_vs_sequential=f"{agree_seq}/{ns}",
        jaxstab_vs_highs_all=f"{int(np.sum(exact_verdict == jx.stable))}/{cands.n}",
        jaxstab_early_stop_vs_highs_all=f"{int(np.sum(exact_verdict == runs[True].stable))}/{cands.n}",
        highs_batch_seconds=time.perf_counter() - t0,
        max_abs_margin_error_vs_highs=float(np.max(np.abs(
            jx.margin - np.minimum(hp.min(1), ha)))))
    out["speedup"] = dict(
        early_stop_false=seq_full / runs[False].timings["total"],
        early_stop_true=seq_full / runs[True].timings["total"],
        best=seq_full / runs[best_es].timings["total"], best_is_early_stop=best_es,
        best_one_thread=seq_full / min(r.timings["total"] for r in one_core.values()))
    print(f"verdicts: vs sequential {agree_seq}/{ns}, vs HiGHS (all) "
          f"{out['verdicts']['jaxstab_vs_highs_all']}; speed-up {out['speedup']['best']:.0f}x",
          flush=True)

    # ---- conservatism table.
    ne = min(args.exact_n, cands.n)
    sub = cands[:ne]
    t0 = time.perf_counter()
    ex = jaxstab.screen(scene, sub, op, robust="exact", certify=True, progress=False)
    exact_s = time.perf_counter() - t0
    table = []
    for npr in (4, 6, 8, 12, 16):
        r = jaxstab.screen(scene, sub, op.with_primitives(npr), certify=True, progress=False)
        table.append(dict(n_primitives=npr, stable_fraction=r.stable_fraction,
                          exact_stable_fraction=ex.stable_fraction,
                          false_rejections=int(np.sum(ex.stable & ~r.stable)),
                          polyhedral_stable_but_exact_not=int(np.sum(r.stable & ~ex.stable)),
                          mean_margin_gap=float(np.mean(np.clip(ex.margin, -1e3, None)
                                                        - np.clip(r.margin, -1e3, None)))))
    out["conservatism"] = dict(candidates=ne, exact_seconds=exact_s, table=table)

    print(f"\n{'n_prim':>6} {'stable (poly)':>14} {'stable (exact)':>15} {'false rejects':>14}"
          f" {'mean gap':>9}")
    for row in table:
        print(f"{row['n_primitives']:>6} {100 * row['stable_fraction']:>13.2f}% "
              f"{100 * row['exact_stable_fraction']:>14.2f}% {row['false_rejections']:>14d} "
              f"{row['mean_margin_gap']:>9.4f}")
    print(f"\nend to end, {cands.n} candidates: jaxstab {runs[best_es].timings['total']:.2f} s "
          f"(early_stop={best_es}) vs sequential HiGHS {seq_full:.1f} s"
          f"{' (extrapolated from ' + str(ns) + ')' if ns < cands.n else ''}: "
          f"{out['speedup']['best']:.0f}x")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
