"""GPU (or CPU) throughput of jaxstab: solver at several batch sizes, kinematics, MJX, screening.

Runs on whatever JAX's default backend is, so the same command measures a GPU machine and
this CPU. Writes one JSON file with the device, the versions and every number, and the
margins of the first 10,000 solver instances (``--margins``) so that their accuracy can be
checked against HiGHS on another machine.

    python benchmarks/gpu.py --out results/gpu.json --sizes 1e4,1e5,1e6,1e7 --screen 1e6

The solver instances are ``jaxstab.testing.random_grasp_problems(0, 100_000)`` (dual arm,
two 7-joint arms), repeated to reach the larger batch sizes (throughput does not depend on
repetition: every problem is solved independently).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import traceback


def _now():
    return time.perf_counter()


def _versions():
    import jax
    import mujoco
    out = {"jax": jax.__version__, "mujoco": mujoco.__version__, "python": platform.python_version()}
    try:
        import jaxlib
        out["jaxlib"] = jaxlib.__version__
    except Exception:  # pragma: no cover - informational only
        pass
    try:
        from mujoco import mjx  # noqa: F401
        import importlib.metadata as md
        out["mujoco-mjx"] = md.version("mujoco-mjx")
    except Exception:
        pass
    return out


def bench_solver(sizes, chunk, margins_path, log):
    import jax
    import jax.numpy as jnp
    import numpy as np
    import jaxstab
    from jaxstab.testing import random_grasp_problems

    base = random_grasp_problems(0, 100_000)
    base = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), base)
    rows = []
    for n in sizes:
        reps = -(-n // 100_000)
        prob = jax.tree_util.tree_map(
            lambda a: jnp.tile(a, (reps,) + (1,) * (a.ndim - 1))[:n], base)
        jax.block_until_ready(prob)
        # chunk 0: the solver's default for this backend (SolverOptions(chunk_size=None)).
        opts = jaxstab.SolverOptions(chunk_size=min(n, chunk) if chunk else None)
        resolve = getattr(jaxstab._solver, "chunk_size_of", None)   # absent before v0.1.1
        used_chunk = resolve(opts) if resolve else (opts.chunk_size or 1024)
        fn = jax.jit(lambda p: jaxstab.solve_margin(p, options=opts))
        t0 = _now()
        sol = fn(prob)
        jax.block_until_ready(sol.margin)
        first = _now() - t0
        times = []
        for _ in range(3 if n <= 1_000_000 else 2):
            t0 = _now()
            sol = fn(prob)
            jax.block_until_ready(sol.margin)
            times.append(_now() - t0)
        steady = min(times)
        status = np.bincount(np.asarray(sol.status), minlength=7).tolist()
        row = dict(n=n, chunk=min(n, used_chunk), first_call_s=first, steady_s=steady,
                   lps_per_s=n / steady, us_per_lp=steady / n * 1e6, status_counts=status,
                   iterations_max=int(sol.iterations.max()),
                   iterations_mean=float(jnp.mean(sol.iterations.astype(jnp.float32))))
        rows.append(row)
        log(f"solver n={n:>10,} chunk {min(n, used_chunk):>8}  compile+first {first:7.2f} s  steady {steady:8.4f} s  "
            f"{n / steady / 1e6:8.2f} M LP/s  status {status}")
        if n == sizes[0] and margins_path:
            np.savez(margins_path, margin=np.asarray(sol.margin[:10_000]),
                     status=np.asarray(sol.status[:10_000]))
        del prob, sol
    return rows


def bench_kinematics(n, n_mjx, log):
    import jax
    import jax.numpy as jnp
    import numpy as np
    import jaxstab

    left, right = jaxstab.load_dual_arm()
    rng = np.random.default_rng(0)
    out = {}
    qs = []
    for arm in (left, right):
        lo, hi = (np.asarray(x) for x in arm.joint_limits)
        qs.append(jnp.asarray(rng.uniform(lo, hi, size=(n, arm.dof)), jnp.float32))

    @jax.jit
    def both(ql, qr):
        return left.kinematics(ql), right.kinematics(qr)

    t0 = _now()
    jax.block_until_ready(both(*qs))
    first = _now() - t0
    times = []
    for _ in range(3):
        t0 = _now()
        jax.block_until_ready(both(*qs))
        times.append(_now() - t0)
    steady = min(times)
    out["jaxstab"] = dict(n=n, first_call_s=first, steady_s=steady, us_per_config=steady / n * 1e6,
                          configs_per_s=n / steady)
    log(f"kinematics jaxstab n={n:,}: {steady / n * 1e9:.1f} ns/config (both arms, FK+J+gravity)")
    try:
        ml, mr = left.with_backend("mjx"), right.with_backend("mjx")
        qm = [q[:n_mjx] for q in qs]

        @jax.jit
        def both_mjx(ql, qr):
            return ml.kinematics(ql), mr.kinematics(qr)

        t0 = _now()
        jax.block_until_ready(both_mjx(*qm))
        first = _now() - t0
        times = []
        for _ in range(3):
            t0 = _now()
            jax.block_until_ready(both_mjx(*qm))
            times.append(_now() - t0)
        steady = min(times)
        out["mjx"] = dict(n=n_mjx, first_call_s=first, steady_s=steady,
                          us_per_config=steady / n_mjx * 1e6, configs_per_s=n_mjx / steady)
        log(f"kinematics mjx     n={n_mjx:,}: {steady / n_mjx * 1e9:.1f} ns/config")
    except Exception as err:  # keep the other numbers if MJX fails here
        out["mjx"] = dict(error=repr(err))
        log(f"kinematics mjx failed: {err!r}")
    return out


def bench_screen(n, chunk, log, margins_path=None):
    import jax
    import numpy as np
    import jaxstab

    scene = jaxstab.scenes.dual_arm_board()
    op = scene.default_operation()
    t0 = _now()
    cands = scene.sample_candidates(n, jax.random.PRNGKey(0))
    t_sample = _now() - t0
    log(f"screen: sampled {cands.n:,} candidates (IK) in {t_sample:.1f} s")
    t0 = _now()
    chunk = chunk or None    # 0: screen's default for this backend
    res = jaxstab.screen(scene, cands, op, progress=False, chunk_size=chunk)
    first = _now() - t0
    t0 = _now()
    res = jaxstab.screen(scene, cands, op, progress=False, chunk_size=chunk)
    steady = _now() - t0
    n_lps = int(getattr(res, "n_lps", cands.n * 9))
    out = dict(n_candidates=cands.n, n_primitives=8, sample_s=t_sample, first_call_s=first,
               steady_s=steady, candidates_per_s=cands.n / steady, lps=n_lps,
               lps_per_s=n_lps / steady, stable_fraction=float(np.mean(np.asarray(res.stable))),
               timings={k: float(v) for k, v in dict(res.timings).items()})
    if margins_path:
        np.savez(margins_path, margin=np.asarray(res.margin), status=np.asarray(res.status))
    log(f"screen: {cands.n:,} candidates x (8 primitives + apex) in {steady:.2f} s steady "
        f"({cands.n / steady:,.0f} candidates/s), first call {first:.1f} s, "
        f"stable {out['stable_fraction']:.3f}")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="gpu.json")
    ap.add_argument("--margins", default=None, help="npz for the first 10,000 margins")
    ap.add_argument("--sizes", default="1e4,1e5,1e6")
    ap.add_argument("--chunk", type=float, default=0,
                    help="solver chunk_size; 0 (default): the solver's default for the backend")
    ap.add_argument("--kin", type=float, default=1e6)
    ap.add_argument("--kin-mjx", type=float, default=1e5)
    ap.add_argument("--screen", type=float, default=1e5)
    ap.add_argument("--screen-margins", default=None,
                    help="npz for the screen's margins and statuses (to compare two runs)")
    ap.add_argument("--screen-chunk", type=float, default=0,
                    help="screen chunk_size; 0 (default): screen's default for the backend")
    ap.add_argument("--skip", default="", help="comma list of: solver,kinematics,screen")
    args = ap.parse_args(argv)
    import jax

    def log(msg):
        print(msg, flush=True)

    dev = jax.devices()[0]
    result = dict(device=str(dev), device_kind=getattr(dev, "device_kind", ""),
                  n_devices=len(jax.devices()), backend=jax.default_backend(),
                  versions=_versions(), cpu=platform.processor() or platform.machine())
    log(f"device: {result['device_kind']} x{result['n_devices']} ({result['backend']}), {result['versions']}")
    skip = set(filter(None, args.skip.split(",")))
    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    for name, fn in (("solver", lambda: bench_solver(sizes, int(args.chunk), args.margins, log)),
                     ("kinematics", lambda: bench_kinematics(int(args.kin), int(args.kin_mjx), log)),
                     ("screen", lambda: bench_screen(int(args.screen), int(args.screen_chunk), log,
                                                  args.screen_margins))):
        if name in skip:
            continue
        try:
            result[name] = fn()
        except Exception as err:
            traceback.print_exc()
            result[name] = dict(error=repr(err))
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
