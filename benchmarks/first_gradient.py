"""Time to a first gradient from Python: a fresh process's first ``jax.grad`` of
``jaxstab.grasp_margin`` on the default scene, with an empty and with a warm persistent
compilation cache (:func:`jaxstab.enable_compilation_cache`).

    python benchmarks/first_gradient.py [--rounds 5]

Each round runs two fresh processes on one new cache folder (the first fills it, the second
reuses it) and times each whole process (interpreter start, ``import jax``, the scene, one
candidate's IK, the gradient); rounds are interleaved in that way, and the medians and ranges
are printed with the machine's load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import jax, jaxstab
jaxstab.enable_compilation_cache()
scene = jaxstab.scenes.dual_arm_board()
op = scene.default_operation()
cands = scene.sample_candidates(64, jax.random.PRNGKey(0))
params = jaxstab.GraspParams.from_candidates(scene, cands[:1])
g = jax.grad(lambda p: jaxstab.grasp_margin(scene, p, op).sum())(params)
jax.block_until_ready(g)
print("ok")
"""


def one(cache: str) -> float:
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache, JAXSTAB_NO_CACHE="0")
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if out.returncode != 0 or "ok" not in out.stdout:
        raise RuntimeError(out.stderr[-2000:])
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    cold, warm = [], []
    for _ in range(args.rounds):
        with tempfile.TemporaryDirectory() as cache:
            cold.append(one(cache))
            warm.append(one(cache))
    med = lambda xs: sorted(xs)[len(xs) // 2]
    import jax

    res = dict(
        benchmark="first_gradient",
        rounds=args.rounds,
        cold_median_s=med(cold),
        cold_range_s=[min(cold), max(cold)],
        warm_median_s=med(warm),
        warm_range_s=[min(warm), max(warm)],
        load_average=os.getloadavg(),
        jax=jax.__version__,
        cpus=os.cpu_count(),
    )
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
