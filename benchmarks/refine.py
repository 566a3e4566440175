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
  candidate once its margin is >= 0.

Both results are certified with HiGHS (``screen(..., certify=True)``). The first (compiling)
call of each method runs on a small subset and is timed separately; the reported wall time is
the steady-state run on the ``--n`` candidates.

Usage::

    python benchmarks/refine.py [--n 1000] [--steps 100] [--target 0.02] [--full]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxstab
from jaxstab._ik import _dls
from jaxstab._refine import _limits
from jaxstab.scenes import dual_arm_board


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
        self.wall = jnp.asarray(np.concatenate([wall, scene.weight_wrench()[None]]),
                                jnp.result_type(float))
        self.opts = jaxstab.SolverOptions(chunk_size=chunk * self.wall.shape[0])
        lo, hi, scale = [], [], []
        for fi in scene.arm_faces:
            f = scene.obj.faces[fi]
            lo.append([-f.half_size[0], -f.half_size[1], f.roll_range[0]])
            hi.append([f.half_size[0], f.half_size[1], f.roll_range[1]])
        self.lo, self.hi = np.array(lo), np.array(hi)
        self.span = np.minimum(self.hi - self.lo, 2 * np.pi)
        self.rng = np.random.default_rng(seed)

        def evaluate(params, qs):
            gp, gr = scene.grip_poses(params)
            qp, err = [], jnp.zeros(params.shape[:1], params.dtype)
            for i, arm in enumerate(scene.arms):
                l, h = _limits(arm, params.dtype)
                q, pe, re = _dls(arm, qs[i], gp[:, i], gr[:, i], l, h, ik_iterations,
                                 jnp.asarray(1e-4, params.dtype), jnp.asarray(0.4, params.dtype))
                qp.append(q)
                err = jnp.maximum(err, jnp.maximum(pe, re))
            cand = jaxstab.Candidates(q=tuple(qp), grip_pos=gp, grip_rot=gr)
            prob = scene.problems_from_arrays(scene.assemble(scene.kinematics(cand), cand),
                                              self.wall)
            m = jnp.min(jaxstab.solve_margin(prob, options=self.opts).margin, axis=-1)
            return m, tuple(qp), gp, gr, err
        self.evaluate = jax.jit(evaluate)

    def run(self, cand, budget, init_margin):
        from jaxstab._refine import face_coordinates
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
                idx = idx_all[c0:c0 + C]
                m = idx.size
                take = np.concatenate([idx, np.full(C - m, idx[-1])])
                step = self.rng.standard_normal(x[take].shape) * sigma[take, None, None] * self.span
                xn = np.clip(x[take] + step, self.lo, self.hi)
                mar, qp, gp, gr, err = self.evaluate(jnp.asarray(xn, dt),
                                                     tuple(jnp.asarray(q[take], dt) for q in best_q))
                mar, err = np.asarray(mar, np.float64)[:m], np.asarray(err)[:m]
                ok = (err < self.tol) & (mar > best_m[idx])
                bi = idx[ok]
                best_m[bi] = mar[ok]
                x[bi] = xn[:m][ok]
                for i in range(sc.k):
                    best_q[i][bi] = np.asarray(qp[i], np.float64)[:m][ok]
                best_gp[bi] = np.asarray(gp, np.float64)[:m][ok]
                best_gr[bi] = np.asarray(gr, np.float64)[:m][ok]
                sigma[idx] = np.where(ok, sigma[idx] * 1.5, sigma[idx] * 1.5 ** -0.25)
                hist[t, idx] = best_m[idx]
                evals[idx] += 1
        out = jaxstab.Candidates(q=tuple(jnp.asarray(q, dt) for q in best_q),
                                 grip_pos=jnp.asarray(best_gp, dt), grip_rot=jnp.asarray(best_gr, dt))
        for t in range(1, budget):   # stopped candidates hold their value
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
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "refine.json"))
    args = ap.parse_args(argv)

    scene = dual_arm_board()
    op = scene.default_operation()
    cand, samp = near_misses(scene, op, args.n, args.seed)
    print(f"{cand.n} near misses (margin in [-0.3, 0)) from {samp['drawn']} sampled, "
          f"{samp['seconds']:.1f} s", file=sys.stderr)
    res = {}

    # Gradient refinement: compile on a subset, then the timed run.
    chunk = max(1, 1024 // 9)   # 9 LPs per candidate: one solver chunk of 1024 LPs
    t0 = time.perf_counter()
    jaxstab.refine(scene, cand[:chunk], op, steps=3, progress=False, target=args.target,
                   chunk_size=chunk)
    jaxstab.screen(scene, cand, op, progress=False)   # refine screens all n: compile that too
    compile_g = time.perf_counter() - t0
    t0 = time.perf_counter()
    rg = jaxstab.refine(scene, cand, op, steps=args.steps, progress=False, target=args.target,
                        chunk_size=chunk)
    wall_g = time.perf_counter() - t0
    cert_g = jaxstab.screen(scene, rg.candidates, op, certify=True, progress=False)
    res["gradient"] = dict(
        target=args.target, first_call_seconds=compile_g, seconds=wall_g,
        timings=rg.timings, stable_fraction_certified=float(cert_g.stable.mean()),
        median_margin_gain=float(np.median(rg.margin - rg.initial_margin)),
        median_final_margin=float(np.median(rg.margin)),
        evaluations_mean=float(np.mean(rg.steps_taken + 1)),
        evaluations_max=int(np.max(rg.steps_taken + 1)),
        never_below_initial=bool(np.all(rg.margin >= rg.initial_margin)))

    # Random local search, same evaluation budget per candidate.
    rs = RandomSearch(scene, op, chunk, seed=args.seed)
    t0 = time.perf_counter()
    rs.run(cand[:chunk], 3, rg.initial_margin[:chunk])
    compile_r = time.perf_counter() - t0
    t0 = time.perf_counter()
    rc, rm, r_evals, r_hist = rs.run(cand, args.steps + 1, rg.initial_margin)
    wall_r = time.perf_counter() - t0
    cert_r = jaxstab.screen(scene, rc, op, certify=True, progress=False)
    res["random_search"] = dict(
        first_call_seconds=compile_r, seconds=wall_r,
        stable_fraction_certified=float(cert_r.stable.mean()),
        median_margin_gain=float(np.median(cert_r.margin - rg.initial_margin)),
        median_final_margin=float(np.median(cert_r.margin)),
        evaluations_mean=float(np.mean(r_evals)), evaluations_max=int(np.max(r_evals)),
        sigma0_fraction_of_range=0.1)
    # Fraction known stable after b evaluations (gradient: F >= 0, a lower bound of the
    # margin; random search: exact margin >= 0).
    budgets = [b for b in (1, 2, 3, 5, 10, 20, 50, args.steps + 1) if b <= args.steps + 1]
    res["stable_vs_evaluations"] = dict(
        evaluations=budgets,
        gradient=[float(np.mean(np.max(rg.history[:b], 0) >= 0)) for b in budgets],
        random_search=[float(np.mean(r_hist[b - 1] >= 0)) for b in budgets])
    print("stable vs evaluations:", res["stable_vs_evaluations"], file=sys.stderr)

    if args.full:
        t0 = time.perf_counter()
        rf = jaxstab.refine(scene, cand, op, steps=args.steps, progress=False, chunk_size=chunk)
        wall_f = time.perf_counter() - t0
        cert_f = jaxstab.screen(scene, rf.candidates, op, certify=True, progress=False)
        res["gradient_full"] = dict(
            target=None, seconds=wall_f, timings=rf.timings,
            stable_fraction_certified=float(cert_f.stable.mean()),
            median_margin_gain=float(np.median(rf.margin - rf.initial_margin)),
            median_final_margin=float(np.median(rf.margin)),
            never_below_initial=bool(np.all(rf.margin >= rf.initial_margin)))

    g, r = res["gradient"], res["random_search"]
    print(f"\n{'method':<26}{'stable (HiGHS)':>16}{'median gain':>14}{'wall s':>10}{'compile s':>11}")
    rows = [("gradient (target %.2g)" % args.target, g, compile_g), ("random search", r, compile_r)]
    if args.full:
        rows.append(("gradient (all steps)", res["gradient_full"], float("nan")))
    for name, d, c in rows:
        print(f"{name:<26}{d['stable_fraction_certified']:>16.3f}{d['median_margin_gain']:>14.3f}"
              f"{d['seconds']:>10.2f}{c:>11.1f}")
    ratio = g["stable_fraction_certified"] / max(r["stable_fraction_certified"], 1e-9)
    goals = dict(half_stable=g["stable_fraction_certified"] >= 0.5,
                 twice_random=ratio >= 2.0, under_10_s=g["seconds"] < 10.0,
                 ratio_vs_random=ratio)
    print(f"goals: {goals}")
    import optax
    out = dict(
        versions=dict(jax=jax.__version__, optax=optax.__version__, jaxstab=jaxstab.__version__,
                      numpy=np.__version__, python=platform.python_version()),
        device=f"{jax.devices()[0].platform} x{len(jax.devices())} ({platform.machine()}, "
               f"{os.cpu_count()} cores)",
        dtype=str(jnp.result_type(float)), n=cand.n, steps=args.steps,
        evaluations_per_candidate=args.steps + 1, sampling=samp, goals=goals, **res)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
