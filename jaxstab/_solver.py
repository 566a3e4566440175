"""The batched grasp-margin solver: a primal-dual interior-point method written for tiny LPs.

The margin LP of :class:`~jaxstab.GraspProblem` is solved in four steps.

1. **Normalize.** Every limit row ``lo_i <= v_i <= hi_i`` (``v = J^T w + tau_offset`` for a
   torque, ``v = w`` for a grip-wrench component) is divided by its half-width
   ``sigma_i = max(r_i, delta_i)``, so that both of its constraints read
   ``g_i(w) >= s`` with ``g_i`` the normalized slack: ``(hi_i - v_i) / sigma_i`` and
   ``(v_i - lo_i) / sigma_i``. The margin is then ``max_w min(1, min_i g_i(w))`` subject to the
   balance ``G w + w_ext = 0``, and every number the solver sees is of order one.
2. **Eliminate the balance.** With the wrench variables in units of their box half-widths and
   each balance row scaled to unit norm (so that nothing below depends on the units of the
   data), a Householder QR of the normalized ``G^T`` (unrolled, once per problem) gives
   an orthonormal basis ``N`` of the null space of ``G`` and the least-norm particular
   solution ``w_p``; with ``w = w_p + N z`` the LP has ``6k - 5`` free variables ``(z, s)``
   and only inequalities. The identity rows of the wrench box become the rows of ``N``: the
   box is never materialized as a matrix.
3. **Solve.** Mehrotra's predictor-corrector interior-point method, started from a point that
   is strictly primal feasible (``z = 0`` and ``s`` below every slack) and exactly dual
   feasible (equal multipliers), so both residuals stay at round-off (the primal one is fed
   back into the steps, the dual one enters the certificate) and the duality gap, which is in
   margin units, bounds the error of the returned margin. Each variable ``z_a`` is scaled by
   a power of two so that its column has unit norm. Each iteration forms
   the ``(6k-5)``-square normal matrix and factors it with an unrolled Cholesky, vectorized
   over the batch (batch-last layout, see :mod:`jaxstab._linalg`), so no LAPACK call is made
   per problem. The batch is processed in chunks; converged problems are frozen, and a few
   slow problems do not keep a chunk iterating: they finish in a smaller batch, or, on small
   (CPU) chunks, packed with the slow problems of the other chunks (:func:`_run_packed`).
4. **Polish.** The final point is projected onto the face of the rows it identifies as
   active (where that set is right, its margin is then exact to round-off; otherwise the
   interior point's own point is kept, within the gap), the multipliers are corrected so that weak
   duality bounds the optimum, and the few problems neither certificate covers are tried at
   the vertex of their largest multipliers (:func:`_polish`).

Gradients come from the envelope theorem (DESIGN.md): the optimal value's derivative with
respect to any problem data is the derivative of the Lagrangian at the optimal primal and dual
solution, computed by a custom JVP (so forward and reverse mode both work) without
differentiating the iterations.

Conventions on edge cases (documented in :func:`solve_margin`):

* A limit of zero width (``lo == hi``) has no range to spare: it is normalized by a tiny
  ``delta_i`` (``1e-6`` of its magnitude or of its group's largest half-width), so the margin
  is at most ``0`` when such a limit is present, and ``0`` exactly when the LP is feasible,
  up to round-off amplified by ``1 / delta_i`` (about ``1e-10`` in float64): use
  ``certify=True`` for exact verdicts on such problems.
* ``s <= 1`` is a row of the LP, so the margin is at most ``1`` even when every limit has zero
  width.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab import _batching, _linalg, _native
from jaxstab._problem import GraspProblem, validate

Array = jax.Array


class Status(enum.IntEnum):
    """Status codes of :class:`MarginSolution` (``sol.status``), one per problem.

    Attributes:
      CONVERGED: the duality gap fell below the tolerance; ``margin`` is within the tolerance
        of the exact margin (and never above it by more than round-off).
      MAX_ITERATIONS: the iteration limit was reached first; ``margin`` is the last primal
        feasible iterate, a lower bound of the exact margin.
      RANK_DEFICIENT: the grasp matrix has rank < 6 but the balance is consistent; the solver
        optimized over the null space of the rank-6 part it found, so ``margin`` is a lower
        bound. ``certify=True`` re-solves those whose margin is below its tolerance.
      INFEASIBLE: no wrench distribution balances the external wrench (rank-deficient and
        inconsistent ``G``). ``margin`` is the most negative finite number of the dtype.
      INVALID_INPUT: the problem held NaN or infinite values, or ``lo > hi`` (only reachable
        inside ``jit``; called eagerly, such input raises ``ValueError``). ``margin`` as for
        ``INFEASIBLE``.
      NUMERICAL_ERROR: a non-finite value appeared during the iterations; the last finite
        iterate is returned and ``margin`` is a lower bound.
      CERTIFIED: ``certify=True`` replaced this problem's answer with HiGHS's exact one.
    """

    CONVERGED = 0
    MAX_ITERATIONS = 1
    RANK_DEFICIENT = 2
    INFEASIBLE = 3
    INVALID_INPUT = 4
    NUMERICAL_ERROR = 5
    CERTIFIED = 6


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Options of :func:`solve_margin` and :func:`smooth_margin` (static: hashable).

    Attributes:
      max_iterations: interior-point iterations at most per problem (``backend="jax"``).
      backend: ``"native"``: the compiled C++ kernel (``csrc/``, through XLA's FFI): an
        active-set method in float64 whatever the input dtype, the batch split over the
        host's cores (``threads``); CPU only. ``"jax"``: the interior-point method written in
        JAX, for GPUs and TPUs. ``None`` (default): ``"native"`` when JAX's default backend
        is the CPU and the kernel is built, else ``"jax"``. :func:`smooth_margin` follows the
        same choice (the native kernel runs the same Newton method in float64); the contact
        solver always uses the JAX kernel.
      max_steps: active-set steps at most per problem (``backend="native"``); a problem
        that reaches it ends ``MAX_ITERATIONS`` with a feasible point's margin. Random
        dual-arm problems take 5-30.
      tolerance: duality-gap tolerance in margin units, relative to ``1 + |margin|``;
        ``None`` picks ``1e-5`` in float32 and ``1e-10`` in float64. A problem is
        ``CONVERGED`` only with a rigorous certificate (weak duality, the dual residual
        accounted for) that the margin is within ``10 * tolerance * (1 + |margin|)``.
      chunk_size: problems solved together (see ``compact_after`` for how a chunk's slow
        problems finish). ``None`` (default) picks by the default backend: on a CPU 512 for
        the grasp-margin LP and 48 for the contact solver (a chunk's working set stays in
        the core's cache), on a GPU or TPU 131072 and 65536 (enough problems to fill the
        device; measured in ``benchmarks/RESULTS.md``).
      certify_tolerance: with ``certify=True``, every problem with ``|margin|`` below this is
        re-solved exactly.
      newton_iterations: Newton iterations at most for :func:`smooth_margin`.
      compact_after: the whole chunk iterates at least this many times; after that, once the
        problems still running fit in a quarter of the chunk, they are gathered into a batch
        of that size and finish there, so that a few slow problems do not keep the whole
        chunk iterating. In small chunks, as on a CPU, both solvers instead pack the running
        problems of all the chunks of a call (of a thread's part, of a device's slice) into
        full chunks, after ``compact_after`` iterations once a chunk is down to half its
        problems, and again each time a chunk of them is (the grasp-margin LP from two full
        chunks on and up to chunks of 2048, on any backend, and not for
        :func:`smooth_margin`; the contact solver up to chunks of 1024; otherwise chunks
        shrink as above). Packing holds the whole call's data and state at once, about 3 KB
        per problem for the grasp-margin LP in float32 with two grips.
        ``compact_after >= max_iterations`` turns it off (every problem then
        finishes in its first round). Each problem runs the same iterations either way;
        only float32 round-off differs with the layout.
      shard: spread the batch over every local device (``jax.local_devices()``): several
        GPUs, or several CPU devices made with
        ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before importing jax),
        which lets a multi-core CPU solve chunks in parallel. Answers do not depend on it.
      threads: host threads that solve parts of a batch at once, each part at least two
        whole chunks (on concrete input only: a call traced by ``jit``, ``vmap`` or ``grad``
        is one compiled program). ``None`` (default): one per usable CPU core when JAX runs
        on a CPU, else 1 (one XLA CPU call uses one core; calls from several threads run side
        by side). Ignored (1) when there are several local devices: the batch is sharded
        instead. Answers do not depend on it, bit for bit: every problem sits in the chunk it
        would sit in without threads. Used by :func:`solve_margin`, :func:`smooth_margin`,
        :func:`~jaxstab.solve_contact_margin` and :func:`~jaxstab.screen` (not by the
        gradient solves of ``robust="exact"``, which are traced).
    """

    max_iterations: int = 40
    tolerance: Optional[float] = None
    backend: Optional[str] = None
    max_steps: int = 1000
    chunk_size: Optional[int] = None
    certify_tolerance: float = 1e-3
    newton_iterations: int = 50
    compact_after: int = 0
    shard: bool = True
    # Not part of the options' identity: the compiled solver is the same for any thread count.
    threads: Optional[int] = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        if self.backend not in (None, "native", "jax"):
            raise ValueError(f"backend: expected None, 'native' or 'jax', got {self.backend!r}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps: expected >= 1, got {self.max_steps}")
        if int(self.max_iterations) < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if self.chunk_size is not None and int(self.chunk_size) < 1:
            raise ValueError(f"chunk_size: expected >= 1, got {self.chunk_size}")
        if self.tolerance is not None and not (0 < self.tolerance < 1):
            raise ValueError(f"tolerance: expected in (0, 1), got {self.tolerance}")
        if not self.certify_tolerance >= 0:
            raise ValueError(f"certify_tolerance: expected >= 0, got {self.certify_tolerance}")
        if self.threads is not None and (isinstance(self.threads, bool)
                                         or not isinstance(self.threads, (int, np.integer))
                                         or self.threads < 1):
            raise ValueError(f"threads: expected None or an integer >= 1, got {self.threads!r}")


# 512: with both cores busy (one host thread each), 7.3 us/LP against 7.9 at 1024 and 10.9 at
# 2048; on one thread 512 and 1024 are equal, 256 is 8% slower (benchmarks/RESULTS.md).
CPU_CHUNK = 512
ACCELERATOR_CHUNK = 131072


def chunk_size_of(opts: SolverOptions, cpu: int = CPU_CHUNK,
                  accelerator: int = ACCELERATOR_CHUNK) -> int:
    """``opts.chunk_size``, or when it is ``None`` the default of the default backend."""
    if opts.chunk_size is not None:
        return int(opts.chunk_size)
    return cpu if jax.default_backend() == "cpu" else accelerator


def backend_of(opts: SolverOptions) -> str:
    """The backend a call with ``opts`` uses: ``"native"`` or ``"jax"`` (see
    :class:`SolverOptions`).

    Raises:
      ValueError: ``backend="native"`` where JAX's default backend is not the CPU, or where
        the native library is not built.
    """
    on_cpu = jax.default_backend() == "cpu"
    if opts.backend == "jax" or (opts.backend is None and not on_cpu):
        return "jax"
    if opts.backend == "native" and not on_cpu:
        raise ValueError(f"backend='native' runs on the CPU only; JAX's default backend is "
                         f"{jax.default_backend()!r}: use backend='jax' or None")
    if opts.backend is None:
        return "native" if _native.available() else "jax"
    _native._library()   # raises NativeUnavailable with instructions when not built
    return "native"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MarginSolution:
    """What :func:`solve_margin` returns. ``...`` is the problem's batch shape.

    Attributes:
      margin: Shape ``(...)``. The optimal ``s`` of the margin LP (DESIGN.md): the fraction of
        every limit's half-range still unused at the tightest limit after the best load
        sharing; ``<= 1``, and ``>= 0`` exactly when the grasp holds. Differentiable.
      stable: Shape ``(...)``, bool. ``margin >= 0`` (and a usable status).
      wrenches: Shape ``(..., 6k)``. An optimal load distribution: the grip-frame wrenches the
        grippers apply on the object.
      torques: Shape ``(..., n)``. The joint torques ``J^T w + tau_offset`` of that
        distribution.
      status: Shape ``(...)``, int32. A :class:`Status` code.
      iterations: Shape ``(...)``, int32. Interior-point iterations each problem used.
    """

    margin: Array
    stable: Array
    wrenches: Array
    torques: Array
    status: Array
    iterations: Array


# ---------------------------------------------------------------------------------------------
# Setup shared by the LP and the smooth margin: normalized rows, null space, particular solution.


def _row_scales(lo, hi, n):
    """``sigma = max(r, delta)`` for each row; ``delta`` guards limits of zero width.

    ``lo``, ``hi``: shape ``(p, B)`` with the ``n`` torque rows first, then the wrench rows.
    """
    r = 0.5 * (hi - lo)
    mag = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    groups = []
    for sl in (slice(0, n), slice(n, None)):
        rg = r[sl]
        gmax = jnp.max(rg, axis=0, keepdims=True) if rg.shape[0] else jnp.zeros((1, r.shape[1]), r.dtype)
        groups.append(jnp.broadcast_to(gmax, rg.shape))
    gmax = jnp.concatenate(groups, axis=0)
    tiny = 1e3 * jnp.finfo(r.dtype).tiny
    delta = 1e-6 * jnp.maximum(mag, gmax) + tiny
    return jnp.maximum(r, delta)


def _setup(G, JT, lo, hi, wext, toff):
    """Normalized LP data in batch-last layout, written as unrolled loops over the small axes.

    The wrench variables are first expressed in units of their box half-widths,
    ``w = sigma_w * u``, and each row of the balance ``G w + w_ext = 0`` is divided by its norm
    in those units. Changing the units of the data (forces in kN, lengths in mm) rescales
    ``w`` and the rows of ``G`` but leaves ``u`` and the normalized balance unchanged, so the
    QR, the null-space basis and every iteration after it see the same numbers.

    Args (batch-last): ``G (6, m, B)``, ``JT (n, m, B)``, ``lo, hi (p, B)`` with ``p = n + m``,
      ``wext (6, B)``, ``toff (n, B)``.

    Returns:
      A dict with ``v0 (p, B)``, the torques and wrenches of the least-norm balanced ``wp``,
      such that ``v = v0 + sigma * (B z)`` are those of ``w = wp + N z`` (the balanced
      wrenches; ``N = sigma_w * U / zscale`` with ``U`` an orthonormal basis of the null
      space in ``u`` units, each column divided by the power of two ``zscale_a`` that brings
      its normalized LP column's norm into ``[1, 2)``; ``zmax (B,)`` is the largest divisor;
      ``N`` itself is never formed, ``n_box = m`` is its row count), ``q1 (m, 6, B)``,
      ``R (6, 6, B)``, ``row_scale (6, B)``, ``sigma (p, B)`` (the
      normalized balance's ``G_n^T = q1 R``, ``G_n = G sigma_w / row_scale``), the rank
      tolerance, the normalized LP rows as a list of ``d`` columns ``bcol[a] (p, B)``, the
      right-hand sides ``hu, hl (p, B)`` (normalized slacks of the upper and lower limits at
      ``z = 0``), and flags ``rank_deficient``, ``inconsistent`` of shape ``(B,)``.
    """
    n = JT.shape[0]
    m = G.shape[1]
    dtype = G.dtype
    eps = jnp.finfo(dtype).eps
    tiny = jnp.finfo(dtype).tiny
    rows = jnp.arange(m)[:, None]
    sigma = _row_scales(lo, hi, n)
    sw = sigma[n:]  # (m, B): w = sw * u
    # Rows of the balance in u units, each scaled to unit norm (a zero row stays zero).
    gu = [G[j] * sw for j in range(6)]
    rnorm = [jnp.sqrt(jnp.sum(g * g, axis=0)) for g in gu]
    row_scale = jnp.stack([jnp.where(r > tiny, r, 1.0) for r in rnorm])  # (6, B)
    gn = [g / row_scale[j][None] for j, g in enumerate(gu)]  # rows of G_n = columns of G_n^T
    cols = list(gn)  # overwritten by the QR
    en = wext / row_scale
    # Householder QR of G_n^T, column by column.
    vs, scales, rdiag = [], [], []
    R = [[None] * 6 for _ in range(6)]
    for j in range(6):
        x = jnp.where(rows >= j, cols[j], 0.0)
        alpha = jnp.sqrt(jnp.sum(x * x, axis=0))
        sign = jnp.where(x[j] >= 0, 1.0, -1.0).astype(dtype)
        v = x.at[j].add(sign * alpha)
        vn2 = jnp.sum(v * v, axis=0)
        scale = jnp.where(vn2 > tiny, 2.0 / jnp.maximum(vn2, tiny), 0.0)
        R[j][j] = -sign * alpha
        for k in range(j + 1, 6):
            cols[k] = cols[k] - scale[None] * v * jnp.sum(v * cols[k], axis=0, keepdims=True)
            R[j][k] = cols[k][j]
        for k in range(j):
            R[j][k] = jnp.zeros_like(alpha)
        vs.append(v)
        scales.append(scale)
        rdiag.append(jnp.abs(R[j][j]))
    gscale = jnp.maximum(functools.reduce(jnp.maximum, rdiag), tiny)
    rank_tol = 64 * eps * m * gscale
    rank_deficient = functools.reduce(jnp.logical_or, [r <= rank_tol for r in rdiag])
    eye = jnp.eye(m, dtype=dtype)

    def q_times(x):  # Q x = H_0 ... H_5 x
        for i in reversed(range(6)):
            x = x - scales[i][None] * vs[i] * jnp.sum(vs[i] * x, axis=0, keepdims=True)
        return x

    def q_column(c):  # Q e_c
        return q_times(jnp.broadcast_to(eye[:, c:c + 1], (m, G.shape[2])))
    q1 = [q_column(c) for c in range(6)]   # (only the JVP rule's multipliers read these)
    ucols = [q_column(c) for c in range(6, m)]  # orthonormal null-space basis, u units
    Rm = jnp.stack([jnp.stack(r) for r in R])  # (6, 6, B)
    coef = _linalg.solve_upper_t(Rm, -en, rank_tol)
    # the least-norm particular solution Q [coef; 0], without forming the first columns of Q
    up = q_times(jnp.concatenate([coef, jnp.zeros((m - 6,) + coef.shape[1:], dtype)], axis=0))
    wp = sw * up
    # Consistency of the normalized balance (every row has unit norm or is zero).
    resid = en + jnp.stack([jnp.sum(g * up, axis=0) for g in gn])
    escale = jnp.sqrt(jnp.sum(en * en, axis=0)) + jnp.sqrt(jnp.sum(up * up, axis=0))
    inconsistent = jnp.sqrt(jnp.sum(resid * resid, axis=0)) > 1e3 * eps * (escale + tiny)

    def jt_times(x):  # J^T x for x (m, B) -> (n, B)
        return functools.reduce(jnp.add, [JT[:, k] * x[k][None] for k in range(m)])
    # LP columns: torque rows J^T (sw U_a) / sigma_t; box rows (sw U_a) / sigma_w = U_a.
    # (the torque rows are computed into memory first, see _linalg.materialized)
    *trows, t0 = _linalg.materialized([jt_times(sw * uc) / sigma[:n] for uc in ucols]
                                      + [jt_times(wp) + toff])
    bcol = [jnp.concatenate([t, uc], axis=0) for t, uc in zip(trows, ucols)]
    # Scale each variable so that its column has a 2-norm in [1, 2): the normal matrix then has
    # entries of one magnitude (powers of two keep the scaling exact).
    zscale = []
    for a, c in enumerate(bcol):
        cn = jnp.sqrt(jnp.sum(c * c, axis=0))
        e = jnp.where(cn > tiny, jnp.floor(jnp.log2(jnp.where(cn > tiny, cn, 1.0))), 0.0)
        sc = jnp.exp2(e).astype(dtype)
        bcol[a] = c / sc[None]
        zscale.append(sc)
    zmax = functools.reduce(jnp.maximum, zscale) if zscale else jnp.ones_like(gscale)
    v0 = jnp.concatenate([t0, wp], axis=0)  # (p, B)
    hu = (hi - v0) / sigma
    hl = (v0 - lo) / sigma
    return dict(v0=v0, n_box=m, q1=jnp.stack(q1, axis=1), R=Rm, row_scale=row_scale,
                rank_tol=rank_tol, bcol=bcol, hu=hu, hl=hl, sigma=sigma, zmax=zmax,
                rank_deficient=rank_deficient, inconsistent=inconsistent)


def _limit_values(setup, bz):
    """The torques and wrenches ``v = v0 + sigma * (B z)`` of the point ``w = wp + N z``
    (``bz = B z``; the rows of ``B`` are the limits' rows in normalized units), as
    ``(torques (n, B), wrenches (m, B))``. Read off the LP's own rows, so that no ``J^T w``
    product is formed again."""
    v = setup["v0"] if bz is None else setup["v0"] + setup["sigma"] * bz
    n = v.shape[0] - setup["n_box"]
    return v[:n], v[n:]


def _z_norm_bound(hu, hl, zmax, n_box, s_low):
    """An upper bound of ``|z|_2`` at any point of the LP whose ``s >= s_low``.

    The box rows of the LP are the rows of ``U D^{-1}`` with ``U`` orthonormal and ``D`` the
    column divisors (at most ``zmax``), so ``|D^{-1} z| = |U D^{-1} z|``, and every box row
    keeps ``(B z)_i`` within ``[-(hl_i - s), hu_i - s]``. This bounds the optimum's ``|z|``
    once a feasible ``s_low`` is known, which turns an inexact dual (``A^T lam = c`` up to a
    residual ``r``) into a rigorous bound: ``optimum <= h^T lam + |r_z| |z*| + ...``.
    """
    hu, hl = hu[-n_box:], hl[-n_box:]
    reach = jnp.maximum(jnp.maximum(hu, hl) - s_low[None], 0.0)
    return zmax * jnp.sqrt(jnp.sum(reach * reach, axis=0))


def _normal_matrix(bcol, w_up, w_lo, w_cap):
    """``A^T diag(w) A`` for the LP rows ``[B_i, 1]`` (upper), ``[-B_i, 1]`` (lower) and
    ``[0, 1]`` (the cap), as nested lists of ``(B,)`` arrays, with its largest diagonal entry."""
    d = len(bcol)
    wsum, wdif = w_up + w_lo, w_up - w_lo
    mat = [[None] * (d + 1) for _ in range(d + 1)]
    for a in range(d):
        wa = bcol[a] * wsum
        for b in range(a, d):
            mat[a][b] = mat[b][a] = jnp.sum(wa * bcol[b], axis=0)
        mat[a][d] = mat[d][a] = jnp.sum(bcol[a] * wdif, axis=0)
    mat[d][d] = jnp.sum(wsum, axis=0) + w_cap
    return mat, functools.reduce(jnp.maximum, [mat[i][i] for i in range(d + 1)])


def _row_sum(x):
    """``jnp.sum(x, axis=0)`` for a few rows, written out as elementwise additions.

    Used for the interior point's predicted gap, a sum of a product of eight ``(p, B)``
    operands: as a reduction, XLA's CPU backend ran it as a library kernel that took a
    fifth of the iteration's kernel time in a profile; written out it is one loop (the whole
    solve 2-3% faster). The sums of two or three operands (the normal matrix, ``B^T y``)
    are faster as reductions (measured: 20-45% slower written out)."""
    return functools.reduce(jnp.add, [x[i] for i in range(x.shape[0])])


def _bz(bcol, z):
    """``B z`` for the column list ``bcol`` (each ``(p, B)``) and ``z`` a list of ``(B,)``."""
    if not bcol:
        return None
    return functools.reduce(jnp.add, [c * zi[None] for c, zi in zip(bcol, z)])


def _bty(bcol, y):
    """``B^T y`` as a list of ``(B,)`` arrays, for ``y (p, B)``."""
    return [jnp.sum(c * y, axis=0) for c in bcol]


def _dual_residual(bcol, lu, ll, lc):
    """``c - A^T lam`` of the LP, as ``d`` components for ``z`` then the one for ``s``."""
    return [-g for g in _bty(bcol, lu - ll)] + [1.0 - jnp.sum(lu + ll, axis=0) - lc]


# ---------------------------------------------------------------------------------------------
# The interior-point method on one chunk.


def _ipm(setup, opts: SolverOptions, tol):
    """Mehrotra predictor-corrector on ``max s  s.t.  B z + s <= hu, -B z + s <= hl, s <= 1``.

    The start is primal feasible (``z = 0``, ``s`` 0.3 below the smallest slack) and dual
    feasible (all multipliers ``1 / (2p + 1)``), and every step keeps both in exact
    arithmetic, so the loop runs until the complementarity (the duality gap) is within the
    tolerance. Round-off is handled on both sides: the primal residual of the carried slacks
    is fed back into each step, the dual residual is accounted for in the final certificate.
    Returns the final state and the certificate flag ``(B,)``. :func:`_ipm_parts` gives its
    pieces (used by :func:`_run_packed`).
    """
    state0, make_step, running, finish = _ipm_parts(setup, opts, tol)
    # The chunk iterates as a whole for `compact_after` iterations; then the problems still
    # running are gathered into a smaller batch once they fit in it (_batching).
    st = _batching.iterate_shrinking(make_step, running, _iteration_data(setup), state0,
                                     first=opts.compact_after)
    return finish(st)


def _iteration_data(setup):
    """What one interior-point iteration reads: the LP columns and right-hand sides."""
    return (setup["bcol"], setup["hu"], setup["hl"])


def _ipm_parts(setup, opts: SolverOptions, tol):
    """The interior point of :func:`_ipm` in pieces: ``(state0, make_step, running, finish)``.

    ``state0`` is the start for the chunk ``setup``; ``make_step(data)`` the iteration
    ``state -> state`` for any batch ``data`` of :func:`_iteration_data` (the chunk's, or
    rows gathered from several chunks); ``running(state)`` the problems still iterating;
    ``finish(state)`` the final point's margin and certificate for the chunk ``setup``.
    """
    bcol, hu, hl = setup["bcol"], setup["hu"], setup["hl"]
    d = len(bcol)
    p, nb = hu.shape
    dtype = hu.dtype
    n_rows = 2 * p + 1
    barrier = jax.lax.optimization_barrier
    floor_rel = 1e-13 if dtype == jnp.float64 else 1e-7

    s0 = jnp.minimum(jnp.minimum(jnp.min(hu, axis=0), jnp.min(hl, axis=0)), 1.0) - 0.3
    lam0 = jnp.full((nb,), 1.0 / n_rows, dtype)
    state0 = dict(
        z=[jnp.zeros((nb,), dtype) for _ in range(d)], s=s0,
        su=hu - s0[None], sl=hl - s0[None], sc=1.0 - s0,
        lu=jnp.broadcast_to(lam0, (p, nb)), ll=jnp.broadcast_to(lam0, (p, nb)), lc=lam0,
        done=jnp.zeros((nb,), bool), bad=jnp.zeros((nb,), bool),
        iters=jnp.zeros((nb,), jnp.int32),
    )
    max_it = opts.max_iterations

    def gap(st):
        return jnp.sum(st["su"] * st["lu"] + st["sl"] * st["ll"], axis=0) + st["sc"] * st["lc"]

    n_box = setup["n_box"]
    zmax = setup["zmax"]

    # The start is exactly dual feasible and the Newton steps keep it so in exact arithmetic;
    # round-off in late, ill-conditioned steps leaves a dual residual r_d. In float64 it is
    # fed back into each step (the normal equations are accurate enough for that to cancel
    # it). In float32 it is not: there the feedback chases round-off and can throw a nearly
    # optimal iterate far off; the residual only enters the certificate (dual_slop), and
    # _polish corrects the multipliers where that certificate fails.
    dual_feedback = dtype == jnp.float64

    def dual_slop(st):
        """How much the dual residual can add to the gap's bound on the error of ``s``.

        For any primal point ``x``, ``c'x <= h'lambda + r_d'x``, so the gap plus
        ``|r_d| |x*|`` (``|z*|`` bounded by :func:`_z_norm_bound`) bounds the distance of ``s``
        to the optimum.
        """
        *rdz, rds = _dual_residual(bcol, st["lu"], st["ll"], st["lc"])
        rz = jnp.sqrt(functools.reduce(jnp.add, [r * r for r in rdz], jnp.zeros_like(rds)))
        return (rz * _z_norm_bound(hu, hl, zmax, n_box, st["s"])
                + jnp.abs(rds) * (1.0 + jnp.abs(st["s"])))

    def small_gap(st):
        return gap(st) <= tol * (1.0 + jnp.abs(st["s"]))

    def max_step(x, dx):
        ratio = jnp.where(dx < 0, -x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio, axis=0))

    def step(bcol, hu, hl, st):
        su, sl, sc, lu, ll, lc = st["su"], st["sl"], st["sc"], st["lu"], st["ll"], st["lc"]
        # The loop runs only while some problem is running, so `live` is true here; it lets
        # the per-problem step quantities be computed once (see _linalg.computed_once).
        live = jnp.any(running(st))
        once = _linalg.computed_once
        # Primal residuals of the carried slacks: zero in exact arithmetic, but in float32 a
        # long step along a badly conditioned direction leaves the slacks out of step with
        # z. Feeding them back makes each step remove a fraction ``ap`` of the drift instead
        # of letting it accumulate (without it, z could end far from the slacks' point).
        bz = _bz(bcol, st["z"]) if d else jnp.zeros_like(su)
        rpu = hu - bz - st["s"][None] - su
        rpl = hl + bz - st["s"][None] - sl
        rpc = 1.0 - st["s"] - sc
        mat, diag_max = _normal_matrix(bcol, lu / su, ll / sl, lc / sc)
        L = barrier(_linalg.cholesky(mat, floor_rel * diag_max + jnp.finfo(dtype).tiny))
        if dual_feedback:
            *rdz, rds = _dual_residual(bcol, lu, ll, lc)
        else:
            rdz, rds = [0.0] * d, 0.0

        def direction(rcu, rcl, rcc):
            qu, ql, qc = (rcu - lu * rpu) / su, (rcl - ll * rpl) / sl, (rcc - lc * rpc) / sc
            rhs = [r - g for r, g in zip(rdz, _bty(bcol, qu - ql))]
            rhs.append(rds - (jnp.sum(qu + ql, axis=0) + qc))
            dx = barrier(_linalg.cholesky_solve(L, rhs))
            dz, ds = dx[:d], dx[d]
            bdz = once(live, _bz(bcol, dz), jnp.zeros_like(su)) if d else jnp.zeros_like(su)
            dsu = rpu - bdz - ds[None]
            dsl = rpl + bdz - ds[None]
            dsc = rpc - ds
            return dz, ds, dsu, dsl, dsc, (rcu - lu * dsu) / su, (rcl - ll * dsl) / sl, (rcc - lc * dsc) / sc

        def steps(dsu, dsl, dsc, dlu, dll, dlc):
            ap = jnp.minimum(jnp.minimum(max_step(su, dsu), max_step(sl, dsl)),
                             max_step(sc[None], dsc[None]))
            ad = jnp.minimum(jnp.minimum(max_step(lu, dlu), max_step(ll, dll)),
                             max_step(lc[None], dlc[None]))
            return ap, ad

        # Predictor (affine scaling).
        _, _, dsu, dsl, dsc, dlu, dll, dlc = direction(-su * lu, -sl * ll, -sc * lc)
        ap, ad = steps(dsu, dsl, dsc, dlu, dll, dlc)
        mu = gap(st) / n_rows
        gap_aff = (_row_sum((su + ap[None] * dsu) * (lu + ad[None] * dlu)
                            + (sl + ap[None] * dsl) * (ll + ad[None] * dll))
                   + (sc + ap * dsc) * (lc + ad * dlc))
        target = once(live, barrier(jnp.clip(gap_aff / (n_rows * mu), 0.0, 1.0) ** 3 * mu),
                      jnp.zeros_like(mu))
        # Corrector.
        dz, ds, dsu2, dsl2, dsc2, dlu2, dll2, dlc2 = direction(
            target[None] - su * lu - dsu * dlu, target[None] - sl * ll - dsl * dll,
            target - sc * lc - dsc * dlc)
        ap, ad = steps(dsu2, dsl2, dsc2, dlu2, dll2, dlc2)
        ap, ad = once(live, barrier((0.99 * ap, 0.99 * ad)), (jnp.zeros_like(ap), jnp.zeros_like(ad)))
        new = dict(
            z=[zi + ap * dzi for zi, dzi in zip(st["z"], dz)], s=st["s"] + ap * ds,
            su=su + ap[None] * dsu2, sl=sl + ap[None] * dsl2, sc=sc + ap * dsc2,
            lu=lu + ad[None] * dlu2, ll=ll + ad[None] * dll2, lc=lc + ad * dlc2,
        )
        finite = jnp.isfinite(new["s"]) & jnp.isfinite(gap(new))
        for zi in new["z"]:
            finite &= jnp.isfinite(zi)
        stopped = st["done"] | (st["iters"] >= max_it)
        keep = once(live, stopped | ~finite, jnp.ones_like(stopped))
        out = jax.tree_util.tree_map(lambda old, nw: jnp.where(keep, old, nw),
                                     {k: st[k] for k in new}, new)
        out["bad"] = st["bad"] | (~stopped & ~finite)
        out["iters"] = st["iters"] + (~keep).astype(jnp.int32)
        # Stop once the complementarity is within the tolerance: whether the dual residual
        # lets that bound the error is decided at the end (dual_slop), and if not, the
        # polish certifies the point with corrected multipliers (or at a vertex).
        out["done"] = st["done"] | ~finite | small_gap(out)
        return out

    def running(st):
        return ~st["done"] & (st["iters"] < max_it)

    state0["done"] = small_gap(state0)

    def finish(st):
        # The margin of the final point itself: min(1, smallest normalized slack of
        # w = wp + N z), a value the LP attains exactly, so never above the optimum (up to
        # round-off). The certificate is checked again with the slacks recomputed from z (the
        # carried slacks can drift in float32 on ill-conditioned problems).
        st = dict(st)
        bz = _bz(bcol, st["z"]) if d else jnp.zeros_like(hu)
        s_primal = jnp.minimum(jnp.minimum(jnp.min(hu - bz, axis=0), jnp.min(hl + bz, axis=0)), 1.0)
        s_ipm = st["s"]
        true_gap = (jnp.sum(jnp.abs(hu - bz - s_ipm[None]) * st["lu"]
                            + jnp.abs(hl + bz - s_ipm[None]) * st["ll"], axis=0)
                    + jnp.abs(1.0 - s_ipm) * st["lc"])
        scale = 1.0 + jnp.abs(s_primal)
        slop = dual_slop(st)
        conv = small_gap(st) & (gap(st) + slop <= tol * (1.0 + jnp.abs(s_ipm)))
        honest = (true_gap + slop <= 10 * tol * scale) & (jnp.abs(s_ipm - s_primal) <= 10 * tol * scale)
        st["s"] = s_primal
        return st, conv & honest & ~st["bad"]

    return state0, lambda data: functools.partial(step, *data), running, finish


def _polish(setup, st, tol, conv):
    """The final point's accuracy and certificate, after the interior point.

    1. :func:`_project_to_face`: the interior point is moved onto the face of the rows it
       identifies as active, where its margin is exact (to round-off) rather than within the
       gap, when that set is right (else the point stays).
    2. :func:`_dual_certificate`: the multipliers are corrected and weak duality bounds the
       optimum from above; the problem is certified when that bound is within the tolerance
       of the point's margin.
    3. :func:`_rescue`: the few problems that neither this nor the interior point's own
       certificate ``conv`` covers (a few per thousand) are gathered into a small batch and
       tried at the vertex the largest multipliers identify (:func:`_vertex`, a crossover
       with a KKT check).

    Returns the point ``z`` (every candidate is an exact primal point, so the margin stays a
    lower bound), the certificate flag ``(B,)`` (``conv`` included) and the (corrected where
    certified) multipliers ``(lu, ll, lc)``.
    """
    z, s_best = _project_to_face(setup, st)
    cert, dual_bound, corrected = _dual_certificate(setup, st, s_best, tol)
    z, certified, by_bound = _rescue(setup, st, tol, z, s_best, conv | cert, dual_bound)
    keep = cert | by_bound   # the corrected multipliers gave these problems' certificate
    multipliers = tuple(jnp.where(keep, new, st[k]) for new, k in zip(corrected, ("lu", "ll", "lc")))
    return z, certified, multipliers


def _slack_margin(setup, z):
    """``min(1, smallest normalized slack)`` of the point ``w = wp + N z``: the LP's ``s`` at
    ``z``, a value it attains exactly."""
    bz = _bz(setup["bcol"], z) if z else jnp.zeros_like(setup["hu"])
    return jnp.minimum(jnp.minimum(jnp.min(setup["hu"] - bz, axis=0),
                                   jnp.min(setup["hl"] + bz, axis=0)), 1.0)


def _project_to_face(setup, st):
    """The interior point moved onto the face of its active rows, where it is better.

    Near the optimum a row is active when its multiplier exceeds its slack (strict
    complementarity: an active row's multiplier is of order one and its slack of order
    ``mu``, an inactive row's the other way round). The least-norm step that makes every
    active row hold with equality solves the normal equations of those rows, regularized
    so that a face of dimension one or more (a dual-degenerate LP, as half of the screen's
    are) is still a well-posed system, and it is small, so the inactive rows keep their
    slack. The projected point is taken where its margin (recomputed from its ``z``, so
    exact) is larger. One ``(d+1)``-square system per problem: no sort, no gather, which a
    vertex crossover needs.

    Returns ``(z, s)``: the better point and its margin.
    """
    bcol, hu, hl = setup["bcol"], setup["hu"], setup["hl"]
    d = len(bcol)
    dtype = hu.dtype
    z0, s0 = st["z"], st["s"]   # _ipm's finish returns the margin of its own z
    if not d:
        return z0, s0
    bz0 = _bz(bcol, z0)
    gu, gl, gc = hu - bz0 - s0[None], hl + bz0 - s0[None], 1.0 - s0    # the rows' slacks at the point
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    mu = jnp.where(st["lu"] > gu, one, zero)
    ml = jnp.where(st["ll"] > gl, one, zero)
    mc = jnp.where(st["lc"] > gc, one, zero)
    mat, diag_max = _normal_matrix(bcol, mu, ml, mc)
    reg = 1e-6 * diag_max + jnp.finfo(dtype).tiny
    for a in range(d + 1):
        mat[a][a] = mat[a][a] + reg
    ru, rl = mu * gu, ml * gl
    rhs = _bty(bcol, ru - rl) + [jnp.sum(ru + rl, axis=0) + mc * gc]
    dx = _linalg.cholesky_solve(_linalg.cholesky(mat, reg), rhs)
    zf = [a + b for a, b in zip(z0, dx[:d])]
    sf = _slack_margin(setup, zf)
    better = jnp.isfinite(sf) & (sf > s0)
    for x in zf:
        better &= jnp.isfinite(x)
    return [jnp.where(better, a, b) for a, b in zip(zf, z0)], jnp.where(better, sf, s0)


def _dual_certificate(setup, st, s_best, tol):
    """An upper bound of the optimum from the interior point's multipliers, corrected.

    The interior point's multipliers satisfy ``A^T lam = c`` only to ~1e-5 in float32 (its
    normal equations are ill-conditioned near the optimum). They are corrected by the
    weighted least-norm step ``lam_j <- lam_j (1 + a_j . u)`` with
    ``(A^T diag(lam) A) u = c - A^T lam`` (twice): the weights keep the inactive rows'
    multipliers small, and the matrix is well conditioned (``lam``, not ``lam / slack``). Any
    ``lam >= 0`` with ``A^T lam = c`` bounds the optimum by ``h^T lam`` (weak duality); the
    residual left after the correction enters the bound through ``|x|``.

    Returns ``(cert, dual_bound, (lu, ll, lc))``: whether the bound is within
    ``10 * tol * (1 + |s_best|)`` of ``s_best``, the bound, and the corrected multipliers.
    """
    bcol, hu, hl = setup["bcol"], setup["hu"], setup["hl"]
    d = len(bcol)
    dtype = hu.dtype
    lu, ll, lc = st["lu"], st["ll"], st["lc"]
    for _ in range(2):
        mat, diag_max = _normal_matrix(bcol, lu, ll, lc)
        u = _linalg.cholesky_solve(_linalg.cholesky(mat, 1e-7 * diag_max + jnp.finfo(dtype).tiny),
                                   _dual_residual(bcol, lu, ll, lc))
        bu = _bz(bcol, u[:d]) if d else jnp.zeros_like(hu)
        lu = jnp.maximum(lu * (1.0 + bu + u[d][None]), 0.0)
        ll = jnp.maximum(ll * (1.0 - bu + u[d][None]), 0.0)
        lc = jnp.maximum(lc * (1.0 + u[d]), 0.0)
    rd2 = _dual_residual(bcol, lu, ll, lc)
    rz = jnp.sqrt(functools.reduce(jnp.add, [r * r for r in rd2[:d]], jnp.zeros_like(rd2[d])))
    slop = (rz * _z_norm_bound(hu, hl, setup["zmax"], setup["n_box"], s_best)
            + jnp.abs(rd2[d]) * (1.0 + jnp.abs(s_best)))
    dual_bound = (jnp.sum(lu * hu + ll * hl, axis=0) + lc) + slop
    return _within(dual_bound, s_best, tol), dual_bound, (lu, ll, lc)


def _within(dual_bound, s, tol):
    """Whether the upper bound ``dual_bound`` certifies ``s`` to ``10 * tol * (1 + |s|)``."""
    return jnp.isfinite(dual_bound) & (dual_bound - s <= 10 * tol * (1.0 + jnp.abs(s)))


# A chunk's uncertified problems are tried at a vertex in a batch of this fraction of the
# chunk (at least one problem): measured, a few per thousand need it.
RESCUE_FRACTION = 32


def _rescue(setup, st, tol, z, s_best, certified, dual_bound):
    """The uncertified problems of a chunk, tried at the vertex of their largest multipliers.

    They are gathered, ``B // RESCUE_FRACTION`` at a time (in their order; one round almost
    always suffices), into a small batch where :func:`_vertex` is solved; a vertex that
    passes its KKT check, or whose margin is better than ``s_best`` by more than its
    round-off, replaces the point, and the dual bound is checked again against its margin.
    Every such problem gets its round, and each one's arithmetic is its own (the batch's
    slots do not interact), so its answer does not depend on its chunk-mates. Problems whose
    balance is inconsistent (``INFEASIBLE``) are left out. Returns ``(z, certified,
    by_bound)``, the last flagging the problems certified here by the dual bound.
    """
    bcol = setup["bcol"]
    nb = setup["hu"].shape[-1]
    size = max(1, nb // RESCUE_FRACTION)
    need = ~certified & ~setup["inconsistent"]

    def one_round(carry):
        z, certified, by_bound, tried = carry
        todo = need & ~tried
        slots = _batching.running_first(todo)[:size]
        take = lambda x: jnp.take(x, slots, axis=-1)
        put = lambda x, new: x.at[slots].set(new, unique_indices=True)
        sub = dict(bcol=[take(c) for c in bcol], hu=take(setup["hu"]), hl=take(setup["hl"]))
        sub_st = dict(z=[take(x) for x in z], s=take(s_best), lu=take(st["lu"]),
                      ll=take(st["ll"]), lc=take(st["lc"]))
        zv, sv, ok, better = _vertex(sub, sub_st, tol)
        mine = take(todo)
        use = mine & (ok | better)
        z = [put(x, jnp.where(use, a, take(x))) for x, a in zip(z, zv)]
        bound = mine & ~ok & better & _within(take(dual_bound), sv, tol)
        return (z, put(certified, take(certified) | (mine & ok) | bound),
                put(by_bound, take(by_bound) | bound), put(tried, take(tried) | mine))
    none = jnp.zeros_like(certified)
    z, certified, by_bound, _ = jax.lax.while_loop(
        lambda carry: jnp.any(need & ~carry[3]), one_round, (z, certified, none, none))
    return z, certified, by_bound


def _vertex(setup, st, tol):
    """Crossover to the vertex that the interior point identifies, with a KKT check.

    The ``d + 1`` rows with the largest multipliers are taken as the active set; the vertex
    where they hold with equality is solved exactly (a ``(d+1)``-square system), and its
    multipliers from the transposed system. The vertex passes (``ok``) when it is primal
    feasible (its ``s`` equals its smallest normalized slack, to round-off) and its
    multipliers are non-negative: then it satisfies the KKT conditions and is optimal,
    whatever the accuracy the interior point reached. Returns ``(z_v, s_v, ok, better)``:
    the vertex, its margin, the check, and whether its margin beats ``st["s"]`` by more than
    its own round-off (both are exact primal points).
    """
    bcol, hu, hl = setup["bcol"], setup["hu"], setup["hl"]
    d = len(bcol)
    p, nb = hu.shape
    dtype = hu.dtype
    # The LP's rows [B_i, 1] (upper limits), [-B_i, 1] (lower limits), [0, 1] (the cap), as a
    # list of d + 1 columns of shape (2p + 1, B), and their right-hand sides.
    ones = jnp.ones((1, nb), dtype)
    cols = [jnp.concatenate([c, -c, jnp.zeros((1, nb), dtype)], axis=0) for c in bcol]
    cols.append(jnp.ones((2 * p + 1, nb), dtype))
    rhs = jnp.concatenate([hu, hl, ones], axis=0)  # (2p+1, B)
    lam = jnp.concatenate([st["lu"], st["ll"], st["lc"][None]], axis=0)
    _, idx = jax.lax.top_k(lam.T, d + 1)  # (B, d+1): the rows of the largest multipliers
    idx = idx.T  # (d+1, B)
    pick = lambda x: jnp.take_along_axis(x, idx, axis=0)  # (2p+1, B) -> (d+1, B)
    act_cols = [pick(c) for c in cols]  # act[i][j] = act_cols[j][i]
    act = [[act_cols[j][i] for j in range(d + 1)] for i in range(d + 1)]
    act_t = [[act_cols[i][j] for j in range(d + 1)] for i in range(d + 1)]
    h_act = pick(rhs)
    h_rows = [h_act[i] for i in range(d + 1)]
    c = [jnp.zeros((nb,), dtype)] * d + [jnp.ones((nb,), dtype)]
    x = _linalg.gauss_solve(act, h_rows)
    lam_act = _linalg.gauss_solve(act_t, c)
    zv = x[:d]
    s_v = _slack_margin(setup, zv)
    s_ipm = st["s"]
    scale = 1.0 + jnp.abs(s_v)

    def max_abs(vals):
        return functools.reduce(jnp.maximum, [jnp.abs(v) for v in vals])

    def dot(row, vec):
        return functools.reduce(jnp.add, [a * v for a, v in zip(row, vec)])
    resid_p = max_abs([dot(act[i], x) - h_rows[i] for i in range(d + 1)])
    resid_d = max_abs([dot(act_t[i], lam_act) - c[i] for i in range(d + 1)])
    all_finite = lambda vals: functools.reduce(jnp.logical_and, [jnp.isfinite(v) for v in vals])
    finite = all_finite(x) & all_finite(lam_act) & jnp.isfinite(s_v)
    # The vertex's own margin is computed in the working precision from B z: where the vertex
    # is far out (a nearly singular active set gives a huge z), cancellation leaves it only
    # accurate to round_v, and it must beat the interior point's by more than that to be
    # taken (otherwise round-off alone decides, and the answer would jump by ulps of |B z|).
    eps = jnp.finfo(dtype).eps
    bz_mag = functools.reduce(jnp.add, [jnp.abs(c) * jnp.abs(za)[None]
                                        for c, za in zip(bcol, zv)]) if d else jnp.zeros_like(hu)
    # (maxima over the rows written out: a max-reduction over the leading axis is a slow
    # kernel on XLA's CPU backend)
    row_max = lambda x: functools.reduce(jnp.maximum, [x[i] for i in range(x.shape[0])])
    round_v = 4 * (d + 1) * eps * (row_max(jnp.maximum(jnp.abs(hu), jnp.abs(hl)))
                                   + row_max(bz_mag))
    # KKT at the vertex, with the multipliers' round-off accounted for: for any feasible point,
    # s - s_v = -sum_j lam_j slack_j, so a negative multiplier can lose at most |lam_j| times
    # the largest slack its row can have at a point with s >= s_v (upper and lower slacks of
    # one limit add up to hu + hl - 2 s; the cap's slack is 1 - s).
    reach = jnp.maximum(hu + hl - 2.0 * s_v[None], 0.0)
    reach_act = pick(jnp.concatenate([reach, reach, jnp.maximum(1.0 - s_v, 0.0)[None]], axis=0))
    loss = functools.reduce(jnp.add, [jnp.maximum(-lam_act[i], 0.0) * reach_act[i]
                                      for i in range(d + 1)])
    ok = finite & (jnp.abs(s_v - x[d]) <= 10 * tol * scale) & (s_v >= s_ipm - tol * scale)
    ok &= (loss <= 10 * tol * scale) & (resid_p <= 10 * tol * scale)
    ok &= resid_d <= 10 * tol
    better = finite & (s_v - round_v >= s_ipm)
    return zv, s_v, ok, better


def _multipliers(setup, G, JT, pu, pl):
    """Equality multipliers ``y`` from stationarity in ``w``: ``G^T y = -d/dw sum pi g``.

    Solved through the normalized balance: ``G^T = sigma_w^{-1} G_n^T row_scale`` with
    ``G_n^T = q1 R``, so ``y = -row_scale^{-1} R^{-1} q1^T (sigma_w * d/dw ...)``.
    """
    sigma = setup["sigma"]
    n = JT.shape[0]
    c = (pl - pu) / sigma  # d g / d v for each row, summed over both sides, (p, B)
    gw = (jnp.sum(JT * c[:n, None, :], axis=0) + c[n:]) * sigma[n:]  # (m, B), u units
    qtg = jnp.sum(setup["q1"] * gw[:, None, :], axis=0)  # (6, B)
    return -_linalg.solve_upper(setup["R"], qtg, setup["rank_tol"]) / setup["row_scale"]


def _lagrangian(data, w, pu, pl, y):
    """The data-dependent part of the Lagrangian at fixed primal and dual values.

    ``data`` holds batch-last arrays ``G, JT, lo, hi, wext, toff``; the optimal value's
    derivative with respect to the data equals this function's (envelope theorem).
    """
    G, JT, lo, hi, wext, toff = data
    n = JT.shape[0]
    sigma = _row_scales(lo, hi, n)
    v = jnp.concatenate([jnp.sum(JT * w[None], axis=1) + toff, w], axis=0)
    value = jnp.sum(pu * (hi - v) / sigma + pl * (v - lo) / sigma, axis=0)
    return value + jnp.sum(y * (jnp.sum(G * w[None], axis=1) + wext), axis=0)


# ---------------------------------------------------------------------------------------------
# Batch plumbing: broadcast, flatten, chunk, transpose to batch-last and back.


def _default_tol(dtype):
    return 1e-10 if dtype == jnp.float64 else 1e-5


def _prepare(problem: GraspProblem):
    batch, m, n = validate(problem)
    dtype = jnp.result_type(*[getattr(problem, f) for f in
                              ("grasp_matrix", "jacobian_t", "torque_lo", "torque_hi",
                               "wrench_lo", "wrench_hi", "external_wrench")])
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    dtype = jax.dtypes.canonicalize_dtype(dtype)

    def bc(x, trailing):
        return jnp.broadcast_to(jnp.asarray(x, dtype), batch + trailing)

    toff = problem.torque_offset
    arrays = (
        bc(problem.grasp_matrix, (6, m)),
        bc(problem.jacobian_t, (n, m)),
        bc(problem.torque_lo, (n,)), bc(problem.torque_hi, (n,)),
        bc(problem.wrench_lo, (m,)), bc(problem.wrench_hi, (m,)),
        bc(problem.external_wrench, (6,)),
        bc(jnp.zeros((n,), dtype) if toff is None else toff, (n,)),
    )
    return batch, m, n, dtype, arrays


def _to_chunks(x, n_chunks, chunk):
    """``(N, ...)`` -> ``(n_chunks, ..., chunk)`` (batch-last inside each chunk), padded."""
    total = n_chunks * chunk
    pad = total - x.shape[0]
    if pad:
        x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])], axis=0)
    x = x.reshape((n_chunks, chunk) + x.shape[1:])
    return jnp.moveaxis(x, 1, -1)


def _from_chunks(x, total):
    """``(n_chunks, ..., chunk)`` -> ``(total, ...)``."""
    x = jnp.moveaxis(x, -1, 1)
    x = x.reshape((-1,) + x.shape[2:])
    return x[:total]


def _sanitize(G, JT, tlo, thi, wlo, whi, wext, toff):
    """Flags invalid problems (NaN/inf, lo > hi) and replaces their data by a harmless one.

    Batch-first (flat batch ``(N, ...)``), applied once to the whole batch before it is cut
    into chunks: inside a chunk, XLA's CPU fusion would repeat the cleaning (a chain of
    selects per element) in every consumer of each array.
    """
    def bad_any(x):
        return jnp.any(~jnp.isfinite(x).reshape(x.shape[0], -1), axis=1)
    invalid = functools.reduce(jnp.logical_or, [bad_any(x) for x in
                                                (G, JT, tlo, thi, wlo, whi, wext, toff)])
    if tlo.shape[-1]:
        invalid |= jnp.any(tlo > thi, axis=-1)
    invalid |= jnp.any(wlo > whi, axis=-1)
    m = G.shape[-1]
    eye = jnp.tile(jnp.eye(6, dtype=G.dtype), (1, m // 6))

    def fix(x, safe):
        flag = invalid.reshape(invalid.shape + (1,) * (x.ndim - 1))
        return jnp.where(flag, safe, jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0))
    G = fix(G, eye)
    JT = fix(JT, 0.0)
    tlo, thi = fix(tlo, -1.0), fix(thi, 1.0)
    wlo, whi = fix(wlo, -1.0), fix(whi, 1.0)
    return invalid, G, JT, tlo, thi, wlo, whi, fix(wext, 0.0), fix(toff, 0.0)


def _chunk_setup(arrays):
    """``(inputs, setup)`` of one chunk (batch-last, data cleaned by :func:`_sanitize`)."""
    # The chunk's slice of the batch, copied out once (_linalg.materialized): consumers that
    # read it through the loop's dynamic slice are not vectorized by XLA's CPU backend.
    inputs = _linalg.materialized(arrays)
    invalid, G, JT, tlo, thi, wlo, whi, wext, toff = inputs
    lo = jnp.concatenate([tlo, wlo], axis=0)
    hi = jnp.concatenate([thi, whi], axis=0)
    return inputs, _setup(G, JT, lo, hi, wext, toff)


def _chunk_solve(opts, tol, arrays):
    """The LP on one chunk (batch-last, data cleaned by :func:`_sanitize`). Returns the
    primal-dual solution and status."""
    inputs, setup = _chunk_setup(arrays)
    st, conv = _ipm(setup, opts, tol)
    return _chunk_answer(tol, inputs, setup, st, conv)


def _chunk_answer(tol, inputs, setup, st, conv):
    """The answers of one chunk from the interior point's final state ``st`` and
    certificate ``conv``: the polish, then margins, wrenches, torques, statuses and the
    multipliers of the JVP rule."""
    invalid, G, JT, tlo, thi, wlo, whi, wext, toff = inputs
    z, conv, (lu, ll, lc) = _polish(setup, st, tol, conv)
    st["lu"], st["ll"], st["lc"] = lu, ll, lc
    st["s"] = _slack_margin(setup, z)
    torques, w = _limit_values(setup, _bz(setup["bcol"], z) if z else None)
    y = _multipliers(setup, G, JT, st["lu"], st["ll"])
    floor = jnp.finfo(w.dtype).min
    infeasible = setup["inconsistent"] & ~invalid
    status = jnp.where(conv, Status.CONVERGED, Status.MAX_ITERATIONS)
    status = jnp.where(st["bad"] & ~conv, Status.NUMERICAL_ERROR, status)
    status = jnp.where(setup["rank_deficient"], Status.RANK_DEFICIENT, status)
    status = jnp.where(infeasible, Status.INFEASIBLE, status)
    status = jnp.where(invalid, Status.INVALID_INPUT, status).astype(jnp.int32)
    unusable = invalid | infeasible
    margin = jnp.where(unusable, floor, st["s"])
    zero_p = jnp.zeros_like(st["lu"])
    pu = jnp.where(unusable, zero_p, st["lu"])
    pl = jnp.where(unusable, zero_p, st["ll"])
    y = jnp.where(unusable, 0.0, y)
    return margin, w, torques, status, st["iters"], pu, pl, y


def _smooth_newton(setup, z0, temperature, opts: SolverOptions, tol):
    """Maximizes the soft minimum ``-T log sum_j exp(-g_j / T)`` of the normalized slacks.

    The entries ``g_j`` are the upper and lower normalized slacks of every limit and the
    constant ``1`` (the cap ``s <= 1``). Newton's method with a small backtracking search over
    ``z``, started at the LP solution; returns the value and the softmax weights of the
    upper and lower rows, which play the part of the LP's multipliers in the gradient.
    """
    bcol, hu, hl = setup["bcol"], setup["hu"], setup["hl"]
    d = len(bcol)
    T = jnp.asarray(temperature, hu.dtype)
    barrier = jax.lax.optimization_barrier

    def value(z):
        bz = _bz(bcol, z)
        gu, gl = (hu - bz, hl + bz) if d else (hu, hl)
        gmin = jnp.minimum(jnp.minimum(jnp.min(gu, axis=0), jnp.min(gl, axis=0)), 1.0)
        eu, el = jnp.exp(-(gu - gmin[None]) / T), jnp.exp(-(gl - gmin[None]) / T)
        ec = jnp.exp(-(1.0 - gmin) / T)
        zsum = jnp.sum(eu, axis=0) + jnp.sum(el, axis=0) + ec
        return gmin - T * jnp.log(zsum), eu / zsum[None], el / zsum[None]

    if d == 0:
        return (z0,) + value(z0)

    def body(carry):
        z, f, pu, pl, lm, it, done = carry
        grad = _bty(bcol, pl - pu)
        wsum = pu + pl
        mat = [[None] * d for _ in range(d)]
        for a in range(d):
            wa = bcol[a] * wsum
            for b in range(a, d):
                mat[a][b] = mat[b][a] = (jnp.sum(wa * bcol[b], axis=0) - grad[a] * grad[b]) / T
        diag_max = functools.reduce(jnp.maximum, [mat[i][i] for i in range(d)])
        floor = 1e-12 * diag_max + jnp.finfo(hu.dtype).tiny
        for a in range(d):  # Levenberg-Marquardt damping, adapted below
            mat[a][a] = mat[a][a] + lm * diag_max + floor
        dz = barrier(_linalg.cholesky_solve(_linalg.cholesky(mat, floor), grad))
        decrement = functools.reduce(jnp.add, [g * x for g, x in zip(grad, dz)])
        best = (z, f, pu, pl)
        for alpha in (1.0, 0.5, 0.25, 0.125):
            zt = [zi + alpha * di for zi, di in zip(z, dz)]
            ft, put, plt = value(zt)
            better = jnp.isfinite(ft) & (ft > best[1])
            best = jax.tree_util.tree_map(lambda new, old: jnp.where(better, new, old),
                                          (zt, ft, put, plt), best)
        improved = best[1] > f
        zn, fn, pun, pln = jax.tree_util.tree_map(
            lambda new, old: jnp.where(done, old, new), best, (z, f, pu, pl))
        lm = jnp.where(improved, jnp.maximum(lm * 0.25, 1e-12), lm * 16.0)
        done = done | (decrement <= tol * (1.0 + jnp.abs(fn))) | (lm > 1e8)
        return zn, fn, pun, pln, lm, it + 1, done

    def cond(carry):
        return (carry[5] < opts.newton_iterations) & ~jnp.all(carry[6])

    f0, pu0, pl0 = value(z0)
    nb = hu.shape[1]
    lm0 = jnp.full((nb,), 1e-6, hu.dtype)
    carry = (z0, f0, pu0, pl0, lm0, jnp.array(0, jnp.int32), jnp.zeros((nb,), bool))
    z, f, pu, pl, _, _, _ = jax.lax.while_loop(cond, body, carry)
    return z, f, pu, pl


def _chunk_smooth(opts, tol, temperature, arrays):
    """The smooth margin on one chunk (batch-last); same inputs and outputs as
    :func:`_chunk_solve`."""
    invalid, G, JT, tlo, thi, wlo, whi, wext, toff = _linalg.materialized(arrays)
    lo = jnp.concatenate([tlo, wlo], axis=0)
    hi = jnp.concatenate([thi, whi], axis=0)
    setup = _setup(G, JT, lo, hi, wext, toff)
    st, conv = _ipm(setup, opts, tol)
    z, value, pu, pl = _smooth_newton(setup, st["z"], temperature, opts, tol)
    torques, w = _limit_values(setup, _bz(setup["bcol"], z))
    y = _multipliers(setup, G, JT, pu, pl)
    infeasible = setup["inconsistent"] & ~invalid
    unusable = invalid | infeasible
    status = jnp.where(setup["rank_deficient"], Status.RANK_DEFICIENT, Status.CONVERGED)
    status = jnp.where(infeasible, Status.INFEASIBLE, status)
    status = jnp.where(invalid, Status.INVALID_INPUT, status).astype(jnp.int32)
    value = jnp.where(unusable, jnp.finfo(w.dtype).min, value)
    pu = jnp.where(unusable, 0.0, pu)
    pl = jnp.where(unusable, 0.0, pl)
    y = jnp.where(unusable, 0.0, y)
    return value, w, torques, status, st["iters"], pu, pl, y


def _run_chunked(fn, arrays, chunk_size):
    """Applies ``fn`` (batch-last chunk -> tuple of batch-last outputs) over a flat batch."""
    total = arrays[0].shape[0]
    chunk = max(1, min(int(chunk_size), total))
    n_chunks = -(-total // chunk)
    chunked = tuple(_to_chunks(a, n_chunks, chunk) for a in arrays)
    if n_chunks == 1:
        outs = fn(tuple(a[0] for a in chunked))
        outs = tuple(o[None] for o in outs)
    else:
        outs = jax.lax.map(fn, chunked)
    return tuple(_from_chunks(o, total) for o in outs)


# The LP on chunks of at most this many problems (the CPU's) packs the slow problems of all
# chunks together (_run_packed); larger chunks (accelerators') shrink inside each chunk.
PACK_MAX_CHUNK = 2048


def _run_packed(opts, tol, arrays, chunk_size):
    """:func:`_chunk_solve` over the flat batch, the slow tail of every chunk finished together.

    Each chunk is set up and iterates whole (at least ``opts.compact_after`` times) until no
    more than half of its problems still run; then, round by round, the problems still
    running in all the chunks are packed into full chunks (in their order, by a prefix sum),
    each of which iterates until half of it still runs (the last round, when they fit in one
    chunk, until every one has stopped), and each chunk's answers are finished from the
    final states. On a CPU an iteration costs more per problem in a small batch than in a
    chunk of 512, so the few problems that need more iterations than most (6% more than 7,
    the slowest 13) are best finished in full chunks. Each problem runs
    the same iterations as in :func:`_chunk_solve`, and no problem's arithmetic involves its
    chunk-mates or its slot, so the answers do not depend on how a batch is split across
    threads (tested bit for bit); against :func:`_chunk_solve`, whose tail runs in a batch of
    another size compiled apart, float32 round-off can differ. The setup and state of the whole
    batch (of a thread's part, of a device's slice) are held at once, about 3 KB per problem
    in float32 with two grips, against one chunk's in :func:`_chunk_solve`.
    """
    total = arrays[0].shape[0]
    chunk = max(1, min(int(chunk_size), total))
    n_chunks = -(-total // chunk)
    n = n_chunks * chunk
    chunked = tuple(_to_chunks(a, n_chunks, chunk) for a in arrays)
    max_it = opts.max_iterations
    leave = chunk // 2

    def running(st):
        return ~st["done"] & (st["iters"] < max_it)

    def first(ch):
        _, setup = _chunk_setup(ch)
        state0, make_step, run, _ = _ipm_parts(setup, opts, tol)
        st = _batching.iterate(make_step(_iteration_data(setup)), run, state0,
                               at_least=opts.compact_after, while_more_than=leave)
        setup = {k: v for k, v in setup.items() if k != "n_box"}   # (a static int)
        return setup, st
    setups, sts = jax.lax.map(first, chunked)          # leaves (n_chunks, ..., chunk)
    n_box = arrays[1].shape[-1]   # m: G is (N, 6, m)

    # The slow problems' data and states as rows (batch-first), gathered chunk by chunk.
    rows = lambda t: jax.tree_util.tree_map(
        lambda x: jnp.moveaxis(x, -1, 1).reshape((n,) + x.shape[1:-1]), t)
    cols = lambda t: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), t)
    data = rows((_iteration_data(setups), setups["zmax"]))
    st = rows(sts)
    st["done"] = st["done"] | (jnp.arange(n) >= total)   # the padding needs no iterations

    def iterate_rows(ids, st, keep):
        # the problems `ids` (a chunk of their rows) iterate until at most `keep` of them run.
        # (Every iteration runs in a batch of one chunk's size: a batch of another size is
        # compiled apart and rounds differently, and which problems reach such a batch would
        # depend on how a call is split across threads.)
        take = lambda t: cols(jax.tree_util.tree_map(lambda x: jnp.take(x, ids, axis=0), t))
        (bcol, hu, hl), zmax = take(data)
        _, make_step, run, _ = _ipm_parts(
            dict(bcol=bcol, hu=hu, hl=hl, zmax=zmax, n_box=n_box), opts, tol)
        out = _batching.iterate(make_step((bcol, hu, hl)), run, take(st), while_more_than=keep)
        return jax.tree_util.tree_map(
            lambda x, y: x.at[ids].set(jnp.moveaxis(y, -1, 0), unique_indices=True), st, out)

    def one_round(st):
        slow = running(st)
        order = _batching.running_first(slow)
        n_slow = jnp.sum(slow.astype(jnp.int32))
        # each chunk of the round iterates until at most half of it runs; the last round (all
        # running problems in one chunk) to the end. The round's first chunk is full, so every
        # round makes progress.
        keep = jnp.where(n_slow <= chunk, 0, leave)
        return jax.lax.fori_loop(
            0, (n_slow + chunk - 1) // chunk,
            lambda j, st: iterate_rows(jax.lax.dynamic_slice_in_dim(order, j * chunk, chunk),
                                       st, keep), st)
    st = jax.lax.while_loop(lambda st: jnp.any(running(st)), one_round, st)
    sts = jax.tree_util.tree_map(
        lambda x: jnp.moveaxis(x.reshape((n_chunks, chunk) + x.shape[1:]), 1, -1), st)

    def last(args):
        ch, setup, st = args
        setup = dict(setup, n_box=n_box)
        _, _, _, finish = _ipm_parts(setup, opts, tol)
        st, conv = finish(st)
        return _chunk_answer(tol, _linalg.materialized(ch), setup, st, conv)
    outs = jax.lax.map(last, (chunked, setups, sts))
    return tuple(_from_chunks(o, total) for o in outs)


def _run_sharded(fn, arrays, chunk_size, run_chunked=None):
    """``run_chunked`` (default :func:`_run_chunked`) spread over every local device.

    ``arrays`` is any pytree of arrays sharing the leading (flat batch) axis. Each device
    solves a contiguous slice of the batch in its own chunks; problems are independent and
    each one's arithmetic does not depend on its neighbours, so the answers are those of one
    device. With one device this is ``run_chunked`` itself.
    """
    run_chunked = _run_chunked if run_chunked is None else run_chunked
    devices = jax.local_devices()
    nd = len(devices)
    total = jax.tree_util.tree_leaves(arrays)[0].shape[0]
    if nd == 1 or total < 2 * nd:
        return run_chunked(fn, arrays, chunk_size)
    per = -(-total // nd)
    arrays = _batching.pad_batch(arrays, per * nd)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    sharded = jax.shard_map(lambda a: run_chunked(fn, a, chunk_size), mesh=mesh,
                            in_specs=(spec,), out_specs=spec, check_vma=False)
    return jax.tree_util.tree_map(lambda o: o[:total], sharded(arrays))


def _to_batch_last(arrays):
    return tuple(jnp.moveaxis(a, 0, -1) for a in arrays)


def _envelope_tangent(flat_primals, flat_tangents, w, pu, pl, y):
    """``dV`` for tangents of the flat (batch-first) data, at fixed primal-dual solution."""
    def lag(G, JT, tlo, thi, wlo, whi, wext, toff):
        # Invalid problems have zero multipliers; clean their data so that 0 * NaN cannot
        # leak into the tangent.
        G, JT, tlo, thi, wlo, whi, wext, toff = (
            jnp.where(jnp.isfinite(x), x, 0.0) for x in (G, JT, tlo, thi, wlo, whi, wext, toff))
        lo = jnp.concatenate([tlo, wlo], axis=-1)
        hi = jnp.concatenate([thi, whi], axis=-1)
        data = _to_batch_last((G, JT, lo, hi, wext, toff))
        return _lagrangian(data, *_to_batch_last((w, pu, pl, y)))
    consts = [jax.lax.stop_gradient(x) for x in (w, pu, pl, y)]
    w, pu, pl, y = consts
    _, dv = jax.jvp(lag, tuple(flat_primals), tuple(flat_tangents))
    return dv


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _solve_flat(opts: SolverOptions, temperature, G, JT, tlo, thi, wlo, whi, wext, toff):
    tol = opts.tolerance if opts.tolerance is not None else _default_tol(G.dtype)
    if backend_of(opts) == "native":
        native = lambda fn, arrays, chunk: _native.margin_lp(
            *arrays, max_steps=opts.max_steps, tol=tol, threads=opts.threads,
            temperature=temperature, newton_iterations=opts.newton_iterations)
        arrays = (G, JT, tlo, thi, wlo, whi, wext, toff)
        if opts.shard:
            return _run_sharded(None, arrays, 1, native)
        return native(None, arrays, 1)
    if temperature is None:
        fn = functools.partial(_chunk_solve, opts, tol)
    else:
        fn = functools.partial(_chunk_smooth, opts, tol, float(temperature))
    chunk = chunk_size_of(opts)
    run_chunked = _run_chunked
    if temperature is None and chunk <= PACK_MAX_CHUNK and opts.compact_after < opts.max_iterations:
        run_chunked = lambda fn, arrays, chunk: (
            _run_packed(opts, tol, arrays, chunk) if arrays[0].shape[0] >= 2 * chunk
            else _run_chunked(fn, arrays, chunk))
    arrays = _sanitize(G, JT, tlo, thi, wlo, whi, wext, toff)
    if opts.shard:
        outs = _run_sharded(fn, arrays, chunk, run_chunked)
    else:
        outs = run_chunked(fn, arrays, chunk)
    margin, w, torques, status, iters, pu, pl, y = outs
    return margin, w, torques, status, iters, pu, pl, y


@functools.partial(jax.jit, static_argnums=(0, 1))
def _solve_flat_jit(opts: SolverOptions, temperature, *flat):
    """:func:`_solve_flat` without the multipliers, which only its JVP rule uses: when no
    derivative is taken, XLA then never computes them (nor moves them back to batch-first)."""
    return _solve_flat(opts, temperature, *flat)[:5]


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _solve_flat_native_jit(opts: SolverOptions, temperature, threads, *flat):
    """:func:`_solve_flat_jit` for the native kernel, whose thread count is compiled into the
    call: ``threads`` is a static argument of its own (``SolverOptions`` leaves it out of its
    identity, so ``opts`` alone would let a later call reuse another count's program)."""
    return _solve_flat(dataclasses.replace(opts, threads=threads), temperature, *flat)[:5]


def _solve_flat_threaded(opts: SolverOptions, temperature, flat):
    """:func:`_solve_flat_jit` on the flat batch, split across host threads where that helps
    (:func:`jaxstab._batching.threaded`: concrete input, one CPU device, several cores). The
    native kernel splits the batch over the cores itself."""
    if backend_of(opts) == "native":
        threads = _native.default_threads() if opts.threads is None else int(opts.threads)
        return _solve_flat_native_jit(opts, temperature, threads, *flat)
    return _batching.threaded(lambda fl: _solve_flat_jit(opts, temperature, *fl), flat,
                              chunk_size_of(opts), opts.threads)


def _zero_tangent(x):
    if jnp.issubdtype(x.dtype, jnp.integer):
        return np.zeros(x.shape, dtype=jax.dtypes.float0)
    return jnp.zeros_like(x)


@_solve_flat.defjvp
def _solve_flat_jvp(opts, temperature, primals, tangents):
    outs = _solve_flat(opts, temperature, *primals)
    margin, w, torques, status, iters, pu, pl, y = outs
    dmargin = _envelope_tangent(primals, tangents, w, pu, pl, y)
    tangent_out = (dmargin,) + tuple(_zero_tangent(o) for o in outs[1:])
    return outs, tangent_out


def solve_margin(problem: GraspProblem, *, certify: bool = False,
                 options: Optional[SolverOptions] = None) -> MarginSolution:
    r"""Solves a batch of grasp-margin LPs.

    For every problem of the batch, with ``r = (hi - lo) / 2`` for each limit::

        margin = max s  over (w, s)
                 s.t.   G w + w_ext = 0
                        tau_lo + s r_tau <= J^T w + tau_offset <= tau_hi - s r_tau
                        w_lo   + s r_w   <= w                  <= w_hi   - s r_w
                        s <= 1

    Args:
      problem: a :class:`GraspProblem` of any batch shape ``(...)``.
      certify: re-solve with HiGHS (exact simplex, float64) every problem whose ``|margin|``
        is below ``options.certify_tolerance``, and every problem not ``CONVERGED`` whose
        margin is below it, and use HiGHS's answer for those (status ``CERTIFIED``), so that
        every verdict equals the exact LP's. (A margin at or above the tolerance is the value
        of a feasible point whatever the status, so its stable verdict is already exact.)
        Needs concrete (not traced) input; its replaced margins carry no gradient.
      options: :class:`SolverOptions`; ``None`` for the defaults.

    Returns:
      A :class:`MarginSolution`. ``jax.grad`` of ``margin`` with respect to the problem's
      fields gives the envelope-theorem gradient ``dL/d data`` at the optimal primal and dual
      solution (a subgradient where the optimum is not unique); ``wrenches`` and ``torques``
      carry no gradient.

    Raises:
      ValueError: called eagerly on a problem with wrong shapes, NaN or infinite values, or
        ``lo > hi`` (the message names the field). Inside ``jit`` the same input gives status
        ``INVALID_INPUT`` and finite outputs.

    Edge cases: a zero external wrench is an ordinary problem; a single grip (``k = 1``)
    determines ``w`` from the balance, so the margin is the tightest normalized slack of that
    ``w``; a rank-deficient grasp matrix gives ``RANK_DEFICIENT`` (a lower bound) or
    ``INFEASIBLE``; a limit of zero width caps the margin at ``0`` (see module docstring).
    """
    opts = options if options is not None else SolverOptions()
    if backend_of(opts) == "native" and _batching.is_concrete(problem):
        return _solve_native_eager(problem, opts, certify)
    batch, m, n, dtype, arrays = _prepare(problem)
    total = int(np.prod(batch)) if batch else 1
    flat = tuple(a.reshape((total,) + a.shape[len(batch):]) for a in arrays)
    if total == 0:
        z = jnp.zeros(batch, dtype)
        zi = jnp.zeros(batch, jnp.int32)
        return MarginSolution(z, z.astype(bool), jnp.zeros(batch + (m,), dtype),
                              jnp.zeros(batch + (n,), dtype), zi, zi)
    margin, w, torques, status, iters = _solve_flat_threaded(opts, None, flat)
    margin, w, torques, status, iters = (
        margin.reshape(batch), w.reshape(batch + (m,)), torques.reshape(batch + (n,)),
        status.reshape(batch), iters.reshape(batch))
    if certify:
        margin, w, torques, status = _certify(problem, arrays, margin, w, torques, status, opts)
    stable = ((margin >= 0) & (status != int(Status.INVALID_INPUT))
              & (status != int(Status.INFEASIBLE)))
    return MarginSolution(margin=margin, stable=stable, wrenches=w, torques=torques,
                          status=status, iterations=iters)


# The eager native path pads each call's batch to a power of two (at least NATIVE_MIN_BUCKET,
# the padding costs no solve) and cuts batches above NATIVE_MAX_CALL into calls of that size,
# so a long-lived process compiles one small program per bucket, at most a dozen.
NATIVE_MIN_BUCKET = 64
NATIVE_MAX_CALL = 65536


def native_bucket(total: int) -> int:
    """The padded batch size of an eager native call of ``total`` problems."""
    return max(NATIVE_MIN_BUCKET, 1 << max(0, int(total) - 1).bit_length())


@functools.partial(jax.jit, static_argnums=(0, 1))
def _native_jit(opts: SolverOptions, threads, count, *flat):
    """The native solve of one padded batch, without the multipliers (only the JVP rule,
    which runs the traced path, reads them). ``threads`` is a static argument of its own:
    ``SolverOptions`` leaves it out of its identity."""
    opts = dataclasses.replace(opts, threads=threads)
    tol = opts.tolerance if opts.tolerance is not None else _default_tol(flat[0].dtype)
    return _native.margin_lp(*flat, max_steps=opts.max_steps, tol=tol, threads=threads,
                             count=count)[:5]


def _prepare_host(problem: GraspProblem):
    """:func:`_prepare` in numpy, for concrete input: no per-shape XLA program is compiled."""
    batch, m, n = validate(problem)
    fields = [np.asarray(getattr(problem, f)) for f in
              ("grasp_matrix", "jacobian_t", "torque_lo", "torque_hi", "wrench_lo",
               "wrench_hi", "external_wrench")]
    dtype = np.result_type(*fields)
    if not np.issubdtype(dtype, np.floating):
        dtype = np.dtype(jnp.result_type(float))
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(dtype))
    toff = problem.torque_offset
    fields.append(np.zeros((n,), dtype) if toff is None else np.asarray(toff))
    trailing = ((6, m), (n, m), (n,), (n,), (m,), (m,), (6,), (n,))
    total = int(np.prod(batch)) if batch else 1
    flat = tuple(np.broadcast_to(f.astype(dtype, copy=False), batch + t).reshape((total,) + t)
                 for f, t in zip(fields, trailing))
    return batch, m, n, dtype, flat


def _solve_native_eager(problem: GraspProblem, opts: SolverOptions, certify: bool):
    """:func:`solve_margin` on concrete input with the native kernel: host-side preparation,
    one compiled call per bucket of batch sizes (:func:`native_bucket`)."""
    batch, m, n, dtype, flat = _prepare_host(problem)
    total = flat[0].shape[0]
    threads = _native.default_threads() if opts.threads is None else int(opts.threads)
    parts = []
    for start in range(0, total, NATIVE_MAX_CALL):
        piece = [a[start:start + NATIVE_MAX_CALL] for a in flat]
        k = piece[0].shape[0]
        size = native_bucket(k)
        if size > k:
            piece = [np.concatenate([a, np.zeros((size - k,) + a.shape[1:], a.dtype)]) for a in piece]
        outs = _native_jit(opts, threads, np.int32(k), *piece)
        parts.append([np.asarray(o)[:k] for o in outs])
    if parts:
        margin, w, torques, status, iters = (np.concatenate(p) for p in zip(*parts))
    else:
        margin, w, torques = (np.zeros((0,) + t, dtype) for t in ((), (m,), (n,)))
        status, iters = np.zeros(0, np.int32), np.zeros(0, np.int32)
    margin, w, torques, status, iters = (
        margin.reshape(batch), w.reshape(batch + (m,)), torques.reshape(batch + (n,)),
        status.reshape(batch), iters.reshape(batch))
    if certify:
        arrays = tuple(a.reshape(batch + a.shape[1:]) for a in flat)
        margin, w, torques, status = (np.asarray(x) for x in _certify(
            problem, arrays, jnp.asarray(margin), jnp.asarray(w), jnp.asarray(torques),
            jnp.asarray(status), opts))
    stable = ((margin >= 0) & (status != int(Status.INVALID_INPUT))
              & (status != int(Status.INFEASIBLE)))
    # (jax.device_put: jnp.asarray would compile a small copy program for every new shape)
    return MarginSolution(*jax.device_put((margin, stable, w, torques, status, iters)))


def certify_indices(margin, status, tolerance) -> np.ndarray:
    """Flat indices of the answers that ``certify=True`` re-solves with HiGHS (host side).

    A margin ``>= tolerance`` is a feasible point whatever the status (the solver returns exact
    primal values), so its stable verdict needs no re-solve; every other problem that is
    borderline (``|margin| < tolerance``) or not certified optimal goes to HiGHS.
    """
    m_np = np.asarray(margin).reshape(-1)
    converged = np.asarray(status).reshape(-1) == Status.CONVERGED
    return np.flatnonzero((np.abs(m_np) < tolerance) | (~converged & (m_np < tolerance)))


def highs_answers(sub):
    """HiGHS on flat float64 problems (the 8 arrays of :func:`_prepare`, batch ``(b,)``).

    Returns ``(ok, infeasible, margin, wrenches)``: ``ok`` where HiGHS found the optimum (its
    margin and wrenches then replace the solver's), ``infeasible`` where it proved the LP
    infeasible (margin ``-inf`` in spirit: the dtype's lowest value).
    """
    from jaxstab._highs import highs_margin  # local import: the solver needs HiGHS only here

    res = highs_margin(GraspProblem(*sub))
    hm = np.asarray(res.margin, np.float64)
    hw = np.asarray(res.wrenches, np.float64)
    ok = np.isfinite(hm)
    infeasible = np.asarray(res.status) == 1  # HiGHS: primal infeasible
    return ok, infeasible, hm, hw


def _certify(problem, arrays, margin, w, torques, status, opts):
    """Replaces borderline or unconverged answers with HiGHS's exact ones (host side)."""
    for x in (margin, status):
        if isinstance(x, jax.core.Tracer):
            raise ValueError("certify=True needs concrete input: call solve_margin outside jit")
    idx = certify_indices(margin, status, opts.certify_tolerance)
    if idx.size == 0:
        return margin, w, torques, status
    # Only the problems to re-solve leave the device.
    flat_idx = jnp.asarray(idx)
    batch = margin.shape
    sub = [np.asarray(jnp.take(a.reshape((-1,) + a.shape[len(batch):]), flat_idx, axis=0), np.float64)
           for a in arrays]
    ok, infeasible, hm, hw = highs_answers(sub)
    floor = np.finfo(margin.dtype).min
    dtype = margin.dtype
    i_ok, i_inf = jnp.asarray(idx[ok]), jnp.asarray(idx[infeasible])
    hq = np.einsum("bij,bj->bi", sub[1][ok], hw[ok]) + sub[7][ok]

    def put(x, rows, values):  # scatter on the device, where the answers already are
        flat = x.reshape((-1,) + x.shape[len(batch):])
        return flat.at[rows].set(jnp.asarray(values, x.dtype)).reshape(x.shape)
    new_m = put(put(margin, i_ok, hm[ok]), i_inf, np.full(i_inf.shape, floor))
    new_s = put(put(status, i_ok, np.full(i_ok.shape, int(Status.CERTIFIED))), i_inf,
                np.full(i_inf.shape, int(Status.INFEASIBLE)))
    new_w = put(w, i_ok, hw[ok])
    new_t = put(torques, i_ok, hq)
    return new_m.astype(dtype), new_w, new_t, new_s.astype(jnp.int32)


def smooth_margin(problem: GraspProblem, temperature: float = 0.01, *,
                  options: Optional[SolverOptions] = None) -> Array:
    r"""A smooth lower bound of the grasp margin, for gradient ascent.

    With ``g_j(w)`` the normalized slacks of every limit (both sides; see
    :func:`solve_margin`) and the constant ``1``, the exact margin is
    ``max_w min_j g_j(w)`` over the balanced wrenches ``G w + w_ext = 0``. The smooth margin
    replaces the inner minimum by a soft minimum at temperature ``T``::

        smooth = max_w  -T log sum_j exp(-g_j(w) / T)      s.t.  G w + w_ext = 0

    so ``margin - T log(2 p + 1) <= smooth <= margin`` (``p`` limit rows): it tends to the
    exact margin as ``T -> 0``. Its gradient (envelope theorem, with the soft-min weights in
    place of the LP's multipliers) blends every limit within a few ``T`` of the tightest one,
    so it is informative where the exact margin has a kink.

    Args:
      problem: a :class:`GraspProblem` of any batch shape ``(...)``.
      temperature: ``T > 0``, in margin units (fractions of a half-range).
      options: :class:`SolverOptions`.

    Returns:
      Shape ``(...)``: the smooth margin, differentiable with respect to every field.
    """
    if not (isinstance(temperature, (int, float)) and temperature > 0):
        raise ValueError(f"temperature: expected a positive Python float, got {temperature!r}")
    opts = options if options is not None else SolverOptions()
    batch, m, n, dtype, arrays = _prepare(problem)
    total = int(np.prod(batch)) if batch else 1
    if total == 0:
        return jnp.zeros(batch, dtype)
    flat = tuple(a.reshape((total,) + a.shape[len(batch):]) for a in arrays)
    value = _solve_flat_threaded(opts, float(temperature), flat)[0]
    return value.reshape(batch)
