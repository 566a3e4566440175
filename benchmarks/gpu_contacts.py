"""Contact solver (JAX kernel) on an accelerator: statuses and throughput of both cones.

The benchmark family of ``benchmarks/contacts.py`` (8 environmental contacts, 2 grips,
``jaxstab.testing.random_contact_problems``, seed 0) at ``--n`` problems, float32 and float64,
exact cone and pyramid, default options (on a GPU: the JAX kernel, large chunks). Per entry:
the first call (trace + compile + run) apart, then ``--rounds`` interleaved rounds
(``benchmarks/_timing.py``), and the status counts. Meant for the GPU machine, where no
reference solver runs; verdicts against Clarabel are checked on the CPU
(``benchmarks/contacts.py``, ``tests/test_contact.py``).

    python benchmarks/gpu_contacts.py --n 100000 --rounds 5 --json results/gpu_contacts.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    _timing.add_common_args(ap, _timing.results_path("gpu_contacts.json"))
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import jaxstab
    from jaxstab.testing import random_contact_problems

    raw = random_contact_problems(np.random.default_rng(0), args.n, c=8, grips=2)
    bench = _timing.Bench(
        f"contact margin, JAX kernel, {args.n} problems (8 contacts, 2 grips)",
        unit="problem",
        rounds=args.rounds,
    )
    for dtype, x64 in ((np.float32, False), (np.float64, True)):
        for cone in ("exact", "pyramid"):

            def run(dtype=dtype, cone=cone):
                prob = jaxstab.ContactProblem(**{k: jnp.asarray(v, dtype) for k, v in raw.items()})
                return jaxstab.solve_contact_margin(prob, cone=cone)

            bench.add(
                f"{cone}_{np.dtype(dtype).name}",
                run,
                n=args.n,
                kind="jaxstab",
                cores=str(jax.devices()[0].platform),
                x64=x64,
            )
    try:
        bench.run()
    finally:
        bench.close()
    statuses = {}
    for e in bench.entries:
        st = np.asarray(e.output.status)
        statuses[e.name] = {
            jaxstab.Status(int(c)).name: int(k) for c, k in zip(*np.unique(st, return_counts=True))
        }
        e.info["statuses"] = statuses[e.name]
    bench.report()
    print(json.dumps(statuses, indent=1))
    bench.write(args.json, extra=dict(devices=[str(d) for d in jax.devices()]))


if __name__ == "__main__":
    main()
