"""Iterating a batch of independent problems until each has stopped, with less and less work.

The interior points of this library stop each problem as soon as it has converged, but a
batch of them costs as much per iteration as long as one of its problems is still running:
their iteration counts spread (the grasp-margin LP needs 5 to about 15, the contact SOCP 6 to
30), and a chunk would run until its slowest problem stops. :func:`iterate_shrinking`
therefore gathers the problems still running into a batch of half the size whenever they
fit in it, down to a small floor, and scatters the results back: the work follows the number
of problems still running. Each problem runs the same iterations whichever batch it sits in;
only float32 round-off can differ with the layout (XLA vectorizes a batch of another size
differently).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def iterate_shrinking(make_step, running, data, state, *, first=0, min_size=8):
    """Iterates ``state`` until no problem is ``running``, shrinking the batch as they stop.

    Args:
      make_step: ``make_step(data)`` returns the iteration ``state -> state`` for the batch
        ``data`` (the full batch or a gathered part of it).
      running: ``running(state)``, a ``(B,)`` bool: the problems that still iterate. A
        problem must stop by itself (converged or at its iteration limit) for the loop to end.
      data, state: pytrees of arrays whose last axis is the batch axis ``B``.
      first: the whole batch runs at least this many iterations before it is first shrunk.
        ``first`` at or beyond the problems' iteration limit turns the shrinking off.
      min_size: the smallest batch gathered (the last one runs until all of its problems
        have stopped); the floor keeps the per-iteration overhead of tiny batches bounded.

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

    def level(data, st, size, n_first):
        half = size // 2
        if half < min_size:
            return loop(data, st, lambda st: True)
        # Iterate this batch while its running problems would not fit in half of it.
        st = loop(data, st, lambda st: count(st) > half, n_first)

        def shrink(st):
            idx = jnp.argsort(~running(st), stable=True)[:half]  # running problems first
            take = lambda x: jnp.take(x, idx, axis=-1)
            small = level(jax.tree_util.tree_map(take, data), jax.tree_util.tree_map(take, st),
                          half, 0)
            return jax.tree_util.tree_map(lambda x, y: x.at[..., idx].set(y), st, small)
        return jax.lax.cond(jnp.any(running(st)), shrink, lambda st: st, st)

    return level(data, state, batch, first)
