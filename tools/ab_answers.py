"""A/B check of a restructuring: answers and gradients of every solver path, saved and compared.

    python tools/ab_answers.py save OUT.npz         # run with the tree to record on PYTHONPATH
    python tools/ab_answers.py compare A.npz B.npz  # exit status 1 unless bit-identical

Only the public API is used (and the contact problem generator of ``jaxstab.testing``), so the
same script runs on the tree before and after a change of the package layout. Paths covered,
on fixed seeds: the grasp LP with the JAX interior point (one chunk, and many small chunks,
which packs the slow tail across chunks) and the native kernel, float32 and float64, margins,
statuses, wrenches, torques, iterations and ``jax.grad`` of the margin; ``smooth_margin`` and
its gradient; the contact SOCP and pyramid LP (one chunk and the packed rounds, with grips,
torque rows and ``max_normal_force``), margins, statuses, forces, wrenches and gradients;
``screen`` with both backends, ``grasp_margin`` and its gradient, and a few steps of
``refine``. Arrays are compared bit for bit (NaNs equal where both are NaN).
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np


def _record() -> dict:
    import jax
    import jax.numpy as jnp

    import jaxstab

    # Same programs before and after a pure restructuring: a shared cache saves compiling them
    # twice (a cached executable computes what a fresh compilation does).
    if os.environ.get("AB_CACHE"):
        jax.config.update("jax_compilation_cache_dir", os.environ["AB_CACHE"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    random_problems = getattr(jaxstab.testing, "random_contact_problems", None)
    if random_problems is None:  # a tree from before the generator moved out of the tests
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
        from test_contact import random_problems

    out: dict = {}

    def put(key, value):
        out[key] = np.asarray(value)
        print(f"  {key:40s} {out[key].shape} {out[key].dtype}", flush=True)

    for dt in ("float32", "float64"):
        jax.config.update("jax_enable_x64", dt == "float64")
        for k in (1, 2):
            p = jaxstab.testing.random_grasp_problems(k, 96, n_grips=k, dofs=(7,) * k, dtype=dt)
            runs = (
                ("jax", jaxstab.SolverOptions(backend="jax")),
                ("jaxpacked", jaxstab.SolverOptions(backend="jax", chunk_size=16, compact_after=4)),
                ("native", jaxstab.SolverOptions(backend="native")),
            )
            for name, o in runs:
                s = jaxstab.solve_margin(p, options=o)
                for f in ("margin", "status", "wrenches", "torques", "iterations"):
                    put(f"lp_{dt}_{k}_{name}_{f}", getattr(s, f))
                g = jax.grad(
                    lambda w, o=o: jaxstab.solve_margin(
                        dataclasses.replace(p, external_wrench=w), options=o
                    ).margin.sum()
                )(jnp.asarray(p.external_wrench))
                put(f"lp_{dt}_{k}_{name}_grad", g)
            put(f"smooth_{dt}_{k}", jaxstab.smooth_margin(p, 0.02))
            gs = jax.grad(
                lambda w: jaxstab.smooth_margin(
                    dataclasses.replace(p, external_wrench=w), 0.02
                ).sum()
            )(jnp.asarray(p.external_wrench))
            put(f"smooth_{dt}_{k}_grad", gs)

        rng = np.random.default_rng(7)
        one, packed = jaxstab.SolverOptions(chunk_size=512), jaxstab.SolverOptions(chunk_size=16)
        families = (
            (
                "grips",
                dict(c=8, grips=2),
                (("exact", "one", one), ("exact", "packed", packed), ("pyramid", "packed", packed)),
            ),
            (
                "torque_fmax",
                dict(c=6, grips=1, fmax=True, torque_rows=7),
                (("exact", "packed", packed),),
            ),
        )
        for fam, kw, runs in families:
            raw = random_problems(rng, 120, **kw)
            prob = jaxstab.ContactProblem(**{a: jnp.asarray(v, dt) for a, v in raw.items()})
            for cone, name, o in runs:
                s = jaxstab.solve_contact_margin(prob, cone=cone, options=o)
                for f in ("margin", "status", "forces", "wrenches", "iterations", "raw_margin"):
                    put(f"contact_{dt}_{fam}_{cone}_{name}_{f}", getattr(s, f))
                g = jax.grad(
                    lambda w, o=o, cone=cone: jaxstab.solve_contact_margin(
                        dataclasses.replace(prob, external_wrench=w), cone=cone, options=o
                    ).margin.sum()
                )(prob.external_wrench)
                put(f"contact_{dt}_{fam}_{cone}_{name}_grad", g)

    jax.config.update("jax_enable_x64", False)
    scene = jaxstab.scenes.dual_arm_board()
    cands = scene.sample_candidates(32, jax.random.PRNGKey(0))
    op = scene.default_operation()
    for be in ("jax", "native"):
        r = jaxstab.screen(
            scene, cands, op, progress=False, options=jaxstab.SolverOptions(backend=be)
        )
        put(f"screen_{be}_margin", r.margin)
        put(f"screen_{be}_status", r.status)
    params = jaxstab.GraspParams.from_candidates(scene, cands[:8])
    put("grasp_margin", jaxstab.grasp_margin(scene, params, op))
    g = jax.grad(lambda q: jaxstab.grasp_margin(scene, q, op, smooth=0.02).sum())(params)
    for i, leaf in enumerate(jax.tree_util.tree_leaves(g)):
        put(f"grasp_margin_grad_{i}", leaf)
    rf = jaxstab.refine(scene, cands[:4], op, steps=5, progress=False)
    put("refine_margin", rf.margin)
    return out


def _compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    keys = sorted(set(a.files) | set(b.files))
    bad = 0
    for k in keys:
        if k not in a.files or k not in b.files:
            print(f"MISSING {k} ({'only in ' + (a_path if k in a.files else b_path)})")
            bad += 1
            continue
        x, y = a[k], b[k]
        same = (
            x.shape == y.shape
            and x.dtype == y.dtype
            and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
        )
        if not same:
            diff = (
                np.nanmax(np.abs(x.astype(float) - y.astype(float)))
                if x.shape == y.shape
                else "shape"
            )
            print(f"DIFFER  {k}: max |a - b| = {diff}")
            bad += 1
    print(f"{len(keys) - bad} of {len(keys)} arrays bit-identical")
    return 1 if bad else 0


def main(argv) -> int:
    if len(argv) == 3 and argv[1] == "save":
        out = _record()
        np.savez(argv[2], **out)
        print(f"{len(out)} arrays -> {argv[2]}")
        return 0
    if len(argv) == 4 and argv[1] == "compare":
        return _compare(argv[2], argv[3])
    print(__doc__)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
