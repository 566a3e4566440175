"""Contact-margin benchmark: 10,000 problems with 8 environmental contacts and 2 robot grips.

jaxstab ``exact`` (SOCP interior point) and ``pyramid`` (LP, 8 sides) on the whole batch, with
the default backend (the native C++ kernel on a CPU: ``csrc/contact_socp.h``, float64 inside)
and with the JAX kernel (``exact_jax``, ``pyramid_jax``),
against the float64 references of ``jaxstab.solvers.reference.clarabel`` in single-threaded Python loops on
the first ``--ref`` problems: Clarabel (exact cone) and HiGHS (pyramid LP). Each loop runs over
a pool of ``os.cpu_count()`` processes (``clarabel``, ``highs``: each process holds a contiguous
part of the problems; the same cores as jaxstab's host threads) and on one core
(``clarabel_1core``, ``highs_1core``); their model building (``jaxstab.solvers.reference.clarabel.build``: the dense
rows of each problem, pure Python) is timed apart from solving (``solve_clarabel`` /
``solve_highs``: the sparse matrix and the solver call). A loop's cost per problem does not
depend on the batch, so times are compared per problem.

Timing follows ``benchmarks/_timing.py``: every entry's first call alone (compile for jaxstab),
then ``--rounds`` interleaved rounds; per entry median, min, max and IQR; ratios of medians
(peer / jaxstab, per problem) with the spread of the per-round ratios. Verdict and margin
agreement of jaxstab with the references on their subset.

    python benchmarks/contacts.py [--n 10000] [--ref 500] [--rounds 5] [--baseline] [--json PATH]

``--baseline`` also times, in the same rounds, both cones with the compaction of slow problems
turned off (``compact_after = max_iterations``: every chunk iterates until its slowest problem
is done), on one core (``threads=1``), in chunks of 512 on one core, and with compaction inside
each chunk instead of the packing of all chunks' running problems into full chunks
(``_per_chunk_compaction``, threaded and on one core). ``--chunk`` overrides the library's
default chunk size (48 on a CPU). Writes ``benchmarks/results/contacts_margin.json`` unless
``--json`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _timing  # noqa: E402
from jaxstab.solvers.reference.clarabel import build, solve_clarabel, solve_highs, _phi  # noqa: E402
from jaxstab.solvers.socp import solve as _solve  # noqa: E402

SIDES = 8


def _backend_of(opts):
    from jaxstab.solvers.options import backend_of

    return backend_of(opts)


class ReferenceLoop:
    """One reference loop over a part of the problems (a dict of float64 arrays)."""

    cone = None
    solve_one = None

    def __init__(self, part):
        self.part = part
        self.B = len(part["friction"])
        # make this process's solver objects (HiGHS: the module's one reused Highs) once
        type(self).solve_one(build(self.problem(0), self.cone, SIDES))

    def problem(self, b):
        return {k: v[b] for k, v in self.part.items()}

    def build(self):
        self.models = [build(self.problem(b), self.cone, SIDES) for b in range(self.B)]

    def solve(self):
        return np.array([_phi(type(self).solve_one(d)[0]) for d in self.models])


class ClarabelLoop(ReferenceLoop):
    cone = "exact"
    solve_one = staticmethod(solve_clarabel)


class HighsLoop(ReferenceLoop):
    cone = "pyramid"
    solve_one = staticmethod(solve_highs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--ref", type=int, default=500, help="problems solved by each reference loop")
    ap.add_argument(
        "--chunk", type=int, default=None, help="chunk size (default: the library's, 48 on a CPU)"
    )
    ap.add_argument(
        "--processes",
        type=int,
        default=None,
        help="processes of the reference loops' pools (default os.cpu_count())",
    )
    ap.add_argument(
        "--baseline",
        action="store_true",
        help="also time both cones without compaction (compact_after = "
        "max_iterations), on one thread, in chunks of 512 on one thread, and "
        "with per-chunk compaction (threaded and one thread)",
    )
    _timing.add_common_args(ap, _timing.results_path("contacts_margin.json"))
    args = ap.parse_args()

    import jaxstab
    from jaxstab.solvers import batching as _batching
    from jaxstab.solvers.options import chunk_size_of
    from jaxstab.testing import random_contact_problems as random_problems

    rng = np.random.default_rng(0)
    kw = random_problems(rng, args.n, c=8, grips=2)
    prob = jaxstab.ContactProblem(**{k: np.asarray(v, np.float32) for k, v in kw.items()})
    opts = jaxstab.SolverOptions(chunk_size=args.chunk)
    jax_opts = jaxstab.SolverOptions(backend="jax", chunk_size=args.chunk)
    out = dict(
        benchmark="contact margin, 8 environmental contacts + 2 robot grips",
        n=args.n,
        contacts=8,
        grips=2,
        ref_subset=args.ref,
        pyramid_sides=SIDES,
        chunk_size=(
            args.chunk
            if args.chunk is not None
            else chunk_size_of(
                jaxstab.SolverOptions(), cpu=_solve.CPU_CHUNK, accelerator=_solve.ACCELERATOR_CHUNK
            )
        ),
        threads=_batching.host_threads(None),
        compact_after=opts.compact_after,
    )

    variants = [(cone, cone, opts) for cone in ("exact", "pyramid")]
    variants += [(cone + "_jax", cone, jax_opts) for cone in ("exact", "pyramid")]
    if args.baseline:
        off = jaxstab.SolverOptions(
            backend="jax", chunk_size=args.chunk, compact_after=opts.max_iterations
        )
        one = jaxstab.SolverOptions(backend="jax", chunk_size=args.chunk, threads=1)
        before = jaxstab.SolverOptions(backend="jax", chunk_size=512, threads=1)
        for cone in ("exact", "pyramid"):
            variants += [
                (cone + "_native_one_thread", cone, jaxstab.SolverOptions(threads=1)),
                (cone + "_no_compaction", cone, off),
                (cone + "_one_thread", cone, one),
                (cone + "_chunk512_one_thread", cone, before),
                (cone + "_per_chunk_compaction", cone, jax_opts),
                (cone + "_per_chunk_compaction_one_thread", cone, one),
            ]
    gather_max = _solve.GATHER_MAX_CHUNK

    def jaxstab_fn(name, cone, o):
        # the *_per_chunk_compaction rows: each chunk gathers only its own slow problems,
        # instead of packing those of all chunks into full chunks
        gather = 0 if "per_chunk_compaction" in name else gather_max

        def fn():
            _solve.GATHER_MAX_CHUNK = gather
            try:
                return jaxstab.solve_contact_margin(prob, cone=cone, options=o)
            finally:
                _solve.GATHER_MAX_CHUNK = gather_max

        return fn

    bench = _timing.Bench(
        "contact margin (8 contacts, 2 grips)",
        unit="problem",
        rounds=args.rounds,
        extra_dists=("clarabel", "scipy"),
    )
    nref = min(args.ref, args.n)
    sub = {k: np.asarray(v, np.float64)[:nref] for k, v in kw.items()}
    try:
        for name, cone, o in variants:
            th = _batching.host_threads(o.threads)
            bench.add(
                name,
                jaxstab_fn(name, cone, o),
                n=args.n,
                kind="jaxstab",
                cone=cone,
                cores=f"{th} thread{'s' if th > 1 else ''}",
                options=repr(o),
            )
        for peer, cls, cone in (
            ("clarabel", ClarabelLoop, "exact"),
            ("highs", HighsLoop, "pyramid"),
        ):
            bench.add_loop_peer(
                peer,
                cls,
                sub,
                n=nref,
                processes=args.processes,
                cone=cone,
                reference=cone,
                one_core_reference=cone + "_one_thread" if args.baseline else cone,
                note=f"jaxstab.solvers.reference.clarabel: build + solve_{peer}",
            )
        bench.run()
    finally:
        bench.close()

    for name, _, _ in variants:
        sol = bench.output(name)
        e = bench.entry(name)
        e.info.update(
            status_counts=np.bincount(np.asarray(sol.status), minlength=7).tolist(),
            mean_iterations=float(np.mean(np.asarray(sol.iterations))),
            stable_fraction=float(np.mean(np.asarray(sol.stable))),
        )
    refs = {}
    for peer, cone in (("clarabel", "exact"), ("highs", "pyramid")):
        margins = bench.output(peer)
        mine = np.asarray(bench.output(cone).margin, np.float64)[:nref]
        err = np.abs(mine - margins)
        refs[peer] = dict(
            cone=cone,
            problems=nref,
            verdict_agreement=float(np.mean((mine >= 0) == (margins >= 0))),
            verdict_mismatches=int(np.sum((mine >= 0) != (margins >= 0))),
            max_abs_margin_error=float(np.max(err)),
            p99_abs_margin_error=float(np.percentile(err, 99)),
            one_core_answers_equal=bool(
                np.array_equal(margins, bench.output(peer + "_1core"), equal_nan=True)
            ),
        )
        print(
            f"jaxstab {cone} vs {peer} ({nref} problems): verdicts agree "
            f"{refs[peer]['verdict_agreement']:.4f}, max |dmargin| "
            f"{refs[peer]['max_abs_margin_error']:.2e}"
        )
    out["agreement_with_references"] = refs
    bench.report(
        reference="exact", one_core_reference="exact_one_thread" if args.baseline else None
    )
    sp = {}
    pairs = [
        ("clarabel", "exact"),
        ("highs", "pyramid"),
        ("clarabel_1core", "exact"),
        ("highs_1core", "pyramid"),
        ("clarabel", "exact_jax"),
        ("highs", "pyramid_jax"),
    ]
    if args.baseline:
        pairs += [("clarabel_1core", "exact_one_thread"), ("highs_1core", "pyramid_one_thread")]
    for peer, ref in pairs:
        r = bench.ratio(bench.entry(peer), bench.entry(ref))
        rs = bench.ratio(bench.entry(peer), bench.entry(ref), "solve")
        sp[f"{peer}_vs_jaxstab_{ref}"] = dict(
            ratio_of_medians=r["ratio_of_medians"],
            per_round=r["per_round"],
            per_round_stats=r["per_round_stats"],
            solve_only_ratio_of_medians=rs["ratio_of_medians"],
        )
    out["speedup"] = sp
    out["backend_of_exact"] = _backend_of(opts)
    out["goal_200x_met_by_median_vs_pooled_clarabel"] = bool(
        sp["clarabel_vs_jaxstab_exact"]["ratio_of_medians"] >= 200
    )
    bench.write(args.json, extra=out)


if __name__ == "__main__":
    main()
