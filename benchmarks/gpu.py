"""GPU (or CPU) throughput of jaxstab: solver at several batch sizes, kinematics, MJX, screening.

Runs on whatever JAX's default backend is, so the same command measures a GPU machine and a
CPU. Timing follows ``benchmarks/_timing.py`` (as ``benchmarks/solver.py`` and
``benchmarks/kinematics.py``): the first call of every configuration is timed alone (trace +
compile + one run, reported apart), then ``--rounds`` (default 5) interleaved rounds, each
timing every configuration of a section once, the order rotated by one each round; per entry
the median, min, max, quartiles and IQR of the per-round times, and every per-round time, go
into the JSON, with the machine load (start, after every round, end), the versions and the JAX
devices. Three sections, each its own set of interleaved rounds:

* ``solver``: :func:`jaxstab.solve_margin` (float32, no certification) at every batch size of
  ``--sizes``, one entry ``solver_N`` per size (all sizes are held in memory together, so that
  their rounds interleave). The instances are ``jaxstab.testing.random_grasp_problems(0,
  100_000)`` (dual arm, two 7-joint arms), repeated to reach the larger sizes (throughput does
  not depend on repetition: every problem is solved independently). Solver backend: default
  :class:`jaxstab.SolverOptions` (``--backend default``), which on a GPU is the JAX kernel
  (``backend="jax"``) and on a CPU the native kernel (``backend="native"``); ``--backend jax``
  or ``native`` forces one. Accuracy outputs: status counts and iterations per size, and the
  margins and statuses of the first 10,000 instances of the first size (``--margins`` npz) so
  that they can be checked against HiGHS on another machine.
* ``kinematics``: FK + Jacobian + gravity of both arms of the default dual Panda, float32:
  ``Robot.kinematics`` (entry ``jaxstab``, ``--kin`` configurations) and the same through the
  MJX backend (entry ``mjx``, ``--kin-mjx`` configurations), with the max relative difference
  of MJX's outputs from jaxstab's.
* ``screen``: :func:`jaxstab.screen` of ``--screen`` candidates of the default scene
  (``dual_arm_board``, default operation, 8 primitives + apex); sampling the candidates (IK) is
  timed once, untimed in the rounds. Accuracy outputs: the stable fraction, LPs solved, the
  screen's own phase timings, and the margins and statuses (``--screen-margins`` npz, to
  compare two runs).

Usage::

    python benchmarks/gpu.py --json benchmarks/results/gpu.json --sizes 1e4,1e5,1e6,1e7 --screen 1e6
    python benchmarks/gpu.py --sizes 1e3 --kin 1e3 --kin-mjx 1e2 --screen 200 --rounds 2  # smoke

``--out`` is an alias of ``--json``; ``--skip solver,kinematics,screen`` leaves sections out.
The JSON is rewritten after every section, so a failing section keeps the others' numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import traceback

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402

SECTIONS = ("solver", "kinematics", "screen")
BASE_N = 100_000  # distinct instances; larger sizes repeat them
MARGINS_N = 10_000  # margins saved by --margins
EXTRA_DISTS = ("mujoco-mjx",)


def _log(msg):
    print(msg, flush=True)


def _solver_options(chunk, n, backend):
    import jaxstab

    kw = {}
    if chunk:
        kw["chunk_size"] = min(n, int(chunk))
    if backend != "default":
        if "backend" not in {f.name for f in dataclasses.fields(jaxstab.SolverOptions)}:
            raise ValueError("--backend: this jaxstab's SolverOptions has no backend option")
        kw["backend"] = backend
    return jaxstab.SolverOptions(**kw)


def bench_solver(sizes, chunk, backend, margins_path, rounds):
    import jax
    import jax.numpy as jnp

    import jaxstab
    from jaxstab.testing import random_grasp_problems

    from jaxstab.solvers import options as _solver

    base_n = min(BASE_N, max(sizes))
    base = random_grasp_problems(0, base_n)
    base = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), base)
    bench = _timing.Bench(
        f"solver: grasp-margin LP, dual arm (2 x 7 joints), float32, {jax.default_backend()}",
        unit="LP",
        rounds=rounds,
        extra_dists=EXTRA_DISTS,
    )
    for n in sizes:
        reps = -(-n // base_n)
        prob = jax.tree_util.tree_map(
            lambda a: jnp.tile(a, (reps,) + (1,) * (a.ndim - 1))[:n], base
        )
        prob = jax.block_until_ready(prob)
        opts = _solver_options(chunk, n, backend)
        resolve = getattr(_solver, "chunk_size_of", None)  # absent before v0.1.1
        used_chunk = resolve(opts) if resolve else (opts.chunk_size or 1024)
        which = getattr(_solver, "backend_of", None)
        used_backend = which(opts) if which else "jax"
        bench.add(
            f"solver_{n}",
            (lambda prob=prob, opts=opts: jaxstab.solve_margin(prob, options=opts)),
            n=n,
            kind="jaxstab",
            cores=jax.default_backend(),
            x64=False,
            options=repr(opts),
            chunk=min(n, used_chunk),
            solver_backend=used_backend,
            distinct_instances=min(n, base_n),
        )
    del base
    try:
        bench.run()
    finally:
        bench.close()
    for i, e in enumerate(bench.entries):
        sol = e.output
        status = np.asarray(sol.status)
        it = np.asarray(sol.iterations)
        e.info["status_counts"] = np.bincount(status.reshape(-1), minlength=7).tolist()
        e.info["iterations_max"] = int(it.max())
        e.info["iterations_mean"] = float(it.astype(np.float64).mean())
        e.info["stable_fraction"] = float(np.mean(np.asarray(sol.margin) >= 0))
        med = np.median(e.times)
        _log(
            f"solver n={e.n:>10,} chunk {e.info['chunk']:>8} ({e.info['solver_backend']})  "
            f"first call {e.first_call_s:7.2f} s  median {med:8.4f} s  "
            f"{e.n / med / 1e6:8.2f} M LP/s  status {e.info['status_counts']}"
        )
        if i == 0 and margins_path:
            np.savez(
                margins_path,
                margin=np.asarray(sol.margin[:MARGINS_N]),
                status=np.asarray(sol.status[:MARGINS_N]),
            )
            _log(f"wrote {margins_path} (first {min(MARGINS_N, e.n):,} margins of n={e.n:,})")
        e.output = None  # free the device memory of the solutions
    bench.report()
    return bench.summary()


def _max_rel_err(ours, theirs, n):
    """Max over every output leaf of ``max |a - b| / max(1, max |b|)`` on the first ``n``."""
    import jax

    err = 0.0
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs)):
        a = np.asarray(a, np.float64)[:n]
        b = np.asarray(b, np.float64)[:n].reshape(a.shape)
        err = max(err, float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(b)))))
    return err


def bench_kinematics(n, n_mjx, rounds):
    import jax
    import jax.numpy as jnp

    import jaxstab

    left, right = jaxstab.load_dual_arm()
    rng = np.random.default_rng(0)
    qs = []
    for arm in (left, right):
        lo, hi = (np.asarray(x) for x in arm.joint_limits)
        qs.append(jnp.asarray(rng.uniform(lo, hi, size=(n, arm.dof)), jnp.float32))
    bench = _timing.Bench(
        f"kinematics: FK + Jacobian + gravity, dual Panda (both arms), float32, "
        f"{jax.default_backend()}",
        unit="configuration",
        rounds=rounds,
        extra_dists=EXTRA_DISTS,
    )
    both = jax.jit(lambda ql, qr: (left.kinematics(ql), right.kinematics(qr)))
    bench.add(
        "jaxstab", lambda: both(*qs), n=n, kind="jaxstab", cores=jax.default_backend(), x64=False
    )
    nm = min(n_mjx, n)
    mjx_error = None
    try:
        ml, mr = left.with_backend("mjx"), right.with_backend("mjx")
        qm = [q[:nm] for q in qs]
        both_mjx = jax.jit(lambda ql, qr: (ml.kinematics(ql), mr.kinematics(qr)))
        bench.add(
            "mjx", lambda: both_mjx(*qm), n=nm, kind="peer", cores=jax.default_backend(), x64=False
        )
    except Exception as err:  # keep jaxstab's numbers if MJX is missing here
        mjx_error = repr(err)
        _log(f"kinematics mjx unavailable: {err!r}")
    try:
        bench.run()
    except Exception as err:
        if mjx_error is not None or len(bench.entries) < 2:
            raise
        # MJX failing in its calls: rerun jaxstab alone
        mjx_error = repr(err)
        traceback.print_exc()
        _log(f"kinematics mjx failed: {err!r}; timing jaxstab alone")
        bench.close()
        bench = _timing.Bench(
            bench.title, unit="configuration", rounds=rounds, extra_dists=EXTRA_DISTS
        )
        bench.add(
            "jaxstab",
            lambda: both(*qs),
            n=n,
            kind="jaxstab",
            cores=jax.default_backend(),
            x64=False,
        )
        bench.run()
    finally:
        bench.close()
    names = [e.name for e in bench.entries]
    if "mjx" in names:
        bench.entry("mjx").info["max_rel_err_vs_jaxstab"] = _max_rel_err(
            bench.output("jaxstab"), bench.output("mjx"), nm
        )
    for e in bench.entries:
        med = np.median(e.times)
        extra = (
            f", max rel. difference vs jaxstab {e.info['max_rel_err_vs_jaxstab']:.2e}"
            if "max_rel_err_vs_jaxstab" in e.info
            else ""
        )
        _log(
            f"kinematics {e.name:<8} n={e.n:,}: {med / e.n * 1e9:.1f} ns/config median "
            f"(both arms, FK+J+gravity), first call {e.first_call_s:.2f} s{extra}"
        )
        e.output = None
    bench.report(reference="jaxstab")
    out = bench.summary()
    if mjx_error is not None:
        out["mjx_error"] = mjx_error
    return out


def bench_screen(n, chunk, rounds, margins_path=None):
    import jax

    import jaxstab

    scene = jaxstab.scenes.dual_arm_board()
    op = scene.default_operation()
    t0 = time.perf_counter()
    cands = scene.sample_candidates(n, jax.random.PRNGKey(0))
    _timing._block(cands)
    t_sample = time.perf_counter() - t0
    _log(f"screen: sampled {cands.n:,} candidates (IK) in {t_sample:.1f} s")
    chunk = int(chunk) or None  # 0: screen's default for this backend
    bench = _timing.Bench(
        f"screening: default scene, default operation (8 primitives + apex), "
        f"{jax.default_backend()}",
        unit="candidate",
        rounds=rounds,
        extra_dists=EXTRA_DISTS,
    )
    bench.add(
        "screen",
        lambda: jaxstab.screen(scene, cands, op, progress=False, chunk_size=chunk),
        n=cands.n,
        kind="jaxstab",
        cores=jax.default_backend(),
        chunk_size=chunk,
    )
    try:
        bench.run()
    finally:
        bench.close()
    e = bench.entry("screen")
    res = e.output
    n_lps = int(getattr(res, "n_lps", cands.n * 9))
    med = float(np.median(e.times))
    e.info.update(
        n_primitives=8,
        sample_s=t_sample,
        lps=n_lps,
        lps_per_s_median=n_lps / med,
        candidates_per_s_median=cands.n / med,
        stable_fraction=float(np.mean(np.asarray(res.stable))),
        timings_last_call={k: float(v) for k, v in dict(res.timings).items()},
    )
    if margins_path:
        np.savez(margins_path, margin=np.asarray(res.margin), status=np.asarray(res.status))
        _log(f"wrote {margins_path}")
    _log(
        f"screen: {cands.n:,} candidates x (8 primitives + apex): median {med:.3f} s "
        f"({cands.n / med:,.0f} candidates/s, {n_lps / med:,.0f} LP/s), first call "
        f"{e.first_call_s:.1f} s, stable {e.info['stable_fraction']:.3f}"
    )
    e.output = None
    bench.report()
    return bench.summary()


def _write(path, result):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=1, default=_timing._json_default)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--margins",
        default=None,
        help=f"npz for the first {MARGINS_N:,} solver margins of the first size",
    )
    ap.add_argument(
        "--sizes",
        default="1e4,1e5,1e6",
        help="comma list of solver batch sizes (default 1e4,1e5,1e6)",
    )
    ap.add_argument(
        "--chunk",
        type=float,
        default=0,
        help="solver chunk_size; 0 (default): the solver's default for the backend",
    )
    ap.add_argument(
        "--backend",
        choices=("default", "jax", "native"),
        default="default",
        help="solver backend: default (SolverOptions' own: 'jax' on a GPU, "
        "'native' on a CPU), or force one",
    )
    ap.add_argument("--kin", type=float, default=1e6, help="configurations for jaxstab kinematics")
    ap.add_argument("--kin-mjx", type=float, default=1e5, help="configurations for MJX")
    ap.add_argument("--screen", type=float, default=1e5, help="candidates to screen")
    ap.add_argument(
        "--screen-margins",
        default=None,
        help="npz for the screen's margins and statuses (to compare two runs)",
    )
    ap.add_argument(
        "--screen-chunk",
        type=float,
        default=0,
        help="screen chunk_size; 0 (default): screen's default for the backend",
    )
    ap.add_argument("--skip", default="", help="comma list of: " + ",".join(SECTIONS))
    _timing.add_common_args(ap, _timing.results_path("gpu.json"))
    args = ap.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    if skip - set(SECTIONS):
        ap.error(
            f"--skip: unknown {sorted(skip - set(SECTIONS))}; choose from {', '.join(SECTIONS)}"
        )
    sizes = [int(float(s)) for s in args.sizes.split(",") if s.strip()]
    if "solver" not in skip and (not sizes or min(sizes) < 1):
        ap.error("--sizes: expected a comma list of positive sizes")

    import jax

    dev = jax.devices()[0]
    result = dict(
        benchmark="jaxstab throughput on JAX's default backend: solver, kinematics, screening",
        device=str(dev),
        device_kind=getattr(dev, "device_kind", ""),
        n_devices=len(jax.devices()),
        backend=jax.default_backend(),
        machine=_timing.machine_info(EXTRA_DISTS),
        load_start=list(os.getloadavg()),
        args=vars(args),
        rounds=args.rounds,
    )
    _log(
        f"device: {result['device_kind']} x{result['n_devices']} ({result['backend']}), "
        f"{result['machine']['versions']}"
    )
    runs = dict(
        solver=lambda: bench_solver(sizes, args.chunk, args.backend, args.margins, args.rounds),
        kinematics=lambda: bench_kinematics(int(args.kin), int(args.kin_mjx), args.rounds),
        screen=lambda: bench_screen(
            int(args.screen), args.screen_chunk, args.rounds, args.screen_margins
        ),
    )
    for name in SECTIONS:
        if name in skip:
            continue
        try:
            result[name] = runs[name]()
        except Exception as err:
            traceback.print_exc()
            result[name] = dict(error=repr(err))
        result["load_end"] = list(os.getloadavg())
        _write(args.json, result)
    _log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
