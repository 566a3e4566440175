"""The batch driver: a flat batch solved in chunks, spread over the local devices."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.solvers import batching as _batching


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

