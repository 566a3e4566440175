"""``jaxstab screen`` as a stream: sampling, IK, screening and the result files chunk by chunk.

The candidates come from :func:`jaxstab.screening_stream.candidate_chunks` (the draws of
``scene.sample_candidates(n, key)``, block by block), every chunk is screened as it comes
(:func:`jaxstab.cli.pipeline.screen_chunked`, certified verdicts settled per chunk) and its
rows are appended to the ``.npz`` columns (:class:`~jaxstab.cli.stream_files.ArrayStream`) and
the CSV, so memory stays bounded whatever ``--n``; the summary's counts are running totals and
its margin quantiles are read back from the margin column at the end.
"""

from __future__ import annotations

import collections
import csv
import resource
import time

import numpy as np

from jaxstab.cli.pipeline import status_name, screen_chunked
from jaxstab.cli.progress import Progress, UsageError
from jaxstab.cli.stream_files import ArrayStream, streamed_quantiles
from jaxstab.defaults import STREAM_CHUNK

QUANTILES = dict(min=0.0, p10=0.1, p50=0.5, p90=0.9, max=1.0)


def chunk_for(n: int) -> int:
    """Candidates per screened chunk of a stream of ``n`` draws: ``STREAM_CHUNK``, or for a
    smaller ``n`` the power of two (at least 64) that holds it (every chunk is padded to this
    size: one compilation)."""
    c = 64
    while c < min(n, STREAM_CHUNK):
        c *= 2
    return c


def _padded(cands, size: int):
    m = cands.n
    if m == size:
        return cands
    return cands[np.concatenate([np.arange(m), np.full(size - m, m - 1)])]


class _Rows:
    """The CSV, written row by row (header with the first chunk)."""

    def __init__(self, path):
        self.f = open(path, "w", newline="") if path else None
        self.w = csv.writer(self.f) if self.f else None
        self.head = False

    def add(self, start, cands, res, params):
        if self.w is None:
            return
        from jaxstab.cli.files import candidate_columns

        grip_head, grip_cells = candidate_columns(cands, params)
        P = res.per_primitive.shape[1]
        if not self.head:
            head = ["index", "stable", "margin", "status", "worst_primitive", "apex_margin"]
            self.w.writerow(head + [f"prim_{j}" for j in range(P)] + grip_head)
            self.head = True
        for c in range(cands.n):
            row = [start + c, int(res.stable[c]), f"{res.margin[c]:.6g}",
                   status_name(res.status[c]), int(res.worst_primitive[c]),
                   f"{res.apex_margin[c]:.6g}"]  # fmt: skip
            row += [f"{x:.6g}" for x in res.per_primitive[c]]
            self.w.writerow(row + grip_cells[c])

    def close(self):
        if self.f:
            self.f.close()


def _append(out: ArrayStream, cands, res, params, with_collision: bool):
    for i, q in enumerate(cands.q):
        out.append(f"q_{i}", np.asarray(q))
    out.append("grip_pos", np.asarray(cands.grip_pos))
    out.append("grip_rot", np.asarray(cands.grip_rot))
    out.append("grip_params", np.asarray(params))
    for f in ("margin", "stable", "per_primitive", "worst_primitive", "apex_margin", "status"):
        out.append(f, np.asarray(getattr(res, f)))
    if with_collision:
        out.append("collision", np.asarray(cands.collision, bool))


def stream_screen(scene, op, n: int, seed: int, *, certify: bool, prog: Progress, npz: str,
                  csv_path, model=None) -> dict:  # fmt: skip
    """Streams the screen of ``n`` draws into ``npz`` (and ``csv_path``); returns the totals
    ``cmd_screen`` summarizes: counts, stable, status counts, collisions, margin quantiles,
    timings and the array shapes. UsageError when no candidate survives."""
    import jax

    from jaxstab.cli.plots import grip_face_coordinates
    from jaxstab.screening_stream import candidate_chunks, head_of

    size = chunk_for(n)
    out, rows = ArrayStream(npz), _Rows(csv_path)
    status: collections.Counter = collections.Counter()
    times: list = []
    acc = dict(stable=0, colliding=0, stable_and_colliding=0, settled=0, n_lps=0)
    t_sample, counts, coll_seen = 0.0, None, None
    try:
        with prog.stage("sampling + IK + screening", total=n, unit="candidates") as st:
            for part in candidate_chunks(scene, n, jax.random.PRNGKey(seed), chunk_size=size):
                t_sample += part.seconds_sampling
                counts, cands, m = part.counts, part.candidates, part.candidates.n
                t0 = time.perf_counter()
                res, tim = screen_chunked(scene, _padded(cands, size), op, certify=certify,
                                          prog=Progress(False), chunk=size, model=model,
                                          rerun=False)  # fmt: skip
                times.append(time.perf_counter() - t0)
                res = head_of(res, m)
                acc["settled"] += tim["settled"]
                acc["n_lps"] += res.n_lps
                params = grip_face_coordinates(scene, cands.grip_pos, cands.grip_rot)
                coll_seen = cands.collision is not None
                _append(out, cands, res, params, coll_seen)
                rows.add(part.start, cands, res, params)
                acc["stable"] += int(np.sum(res.stable))
                codes, cnt = np.unique(np.asarray(res.status), return_counts=True)
                status.update(dict(zip(codes.tolist(), cnt.tolist())))
                if coll_seen:
                    c = np.asarray(cands.collision, bool)
                    acc["colliding"] += int(c.sum())
                    acc["stable_and_colliding"] += int(np.sum(c & res.stable))
                # the draws behind the candidates screened so far (blocks are drawn whole)
                st.update(int(round(counts.drawn * (part.start + m) / max(counts.kept, 1))))
        if counts is None:
            raise UsageError("no candidate survived IK: nothing to screen")
        out.constant("forces", np.asarray(op.forces()))
        quantiles = streamed_quantiles(out.column("margin"), QUANTILES)
        shapes = out.shapes
        out.close()
    except BaseException:
        out.discard()
        raise
    finally:
        rows.close()
    steady = float(np.median(times[1:])) if len(times) > 1 else times[0]
    return dict(
        counts=counts,
        stable=acc["stable"],
        status_counts={status_name(c): k for c, k in sorted(status.items())},
        collisions=coll_seen,
        colliding=acc["colliding"],
        stable_and_colliding=acc["stable_and_colliding"],
        settled=acc["settled"],
        n_lps=acc["n_lps"],
        margin_quantiles=quantiles,
        arrays={k: list(v) for k, v in shapes.items()},
        timings=dict(
            sampling_ik=t_sample,
            screen_first_chunk=times[0],
            screen_compile=max(0.0, times[0] - steady),
            screen_steady_per_candidate=steady / size,
            screen_total=float(np.sum(times)),
        ),
        stream=dict(chunk=size, chunks=len(times), peak_rss_mb=peak_rss_mb()),
    )


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB; Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
