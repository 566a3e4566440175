"""Screening benchmark: 10,000 candidates of the default scene under the default drilling
operation (conic, 8 primitives), end to end (kinematics, problem building, solving).

Compared on the same candidates, in the same interleaved rounds (``benchmarks/_timing.py``:
the first call of every entry timed alone, then ``--rounds`` rounds each timing every entry
once; median, min, max and IQR per entry; ratios of medians per candidate with the spread of
the per-round ratios):

* ``jaxstab`` / ``jaxstab_early_stop``: ``jaxstab.screen`` (certify=True) without and with
  early stopping, default options (host threads over every core), on all ``--n`` candidates;
  ``jaxstab_1t`` / ``jaxstab_early_stop_1t``: the same with ``SolverOptions(threads=1)``.
* ``sequential_highs``: the seed's sequential pipeline, a single-threaded Python loop, over a
  pool of ``os.cpu_count()`` processes (each holds a contiguous part of the first ``--seq-n``
  candidates and builds its MuJoCo data and ``Highs`` object once), and ``sequential_highs_1core``
  on one core. Per candidate: MuJoCo C kinematics (``mj_kinematics``, ``mj_comPos``,
  ``mj_jacSite``, ``mj_rne`` at zero velocity) and the LP data of every primitive and the apex
  with numpy in float64 (phase ``build``), then HiGHS (``jaxstab.solvers.reference.highs``' fastest settings:
  one reused ``Highs`` object, presolve off, primal simplex, array ``passModel``; the sparsity
  pattern built once) solving the primitives and the apex one by one, stopping at the first
  failure (phase ``solve``). Its cost per candidate does not depend on the batch, so its time
  per candidate on ``--seq-n`` candidates is compared with jaxstab's on ``--n``.

Verdicts: jaxstab's certified verdicts against the sequential pipeline's on its subset, and
against batched exact HiGHS on every candidate; the one-thread runs must be bit-identical.

Conservatism table (timed once, not a comparison): stable fraction with 4, 6, 8, 12, 16
primitives (polyhedral, certified) against ``robust="exact"`` on the first ``--exact-n``
candidates.

Usage::

    python benchmarks/screening.py [--n 10000] [--seq-n 1000] [--exact-n 10000] [--rounds 5]

Writes ``benchmarks/results/screening_end_to_end.json`` (``--json``) and prints a table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import mujoco
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402
import jaxstab  # noqa: E402
from jaxstab.solvers import batching as _batching
from jaxstab.solvers.reference import highs as shared_highs
from jaxstab.solvers.reference.highs import Pattern, highs_margin
from jaxstab.scenes import dual_arm_board  # noqa: E402


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


class SequentialHighs:
    """The seed's pipeline: one candidate at a time, MuJoCo C + numpy + HiGHS, early exit."""

    def __init__(self, scene, operation):
        import highspy

        self.scene = scene
        self.arms = scene.arms
        self.data = [mujoco.MjData(a.model) for a in self.arms]
        self.sites = [
            mujoco.mj_name2id(a.model, mujoco.mjtObj.mjOBJ_SITE, a.tool) for a in self.arms
        ]
        self.wext = np.concatenate(
            [scene.external_wrenches(operation), scene.weight_wrench()[None]]
        )  # (Q, 6)
        self.Q = self.wext.shape[0]
        self.tlo, self.thi = scene.torque_limits()
        self.wlo, self.whi = scene.wrench_box()
        self.r = scene.obj.to_world(scene.obj.ref_point)
        k, n = scene.k, scene.n_torque
        m = 6 * k
        jt_mask = np.zeros((n, m), bool)
        row = 0
        for i, a in enumerate(self.arms):
            jt_mask[row : row + a.dof, 6 * i : 6 * i + 6] = True
            row += a.dof
        self.pat = Pattern(m, n, np.ones((6, m), bool), jt_mask)
        self.h = shared_highs.shared_highs()
        self.k_opt = highspy.HighsModelStatus.kOptimal
        self.args = (
            self.pat.num_col,
            self.pat.num_row,
            self.pat.nnz,
            highspy.MatrixFormat.kColwise.value,
            highspy.ObjSense.kMaximize.value,
            0.0,
            self.pat.col_cost,
            self.pat.col_lower,
            self.pat.col_upper,
        )

    def model(self, qs, grip_pos, grip_rot):
        """Kinematics and the LP values and row bounds of every force of one candidate."""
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
            G[:3, 6 * i : 6 * i + 3] = R
            G[3:, 6 * i : 6 * i + 3] = _skew(grip_pos[i] - self.r) @ R
            G[3:, 6 * i + 3 : 6 * i + 6] = R
            JT[row : row + arm.dof, 6 * i : 6 * i + 3] = jp[:, dofs].T @ R
            JT[row : row + arm.dof, 6 * i + 3 : 6 * i + 6] = jr[:, dofs].T @ R
            if self.scene.gravity:
                off[row : row + arm.dof] = bias[dofs]
            row += arm.dof
        Q = self.Q
        f = dict(
            G=np.broadcast_to(G, (Q,) + G.shape),
            JT=np.broadcast_to(JT, (Q,) + JT.shape),
            tlo=np.broadcast_to(self.tlo, (Q, n)),
            thi=np.broadcast_to(self.thi, (Q, n)),
            wlo=np.broadcast_to(self.wlo, (Q, 6 * k)),
            whi=np.broadcast_to(self.whi, (Q, 6 * k)),
            wext=self.wext,
            off=np.broadcast_to(off, (Q, n)),
        )
        return self.pat.values(f, np.arange(Q))

    def solve(self, model):
        """Verdict and LPs solved for one candidate: the forces in turn, up to a failure."""
        val, lo, hi = model
        h = self.h
        for j in range(self.Q):
            h.passModel(
                *self.args,
                lo[j],
                hi[j],
                self.pat.start,
                self.pat.index,
                val[j],
                self.pat.integrality,
            )
            h.run()
            if h.getModelStatus() != self.k_opt or h.getSolution().col_value[-1] < 0:
                return False, j + 1
        return True, self.Q


def candidate_arrays(cands, n):
    """The first ``n`` candidates as float64 numpy arrays (what a pool worker gets)."""
    d = {f"q{i}": np.asarray(q, np.float64)[:n] for i, q in enumerate(cands.q)}
    d["grip_pos"] = np.asarray(cands.grip_pos, np.float64)[:n]
    d["grip_rot"] = np.asarray(cands.grip_rot, np.float64)[:n]
    return d


class SequentialLoop:
    """The sequential pipeline on a part of the candidates (one per pool worker): the scene,
    MuJoCo data and ``Highs`` object built once; ``build`` = kinematics + LP data of every
    candidate, ``solve`` = the HiGHS loop with early exit."""

    def __init__(self, part):
        scene = dual_arm_board()
        self.seq = SequentialHighs(scene, scene.default_operation())
        self.part = part
        self.k = scene.k

    def build(self):
        p = self.part
        self.models = [
            self.seq.model(
                [p[f"q{i}"][j] for i in range(self.k)], p["grip_pos"][j], p["grip_rot"][j]
            )
            for j in range(len(p["grip_pos"]))
        ]

    def solve(self):
        out = [self.seq.solve(m) for m in self.models]
        return dict(
            stable=np.array([o[0] for o in out], bool),
            n_lps=np.array([o[1] for o in out], np.int64),
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument(
        "--seq-n",
        type=int,
        default=1000,
        help="candidates of the sequential HiGHS pipeline (default 1000)",
    )
    ap.add_argument("--exact-n", type=int, default=10000)
    ap.add_argument(
        "--processes",
        type=int,
        default=None,
        help="processes of the sequential pipeline's pool (default os.cpu_count())",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="old name of --rounds (steady calls per configuration)",
    )
    _timing.add_common_args(ap, _timing.results_path("screening_end_to_end.json"))
    args = ap.parse_args()
    if args.repeats is not None:
        args.rounds = args.repeats

    scene = dual_arm_board()
    op = scene.default_operation()
    out = dict(
        benchmark="screening end to end, default scene and drilling operation",
        dtype=str(jax.numpy.result_type(float)),
        n=args.n,
        threads=_batching.host_threads(None),
        operation=dict(
            kind="conic",
            magnitude=op.magnitude,
            half_angle_deg=float(np.degrees(op.half_angle)),
            n_primitives=op.n_primitives,
        ),
    )

    t0 = time.perf_counter()
    cands = scene.sample_candidates(args.n, jax.random.PRNGKey(2026), fill=True)
    out["sampling"] = dict(
        seconds=time.perf_counter() - t0,
        kept=cands.n,
        requested=cands.n_requested,
        dropped_ik=cands.n_dropped_ik,
        dropped_limits=cands.n_dropped_limits,
    )
    print(
        f"sampled {cands.n} candidates ({cands.n_dropped} of {cands.n_requested} dropped) "
        f"in {out['sampling']['seconds']:.1f} s",
        flush=True,
    )

    bench = _timing.Bench(
        "screening end to end (default scene, conic drilling, 8 primitives)",
        unit="candidate",
        rounds=args.rounds,
    )
    configs = {
        "jaxstab": (False, None),
        "jaxstab_early_stop": (True, None),
        "jaxstab_1t": (False, 1),
        "jaxstab_early_stop_1t": (True, 1),
    }
    ns = min(args.seq_n, cands.n)
    try:
        for name, (es, threads) in configs.items():
            opts = jaxstab.SolverOptions(threads=threads)
            th = _batching.host_threads(threads)
            bench.add(
                name,
                (
                    lambda es=es, opts=opts: jaxstab.screen(
                        scene, cands, op, certify=True, early_stop=es, progress=False, options=opts
                    )
                ),
                n=cands.n,
                kind="jaxstab",
                cores=f"{th} thread{'s' if th > 1 else ''}",
                early_stop=es,
                options=repr(opts),
            )
        bench.add_loop_peer(
            "sequential_highs",
            SequentialLoop,
            candidate_arrays(cands, ns),
            n=ns,
            processes=args.processes,
            note="MuJoCo C + numpy (build) + HiGHS with early exit (solve)",
        )
        bench.run()
    finally:
        bench.close()

    runs = {name: bench.output(name) for name in configs}
    for name, res in runs.items():
        e = bench.entry(name)
        e.info.update(
            n_lps=res.n_lps, stable_fraction=res.stable_fraction, last_call_timings=res.timings
        )
    identical = {
        es: bool(
            np.array_equal(
                runs[f"jaxstab{es}_1t"].per_primitive,
                runs[f"jaxstab{es}"].per_primitive,
                equal_nan=True,
            )
            and np.array_equal(runs[f"jaxstab{es}_1t"].stable, runs[f"jaxstab{es}"].stable)
        )
        for es in ("", "_early_stop")
    }
    out["one_thread_bit_identical"] = identical
    if not all(identical.values()):
        print(
            f"WARNING: one-thread answers differ from the threaded ones: {identical}",
            file=sys.stderr,
        )
    jx = runs["jaxstab"]
    seq = bench.output("sequential_highs")
    agree_seq = int(np.sum(seq["stable"] == jx.stable[:ns]))
    bench.entry("sequential_highs").info.update(n_lps=int(seq["n_lps"].sum()))
    bench.entry("sequential_highs_1core").info.update(
        n_lps=int(bench.output("sequential_highs_1core")["n_lps"].sum())
    )

    # ---- batched exact HiGHS on every candidate (verdict reference; untimed comparison).
    t0 = time.perf_counter()
    hp = highs_margin(scene.grasp_problems(cands, op), duals=False).margin
    ha = highs_margin(scene.apex_problems(cands), duals=False).margin
    exact_verdict = np.minimum(hp.min(1), ha) >= 0
    out["verdicts"] = dict(
        jaxstab_vs_sequential=f"{agree_seq}/{ns}",
        sequential_vs_highs=f"{int(np.sum(seq['stable'] == exact_verdict[:ns]))}/{ns}",
        jaxstab_vs_highs_all=f"{int(np.sum(exact_verdict == jx.stable))}/{cands.n}",
        jaxstab_early_stop_vs_highs_all=(
            f"{int(np.sum(exact_verdict == runs['jaxstab_early_stop'].stable))}/{cands.n}"
        ),
        highs_batch_seconds=time.perf_counter() - t0,
        max_abs_margin_error_vs_highs=float(np.max(np.abs(jx.margin - np.minimum(hp.min(1), ha)))),
    )
    print(
        f"verdicts: vs sequential {agree_seq}/{ns}, vs HiGHS (all) "
        f"{out['verdicts']['jaxstab_vs_highs_all']}",
        flush=True,
    )

    # ---- conservatism table (each screen timed once; not a speed comparison).
    ne = min(args.exact_n, cands.n)
    sub = cands[:ne]
    t0 = time.perf_counter()
    ex = jaxstab.screen(scene, sub, op, robust="exact", certify=True, progress=False)
    exact_s = time.perf_counter() - t0
    table = []
    for npr in (4, 6, 8, 12, 16):
        r = jaxstab.screen(scene, sub, op.with_primitives(npr), certify=True, progress=False)
        table.append(
            dict(
                n_primitives=npr,
                stable_fraction=r.stable_fraction,
                exact_stable_fraction=ex.stable_fraction,
                false_rejections=int(np.sum(ex.stable & ~r.stable)),
                polyhedral_stable_but_exact_not=int(np.sum(r.stable & ~ex.stable)),
                mean_margin_gap=float(
                    np.mean(np.clip(ex.margin, -1e3, None) - np.clip(r.margin, -1e3, None))
                ),
            )
        )
    out["conservatism"] = dict(candidates=ne, exact_seconds_first_call=exact_s, table=table)

    print(
        f"\n{'n_prim':>6} {'stable (poly)':>14} {'stable (exact)':>15} {'false rejects':>14}"
        f" {'mean gap':>9}"
    )
    for row in table:
        print(
            f"{row['n_primitives']:>6} {100 * row['stable_fraction']:>13.2f}% "
            f"{100 * row['exact_stable_fraction']:>14.2f}% {row['false_rejections']:>14d} "
            f"{row['mean_margin_gap']:>9.4f}"
        )

    bench.report(reference="jaxstab", one_core_reference="jaxstab_1t")
    speed = {}
    for peer in ("sequential_highs", "sequential_highs_1core"):
        for ref in configs:
            r = bench.ratio(bench.entry(peer), bench.entry(ref))
            if r is not None:
                speed[f"{peer}_vs_{ref}"] = dict(
                    ratio_of_medians=r["ratio_of_medians"], per_round=r["per_round"]
                )
    out["speedup"] = speed
    bench.write(args.json, extra=out)


if __name__ == "__main__":
    main()
