"""The grasp LP's interior-point iterations fused into one GPU kernel (Pallas, Triton).

As XLA builds it, every iteration of :mod:`jaxstab.solvers.lp.ipm` on a GPU is a chain of
kernels that pass each problem's intermediates (about 100 values per row of a dual-arm LP)
through the device's global memory. Here one Pallas program instance runs a block of problems
through all their iterations with each problem's state in its lanes: the LP data are read
from memory at each iteration (the caches hold them), the state only at the start and the end.

The arithmetic is the interior point's, operation for operation: the same Mehrotra predictor
and corrector, the same step rule and the same stopping test (:func:`jaxstab.solvers.lp.ipm.
_ipm_parts`, whose start and whose final certificate are used unchanged). Only the layout
differs: every per-row quantity is a Python list of one-dimensional ``(block,)`` arrays, since
Triton requires every array's size to be a power of two and the LP's row count is not; sums
over rows are therefore summed in row order (XLA may associate them otherwise), so answers
agree with the XLA loop to round-off, not bit for bit.

On a CPU the kernel runs in Pallas' interpret mode (slow: for the tests only).
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from jaxstab.solvers import linalg
from jaxstab.solvers.lp.ipm import State

Array = jax.Array


class FusedConfig(NamedTuple):
    """Static configuration of the fused loop.

    Attributes:
      block: problems per program instance (a power of two); one lane each.
      num_warps: Triton warps per program instance.
      reload: read the LP data at every iteration (``True``) rather than once before the loop:
        holding a dual-arm LP's ~200 values per problem in registers across the loop spills.
    """

    block: int = 128
    num_warps: int = 4
    reload: bool = True


def _rsum(xs):
    return functools.reduce(jnp.add, xs)


def _rmin(xs):
    return functools.reduce(jnp.minimum, xs)


class _Rows(NamedTuple):
    """The state of :class:`~jaxstab.solvers.lp.ipm.State` with per-row arrays as lists."""

    z: list
    s: Array
    su: list
    sl: list
    sc: Array
    lu: list
    ll: list
    lc: Array
    done: Array
    bad: Array
    iters: Array


def _bz(bcol, z, p):
    """``B z`` as ``p`` rows (``bcol[k][i]`` the row ``i`` of column ``k``)."""
    return [_rsum([bcol[k][i] * z[k] for k in range(len(bcol))]) for i in range(p)]


def _bty(bcol, y):
    """``B^T y`` as ``d`` values, for the rows ``y``."""
    return [_rsum([c[i] * y[i] for i in range(len(y))]) for c in bcol]


def _gap(st: _Rows):
    return _rsum([u * a + v * b for u, a, v, b in zip(st.su, st.lu, st.sl, st.ll)]) + st.sc * st.lc


def _max_step(x, dx):
    ratio = [jnp.where(b < 0, -a / jnp.where(b < 0, b, -1.0), jnp.inf) for a, b in zip(x, dx)]
    return jnp.minimum(1.0, _rmin(ratio))


class _Newton(NamedTuple):
    """What both directions of an iteration share: the primal residuals of the carried slacks,
    the factor of the normal matrix and the dual residual (zero without feedback)."""

    rpu: list
    rpl: list
    rpc: Array
    L: list
    rdz: list
    rds: object


def _newton(bcol, hu, hl, st: _Rows, floor_rel, dual_feedback) -> _Newton:
    """The residuals and the normal matrix's factor of ``ipm._ipm_parts``'s ``step``."""
    d, p = len(bcol), len(hu)
    bz = _bz(bcol, st.z, p) if d else [jnp.zeros_like(st.s)] * p
    rpu = [hu[i] - bz[i] - st.s - st.su[i] for i in range(p)]
    rpl = [hl[i] + bz[i] - st.s - st.sl[i] for i in range(p)]
    rpc = 1.0 - st.s - st.sc
    wu = [a / u for a, u in zip(st.lu, st.su)]
    wl = [a / u for a, u in zip(st.ll, st.sl)]
    wsum = [u + v for u, v in zip(wu, wl)]
    wdif = [u - v for u, v in zip(wu, wl)]
    mat = [[None] * (d + 1) for _ in range(d + 1)]
    for a in range(d):
        wa = [bcol[a][i] * wsum[i] for i in range(p)]
        for b in range(a, d):
            mat[a][b] = mat[b][a] = _rsum([wa[i] * bcol[b][i] for i in range(p)])
        mat[a][d] = mat[d][a] = _rsum([bcol[a][i] * wdif[i] for i in range(p)])
    mat[d][d] = _rsum(wsum) + st.lc / st.sc
    diag_max = functools.reduce(jnp.maximum, [mat[i][i] for i in range(d + 1)])
    L = linalg.cholesky(mat, floor_rel * diag_max + jnp.finfo(st.s.dtype).tiny)
    if dual_feedback:
        rdz = [-g for g in _bty(bcol, [u - v for u, v in zip(st.lu, st.ll)])]
        rds = 1.0 - _rsum([u + v for u, v in zip(st.lu, st.ll)]) - st.lc
    else:
        rdz, rds = [0.0] * d, 0.0
    return _Newton(rpu, rpl, rpc, L, rdz, rds)


def _direction(bcol, st: _Rows, nw: _Newton, rcu, rcl, rcc):
    """The Newton direction for the complementarity right-hand sides ``rcu, rcl, rcc``:
    ``(dz, ds, dsu, dsl, dsc, dlu, dll, dlc)``."""
    d, p = len(bcol), len(st.su)
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    qu = [(rcu[i] - lu[i] * nw.rpu[i]) / su[i] for i in range(p)]
    ql = [(rcl[i] - ll[i] * nw.rpl[i]) / sl[i] for i in range(p)]
    qc = (rcc - lc * nw.rpc) / sc
    rhs = [r - g for r, g in zip(nw.rdz, _bty(bcol, [u - v for u, v in zip(qu, ql)]))]
    rhs.append(nw.rds - (_rsum([u + v for u, v in zip(qu, ql)]) + qc))
    dx = linalg.cholesky_solve(nw.L, rhs)
    dz, ds = dx[:d], dx[d]
    bdz = _bz(bcol, dz, p) if d else [jnp.zeros_like(ds)] * p
    dsu = [nw.rpu[i] - bdz[i] - ds for i in range(p)]
    dsl = [nw.rpl[i] + bdz[i] - ds for i in range(p)]
    dsc = nw.rpc - ds
    dlu = [(rcu[i] - lu[i] * dsu[i]) / su[i] for i in range(p)]
    dll = [(rcl[i] - ll[i] * dsl[i]) / sl[i] for i in range(p)]
    dlc = (rcc - lc * dsc) / sc
    return dz, ds, dsu, dsl, dsc, dlu, dll, dlc


def _step_lengths(st: _Rows, dsu, dsl, dsc, dlu, dll, dlc):
    """The longest primal and dual steps (at most 1) that keep slacks and multipliers >= 0."""
    ap = jnp.minimum(jnp.minimum(_max_step(st.su, dsu), _max_step(st.sl, dsl)),
                     _max_step([st.sc], [dsc]))  # fmt: skip
    ad = jnp.minimum(jnp.minimum(_max_step(st.lu, dlu), _max_step(st.ll, dll)),
                     _max_step([st.lc], [dlc]))  # fmt: skip
    return ap, ad


def _accept(st: _Rows, new: _Rows, max_it, tol) -> _Rows:
    """``new`` where the problem was running and the step is finite, else ``st``; the flags,
    the count of iterations and the stopping test of ``ipm._ipm_parts``'s ``step``."""
    finite = jnp.isfinite(new.s) & jnp.isfinite(_gap(new))
    for zi in new.z:
        finite &= jnp.isfinite(zi)
    stopped = st.done | (st.iters >= max_it)
    keep = stopped | ~finite
    pick = functools.partial(jax.tree_util.tree_map, lambda old, nw: jnp.where(keep, old, nw))
    out = _Rows(
        *(pick(getattr(st, k), getattr(new, k)) for k in _Rows._fields[:8]),
        done=st.done,
        bad=st.bad | (~stopped & ~finite),
        iters=st.iters + jnp.where(keep, 0, 1).astype(jnp.int32),
    )
    small = _gap(out) <= tol * (1.0 + jnp.abs(out.s))
    return out._replace(done=st.done | ~finite | small)


def _step(bcol, hu, hl, st: _Rows, *, n_rows, max_it, tol, floor_rel, dual_feedback):
    """One iteration of the interior point (``ipm._ipm_parts``'s ``step``) on row lists:
    the predictor (affine scaling), the corrector towards Mehrotra's target, 0.99 of the
    longest steps."""
    p = len(hu)
    su, sl, sc, lu, ll, lc = st.su, st.sl, st.sc, st.lu, st.ll, st.lc
    nw = _newton(bcol, hu, hl, st, floor_rel, dual_feedback)
    _, _, dsu, dsl, dsc, dlu, dll, dlc = _direction(
        bcol, st, nw, [-u * a for u, a in zip(su, lu)], [-u * a for u, a in zip(sl, ll)], -sc * lc
    )
    ap, ad = _step_lengths(st, dsu, dsl, dsc, dlu, dll, dlc)
    mu = _gap(st) / n_rows
    gap_aff = _rsum(
        [
            (su[i] + ap * dsu[i]) * (lu[i] + ad * dlu[i])
            + (sl[i] + ap * dsl[i]) * (ll[i] + ad * dll[i])
            for i in range(p)
        ]
    ) + (sc + ap * dsc) * (lc + ad * dlc)
    target = jnp.clip(gap_aff / (n_rows * mu), 0.0, 1.0) ** 3 * mu
    dz, ds, dsu2, dsl2, dsc2, dlu2, dll2, dlc2 = _direction(
        bcol, st, nw,
        [target - su[i] * lu[i] - dsu[i] * dlu[i] for i in range(p)],
        [target - sl[i] * ll[i] - dsl[i] * dll[i] for i in range(p)],
        target - sc * lc - dsc * dlc,
    )  # fmt: skip
    ap, ad = _step_lengths(st, dsu2, dsl2, dsc2, dlu2, dll2, dlc2)
    ap, ad = 0.99 * ap, 0.99 * ad
    new = st._replace(
        z=[zi + ap * dzi for zi, dzi in zip(st.z, dz)],
        s=st.s + ap * ds,
        su=[a + ap * b for a, b in zip(su, dsu2)],
        sl=[a + ap * b for a, b in zip(sl, dsl2)],
        sc=sc + ap * dsc2,
        lu=[a + ad * b for a, b in zip(lu, dlu2)],
        ll=[a + ad * b for a, b in zip(ll, dll2)],
        lc=lc + ad * dlc2,
    )
    return _accept(st, new, max_it, tol)


def _split_data(rows, d, p):
    """``(bcol, hu, hl)`` as row lists from the rows of the packed LP data."""
    cols = [rows[k * p : (k + 1) * p] for k in range(d)]
    return cols, rows[d * p : (d + 1) * p], rows[(d + 1) * p :]


def _state_rows(st: _Rows, dtype):
    """The rows of a packed state (the layout of :func:`_pack_state`)."""
    rows = [*st.z, st.s, *st.su, *st.sl, st.sc, *st.lu, *st.ll, st.lc]
    return rows + [x.astype(dtype) for x in (st.done, st.bad, st.iters)]


def iterate_rows(read_data, st: _Rows, step, max_it: int) -> _Rows:
    """Runs ``step`` until no problem of the block is running (every lane done or out of
    iterations); ``read_data()`` gives the LP data ``(bcol, hu, hl)`` as row lists at each
    iteration. Plain JAX: the body of the fused kernel, and testable outside it."""

    def cond(st):
        running = ~st.done & (st.iters < max_it)
        return jnp.max(jnp.where(running, 1, 0)) > 0

    def body(st):
        return step(*read_data(), st)

    return jax.lax.while_loop(cond, body, st)


def _pack_state(st: State, dtype):
    """The state as one ``(rows, B)`` array (flags and counts as floats: exact below 2^24)."""
    rows = [
        *(zi[None] for zi in st.z),
        st.s[None],
        st.su,
        st.sl,
        st.sc[None],
        st.lu,
        st.ll,
        st.lc[None],
    ]
    rows += [x.astype(dtype)[None] for x in (st.done, st.bad, st.iters)]
    return jnp.concatenate(rows, axis=0)


def _unpack_rows(get, d, p, as_lists):
    """The fields of a packed state, each row read by ``get(i)``."""
    pos = [0]

    def take(n):
        rows = [get(pos[0] + i) for i in range(n)]
        pos[0] += n
        return rows

    z = take(d)
    s = take(1)[0]
    su, sl = take(p), take(p)
    sc = take(1)[0]
    lu, ll = take(p), take(p)
    lc = take(1)[0]
    done, bad, iters = take(3)
    fields = (z, s, su, sl, sc, lu, ll, lc, done, bad, iters)
    if not as_lists:
        fields = tuple(jnp.stack(f) if isinstance(f, list) and f and k in (2, 3, 5, 6) else f
                       for k, f in enumerate(fields))  # fmt: skip
    return fields


def fused_iterations(setup, state0: State, *, max_it: int, tol: float, floor_rel: float,
                     dual_feedback: bool, config: Optional[FusedConfig] = None,
                     mode: str = "pallas") -> State:  # fmt: skip
    """Runs the interior point of ``ipm._ipm_parts`` from ``state0`` to the end for every
    problem of the chunk ``setup`` in one Pallas kernel; the final :class:`State`.

    ``tol``, ``floor_rel`` and ``dual_feedback`` are the interior point's (its tolerance, the
    Cholesky pivot floor relative to the largest diagonal entry, whether the dual residual is
    fed back). Problems beyond a multiple of ``config.block`` are padded with finished ones.
    ``mode``: ``"pallas"`` (compiled for the GPU by Triton), ``"interpret"`` (Pallas'
    interpreter, on any backend) or ``"xla"`` (the kernel's body as plain JAX on the whole
    chunk, no Pallas: what the tests compare the arithmetic with).
    """
    config = config or FusedConfig()
    if mode not in ("pallas", "interpret", "xla"):
        raise ValueError(f"mode: expected 'pallas', 'interpret' or 'xla', got {mode!r}")
    bcol, hu, hl = setup.bcol, setup.hu, setup.hl
    d = len(bcol)
    p, nb = hu.shape
    dtype = hu.dtype
    block = config.block
    if block & (block - 1):
        raise ValueError(f"block: expected a power of two, got {block}")
    n_rows = 2 * p + 1
    data = jnp.concatenate([*bcol, hu, hl], axis=0)  # ((d + 2) p, B)
    packed = _pack_state(state0, dtype)
    total = -(-nb // block) * block
    if total != nb:
        pad = total - nb
        data = jnp.pad(data, ((0, 0), (0, pad)), constant_values=1.0)
        fill = jnp.zeros((packed.shape[0], pad), dtype).at[-3].set(1.0)  # done
        packed = jnp.concatenate([packed, fill], axis=1)

    if mode == "xla":
        rows = list(data)
        fields = _unpack_rows(lambda i: packed[i], d, p, as_lists=True)
        st = _Rows(*fields[:8], fields[8] > 0.5, fields[9] > 0.5, fields[10].astype(jnp.int32))
        out = jnp.stack(
            _state_rows(
                iterate_rows(
                    lambda: _split_data(rows, d, p),
                    st,
                    functools.partial(
                        _step,
                        n_rows=n_rows,
                        max_it=max_it,
                        tol=tol,
                        floor_rel=floor_rel,
                        dual_feedback=dual_feedback,
                    ),
                    max_it,
                ),
                dtype,
            )
        )[:, :nb]
        return _as_state(out, d, p)

    step = functools.partial(
        _step, n_rows=n_rows, max_it=max_it, tol=tol, floor_rel=floor_rel,
        dual_feedback=dual_feedback,
    )  # fmt: skip

    def read_data(ref):
        rows = [ref[i, :] for i in range(ref.shape[0])]
        return _split_data(rows, d, p)

    def kernel(data_ref, state_ref, out_ref):
        fields = _unpack_rows(lambda i: state_ref[i, :], d, p, as_lists=True)
        fixed = None if config.reload else read_data(data_ref)
        st = iterate_rows(
            (lambda: read_data(data_ref)) if fixed is None else (lambda: fixed),
            _Rows(*fields[:8], fields[8] > 0.5, fields[9] > 0.5, fields[10].astype(jnp.int32)),
            step, max_it,
        )  # fmt: skip
        for i, r in enumerate(_state_rows(st, dtype)):
            out_ref[i, :] = r

    spec = lambda rows: pl.BlockSpec((rows, block), lambda j: (0, j))  # noqa: E731
    kwargs = {}
    interpret = mode == "interpret"
    if not interpret:
        from jax.experimental.pallas import triton as pltriton

        kwargs["compiler_params"] = pltriton.CompilerParams(num_warps=config.num_warps)
    out = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct(packed.shape, dtype),
        grid=(total // block,),
        in_specs=[spec(data.shape[0]), spec(packed.shape[0])],
        out_specs=spec(packed.shape[0]),
        interpret=interpret,
        **kwargs,
    )(data, packed)[:, :nb]
    return _as_state(out, d, p)


def _as_state(out, d, p) -> State:
    """The :class:`State` of a packed final state."""
    z, s, su, sl, sc, lu, ll, lc, done, bad, iters = _unpack_rows(
        lambda i: out[i], d, p, as_lists=False
    )
    return State(
        z=z, s=s, su=su, sl=sl, sc=sc, lu=lu, ll=ll, lc=lc, done=done > 0.5, bad=bad > 0.5,
        iters=iters.astype(jnp.int32),
    )  # fmt: skip


def fused_ipm(setup, opts, tol, *, config: Optional[FusedConfig] = None, mode: str = "pallas"):
    """:func:`jaxstab.solvers.lp.ipm._ipm` with the iterations in :func:`fused_iterations`:
    the final state (margin ``s`` of the final point) and the certificate flag."""
    from jaxstab.solvers.lp.ipm import _ipm_parts

    dtype = setup.hu.dtype
    state0, _, _, finish = _ipm_parts(setup, opts, tol)
    st = fused_iterations(
        setup, state0, max_it=opts.max_iterations, tol=tol,
        floor_rel=1e-13 if dtype == jnp.float64 else 1e-7,
        dual_feedback=dtype == jnp.float64, config=config, mode=mode,
    )  # fmt: skip
    return finish(st)
