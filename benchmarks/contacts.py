"""Contact-margin benchmark: 10,000 problems with 8 environmental contacts and 2 robot grips.

jaxstab ``exact`` (SOCP interior point) and ``pyramid`` (LP, 8 sides) on the whole batch, with
the default backend (the native C++ kernel on a CPU: ``csrc/contact_socp.h``, float64 inside)
and with the JAX kernel (``exact_jax``, ``pyramid_jax``),
against loop peers on the first ``--ref`` problems, written as a user of each solver would
write them (``ClarabelLoop``, ``ClarabelFreshLoop``, ``HighsLoop`` below): Clarabel on the
exact cones (one solver per process ``update``d per problem, ``clarabel``; a new solver per
problem, ``clarabel_fresh``) and HiGHS on the pyramid LP (``highs``), each with the solver's
default tolerances. Their models (the program of ``jaxstab.solvers.reference.clarabel``) are
built for the whole part at once, vectorized (``build_batch``), into prebuilt CSC arrays:
timed apart as ``build``; ``solve`` hands those arrays to the solver. Each loop runs over a
pool of ``os.cpu_count()`` processes (each process holds a contiguous part of the problems;
the same cores as jaxstab's host threads) and on one core (``*_1core``). A loop's cost per
problem does not depend on the batch, so times are compared per problem; the ratios quoted
(the last lines of the output) are solve only, against the faster Clarabel loop.

Timing follows ``benchmarks/_timing.py``: every entry's first call alone (compile for jaxstab),
then ``--rounds`` interleaved rounds; per entry median, min, max and IQR; ratios of medians
(peer / jaxstab, per problem) with the spread of the per-round ratios. Verdict and margin
agreement of jaxstab with the references on their subset.

    python benchmarks/contacts.py [--n 10000] [--ref 1000] [--rounds 7] [--baseline] [--json PATH]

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
from jaxstab.solvers.reference.clarabel import margin_phi, build_batch  # noqa: E402
from jaxstab.solvers.socp import solve as _solve  # noqa: E402

SIDES = 8
SOC_DIM = 3  # each exact cone as (mu (n.f - s W), t1.f, t2.f) in Q^3: Clarabel's faster form


def _backend_of(opts):
    from jaxstab.solvers.options import backend_of

    return backend_of(opts)


class _PeerLoop:
    """A loop peer over one part of the problems (a dict of float64 arrays), written as a user
    of the peer would write it: the whole part's models built at once, vectorized
    (:func:`jaxstab.solvers.reference.clarabel.build_batch`, the same program as the
    references': timed as ``build``), into one CSC pattern shared by all problems (the union of
    the part's nonzeros, found once at start); the timed ``solve`` only hands prebuilt arrays
    to the solver. Tolerances: the solvers' defaults (Clarabel's gap and feasibility
    tolerances 1e-8, the tolerance jaxstab's contact kernel answers to; HiGHS's 1e-7)."""

    cone = "exact"

    def __init__(self, part):
        self.part = dict(part)
        if "reference_point" not in self.part:
            self.part["reference_point"] = np.zeros((len(part["friction"]), 3))
        A = build_batch(self.part, self.cone, SIDES, SOC_DIM)["A"]
        mask = np.any(A != 0, axis=0)  # (rows, nv): the part's union pattern
        self.maskT = mask.T
        self.indptr = np.concatenate([[0], np.cumsum(mask.sum(axis=0))]).astype(np.int64)
        self.indices = np.nonzero(self.maskT)[1].astype(np.int64)
        self.shape = mask.shape
        self.build()
        self.setup()

    def build(self):
        d = build_batch(self.part, self.cone, SIDES, SOC_DIM)
        self.dims = d
        # CSC values, column by column (the transpose's rows), contiguous per problem
        self.values = np.ascontiguousarray(np.swapaxes(d["A"], 1, 2)[:, self.maskT])
        self.b = d["b"]

    def setup(self):
        pass


class ClarabelLoop(_PeerLoop):
    """Clarabel on the exact cones: one ``DefaultSolver`` per process (presolve off, so that
    ``update`` may replace the matrix values), whose ``A`` and ``b`` are ``update``d for
    every problem."""

    fresh = False

    def setup(self):
        import clarabel
        from scipy import sparse

        d = self.dims
        self.cones = [clarabel.ZeroConeT(d["n_eq"]), clarabel.NonnegativeConeT(d["n_in"])]
        self.cones += [clarabel.SecondOrderConeT(d["soc_dim"]) for _ in range(d["n_soc"])]
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.presolve_enable = False
        nv = d["nv"]
        self.P = sparse.csc_matrix((nv, nv))
        self.q = np.zeros(nv)
        self.q[-1] = -1.0
        self.solver = clarabel.DefaultSolver(
            self.P, self.q, self._matrix(0), self.b[0], self.cones, self.settings
        )

    def _matrix(self, i):
        from scipy import sparse

        return sparse.csc_matrix((self.values[i], self.indices, self.indptr), shape=self.shape)

    def solve(self):
        import clarabel

        out = np.full(len(self.values), np.nan)
        for i in range(len(out)):
            if self.fresh:
                s = clarabel.DefaultSolver(
                    self.P, self.q, self._matrix(i), self.b[i], self.cones, self.settings
                )
            else:
                s = self.solver
                s.update(A=self.values[i], b=self.b[i])
            sol = s.solve()
            st = str(sol.status)
            if st in ("Solved", "AlmostSolved"):
                out[i] = margin_phi(sol.x[-1])
            elif "Infeasible" in st:
                out[i] = -1.0
        return out


class ClarabelFreshLoop(ClarabelLoop):
    """Clarabel on the exact cones, a new ``DefaultSolver`` (default settings) per problem
    from the prebuilt CSC arrays."""

    fresh = True

    def setup(self):
        super().setup()
        import clarabel

        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False


class HighsLoop(_PeerLoop):
    """HiGHS on the pyramid LP: one reused ``Highs`` per process (presolve off, primal simplex:
    about twice as fast as the default dual simplex here; one thread, default tolerances),
    ``passModel`` of the prebuilt column-wise arrays for every problem."""

    cone = "pyramid"

    def setup(self):
        import highspy

        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")
        h.setOptionValue("solver", "simplex")
        h.setOptionValue("simplex_strategy", 4)
        h.setOptionValue("threads", 1)
        self.h = h
        d = self.dims
        ne, ni, nv = d["n_eq"], d["n_in"], d["nv"]
        inf = highspy.kHighsInf
        self.consts = (
            nv,
            ne + ni,
            len(self.indices),
            highspy.MatrixFormat.kColwise.value,
            highspy.ObjSense.kMaximize.value,
            0.0,
            np.eye(nv)[-1],
            np.full(nv, -inf),
            np.full(nv, inf),
        )
        self.idx32 = (self.indptr.astype(np.int32), self.indices.astype(np.int32))
        self.integrality = np.zeros(nv, np.int32)
        self.k_opt = highspy.HighsModelStatus.kOptimal
        self.k_inf = (
            highspy.HighsModelStatus.kInfeasible,
            highspy.HighsModelStatus.kUnboundedOrInfeasible,
        )

    def build(self):
        super().build()
        ne = self.dims["n_eq"]  # row bounds: the balance rows equalities, the rest one-sided
        self.lo = np.concatenate([self.b[:, :ne], np.full_like(self.b[:, ne:], -np.inf)], 1)

    def solve(self):
        h = self.h
        start, index = self.idx32
        out = np.full(len(self.values), np.nan)
        for i in range(len(out)):
            h.passModel(
                *self.consts, self.lo[i], self.b[i], start, index, self.values[i], self.integrality
            )
            h.run()
            st = h.getModelStatus()
            if st == self.k_opt:
                out[i] = margin_phi(h.getSolution().col_value[-1])
            elif st in self.k_inf:
                out[i] = -1.0
        return out


PEERS = (
    ("clarabel", ClarabelLoop, "exact"),
    ("clarabel_fresh", ClarabelFreshLoop, "exact"),
    ("highs", HighsLoop, "pyramid"),
)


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
        for peer, cls, cone in PEERS:
            bench.add_loop_peer(
                peer,
                cls,
                sub,
                n=nref,
                processes=args.processes,
                cone=cone,
                reference=cone,
                one_core_reference=cone + "_one_thread" if args.baseline else cone,
                note=f"benchmarks/contacts.py {cls.__name__}: build_batch apart, then solve",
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
    for peer, _, cone in PEERS:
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
    pairs = [(peer + sfx, cone) for peer, _, cone in PEERS for sfx in ("", "_1core")]
    pairs += [(peer, cone + "_jax") for peer, _, cone in PEERS]
    if args.baseline:
        pairs += [(peer + "_1core", cone + "_one_thread") for peer, _, cone in PEERS]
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
    # The figures README and RESULTS quote: solve-only ratios (each peer's vectorized model
    # building reported apart), against the faster of the two Clarabel loops.
    fastest = min(
        ("clarabel", "clarabel_fresh"), key=lambda p: np.median(bench.entry(p).phases["solve"])
    )
    print("\nquoted (solve only; peers' build apart, us per problem):")
    for peer, ref in ((fastest, "exact"), (fastest + "_1core", "exact"), ("highs", "pyramid")):
        e = bench.entry(peer)
        ph = {k: 1e6 * float(np.median(v)) / e.n for k, v in e.phases.items()}
        k = f"{peer}_vs_jaxstab_{ref}"
        print(
            f"  {peer} ({e.cores}) vs jaxstab {ref}: solve {ph['solve']:.1f} us, build "
            f"{ph['build']:.1f} us apart -> {sp[k]['solve_only_ratio_of_medians']:.3g}x"
        )
    out["quoted_clarabel_peer"] = fastest
    out["goal_200x_met_by_solve_only_median_vs_pooled_clarabel"] = bool(
        sp[f"{fastest}_vs_jaxstab_exact"]["solve_only_ratio_of_medians"] >= 200
    )
    bench.write(args.json, extra=out)


if __name__ == "__main__":
    main()
