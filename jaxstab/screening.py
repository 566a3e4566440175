"""Batch screening of candidate grasps under a forceful operation: :func:`~jaxstab.screen`.

For each candidate the screen evaluates the margin LP (:func:`jaxstab.solve_margin`) for every force the
operation's model asks to check, and for the conic model also at its apex (zero operation
force, the weight alone), because the admissible set is ``conv(0, primitives)`` and the margin
is concave in the force: its minimum over the set is at one of these vertices. The candidate's
margin is the minimum of these values and it is stable when that minimum is ``>= 0``.

Work is done in chunks of candidates (kinematics, LP building, solving each timed), so memory
stays bounded and progress can be shown. With ``early_stop=True`` a candidate is not solved
for further forces once one has failed: blocks of several chunks are solved in full batches
of (candidate, force) pairs, each candidate taking next the forces that failed most often so
far, so the likeliest failure is tried first (:func:`_early_stop_block`).

``robust="exact"`` goes beyond the primitives: it brackets the worst margin over the whole
admissible set by branch and bound over sub-cones (:mod:`jaxstab.screening_certified`);
``robust="sampled"`` searches the cap for a bad force (:mod:`jaxstab.screening_exact`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.problems.operations import ConicOperation, check_operation
from jaxstab.problems.grasp import problems_from_arrays
from jaxstab.problems.sanity import warn_operation
from jaxstab.problems.scene import Scene
from jaxstab.problems.scene_parts import Candidates
from jaxstab.solvers import batching as _batching
from jaxstab.solvers.certify import certify_indices, highs_answers
from jaxstab.solvers.lp import native as _native
from jaxstab.solvers.lp.family import solve_margin_family
from jaxstab.solvers.lp.solve import solve_margin
from jaxstab.solvers.memory import accelerator_memory, default_chunk_size
from jaxstab.solvers.options import SolverOptions, backend_of, chunk_size_of
from jaxstab.solvers.pinned import has_pinned
from jaxstab.solvers.status import Status
from jaxstab.screening_certified import (
    certified_screen,
    check_exact_arguments,
    exact_without_cone,
)
from jaxstab.screening_parts import (
    EarlyStopRows,
    FailureRates,
    assemble_result,
    check_chunk_size,
    check_collisions_flag,
    chunk_line,
    collision_flags,
    first_bad_status,
    new_timings,
)
from jaxstab.results import ScreenResult  # noqa: F401  (re-exported: its home until now)

_ROBUST = ("polyhedral", "sampled", "exact")
_BYTES_PER_CANDIDATE = 100_000


@functools.partial(jax.jit, static_argnames=("options", "per_candidate", "pins", "threads"))
def _margins_jit(arrays, external_wrench, limits, options, per_candidate, pins, threads=None):
    # `threads` is a static argument of its own: SolverOptions leaves it out of its identity,
    # and the native kernel compiles it into the call. `pins`: whether the scene's limits
    # have one of zero width (checked on the host): without, the solver's program leaves
    # their elimination out and compiles faster.
    if threads is not None:
        options = dataclasses.replace(
            options if options is not None else SolverOptions(), threads=threads
        )
    if not per_candidate and jnp.ndim(external_wrench) == 2:
        # every candidate under every force: one warm-started family per candidate
        return solve_margin_family(
            arrays, external_wrench, limits, options=options, zero_width_limits=pins
        )
    sol = solve_margin(
        problems_from_arrays(arrays, external_wrench, limits, per_candidate=per_candidate),
        options=options,
        zero_width_limits=pins,
    )
    return sol.margin, sol.status


def margins_threaded(arrays, external_wrench, limits, options, per_candidate):
    """:func:`_margins_jit`, with the candidates split across host threads on a multi-core CPU
    (``SolverOptions.threads``, :func:`jaxstab.solvers.batching.threaded`). The LPs are flattened
    candidate-major (``q`` per candidate), so a part of ``unit`` candidates is a whole number
    of the solver's chunks; the split is made only when the chunk count is a whole number of
    units (no padding in the unthreaded call), so every LP is solved in the chunk it would be
    without threads and the answers are the same, bit for bit."""
    opts = options if options is not None else SolverOptions()
    wext = np.asarray(external_wrench)
    pins = bool(np.any(has_pinned(*(np.asarray(x) for x in limits), np)))
    if backend_of(opts) == "native":  # the kernel splits the batch over the cores itself
        threads = _native.default_threads() if opts.threads is None else int(opts.threads)
        return _margins_jit(arrays, wext, limits, options, per_candidate, pins, threads=threads)
    q = 1 if (wext.ndim == 1 or per_candidate) else wext.shape[0]  # LPs per candidate
    chunk = chunk_size_of(opts)
    unit = chunk // math.gcd(chunk, q)  # candidates per whole number of solver chunks
    if arrays[0].shape[0] % unit:
        return _margins_jit(arrays, external_wrench, limits, options, per_candidate, pins)
    chunks = unit * q // chunk  # solver chunks per unit
    if per_candidate:
        call = lambda a: _margins_jit(a[0], a[1], limits, options, True, pins)
        return _batching.threaded(call, (arrays, wext), unit, opts.threads, chunks)
    call = lambda a: _margins_jit(a, wext, limits, options, False, pins)
    return _batching.threaded(call, arrays, unit, opts.threads, chunks)


def _solve(
    scene: Scene, arrays, external_wrench, certify: bool, options, *, per_candidate: bool = False
):
    """``(margin, status)`` (numpy) of a chunk's LPs (:meth:`~jaxstab.Scene.problems_from_arrays`).

    Building and solving the LPs is one compiled call: eagerly, the building and the solver's
    own broadcasting dispatch many operations per chunk, which on a GPU cost more than the
    solve itself. With ``certify`` the answers :func:`~jaxstab.solve_margin` would re-solve with HiGHS
    (``certify_indices``) are then built on the host and re-solved, as it does.
    """
    mar, st = margins_threaded(arrays, external_wrench, scene.limits(), options, per_candidate)
    mar, st = np.array(mar), np.array(st)
    if not certify:
        return mar, st
    tol = (options if options is not None else SolverOptions()).certify_tolerance
    idx = certify_indices(mar, st, tol)
    if idx.size:
        ok, infeasible, hm, _ = highs_answers(
            _host_problems(scene, arrays, external_wrench, idx, mar.shape, per_candidate)
        )
        flat_m, flat_s = mar.reshape(-1), st.reshape(-1)
        flat_m[idx[ok]] = hm[ok]
        flat_s[idx[ok]] = int(Status.CERTIFIED)
        flat_m[idx[infeasible]] = np.finfo(mar.dtype).min
        flat_s[idx[infeasible]] = int(Status.INFEASIBLE)
    return mar, st


def _host_problems(scene: Scene, arrays, external_wrench, idx, batch, per_candidate):
    """The LPs at flat indices ``idx`` of a chunk's batch ``(m,)`` or ``(m, Q)``, as the 8
    float64 numpy arrays :func:`jaxstab.solvers.certify.highs_answers` takes."""
    q = 1 if len(batch) == 1 else batch[1]
    cand, j = idx // q, idx % q
    G, JT, off = (np.asarray(jnp.take(a, jnp.asarray(cand), axis=0), np.float64) for a in arrays)
    wext = np.asarray(external_wrench, np.float64)
    if per_candidate:
        wext = wext[cand]
    elif wext.ndim == 1:
        wext = np.broadcast_to(wext, (idx.size, 6))
    else:
        wext = wext[j]
    b = idx.size
    tlo, thi, wlo, whi = (
        np.broadcast_to(np.asarray(x, np.float64), (b,) + np.shape(x)) for x in scene.limits()
    )
    return [G, JT, tlo, thi, wlo, whi, wext, off]


def _bucket(m: int, cap: int, base: int = 64) -> int:
    """Padded size for ``m`` rows: ``base`` times a power of two, at most ``cap`` (few
    compilations)."""
    b = base
    while b < m:
        b *= 2
    return max(m, min(b, cap))


def _take(arrays, idx):
    return tuple(a[idx] for a in arrays)


# Early stopping solves the candidates of a block of up to this many screen chunks (at most
# _EARLY_STOP_BLOCK_MAX candidates) together, in batches of this many solver chunks of LPs.
_EARLY_STOP_BLOCK_CHUNKS = 16
_EARLY_STOP_BLOCK_MAX = 262144
_EARLY_STOP_BATCH_CHUNKS = 16
# ... each candidate with up to this many forces in a batch (to fill it).
_EARLY_STOP_PER_CANDIDATE = 2


@dataclasses.dataclass
class _Run:
    """A grasp screen under way: what every chunk is solved with, and what it fills in.

    Attributes:
      scene, certify, options: As :func:`~jaxstab.screen`'s.
      all_w: Shape ``(Q, 6)``: the external wrenches checked, the apex's last where checked.
      per: Shape ``(n, Q)``: every candidate's margin under every force (NaN where skipped).
      status: Shape ``(n,)``: every candidate's first status that is not exact, else 0.
      timings: The result's timers (:func:`jaxstab.screening_parts.new_timings`).
      t_start: When the screen started (``time.perf_counter``), for the progress lines.
      n_lps: LPs solved so far.
    """

    scene: Scene
    all_w: np.ndarray
    certify: bool
    options: Optional[SolverOptions]
    per: np.ndarray
    status: np.ndarray
    timings: dict
    t_start: float
    n_lps: int = 0


def _first_pairs(todo, n_block: int, forces: int, size: int, chunk: int):
    """The (candidate, force) pairs of a screen's first batch, before any failure rate is
    known: every force of about a sixteenth of the block's ``n_block`` candidates (as many as
    fill the padded batch, at most ``size`` pairs)."""
    few = max(1, min(size // forces, n_block // 16))
    cand = todo[: max(1, min(_bucket(few * forces, size, chunk), size) // forces)]
    return np.repeat(cand, forces)[:size], np.tile(np.arange(forces), cand.size)[:size]


def _ranked_pairs(todo, done, rate, size: int):
    """The (candidate, force) pairs of a batch once failure rates are known: the candidates
    with the fewest forces solved first, each with its next forces by failure rate ``rate
    (Q,)`` (up to ``_EARLY_STOP_PER_CANDIDATE``, as many as fill the ``size`` pairs)."""
    todo = todo[np.argsort(done[todo].sum(1), kind="stable")]
    per_cand = min(done.shape[1], _EARLY_STOP_PER_CANDIDATE, -(-size // todo.size))
    ranked = np.argsort(np.where(done[todo], np.inf, -rate[None, :]), axis=1, kind="stable")[
        :, :per_cand
    ]
    take = ~done[todo[:, None], ranked]
    idx = np.broadcast_to(todo[:, None], ranked.shape)[take][:size]
    return idx, ranked[take][:size]


def _solve_pairs(run: _Run, arrays, idx, force, size: int, chunk: int):
    """``(margin, status)`` of the pairs ``(idx[i], force[i])`` of a block's LP data
    ``arrays``, solved as one batch padded to its bucket (repeating the last pair)."""
    k = idx.size
    b = _bucket(k, size, chunk)
    pidx = np.concatenate([idx, np.full(b - k, idx[-1])])
    pforce = np.concatenate([force, np.full(b - k, force[-1])])
    mar, st = _solve(
        run.scene,
        _take(arrays, jnp.asarray(pidx)),
        run.all_w[pforce],
        run.certify,
        run.options,
        per_candidate=True,
    )
    return mar[:k], st[:k]


def _early_stop_block(run: _Run, pending, rates: FailureRates, size: int, progress=None):
    """Early stopping over a block of candidates (consecutive chunks ``pending``, each
    ``(first row, candidates, LP data)``).

    The block's LPs are solved in batches of ``size`` (candidate, force) pairs, each with its
    own external wrench, so every batch is full however many candidates are still alive:
    round by round (the candidates with the fewest forces solved first), each candidate
    takes the forces it has left that failed most often so far (``rates``, carried over from
    earlier blocks; as many per candidate as fill the batch: large batches are solved faster
    per LP), and a candidate that fails one is not solved for the rest. The first batch of a
    screen, before any rate is known, solves every force of about a sixteenth of the block's
    candidates (:func:`_first_pairs`). Writes ``run.per`` and ``run.status`` and the rates'
    counts in place; ``progress(lps_done, alive, left)`` is called after each batch when
    given. Returns the number of LPs solved.
    """
    chunk = chunk_size_of(run.options if run.options is not None else SolverOptions())
    first = pending[0][0]
    arrays = tuple(jnp.concatenate([a[k][:m] for _, m, a in pending]) for k in range(3))
    n_block, forces = arrays[0].shape[0], run.all_w.shape[0]
    rows = EarlyStopRows(n_block, forces)
    n_lps = 0
    while (todo := rows.todo()).size:
        if not rates.known:
            idx, force = _first_pairs(todo, n_block, forces, size, chunk)
        else:
            idx, force = _ranked_pairs(todo, rows.done, rates.rate(), size)
        mar, st = _solve_pairs(run, arrays, idx, force, size, chunk)
        n_lps += idx.size
        rows.record(idx, force, mar, st, run.per, run.status, first + idx, rates)
        if progress is not None:
            progress(n_lps, int(rows.alive.sum()), int(rows.todo().size))
    return n_lps


class _EarlyStopBlocks:
    """Early stopping across a screen's chunks: the chunks gather into blocks of up to
    ``_EARLY_STOP_BLOCK_CHUNKS`` chunks (at most ``_EARLY_STOP_BLOCK_MAX`` candidates), each
    solved by :func:`_early_stop_block` in batches of whole solver chunks of LPs (at most the
    LPs of a screen chunk, which is sized to the free memory), with failure rates carried
    over from block to block."""

    def __init__(self, run: _Run, chunk_size: int, progress: bool):
        self.run = run
        self.block = max(
            chunk_size, min(_EARLY_STOP_BLOCK_CHUNKS * chunk_size, _EARLY_STOP_BLOCK_MAX)
        )
        forces = run.all_w.shape[0]
        solver_chunk = chunk_size_of(run.options if run.options is not None else SolverOptions())
        self.lps_per_batch = min(
            _EARLY_STOP_BATCH_CHUNKS * solver_chunk,
            max(solver_chunk, chunk_size * forces // solver_chunk * solver_chunk),
        )
        self.rates = FailureRates(forces)
        self.progress = progress
        self.pending: list = []
        self.n_pending = 0

    def batch_line(self, lps: int, alive: int, left: int) -> None:
        """The progress line after a batch of LPs of a block (stderr)."""
        print(
            f"screen (early stop): {lps} LPs solved in this block, {alive} candidates not "
            f"failed, {left} with forces left, {time.perf_counter() - self.run.t_start:.1f} s",
            file=sys.stderr,
            flush=True,
        )

    def add(self, c0: int, m: int, arrays, last: bool) -> None:
        """Adds the chunk of ``m`` candidates from row ``c0`` (LP data ``arrays``); solves
        the block (timed as ``solve``) once it is full or ``last`` is the screen's last."""
        self.pending.append((c0, m, arrays))
        self.n_pending += m
        if self.n_pending < self.block and not last:
            return
        t0 = time.perf_counter()
        self.run.n_lps += _early_stop_block(
            self.run,
            self.pending,
            self.rates,
            self.lps_per_batch,
            self.batch_line if self.progress else None,
        )
        self.pending, self.n_pending = [], 0
        self.run.timings["solve"] += time.perf_counter() - t0


def _default_chunk_size() -> int:
    """Candidates per screen chunk: 2048 keep a chunk's LP data and solver work in cache on a
    CPU; fewer when free memory is short (~100 kB per candidate: 9 LPs, their data and
    temporaries). On a GPU, chunks of up to 65536 candidates within a quarter of its free
    memory: the per-chunk host work (transfers, bookkeeping) then stays small beside the
    solve."""
    dev_free = accelerator_memory()
    if dev_free is None:
        return default_chunk_size(_BYTES_PER_CANDIDATE, maximum=2048)
    return default_chunk_size(_BYTES_PER_CANDIDATE, maximum=65536, available=dev_free)


def _forces_checked(scene: Scene, operation, check_apex: bool) -> np.ndarray:
    """Shape ``(Q, 6)``: the external wrenches a screen checks: the operation's primitives
    (one for a cone of half angle 0: they are the same force) and, with ``check_apex``, the
    apex (the weight alone) last."""
    wext = scene.external_wrenches(operation)  # (P, 6)
    if isinstance(operation, ConicOperation) and operation.half_angle == 0.0:
        wext = wext[:1]  # identical primitives
    return np.concatenate([wext, scene.weight_wrench()[None]]) if check_apex else wext


def _chunk_arrays(run: _Run, candidates: Candidates, c0: int, c1: int, pad_to: int):
    """The LP data of candidates ``c0:c1``, padded to ``pad_to`` rows (repeating the last
    candidate: every chunk one size, one compilation); kinematics and building timed."""
    n = run.per.shape[0]
    take = np.concatenate([np.arange(c0, c1), np.full(pad_to - (c1 - c0), c1 - 1)])
    sub = candidates[take] if pad_to != n else candidates
    t0 = time.perf_counter()
    kin = jax.block_until_ready(run.scene.kinematics(sub))
    t1 = time.perf_counter()
    arrays = jax.block_until_ready(run.scene.assemble(kin, sub))
    t2 = time.perf_counter()
    run.timings["kinematics"] += t1 - t0
    run.timings["build"] += t2 - t1
    return arrays


def _solve_chunk(run: _Run, arrays, c0: int, c1: int) -> None:
    """Solves every force of candidates ``c0:c1`` (a chunk's LP data ``arrays``, padded) and
    fills in their rows (timed as ``solve``)."""
    t0 = time.perf_counter()
    m = c1 - c0
    mar, st = _solve(run.scene, arrays, run.all_w, run.certify, run.options)  # batch (pad, Q)
    mar, st = mar[:m], st[:m]
    run.per[c0:c1] = mar
    run.n_lps += m * run.all_w.shape[0]
    run.status[c0:c1] = first_bad_status(st)
    run.timings["solve"] += time.perf_counter() - t0


def _polyhedral_pass(run: _Run, candidates, chunk_size, early_stop, keep_arrays, progress):
    """Every chunk's kinematics, LPs and solve (with ``early_stop``, in blocks of chunks:
    :class:`_EarlyStopBlocks`), one progress line per chunk or block. Returns the chunks'
    ``(LP data, candidates)`` where ``keep_arrays`` (for the robust modes), else ``[]``."""
    n = run.per.shape[0]
    chunks_data = []
    blocks = _EarlyStopBlocks(run, chunk_size, progress) if early_stop else None
    pad_to = chunk_size if n >= chunk_size else _bucket(n, chunk_size)
    for c0 in range(0, n, chunk_size):
        c1 = min(n, c0 + chunk_size)
        arrays = _chunk_arrays(run, candidates, c0, c1, pad_to)
        if keep_arrays:
            chunks_data.append((arrays, c1 - c0))
        if blocks is not None:
            blocks.add(c0, c1 - c0, arrays, last=c1 == n)
        else:
            _solve_chunk(run, arrays, c0, c1)
        if progress and (blocks is None or not blocks.pending):
            chunk_line("screen", c1, n, run.t_start, run.per, percent=True)
    return chunks_data


def _robust_pass(res, run: _Run, operation, robust, chunks_data, chunk_size, progress, exact):
    """The robust modes after the polyhedral check (timed as ``robust``): ``"exact"``'s
    certified bracket (:func:`jaxstab.screening_certified.certified_screen`; without a cone,
    the polyhedral margins), ``"sampled"``'s search (:mod:`jaxstab.screening_exact`).
    ``chunks_data``: the chunks' LP data, ``None`` where there is no cone to search;
    ``exact``: ``(exact_samples, exact_steps, exact_tol, exact_splits)``."""
    samples, steps, tol, splits = exact
    if chunks_data is not None and robust == "exact":
        t0 = time.perf_counter()
        res = certified_screen(
            _solve, run.scene, operation, res, chunks_data, run.certify, run.options, tol,
            splits, progress,
        )  # fmt: skip
        run.timings["robust"] = time.perf_counter() - t0
    elif robust == "exact":
        res = exact_without_cone(res, operation)
    if chunks_data is not None and robust == "sampled":
        t0 = time.perf_counter()
        from jaxstab.screening_exact import sampled_worst_case

        res = sampled_worst_case(
            _solve, run.scene, operation, res, chunks_data, chunk_size, run.certify,
            run.options, samples, steps, progress,
        )  # fmt: skip
        run.timings["robust"] = time.perf_counter() - t0
    return res


def screen(
    scene: Scene,
    candidates: Candidates,
    operation=None,
    *,
    certify: bool = False,
    robust: str = "polyhedral",
    progress: bool = True,
    chunk_size: Optional[int] = None,
    early_stop: bool = False,
    check_apex: Optional[bool] = None,
    options=None,
    exact_samples: int = 48,
    exact_steps: int = 8,
    exact_tol: float = 1e-3,
    exact_splits: int = 64,
    model: Optional[str] = None,
    cone: str = "exact",
    collisions: Optional[bool] = None,
) -> ScreenResult:
    r"""Screens candidate grasps: the margin of each under the operation, chunk by chunk.

    Args:
      scene: the :class:`~jaxstab.Scene`.
      candidates: :class:`~jaxstab.Candidates` with ``n`` entries.
      operation: a :class:`~jaxstab.ForcefulOperation` or :class:`~jaxstab.ConicOperation`;
        ``None`` takes ``scene.default_operation()``.
      certify: have the solver re-solve borderline margins exactly (HiGHS), so that every
        verdict equals the exact LP's (see :func:`jaxstab.solve_margin`).
      robust: ``"polyhedral"``: check ``operation.forces()`` (the primitives), a certificate
        for every admissible force, conservative by the primitives' overshoot.
        ``"exact"``: a certified bracket ``[margin_lower, margin_upper]`` of the worst margin
        over every admissible force of the conic model, of width at most ``exact_tol``
        unless ``exact_splits`` runs out (``bracket_status``). The cap is cut into sub-cones
        by branch and bound: over each, the margin's minimum is at least the polyhedral
        check of a polytope that contains the sub-cone's forces (the margin is concave in the
        force), tightened by the affine function that matches it at the vertices of each
        simplex of that polytope (exact where the LP's optimal basis does not change over
        the sub-cone; the contact models' bound is in :mod:`jaxstab.screening_certified`),
        and at most the margin of a force in it; the sub-cone with the lowest bound is split
        in two until the bracket closes. The polyhedral check's own solves start it, so a
        candidate costs those plus 2 LPs and up to 10 per split (21 in all per candidate on
        the shipped scene; ``docs/robust.md``). ``margin`` is
        ``margin_lower`` and ``stable`` the certified verdict; ``certified`` says where
        the bracket does not straddle zero. Every ``model`` takes it.
        ``"sampled"``: the older search for a bad force: the cap is sampled
        (``exact_samples`` forces: a Fibonacci spiral and the rim, plus the primitives'
        directions), and from the worst sample of each candidate a projected descent on the
        cap follows the margin's gradient with respect to the force direction (envelope
        theorem, through the solver) for ``exact_steps`` steps, accepting only decreasing
        steps. Its margin is that of one admissible force: an upper bound of the worst
        case, not a certificate (``polyhedral_margin`` is the lower bound). Grasp model
        only. For an idealized operation (or ``half_angle = 0``) every mode is the
        polyhedral one (``"exact"`` then reports the bracket ``[margin, margin]``).
      progress: print one line per chunk to stderr (with ``early_stop``, one per block of
        chunks and one per batch of LPs).
      chunk_size: candidates per chunk (default on a CPU 2048, or fewer when free memory is
        short, see :func:`jaxstab.solvers.memory.default_chunk_size`: the LP data of a chunk stays
        within a few MB, and the solver's own chunks are full; on a GPU up to 65536 within a
        quarter of the device's free memory).
      early_stop: skip a candidate's remaining forces once one failed (verdicts unchanged;
        a failing candidate's margin is the smallest among the forces solved before the
        stop). Measured in ``benchmarks/screening.py``: faster on a CPU (fewer LPs, in full
        batches), but more compilations on the first call.
      check_apex: also check the zero operation force (default: ``True`` for a conic
        operation, which the certificate needs, ``False`` for an idealized one).
      options: :class:`jaxstab.SolverOptions` for the solver.
      exact_samples: cap samples per candidate for ``robust="sampled"``.
      exact_steps: descent steps for ``robust="sampled"``.
      exact_tol: the bracket width ``robust="exact"`` stops at, in margin units.
      exact_splits: the budget of ``robust="exact"``: sub-cone splits per candidate at most.
      model: ``"grasp"`` (the grasp margin; the default without an environment),
        ``"contacts"`` or ``"hybrid"`` (the default for an :class:`~jaxstab.EnvironmentScene`):
        what each margin means is in :mod:`jaxstab.problems.environment_models`. The
        environment models take ``robust="polyhedral"`` or ``"exact"`` (not ``"sampled"``);
        ``early_stop`` solves them force by force (:mod:`jaxstab.environment_screening`).
      cone: the friction cones of ``"contacts"`` and ``"hybrid"``: ``"exact"`` or
        ``"pyramid"`` (inscribed, conservative; see :func:`jaxstab.solve_contact_margin`).
      collisions: ``None`` (default): report the candidates' own ``collision`` flags (as
        :meth:`Scene.sample_candidates` sets them) in the result's ``collision``, if they
        have them; ``True``: check them now (:func:`jaxstab.check_collisions`, timed as
        ``timings["collision"]``); ``False``: leave ``collision`` ``None``.

    Returns:
      A :class:`ScreenResult`.

    Raises:
      ValueError: naming the argument (wrong candidate shapes, NaN or infinite joint angles
        or grip poses, naming the candidates: :meth:`Scene.check_candidates`; unknown
        ``robust``, bad ``chunk_size``, ``exact_tol`` or ``exact_splits``, not an operation).
    """
    t_start = time.perf_counter()
    if operation is None:
        operation = scene.default_operation()
    check_operation(operation)
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
    if robust not in _ROBUST:
        raise ValueError(f"robust: expected one of {_ROBUST}, got {robust!r}")
    check_exact_arguments(exact_tol, exact_splits)
    if getattr(scene, "environment", None) is not None or model not in (None, "grasp"):
        from jaxstab.environment_screening import screen_environment

        return screen_environment(
            scene,  # type: ignore[arg-type]
            candidates,
            operation,
            model=model,
            cone=cone,
            robust=robust,
            early_stop=early_stop,
            certify=certify,
            chunk_size=chunk_size,
            check_apex=check_apex,
            options=options,
            progress=progress,
            exact_tol=exact_tol,
            exact_splits=exact_splits,
            collisions=collisions,
        )
    n = scene.check_candidates(candidates)
    warn_operation(scene.arms, scene.obj, operation)
    check_collisions_flag(collisions)
    chunk_size = check_chunk_size(_default_chunk_size() if chunk_size is None else chunk_size)
    conic = isinstance(operation, ConicOperation)
    if check_apex is None:
        check_apex = conic
    all_w = _forces_checked(scene, operation, check_apex)
    per, status = np.full((n, all_w.shape[0]), np.nan), np.zeros(n, np.int32)
    run = _Run(scene, all_w, certify, options, per, status, new_timings(), t_start)
    keep_arrays = robust != "polyhedral" and conic and operation.half_angle > 0
    chunks_data = _polyhedral_pass(run, candidates, chunk_size, early_stop, keep_arrays, progress)
    t = run.timings
    res = assemble_result(
        per, status, operation.n_forces, check_apex, t, run.n_lps, early_stop, robust
    )
    exact = (exact_samples, exact_steps, exact_tol, exact_splits)
    kept = chunks_data if keep_arrays else None
    res = _robust_pass(res, run, operation, robust, kept, chunk_size, progress, exact)
    flags = collision_flags(scene, candidates, collisions, t)
    if flags is not None:
        res = dataclasses.replace(res, collision=flags)
    t["total"] = time.perf_counter() - t_start
    return res
