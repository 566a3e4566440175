"""The grasp LP's interior point on a GPU: XLA's loop against the fused Pallas kernel
(:mod:`jaxstab.solvers.lp.fused`), same setup and final certificate, float32 dual-arm problems.

    python benchmarks/gpu_fused.py --sizes 1e5,1e6,1e7 --rounds 5 --json OUT

Per size: the first call (compile) and the median [min-max] of ``--rounds`` interleaved rounds
of each entry (XLA loop; fused kernel per ``--configs`` block:warps:reload), with the
agreement of the fused kernel's final margins, certificates and iterations with XLA's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import jaxstab  # noqa: E402
from jaxstab.solvers.lp import fused, ipm  # noqa: E402
from jaxstab.solvers.lp import solve as lp_solve  # noqa: E402
from jaxstab.solvers.options import SolverOptions  # noqa: E402


def setup_of(flat):
    arrays = lp_solve.sanitize(*flat)
    return lp_solve.chunk_setup(lp_solve.to_batch_last(arrays))[1]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1e5,1e6,1e7")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--configs", default="64:4:1,128:4:1,64:4:0,32:2:1")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    mode = "interpret" if jax.default_backend() == "cpu" else "pallas"
    opts = SolverOptions(backend="jax")
    tol = 1e-5
    base = jaxstab.testing.random_grasp_problems(0, 100_000, dtype=np.float32)
    _, m, n, dtype, arrays = lp_solve.prepare_jax(base)
    base_flat = tuple(np.asarray(a) for a in arrays)

    def ref(flat):
        st, conv = ipm.interior_point(setup_of(flat), opts, tol)
        return st.s, conv, st.iters

    def make_fused(cfg):
        def f(flat):
            st, conv = fused.fused_ipm(setup_of(flat), opts, tol, config=cfg, mode=mode)
            return st.s, conv, st.iters

        return f

    entries = {"xla": jax.jit(ref)}
    for c in args.configs.split(","):
        b, w, r = (int(x) for x in c.split(":"))
        entries[f"fused_b{b}_w{w}_r{r}"] = jax.jit(make_fused(fused.FusedConfig(b, w, bool(r))))
    report = {"device": str(jax.devices()[0]), "jax": jax.__version__, "sizes": {}}
    for size in (int(float(s)) for s in args.sizes.split(",")):
        reps = -(-size // 100_000)
        flat = tuple(
            jax.device_put(np.concatenate([a] * reps)[:size] if reps > 1 else a[:size])
            for a in base_flat
        )
        res, outs = {}, {}
        for name, fn in list(entries.items()):
            t = time.perf_counter()
            try:
                outs[name] = jax.block_until_ready(fn(flat))
            except Exception as e:  # a config that does not lower: say so, go on
                res[name] = {"error": f"{type(e).__name__}: {str(e)[:2000]}"}
                print(name, "failed:", res[name]["error"][:600], flush=True)
                continue
            res[name] = {"first_s": time.perf_counter() - t, "times": []}
            print(size, name, f"first call {res[name]['first_s']:.1f} s", flush=True)
        live = [k for k in entries if "times" in res.get(k, {})]
        for r in range(args.rounds):
            for name in live[r % len(live) :] + live[: r % len(live)]:
                t = time.perf_counter()
                jax.block_until_ready(entries[name](flat))
                res[name]["times"].append(time.perf_counter() - t)
        ref_out = outs.get("xla")
        for name in live:
            ts = res[name]["times"]
            res[name].update(median_s=float(np.median(ts)), min_s=min(ts), max_s=max(ts),
                             lps_per_s=size / float(np.median(ts)))  # fmt: skip
            if ref_out is not None and name != "xla":
                s0, c0, i0 = (np.asarray(x) for x in ref_out)
                s1, c1, i1 = (np.asarray(x) for x in outs[name])
                res[name]["agreement"] = {
                    "max_abs_margin_diff": float(np.max(np.abs(s0 - s1))),
                    "margin_diff_over_1e-4": int(np.sum(np.abs(s0 - s1) > 1e-4)),
                    "certified_xla": float(np.mean(c0)),
                    "certified_fused": float(np.mean(c1)),
                    "cert_disagree": int(np.sum(c0 != c1)),
                    "mean_iters_xla": float(np.mean(i0)),
                    "mean_iters_fused": float(np.mean(i1)),
                }
            print(size, name, {k: v for k, v in res[name].items() if k != "times"}, flush=True)
        report["sizes"][str(size)] = res
        if args.json:
            with open(args.json, "w") as f:
                json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
