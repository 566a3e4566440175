"""Iterating a batch of independent problems until each has stopped, with less and less work.

The interior points of this library stop each problem as soon as it has converged, but a
batch of them costs as much per iteration as long as one of its problems is still running:
their iteration counts spread (the grasp-margin LP needs 5 to about 15, the contact SOCP 6 to
30), and a chunk would run until its slowest problem stops. :func:`iterate_shrinking`
therefore gathers the problems still running into a batch a quarter the size as soon as they
fit in it, finishes them there and scatters the results back. Every batch size is a copy of
the iteration in the compiled program, so one smaller size is the default: on the grasp-margin
LP a ladder of halvings down to 8 problems was no faster (within noise) and compiled 2.4 times
longer (23.5 s against 9.9 s for a chunk of 1024). Each problem runs the same iterations
whichever batch it sits in; only float32 round-off can differ with the layout (XLA vectorizes a batch of another size
differently).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def iterate_shrinking(make_step, running, data, state, *, first=0, factor=4, levels=1, min_size=8):
    """Iterates ``state`` until no problem is ``running``, shrinking the batch as they stop.

    Args:
      make_step: ``make_step(data)`` returns the iteration ``state -> state`` for the batch
        ``data`` (the full batch or a gathered part of it).
      running: ``running(state)``, a ``(B,)`` bool: the problems that still iterate. A
        problem must stop by itself (converged or at its iteration limit) for the loop to end.
      data, state: pytrees of arrays whose last axis is the batch axis ``B``.
      first: the whole batch runs at least this many iterations before it is first shrunk.
        ``first`` at or beyond the problems' iteration limit turns the shrinking off.
      factor: each smaller batch holds ``1 / factor`` of the one before; the problems move
        there once no more than that many are running.
      levels: how many times the batch may shrink (each level is one more copy of the
        iteration for the compiler); the last batch runs until all of its problems stop.
      min_size: no batch smaller than this is made.

    Returns the final ``state``, with every problem's entries where its iterations left them.
    """
    batch = jax.tree_util.tree_leaves(state)[0].shape[-1]

    def count(st):
        return jnp.sum(running(st).astype(jnp.int32))

    def loop(data, st, keep_going, n_first=0):
        step = make_step(data)

        def cond(carry):
            st, k = carry
            return jnp.any(running(st)) & ((k < n_first) | keep_going(st))

        def body(carry):
            st, k = carry
            return step(st), k + 1
        return jax.lax.while_loop(cond, body, (st, jnp.array(0, jnp.int32)))[0]

    def level(data, st, size, n_first, left):
        smaller = size // factor
        if smaller < min_size or left == 0:
            return loop(data, st, lambda st: True)
        # Iterate this batch while its running problems would not fit in the smaller one.
        st = loop(data, st, lambda st: count(st) > smaller, n_first)

        def shrink(st):
            idx = jnp.argsort(~running(st), stable=True)[:smaller]  # running problems first
            take = lambda x: jnp.take(x, idx, axis=-1)
            small = level(jax.tree_util.tree_map(take, data), jax.tree_util.tree_map(take, st),
                          smaller, 0, left - 1)
            return jax.tree_util.tree_map(lambda x, y: x.at[..., idx].set(y), st, small)
        return jax.lax.cond(jnp.any(running(st)), shrink, lambda st: st, st)

    return level(data, state, batch, first, levels)
