"""Refinement benchmark: gradient refinement (jaxstab.refine) vs random local search.

From the default scene (:func:`jaxstab.scenes.dual_arm_board`) and its default operation
(conic drilling, 8 primitives, apex checked), candidates are sampled until ``--n`` of them have
a margin in [-0.3, 0). Both methods then get the same budget of margin evaluations per
candidate (``--steps + 1``: the input and one per step) and stop a candidate once it is
known to hold:

* **gradient**: ``jaxstab.refine`` (grip parameters on the faces + joint null space, Adam),
  stopping a candidate once its smooth lower bound ``F >= --target``;
* **random search**: a (1+1) evolution strategy on each grip's face coordinates (position,
  roll), Gaussian perturbations clipped to the face, step size adapted by the 1/5th success
  rule, IK re-solved from the current best joints (warm start, 20 DLS iterations, accepted
  at 1e-5), exact margin over every primitive and the apex, the best kept; stops a
  candidate once its margin is >= 0. Its random stream is reseeded for every call, so every
  round does the same work.

Timing follows ``benchmarks/_timing.py``: the first (compiling) call of each method on all
``--n`` candidates is timed alone; then ``--rounds`` interleaved rounds each run both methods
(and ``gradient_full`` with ``--full``) once; median, min, max and IQR of wall seconds, ratio of
medians (random search / gradient) with the spread of the per-round ratios. Both methods run
their margin evaluations as jitted XLA CPU programs as the library does (``refine``'s screens
use jaxstab's host threads); neither is a single-threaded Python loop. Results of the last
round are certified with HiGHS (``screen(..., certify=True)``, untimed).

Usage::

    python benchmarks/refine.py [--n 1000] [--steps 100] [--target 0.02] [--full] [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402
import jaxstab  # noqa: E402
from jaxstab.kinematics.ik import dls_steps
from jaxstab.kinematics.ik import joint_limit_arrays
from jaxstab.scenes import dual_arm_board  # noqa: E402


def near_misses(scene, op, n, seed, lo=-0.3, hi=0.0):
    """Samples candidates until ``n`` have a margin in ``[lo, hi)``; returns them and stats."""
    key = jax.random.PRNGKey(seed)
    parts, drawn, t0 = [], 0, time.perf_counter()
    while sum(p.n for p in parts) < n:
        key, sub = jax.random.split(key)
        c = scene.sample_candidates(4096, sub)
        drawn += c.n_requested
        m = jaxstab.screen(scene, c, op, progress=False).margin
        parts.append(c[np.flatnonzero((m >= lo) & (m < hi))])
    cand = jaxstab.Candidates.concatenate(parts)[:n]
    return cand, dict(drawn=drawn, seconds=time.perf_counter() - t0)


class RandomSearch:
    """(1+1)-ES on face coordinates with IK re-solved and the exact margin (see module doc)."""

    def __init__(self, scene, op, chunk, ik_iterations=20, ik_tol=1e-5, seed=0):
        self.scene, self.chunk, self.tol = scene, chunk, ik_tol
        wall = scene.external_wrenches(op)
        self.wall = jnp.asarray(
            np.concatenate([wall, scene.weight_wrench()[None]]), jnp.result_type(float)
        )
        self.opts = jaxstab.SolverOptions(chunk_size=chunk * self.wall.shape[0])
        lo, hi = [], []
        for fi in scene.arm_faces:
            f = scene.obj.faces[fi]
            lo.append([-f.half_size[0], -f.half_size[1], f.roll_range[0]])
            hi.append([f.half_size[0], f.half_size[1], f.roll_range[1]])
        self.lo, self.hi = np.array(lo), np.array(hi)
        self.span = np.minimum(self.hi - self.lo, 2 * np.pi)
        self.seed = seed

        def evaluate(params, qs):
            gp, gr = scene.grip_poses(params)
            qp, err = [], jnp.zeros(params.shape[:1], params.dtype)
            for i, arm in enumerate(scene.arms):
                l, h = joint_limit_arrays(arm, params.dtype)
                q, pe, re = dls_steps(
                    arm,
                    qs[i],
                    gp[:, i],
                    gr[:, i],
                    l,
                    h,
                    ik_iterations,
                    jnp.asarray(1e-4, params.dtype),
                    jnp.asarray(0.4, params.dtype),
                )
                qp.append(q)
                err = jnp.maximum(err, jnp.maximum(pe, re))
            cand = jaxstab.Candidates(q=tuple(qp), grip_pos=gp, grip_rot=gr)
            prob = scene.problems_from_arrays(
                scene.assemble(scene.kinematics(cand), cand), self.wall
            )
            m = jnp.min(jaxstab.solve_margin(prob, options=self.opts).margin, axis=-1)
            return m, tuple(qp), gp, gr, err

        self.evaluate = jax.jit(evaluate)

    def run(self, cand, budget, init_margin):
        from jaxstab.refinement import face_coordinates

        self.rng = np.random.default_rng(self.seed)  # the same work on every call
        sc, C, dt = self.scene, self.chunk, jnp.result_type(float)
        n = cand.n
        x, _ = face_coordinates(sc, cand.grip_pos, cand.grip_rot)
        best_m = np.asarray(init_margin, np.float64).copy()
        best_q = [np.asarray(q, np.float64).copy() for q in cand.q]
        best_gp = np.asarray(cand.grip_pos, np.float64).copy()
        best_gr = np.asarray(cand.grip_rot, np.float64).copy()
        sigma = np.full(n, 0.1)
        hist = np.full((budget, n), np.nan)
        hist[0] = best_m
        evals = np.ones(n, np.int64)
        for t in range(1, budget):
            idx_all = np.flatnonzero(best_m < 0)
            if idx_all.size == 0:
                break
            for c0 in range(0, idx_all.size, C):
                idx = idx_all[c0 : c0 + C]
                m = idx.size
                take = np.concatenate([idx, np.full(C - m, idx[-1])])
                step = self.rng.standard_normal(x[take].shape) * sigma[take, None, None] * self.span
                xn = np.clip(x[take] + step, self.lo, self.hi)
                mar, qp, gp, gr, err = self.evaluate(
                    jnp.asarray(xn, dt), tuple(jnp.asarray(q[take], dt) for q in best_q)
                )
                mar, err = np.asarray(mar, np.float64)[:m], np.asarray(err)[:m]
                ok = (err < self.tol) & (mar > best_m[idx])
                bi = idx[ok]
                best_m[bi] = mar[ok]
                x[bi] = xn[:m][ok]
                for i in range(sc.k):
                    best_q[i][bi] = np.asarray(qp[i], np.float64)[:m][ok]
                best_gp[bi] = np.asarray(gp, np.float64)[:m][ok]
                best_gr[bi] = np.asarray(gr, np.float64)[:m][ok]
                sigma[idx] = np.where(ok, sigma[idx] * 1.5, sigma[idx] * 1.5**-0.25)
                hist[t, idx] = best_m[idx]
                evals[idx] += 1
        out = jaxstab.Candidates(
            q=tuple(jnp.asarray(q, dt) for q in best_q),
            grip_pos=jnp.asarray(best_gp, dt),
            grip_rot=jnp.asarray(best_gr, dt),
        )
        for t in range(1, budget):  # stopped candidates hold their value
            miss = np.isnan(hist[t])
            hist[t, miss] = hist[t - 1, miss]
        return out, best_m, evals, hist


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--target", type=float, default=0.02)
    ap.add_argument("--full", action="store_true", help="also refine without a target")
    ap.add_argument("--seed", type=int, default=0)
    _timing.add_common_args(ap, _timing.results_path("refine_vs_random_search.json"))
    args = ap.parse_args(argv)

    scene = dual_arm_board()
    op = scene.default_operation()
    cand, samp = near_misses(scene, op, args.n, args.seed)
    print(
        f"{cand.n} near misses (margin in [-0.3, 0)) from {samp['drawn']} sampled, "
        f"{samp['seconds']:.1f} s",
        file=sys.stderr,
    )
    init_margin = jaxstab.screen(scene, cand, op, progress=False).margin

    chunk = max(1, 1024 // 9)  # 9 LPs per candidate: one solver chunk of 1024 LPs
    rs = RandomSearch(scene, op, chunk, seed=args.seed)
    bench = _timing.Bench(
        "refinement of near misses: gradient vs random search",
        unit="candidate",
        rounds=args.rounds,
        extra_dists=("optax",),
    )
    bench.add(
        "gradient",
        lambda: jaxstab.refine(
            scene, cand, op, steps=args.steps, progress=False, target=args.target, chunk_size=chunk
        ),
        n=cand.n,
        kind="jaxstab",
        cores="jit + threads",
        x64=False,
        target=args.target,
    )
    bench.add(
        "random_search",
        lambda: rs.run(cand, args.steps + 1, init_margin),
        n=cand.n,
        kind="peer",
        cores="XLA jit",
        x64=False,
        sigma0_fraction_of_range=0.1,
    )
    if args.full:
        bench.add(
            "gradient_full",
            lambda: jaxstab.refine(
                scene, cand, op, steps=args.steps, progress=False, chunk_size=chunk
            ),
            n=cand.n,
            kind="jaxstab",
            cores="jit + threads",
            x64=False,
            target=None,
        )
    try:
        bench.run()
    finally:
        bench.close()

    res = {}
    rg = bench.output("gradient")
    cert_g = jaxstab.screen(scene, rg.candidates, op, certify=True, progress=False)
    res["gradient"] = dict(
        target=args.target,
        timings_last_call=rg.timings,
        stable_fraction_certified=float(cert_g.stable.mean()),
        median_margin_gain=float(np.median(rg.margin - rg.initial_margin)),
        median_final_margin=float(np.median(rg.margin)),
        evaluations_mean=float(np.mean(rg.steps_taken + 1)),
        evaluations_max=int(np.max(rg.steps_taken + 1)),
        never_below_initial=bool(np.all(rg.margin >= rg.initial_margin)),
    )
    rc, rm, r_evals, r_hist = bench.output("random_search")
    cert_r = jaxstab.screen(scene, rc, op, certify=True, progress=False)
    res["random_search"] = dict(
        stable_fraction_certified=float(cert_r.stable.mean()),
        median_margin_gain=float(np.median(cert_r.margin - rg.initial_margin)),
        median_final_margin=float(np.median(cert_r.margin)),
        evaluations_mean=float(np.mean(r_evals)),
        evaluations_max=int(np.max(r_evals)),
        sigma0_fraction_of_range=0.1,
    )
    # Fraction known stable after b evaluations (gradient: F >= 0, a lower bound of the
    # margin; random search: exact margin >= 0).
    budgets = [b for b in (1, 2, 3, 5, 10, 20, 50, args.steps + 1) if b <= args.steps + 1]
    res["stable_vs_evaluations"] = dict(
        evaluations=budgets,
        gradient=[float(np.mean(np.max(rg.history[:b], 0) >= 0)) for b in budgets],
        random_search=[float(np.mean(r_hist[b - 1] >= 0)) for b in budgets],
    )
    print("stable vs evaluations:", res["stable_vs_evaluations"], file=sys.stderr)
    if args.full:
        rf = bench.output("gradient_full")
        cert_f = jaxstab.screen(scene, rf.candidates, op, certify=True, progress=False)
        res["gradient_full"] = dict(
            target=None,
            timings_last_call=rf.timings,
            stable_fraction_certified=float(cert_f.stable.mean()),
            median_margin_gain=float(np.median(rf.margin - rf.initial_margin)),
            median_final_margin=float(np.median(rf.margin)),
            never_below_initial=bool(np.all(rf.margin >= rf.initial_margin)),
        )

    bench.report(reference="gradient")
    g, r = res["gradient"], res["random_search"]
    wall = lambda name: bench.entry_summary(bench.entry(name))["seconds"]
    print(
        f"\n{'method':<26}{'stable (HiGHS)':>16}{'median gain':>14}{'median wall s':>15}"
        f"{'first call s':>14}"
    )
    rows = [
        ("gradient (target %.2g)" % args.target, g, "gradient"),
        ("random search", r, "random_search"),
    ]
    if args.full:
        rows.append(("gradient (all steps)", res["gradient_full"], "gradient_full"))
    for label, d, name in rows:
        print(
            f"{label:<26}{d['stable_fraction_certified']:>16.3f}{d['median_margin_gain']:>14.3f}"
            f"{wall(name)['median']:>15.2f}{bench.entry(name).first_call_s:>14.1f}"
        )
    ratio = g["stable_fraction_certified"] / max(r["stable_fraction_certified"], 1e-9)
    goals = dict(
        half_stable=g["stable_fraction_certified"] >= 0.5,
        twice_random=ratio >= 2.0,
        under_10_s_median=wall("gradient")["median"] < 10.0,
        ratio_vs_random=ratio,
    )
    print(f"goals: {goals}")
    bench.write(
        args.json,
        extra=dict(
            benchmark="refinement of near misses (margin in [-0.3, 0)), default scene",
            dtype=str(jnp.result_type(float)),
            n=cand.n,
            steps=args.steps,
            evaluations_per_candidate=args.steps + 1,
            sampling=samp,
            goals=goals,
            **res,
        ),
    )


if __name__ == "__main__":
    main()
