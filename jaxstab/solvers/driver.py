"""The batch driver: one way to run any batched solver over a flat batch of problems.

A solver plugs in as a :class:`Kernel` (in the spirit of optax's ``GradientTransformation``: a
few pure functions, no class hierarchy): how a chunk of problems starts, one iteration, which
problems still run, and how the final state becomes answers. The driver owns everything
around it, the same for every kernel:

* **chunking**: the flat batch is cut into chunks of ``chunk`` problems (the last one padded
  with copies of the first problem), solved one after the other in a ``lax.map``
  (:func:`run_chunked`);
* **the slow tail**: problems stop one by one, and a chunk would iterate as long as its
  slowest problem runs. Within one chunk the running problems are gathered into a smaller
  batch once they fit (:func:`solve_chunk`); with many small (CPU) chunks the problems still
  running in all of them are packed into full chunks, round by round (:func:`run_packed`);
* **devices**: the batch split over the local devices with ``shard_map``
  (:func:`run_sharded`);
* **host threads**: parts of a concrete batch in host threads
  (:func:`jaxstab.solvers.batching.threaded`);
* **derivatives**: the envelope-theorem JVP rule (:func:`envelope_jvp`), from the kernel's
  Lagrangian at the optimal primal-dual solution;
* **certification**: borderline answers re-solved exactly (:mod:`jaxstab.solvers.certify`).

No problem's arithmetic involves its chunk-mates or its slot, and every iteration runs in a
batch of one size (a chunk's), so the answers do not depend on how a batch is split into
chunks, rounds, threads or devices. The grasp LP (:mod:`jaxstab.solvers.lp.solve`) and the
contact SOCP (:mod:`jaxstab.solvers.socp.solve`) are two kernels; the native CPU kernel plugs
in as a kernel whose ``init`` solves the whole batch in one foreign call (no iterations left).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.solvers import batching as _batching


class Kernel(NamedTuple):
    """A batched solver as the driver runs it.

    ``inputs`` are one chunk's problems, a pytree of batch-first arrays ``(B, ...)``; ``data``
    and ``state`` are pytrees of batch-last arrays ``(..., B)`` (the layout of the vectorized
    kernels, :mod:`jaxstab.solvers.linalg`), ``B`` the problems of a chunk or of rows gathered
    from several chunks.

    Attributes:
      init: ``init(inputs) -> (aux, data, state)``: a chunk's setup kept for its answers
        (``aux``), what the iterations read (``data``) and the start ``state``.
      step: ``step(data) -> (state -> state)``: one iteration on a batch with that data;
        problems that have stopped keep their state.
      running: ``running(state) -> (B,) bool``: the problems still iterating. Every problem
        stops by itself (converged, stalled, or at its iteration limit).
      finish: ``finish(inputs, aux, state) -> result``: a chunk's final point and certificate.
      answer: ``answer(inputs, aux, result) -> outputs``: the answers, a tuple (pytree) of
        batch-first arrays ``(B, ...)``.
    """

    init: Callable[[Any], tuple[Any, Any, Any]]
    step: Callable[[Any], Callable[[Any], Any]]
    running: Callable[[Any], jax.Array]
    finish: Callable[[Any, Any, Any], Any]
    answer: Callable[[Any, Any, Any], Any]


def batch_size(tree) -> int:
    """The flat batch size: the leading axis of the pytree's leaves."""
    return jax.tree_util.tree_leaves(tree)[0].shape[0]


def _layout(total: int, chunk_size: int) -> tuple[int, int]:
    """``(chunk, n_chunks)`` of a flat batch of ``total`` problems."""
    chunk = max(1, min(int(chunk_size), total))
    return chunk, -(-total // chunk)


def _by_chunk(tree, n_chunks: int, chunk: int):
    """Flat ``(N, ...)`` leaves -> ``(n_chunks, chunk, ...)``, padded with copies of row 0."""
    tree = _batching.pad_batch(tree, n_chunks * chunk)
    return jax.tree_util.tree_map(lambda x: x.reshape((n_chunks, chunk) + x.shape[1:]), tree)


def _flat(tree, total: int):
    """``(n_chunks, chunk, ...)`` leaves -> the first ``total`` rows of ``(n_chunks * chunk, ...)``."""
    return jax.tree_util.tree_map(
        lambda o: o.reshape((o.shape[0] * o.shape[1],) + o.shape[2:])[:total], tree
    )


def run_chunked(fn: Callable[[Any], Any], inputs, chunk_size: int):
    """``fn`` (a chunk's inputs -> its outputs, both batch-first pytrees) over a flat batch, one
    chunk after the other."""
    total = batch_size(inputs)
    chunk, n_chunks = _layout(total, chunk_size)
    chunked = _by_chunk(inputs, n_chunks, chunk)
    if n_chunks == 1:
        outs = fn(jax.tree_util.tree_map(lambda x: x[0], chunked))
        outs = jax.tree_util.tree_map(lambda o: o[None], outs)
    else:
        outs = jax.lax.map(fn, chunked)
    return _flat(outs, total)


def solve_chunk(kernel: Kernel, *, first: int) -> Callable[[Any], Any]:
    """The chunk function of :func:`run_chunked` for ``kernel``: the whole chunk iterates at
    least ``first`` times, then, once its running problems fit in a quarter of it, they finish
    in a batch of that size (:func:`jaxstab.solvers.batching.iterate_shrinking`)."""

    def fn(inputs):
        aux, data, state = kernel.init(inputs)
        state = _batching.iterate_shrinking(kernel.step, kernel.running, data, state, first=first)
        return kernel.answer(inputs, aux, kernel.finish(inputs, aux, state))

    return fn


def foreign_kernel(call: Callable[[Any], Any]) -> Kernel:
    """A compiled (native) solver as a :class:`Kernel`: ``call(inputs) -> outputs`` solves a
    whole chunk in one foreign call, so ``init`` holds the answers and no problem is left
    running."""

    def init(inputs):
        return call(inputs), None, jnp.zeros((batch_size(inputs),), bool)

    return Kernel(
        init=init,
        step=lambda data: lambda st: st,
        running=lambda st: st,
        finish=lambda inputs, outs, st: outs,
        answer=lambda inputs, outs, result: result,
    )


def run_whole(kernel: Kernel, inputs):
    """``kernel`` over the flat batch as one chunk (a native kernel, which splits its batch
    over the host's cores itself)."""
    return run_chunked(solve_chunk(kernel, first=0), inputs, batch_size(inputs))


def run_packed(kernel: Kernel, inputs, chunk_size: int, *, first: int):
    """``kernel`` over the flat batch, the slow tail of every chunk finished together.

    The batch is solved in rounds. In each round the problems still running (in their order,
    by a prefix sum) are packed into full chunks, each of which iterates until at most half of
    it runs (in the first round, where every chunk is one of the batch's own, at least
    ``first`` times; in the last round, when they fit in one chunk, until every one has
    stopped); each chunk's answers come from the final states. On a CPU an iteration costs
    nearly as much for a few problems as for a chunk, so the few problems that need more
    iterations than most are best finished in full chunks. Every iteration of every round is
    the one loop body, so the compiled program holds the kernel's step once. Each problem
    runs the iterations of :func:`solve_chunk` (up to float32 round-off: there the slow tail
    runs in a smaller batch, compiled apart). The data and state of the whole batch (of a
    thread's part, of a device's slice) are held at once, a few KB per problem.
    """
    total = batch_size(inputs)
    chunk, n_chunks = _layout(total, chunk_size)
    n = n_chunks * chunk
    chunked = _by_chunk(inputs, n_chunks, chunk)
    leave = chunk // 2

    auxs, datas, states = jax.lax.map(kernel.init, chunked)  # leaves (n_chunks, ..., chunk)

    # The data and states as rows (batch-first), so that a chunk of any problems is gathered
    # (and its state put back) row by row; each packed chunk turns its rows batch-last.
    rows = lambda t: jax.tree_util.tree_map(
        lambda x: jnp.moveaxis(x, -1, 1).reshape((n,) + x.shape[1:-1]), t
    )
    cols = lambda t: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), t)
    data, state = rows(datas), rows(states)
    padding = jnp.arange(n) >= total  # the padding rows need no iterations

    def running(state):
        return kernel.running(state) & ~padding

    def iterate_rows(ids, state, at_least, keep):
        # The problems `ids` (a chunk of rows) iterate (at least `at_least` times) until at
        # most `keep` of them run. (Every iteration runs in a batch of one chunk's size: a
        # batch of another size is compiled apart and rounds differently, and which problems
        # reach it would depend on how a call is split across threads.)
        take = lambda t: cols(jax.tree_util.tree_map(lambda x: jnp.take(x, ids, axis=0), t))
        live = ~jnp.take(padding, ids)
        run = lambda st: kernel.running(st) & live
        out = _batching.iterate(
            kernel.step(take(data)), run, take(state), at_least=at_least, while_more_than=keep
        )
        return jax.tree_util.tree_map(
            lambda x, y: x.at[ids].set(jnp.moveaxis(y, -1, 0), unique_indices=True), state, out
        )

    def one_round(carry):
        state, at_least = carry
        slow = running(state)
        order = _batching.running_first(slow)
        n_slow = jnp.sum(slow.astype(jnp.int32))
        # Each chunk of the round iterates until at most half of it runs; the last round (all
        # running problems in one chunk) to the end. The round's first chunk is full of
        # running problems, so every round makes progress. (In the first round every problem
        # runs, and the chunks are the batch's own, the padding last.)
        keep = jnp.where(n_slow <= chunk, 0, leave)
        state = jax.lax.fori_loop(
            0,
            (n_slow + chunk - 1) // chunk,
            lambda j, st: iterate_rows(
                jax.lax.dynamic_slice_in_dim(order, j * chunk, chunk), st, at_least, keep
            ),
            state,
        )
        return state, jnp.zeros_like(at_least)

    state = jax.lax.while_loop(
        lambda carry: jnp.any(running(carry[0])), one_round, (state, jnp.int32(first))
    )[0]
    states = jax.tree_util.tree_map(
        lambda x: jnp.moveaxis(x.reshape((n_chunks, chunk) + x.shape[1:]), 1, -1), state
    )

    def last(args):
        ch, aux, st = args
        return kernel.answer(ch, aux, kernel.finish(ch, aux, st))

    return _flat(jax.lax.map(last, (chunked, auxs, states)), total)


def run(kernel: Kernel, inputs, chunk_size: int, *, first: int, pack_from: int):
    """``kernel`` over a flat batch: packed rounds (:func:`run_packed`) when the batch has at
    least ``pack_from`` problems, else chunk by chunk (:func:`solve_chunk`)."""
    if batch_size(inputs) >= pack_from:
        return run_packed(kernel, inputs, chunk_size, first=first)
    return run_chunked(solve_chunk(kernel, first=first), inputs, chunk_size)


def run_sharded(run_batch: Callable[[Any], Any], inputs):
    """``run_batch`` (flat inputs -> flat outputs, pytrees) spread over every local device.

    Each device solves a contiguous slice of the batch; problems are independent and each
    one's arithmetic does not depend on its neighbours, so the answers are those of one device.
    With one device this is ``run_batch(inputs)`` itself.
    """
    devices = jax.local_devices()
    nd = len(devices)
    total = batch_size(inputs)
    if nd == 1 or total < 2 * nd:
        return run_batch(inputs)
    per = -(-total // nd)
    inputs = _batching.pad_batch(inputs, per * nd)
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    spec = jax.sharding.PartitionSpec("batch")
    sharded = jax.shard_map(run_batch, mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)
    return jax.tree_util.tree_map(lambda o: o[:total], sharded(inputs))


def zero_tangent(x):
    """The zero tangent of an output (``float0`` for integer outputs)."""
    if jnp.issubdtype(x.dtype, jnp.integer) or x.dtype == jnp.bool_:
        return np.zeros(x.shape, dtype=jax.dtypes.float0)
    return jnp.zeros_like(x)


def envelope_jvp(solve: Callable, value_tangent: Callable) -> Callable:
    """``solve(static, inputs) -> outputs`` with the envelope theorem's JVP rule.

    ``outputs[0]`` is the optimal value; ``value_tangent(static, inputs, tangents, outputs)``
    its directional derivative: the derivative of the Lagrangian with respect to the data, at
    the returned (fixed) primal-dual solution. The other outputs carry zero tangents. Forward
    and reverse mode both work, and the iterations are never differentiated.
    """
    f = jax.custom_jvp(solve, nondiff_argnums=(0,))

    def rule(static, primals, tangents):
        (inputs,), (d_inputs,) = primals, tangents
        outs = f(static, inputs)
        dv = value_tangent(static, inputs, d_inputs, outs)
        return outs, (dv,) + tuple(jax.tree_util.tree_map(zero_tangent, o) for o in outs[1:])

    f.defjvp(rule)
    return f
