"""Size and compile time of the JAX contact kernel's program (issue 25).

    python tools/contact_hlo_size.py [--n 10000] [--family 8c2g] [--dtype float32] [--cone exact]

Lowers the jitted solve of ``jaxstab.solvers.socp.solve`` (what ``solve_contact_margin(...,
backend="jax")`` calls, one thread's part: the whole batch here) for the family's batch,
compiles it and prints, as one JSON line, the lines of the optimized HLO text
(``compile().as_text()``), of the lowered StableHLO text, the lowering and compile seconds,
and the compile's CPU seconds (all threads of the process).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--family", default="8c2g")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--cone", default="exact")
    args = ap.parse_args()
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jaxstab
    from jaxstab.problems.contact import flat_arrays
    from jaxstab.solvers.socp import solve as S
    from contact_statuses import family

    d = family(args.family, 0, args.n)
    p = jaxstab.ContactProblem(**{k: np.asarray(v, args.dtype) for k, v in d.items()})
    opts = jaxstab.SolverOptions(backend="jax")
    arrays = flat_arrays(p)[-1]
    sides = 8 if args.cone == "pyramid" else 0
    static = S.jax_static(args.cone, sides, opts, np.dtype(args.dtype))
    t0 = time.perf_counter()
    lowered = S.solve_flat_jit.lower(*static, arrays)
    t1 = time.perf_counter()
    cpu1 = time.process_time()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    cpu2 = time.process_time()
    print(
        json.dumps(
            dict(
                family=args.family,
                dtype=args.dtype,
                cone=args.cone,
                n=args.n,
                file=jaxstab.__file__,
                optimized_hlo_lines=len(compiled.as_text().splitlines()),
                stablehlo_lines=len(lowered.as_text().splitlines()),
                lower_s=round(t1 - t0, 2),
                compile_s=round(t2 - t1, 2),
                compile_cpu_s=round(cpu2 - cpu1, 2),
                load_1min=os.getloadavg()[0],
            )
        )
    )


if __name__ == "__main__":
    main()
