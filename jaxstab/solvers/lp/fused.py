"""The grasp LP's interior-point iterations fused into one GPU kernel (Pallas, Triton).

As XLA builds it, every iteration of :mod:`jaxstab.solvers.lp.ipm` on a GPU is a chain of
kernels that pass each problem's intermediates (about 100 values per row of a dual-arm LP)
through the device's global memory. Here one Pallas program instance runs a block of problems
through all their iterations with the state on chip: the LP data are read at each iteration
(the caches hold them), the state only at the start and the end.

The arithmetic is the interior point's, operation for operation: the same Mehrotra predictor
and corrector, the same step rule and the same stopping test (``ipm.ipm_parts``, whose start
and whose final certificate are used unchanged). Only the layout differs: Triton requires every
array's size to be a power of two, so the ``p`` limit rows are padded to the next power of two
with rows that take no part: no LP column, slack 1, multiplier 0, and every residual,
direction and centering term of theirs multiplied by a zero mask (a real row's by one, which
changes nothing), so that they stay as they started and add exact zeros to every sum. Sums
over rows may associate differently from XLA's, so answers agree with the XLA loop to
round-off, not bit for bit.

On a CPU the kernel runs in Pallas' interpreter (``mode="interpret"``) or as plain JAX
(``mode="xla"``): for the tests.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from jaxstab.solvers import linalg
from jaxstab.solvers.lp.ipm import ITERATE, State

Array = jax.Array


class FusedConfig(NamedTuple):
    """Static configuration of the fused loop.

    Attributes:
      block: problems per program instance (a power of two).
      num_warps: Triton warps per program instance.
      reload: read the LP data at every iteration (``True``) rather than once before the loop
        (holding a dual-arm LP's ~250 values per problem across the loop spills registers).
    """

    block: int = 64
    num_warps: int = 4
    reload: bool = True


# A block's state is the interior point's State, per-row arrays (P, block) with P the padded
# row count, per-problem ones (block,).


def _bz(bcol, z):
    return functools.reduce(jnp.add, [c * zi[None] for c, zi in zip(bcol, z)])


def _bty(bcol, y):
    return [jnp.sum(c * y, axis=0) for c in bcol]


def _gap(st: State):
    return jnp.sum(st.su * st.lu + st.sl * st.ll, axis=0) + st.sc * st.lc


def _max_step(x, dx):
    ratio = jnp.where(dx < 0, -x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, axis=0))


class _Newton(NamedTuple):
    """What both directions of an iteration share: the masked primal residuals of the carried
    slacks, the factor of the normal matrix, the dual residual (zeros without feedback)."""

    rpu: Array
    rpl: Array
    rpc: Array
    L: list
    rdz: list
    rds: object


def _newton(bcol, hu, hl, st: State, mask, floor_rel, dual_feedback) -> _Newton:
    """The residuals and the normal matrix's factor (``ipm.ipm_parts``'s ``step``)."""
    d = len(bcol)
    bz = _bz(bcol, st.z) if d else jnp.zeros_like(st.su)
    rpu = (hu - bz - st.s[None] - st.su) * mask
    rpl = (hl + bz - st.s[None] - st.sl) * mask
    rpc = 1.0 - st.s - st.sc
    wu, wl = st.lu / st.su, st.ll / st.sl
    wsum, wdif = wu + wl, wu - wl
    mat: list[list[Any]] = [[None] * (d + 1) for _ in range(d + 1)]
    for a in range(d):
        wa = bcol[a] * wsum
        for b in range(a, d):
            mat[a][b] = mat[b][a] = jnp.sum(wa * bcol[b], axis=0)
        mat[a][d] = mat[d][a] = jnp.sum(bcol[a] * wdif, axis=0)
    mat[d][d] = jnp.sum(wsum, axis=0) + st.lc / st.sc
    diag_max = functools.reduce(jnp.maximum, [mat[i][i] for i in range(d + 1)])
    L = linalg.cholesky(mat, floor_rel * diag_max + jnp.finfo(st.s.dtype).tiny)
    rdz: list[Any]
    rds: Any
    if dual_feedback:
        rdz = [-g for g in _bty(bcol, st.lu - st.ll)]
        rds = 1.0 - jnp.sum(st.lu + st.ll, axis=0) - st.lc
    else:
        rdz, rds = [0.0] * d, 0.0
    return _Newton(rpu, rpl, rpc, L, rdz, rds)


def _direction(bcol, st: State, nw: _Newton, mask, rcu, rcl, rcc):
    """The Newton direction for the (masked) complementarity right-hand sides ``rcu, rcl,
    rcc``: ``(dz, ds, dsu, dsl, dsc, dlu, dll, dlc)``."""
    d = len(bcol)
    qu = (rcu - st.lu * nw.rpu) / st.su
    ql = (rcl - st.ll * nw.rpl) / st.sl
    qc = (rcc - st.lc * nw.rpc) / st.sc
    rhs = [r - g for r, g in zip(nw.rdz, _bty(bcol, qu - ql))]
    rhs.append(nw.rds - (jnp.sum(qu + ql, axis=0) + qc))
    dx = linalg.cholesky_solve(nw.L, rhs)
    dz, ds = dx[:d], dx[d]
    bdz = _bz(bcol, dz) if d else jnp.zeros_like(st.su)
    dsu = (nw.rpu - bdz - ds[None]) * mask
    dsl = (nw.rpl + bdz - ds[None]) * mask
    dsc = nw.rpc - ds
    dlu = (rcu - st.lu * dsu) / st.su
    dll = (rcl - st.ll * dsl) / st.sl
    dlc = (rcc - st.lc * dsc) / st.sc
    return dz, ds, dsu, dsl, dsc, dlu, dll, dlc


def _step_lengths(st: State, dsu, dsl, dsc, dlu, dll, dlc):
    """The longest primal and dual steps (at most 1) that keep slacks and multipliers >= 0."""
    ap = jnp.minimum(
        jnp.minimum(_max_step(st.su, dsu), _max_step(st.sl, dsl)),
        _max_step(st.sc[None], dsc[None]),
    )
    ad = jnp.minimum(
        jnp.minimum(_max_step(st.lu, dlu), _max_step(st.ll, dll)),
        _max_step(st.lc[None], dlc[None]),
    )
    return ap, ad


def _accept(st: State, new: State, max_it, tol) -> State:
    """``new`` where the problem was running and the step is finite, else ``st``; the flags,
    the count of iterations and the stopping test of ``ipm.ipm_parts``'s ``step``."""
    finite = jnp.isfinite(new.s) & jnp.isfinite(_gap(new))
    for zi in new.z:
        finite &= jnp.isfinite(zi)
    stopped = st.done | (st.iters >= max_it)
    keep = stopped | ~finite

    def pick(old, nw):
        return jnp.where(keep if old.ndim == 1 else keep[None], old, nw)

    out = st._replace(
        **{k: jax.tree_util.tree_map(pick, getattr(st, k), getattr(new, k)) for k in ITERATE},
        bad=st.bad | (~stopped & ~finite),
        iters=st.iters + jnp.where(keep, 0, 1).astype(jnp.int32),
    )
    small = _gap(out) <= tol * (1.0 + jnp.abs(out.s))
    return out._replace(done=st.done | ~finite | small)


def _step(bcol, hu, hl, st: State, *, n_rows, max_it, tol, floor_rel, dual_feedback):
    """One iteration of the interior point (``ipm.ipm_parts``'s ``step``): the predictor
    (affine scaling), the corrector towards Mehrotra's target, 0.99 of the longest steps."""
    rows = hu.shape[0]
    mask = (jax.lax.broadcasted_iota(jnp.int32, (rows, 1), 0) < (n_rows - 1) // 2).astype(hu.dtype)
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    nw = _newton(bcol, hu, hl, st, mask, floor_rel, dual_feedback)
    _, _, dsu, dsl, dsc, dlu, dll, dlc = _direction(
        bcol, st, nw, mask, -su * lu, -sl * ll, -sc * lc
    )
    ap, ad = _step_lengths(st, dsu, dsl, dsc, dlu, dll, dlc)
    mu = _gap(st) / n_rows
    gap_aff = jnp.sum(
        (su + ap[None] * dsu) * (lu + ad[None] * dlu)
        + (sl + ap[None] * dsl) * (ll + ad[None] * dll),
        axis=0,
    ) + (sc + ap * dsc) * (lc + ad * dlc)
    target = jnp.clip(gap_aff / (n_rows * mu), 0.0, 1.0) ** 3 * mu
    dz, ds, dsu2, dsl2, dsc2, dlu2, dll2, dlc2 = _direction(
        bcol, st, nw, mask,
        (target[None] - su * lu - dsu * dlu) * mask,
        (target[None] - sl * ll - dsl * dll) * mask,
        target - sc * lc - dsc * dlc,
    )  # fmt: skip
    ap, ad = _step_lengths(st, dsu2, dsl2, dsc2, dlu2, dll2, dlc2)
    ap, ad = 0.99 * ap, 0.99 * ad
    new = st._replace(
        z=[zi + ap * dzi for zi, dzi in zip(st.z, dz)],
        s=st.s + ap * ds,
        su=su + ap[None] * dsu2,
        sl=sl + ap[None] * dsl2,
        sc=sc + ap * dsc2,
        lu=lu + ad[None] * dlu2,
        ll=ll + ad[None] * dll2,
        lc=lc + ad * dlc2,
    )
    return _accept(st, new, max_it, tol)


def iterate_block(read_data, st: State, step, max_it: int) -> State:
    """Runs ``step`` until no problem of the block is running (every one done or out of
    iterations); ``read_data()`` gives the LP data ``(bcol, hu, hl)`` at each iteration.
    Plain JAX: the body of the fused kernel, and testable outside it."""

    def cond(st):
        running = ~st.done & (st.iters < max_it)
        return jnp.max(jnp.where(running, 1, 0)) > 0

    return jax.lax.while_loop(cond, lambda st: step(*read_data(), st), st)


class _Layout(NamedTuple):
    """Row offsets of the packed LP data and state (``d`` columns, ``P`` padded rows)."""

    d: int
    P: int

    def data(self, get):
        """``(bcol, hu, hl)`` from ``get(start, size)`` reading rows of the packed data."""
        d, P = self.d, self.P
        return [get(k * P, P) for k in range(d)], get(d * P, P), get((d + 1) * P, P)

    def state(self, get_row, get) -> State:
        """The state from ``get_row(i)`` (one row) and ``get(start, size)``."""
        d, P = self.d, self.P
        z = [get_row(i) for i in range(d)]
        o = d
        s, su, sl = get_row(o), get(o + 1, P), get(o + 1 + P, P)
        o += 1 + 2 * P
        sc, lu, ll = get_row(o), get(o + 1, P), get(o + 1 + P, P)
        o += 1 + 2 * P
        lc, done, bad, iters = (get_row(o + i) for i in range(4))
        return State(z, s, su, sl, sc, lu, ll, lc, done > 0.5, bad > 0.5, iters.astype(jnp.int32))

    @staticmethod
    def rows(st: State, dtype) -> list:
        """The packed state's row groups (each ``(k, B)``), in the order :meth:`state` reads."""
        one = lambda x: x.astype(dtype)[None]  # noqa: E731
        return [*(one(z) for z in st.z), one(st.s), st.su, st.sl, one(st.sc), st.lu, st.ll,
                one(st.lc), one(st.done), one(st.bad), one(st.iters)]  # fmt: skip


def _padded(setup, state0: State, P: int):
    """The packed LP data and state with rows padded from ``p`` to ``P`` (inert rows)."""
    p = setup.hu.shape[0]

    def pad(x, value):
        return jnp.pad(x, ((0, P - p), (0, 0)), constant_values=value)

    data = jnp.concatenate([*(pad(c, 0.0) for c in setup.bcol), pad(setup.hu, 1.0),
                            pad(setup.hl, 1.0)], axis=0)  # fmt: skip
    st = State(
        state0.z, state0.s, pad(state0.su, 1.0), pad(state0.sl, 1.0), state0.sc,
        pad(state0.lu, 0.0), pad(state0.ll, 0.0), state0.lc, state0.done, state0.bad,
        state0.iters,
    )  # fmt: skip
    return data, jnp.concatenate(_Layout.rows(st, data.dtype), axis=0)


def fused_iterations(setup, state0: State, *, max_it: int, tol: float, floor_rel: float,
                     dual_feedback: bool, config: Optional[FusedConfig] = None,
                     mode: str = "pallas") -> State:  # fmt: skip
    """Runs the interior point of ``ipm.ipm_parts`` from ``state0`` to the end for every
    problem of the chunk ``setup``; the final :class:`~jaxstab.solvers.lp.ipm.State`.

    ``tol``, ``floor_rel`` and ``dual_feedback`` are the interior point's (its tolerance, the
    Cholesky pivot floor relative to the largest diagonal entry, whether the dual residual is
    fed back). ``mode``: ``"pallas"`` (one Pallas kernel compiled by Triton, for GPUs; a batch
    that is not a multiple of ``config.block`` is padded with finished problems),
    ``"interpret"`` (the same kernel in Pallas' interpreter, any backend) or ``"xla"`` (its
    body as plain JAX over the whole chunk: what the tests compare the arithmetic with).
    """
    config = config or FusedConfig()
    if mode not in ("pallas", "interpret", "xla"):
        raise ValueError(f"mode: expected 'pallas', 'interpret' or 'xla', got {mode!r}")
    if config.block < 1 or config.block & (config.block - 1):
        raise ValueError(f"block: expected a power of two, got {config.block}")
    p, nb = setup.hu.shape
    layout = _Layout(len(setup.bcol), 1 << max(p - 1, 0).bit_length())
    data, packed = _padded(setup, state0, layout.P)
    step = functools.partial(
        _step, n_rows=2 * p + 1, max_it=max_it, tol=tol, floor_rel=floor_rel,
        dual_feedback=dual_feedback,
    )  # fmt: skip

    def run(get_row, get, read_data):
        st = iterate_block(read_data, layout.state(get_row, get), step, max_it)
        return _Layout.rows(st, data.dtype)

    if mode == "xla":
        fixed = layout.data(lambda a, n: data[a : a + n])
        out = jnp.concatenate(
            run(lambda i: packed[i], lambda a, n: packed[a : a + n], lambda: fixed), axis=0
        )
    else:
        total = -(-nb // config.block) * config.block
        if total != nb:  # padded with finished problems
            data = jnp.pad(data, ((0, 0), (0, total - nb)), constant_values=1.0)
            fill = jnp.zeros((packed.shape[0], total - nb), packed.dtype).at[-3].set(1.0)
            packed = jnp.concatenate([packed, fill], axis=1)
        out = _pallas_loop(run, layout, data, packed, config, interpret=mode == "interpret")
    return _as_state(out[:, :nb], layout, p)


def _pallas_loop(run, layout: _Layout, data, packed, config: FusedConfig, interpret: bool):
    """``run`` in a Pallas kernel over blocks of ``config.block`` problems; the packed final
    state."""

    def kernel(data_ref, state_ref, out_ref):
        def read():
            return layout.data(lambda a, n: data_ref[pl.ds(a, n), :])

        fixed = None if config.reload else read()
        groups = run(
            lambda i: state_ref[i, :],
            lambda a, n: state_ref[pl.ds(a, n), :],
            read if fixed is None else (lambda: fixed),
        )
        row = 0
        for g in groups:
            out_ref[pl.ds(row, g.shape[0]), :] = g
            row += g.shape[0]

    def spec(rows):
        return pl.BlockSpec((rows, config.block), lambda j: (0, j))

    params = None
    if not interpret:
        from jax.experimental.pallas import triton as pltriton

        params = pltriton.CompilerParams(num_warps=config.num_warps)
    return pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct(packed.shape, packed.dtype),
        grid=(packed.shape[1] // config.block,),
        in_specs=[spec(data.shape[0]), spec(packed.shape[0])],
        out_specs=spec(packed.shape[0]),
        interpret=interpret,
        compiler_params=params,
    )(data, packed)


def _as_state(out, layout: _Layout, p: int) -> State:
    """The :class:`~jaxstab.solvers.lp.ipm.State` of a packed final state, without the padding."""
    st = layout.state(lambda i: out[i], lambda a, n: out[a : a + n])
    cut = {k: getattr(st, k)[:p] for k in ("su", "sl", "lu", "ll")}
    return State(**{**st._asdict(), **cut})


def fused_ipm(setup, opts, tol, *, config: Optional[FusedConfig] = None, mode: str = "pallas"):
    """``ipm._ipm`` with the iterations in :func:`fused_iterations`: the final state (margin
    ``s`` of the final point) and the certificate flag."""
    from jaxstab.solvers.lp.ipm import ipm_parts

    dtype = setup.hu.dtype
    state0, _, _, finish = ipm_parts(setup, opts, tol)
    st = fused_iterations(
        setup, state0, max_it=opts.max_iterations, tol=tol,
        floor_rel=1e-13 if dtype == jnp.float64 else 1e-7,
        dual_feedback=dtype == jnp.float64, config=config, mode=mode,
    )  # fmt: skip
    return finish(st)
