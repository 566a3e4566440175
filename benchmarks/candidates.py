"""Where the time of ``Scene.sample_candidates`` goes, on the shipped dual-arm scene.

One fresh process: a small warm-up draw (compilations, the seed tables of the IK, the
collision model), then ``sample_candidates(--n)`` with every stage timed by wrapping the
functions it calls:

* ``draw``: the grip parameters and world grip poses (one jitted program) and their transfer;
* ``ik``: every native IK call (``jaxstab.kinematics.native.dls``): its instances and
  iterations, by attempt (seeded first pass, first stage, continuation, restarts);
* ``collision``: ``check_collisions``, split into the arms' MuJoCo kinematics (``arm_qpos``),
  the sphere pre-check and MuJoCo's ``mj_collision`` on the candidates left;
* ``other``: the rest (Python and numpy glue, the candidates' assembly).

Also the IK's success (candidates kept, dropped by IK or joint limits) and the residual
distribution (position m, orientation rad) of the kept grips per arm, from the IK's own answers.

Usage::

    python benchmarks/candidates.py [--n 1000000] [--collisions flag] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import os
import platform
import time

import jax
import numpy as np


class _Timer:
    """Wraps ``obj.name`` to add its wall time (and call records) under ``key``."""

    def __init__(self):
        self.t: dict = {}
        self.calls: list = []
        self._undo: list = []

    def wrap(self, obj, name, key, record=None):
        fn = getattr(obj, name)

        def wrapped(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            dt = time.perf_counter() - t0
            self.t[key] = self.t.get(key, 0.0) + dt
            if record is not None:
                self.calls.append(dict(record(a, k), seconds=dt))
            return out

        setattr(obj, name, wrapped)
        self._undo.append((obj, name, fn))

    @contextlib.contextmanager
    def active(self):
        try:
            yield self
        finally:
            for obj, name, fn in reversed(self._undo):
                setattr(obj, name, fn)


def _wrap_dls(native, tm):
    """Times every native IK call and counts its steps (each instance's, where the kernel
    reports them; else every instance takes every iteration)."""
    fn = native.dls
    counts = "steps_out" in inspect.signature(fn).parameters

    def wrapped(*a, **k):
        n, iters = int(np.shape(a[1])[0]), int(a[6])
        steps = np.zeros(n, np.int32) if counts else None
        t0 = time.perf_counter()
        out = fn(*a, steps_out=steps, **k) if counts else fn(*a, **k)
        dt = time.perf_counter() - t0
        tm.t["ik"] = tm.t.get("ik", 0.0) + dt
        total = int(steps.sum()) if counts else n * iters
        tm.calls.append(dict(n=n, iterations=iters, steps=total, seconds=dt))
        return out

    native.dls = wrapped
    tm._undo.append((native, "dls", fn))


def _quantiles(x) -> dict:
    x = np.asarray(x, np.float64)
    return {k: float(np.quantile(x, q)) for k, q in (("p50", 0.5), ("p90", 0.9), ("p99", 0.99))} | {
        "max": float(np.max(x))
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--collisions", default="flag", choices=("flag", "drop", "off"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import jaxstab
    from jaxstab.kinematics import native as _native
    from jaxstab.problems import collision as _collision
    from jaxstab.problems import sampling as _sampling
    from jaxstab.scenes import dual_arm_board

    scene = dual_arm_board()
    t0 = time.perf_counter()
    scene.sample_candidates(256, jax.random.PRNGKey(123), collisions=args.collisions)
    warm = time.perf_counter() - t0

    tm = _Timer()
    _wrap_dls(_native, tm)
    tm.wrap(_sampling, "_draw_grips", "draw")
    tm.wrap(_sampling, "check_collisions", "collision")
    tm.wrap(_collision.Checker, "arm_qpos", "collision/arm_kinematics")
    tm.wrap(_collision.Checker, "contacts", "collision/mj_collision")
    if hasattr(_collision.Checker, "sphere_clear"):
        tm.wrap(_collision.Checker, "sphere_clear", "collision/sphere_precheck")
    with tm.active():
        t0 = time.perf_counter()
        c = scene.sample_candidates(
            args.n, jax.random.PRNGKey(args.seed), collisions=args.collisions
        )
        total = time.perf_counter() - t0
    stages = {k: tm.t.get(k, 0.0) for k in sorted(tm.t)}
    top = sum(stages.get(k, 0.0) for k in ("draw", "ik", "collision"))
    stages["other"] = total - top
    lanes = sum(r["steps"] for r in tm.calls)
    # the IK's own residuals (float64) on one detailed round of 10^5 draws: per arm, of the
    # grips it reached
    m = min(args.n, 100_000)
    kp, ki = jax.random.split(jax.random.PRNGKey(args.seed + 1))
    _, per_arm, _ = _sampling.sample_once(scene, m, kp, ki, 1e-5, dict(scene.ik_options), True)
    residuals = [
        dict(
            converged=float(np.mean(a["converged"])),
            pos_err=_quantiles(a["pos_err"][a["converged"]]),
            rot_err=_quantiles(a["rot_err"][a["converged"]]),
        )
        for a in per_arm
    ]
    out = dict(
        n=args.n,
        collisions=args.collisions,
        seconds_total=total,
        us_per_candidate=1e6 * total / args.n,
        stages_seconds=stages,
        warmup_seconds=warm,
        ik_calls=tm.calls,
        ik_instance_iterations=lanes,
        ik_iterations_per_candidate_arm=lanes / (args.n * scene.k),
        kept=c.n,
        dropped_ik=c.n_dropped_ik,
        dropped_limits=c.n_dropped_limits,
        collision_flagged=None if c.collision is None else int(np.sum(c.collision)),
        success_rate=c.n / c.n_requested,
        ik_residuals_1e5=residuals,
        cpus=os.cpu_count(),
        load=os.getloadavg(),
        versions=dict(
            jaxstab=jaxstab.__version__, jax=jax.__version__, python=platform.python_version()
        ),
    )
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
