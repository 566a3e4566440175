"""The bridge's custom ops: one ``torch.library.custom_op`` per jaxstab function, opaque to
``torch.compile``, with an autograd formula of plain torch operations.

Every margin here is a function of its own problem's (or configuration's) data alone. So when
a field requires a gradient, the forward pass broadcasts it to the whole batch and takes
jaxstab's envelope-theorem vector-Jacobian product once, with a cotangent of ones (``jax.vjp``):
that gives ``d margin_b / d field_b`` for every problem ``b`` at once, which the op returns
as an extra output. The backward pass is then ``sum_to_size(g * J)`` in torch: no second
solve, nothing held but tensors (so it runs inside a compiled graph as well), and exact for
any cotangent ``g`` (``torch.autograd.gradcheck``). Only first derivatives are available.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import torch

from jaxstab.torch._convert import check_x64, static_key, statics, to_jax, to_torch


@dataclasses.dataclass(frozen=True)
class OpSpec:
    """One bridged function.

    Attributes:
      name: the custom op's name (``jaxstab::name``).
      fields: ``(field name, number of trailing axes)`` of its tensor arguments.
      outputs: per output, ``(kind, trailing shape from the inputs' sizes)``: kind ``"f"``
        the problem's dtype, ``"i"`` int32, ``"b"`` bool; the first output is the margin.
      call: ``call(statics, arrays) -> tuple`` of JAX outputs (the margin first).
    """

    name: str
    fields: tuple
    outputs: tuple
    call: Callable


def batch_shape(spec: OpSpec, shapes: Sequence) -> tuple:
    lead = [tuple(s)[: len(s) - nt] for (_, nt), s in zip(spec.fields, shapes) if s is not None]
    return tuple(torch.broadcast_shapes(*lead)) if lead else ()


def _forward(spec: OpSpec, tensors, mask: int, key: str):
    st = statics(key)
    device = next(t.device for t in tensors if t is not None)
    check_x64(next(t.dtype for t in tensors if t is not None and t.is_floating_point()))
    idx = [i for i, t in enumerate(tensors) if (mask >> i) & 1 and t is not None]
    # without a gradient, CPU tensors go in as numpy views (jaxstab reads host data in place)
    arrays = [to_jax(f, t, host=not idx) for (f, _), t in zip(spec.fields, tensors)]
    jac: dict = {}
    if not idx:
        outs = tuple(spec.call(st, arrays))
    else:
        batch = batch_shape(spec, [None if a is None else a.shape for a in arrays])
        nts = [spec.fields[i][1] for i in idx]
        diff = [
            jnp.broadcast_to(arrays[i], batch + arrays[i].shape[arrays[i].ndim - nt :])
            for i, nt in zip(idx, nts)
        ]

        def margin_of(*d):
            a = list(arrays)
            for i, x in zip(idx, d):
                a[i] = x
            out = tuple(spec.call(st, a))
            return out[0], out[1:]

        margin, vjp, rest = jax.vjp(margin_of, *diff, has_aux=True)
        jac = dict(zip(idx, vjp(jnp.ones_like(margin))))
        outs = (margin,) + tuple(rest)
    dtype = next(t.dtype for t in tensors if t is not None and t.is_floating_point())
    kinds = {"f": dtype, "i": torch.int32, "b": torch.bool}
    res = []
    for o, (kind, _) in zip(outs, spec.outputs):
        t = to_torch(o, device)
        res.append(t if t.dtype == kinds[kind] else t.to(kinds[kind]))
    for i in range(len(spec.fields)):
        res.append(
            to_torch(jac[i], device) if i in jac else torch.empty(0, dtype=dtype, device=device)
        )
    return res


def _fake(spec: OpSpec, tensors, mask: int, key: str):
    device = next(t.device for t in tensors if t is not None)
    dtype = next(t.dtype for t in tensors if t is not None and t.is_floating_point())
    shapes = [None if t is None else tuple(t.shape) for t in tensors]
    batch = batch_shape(spec, shapes)
    sizes = dict(zip((f for f, _ in spec.fields), shapes))
    kinds = {"f": dtype, "i": torch.int32, "b": torch.bool}
    res = [
        torch.empty(batch + tuple(trailing(sizes)), dtype=kinds[kind], device=device)
        for kind, trailing in spec.outputs
    ]
    for i, ((_, nt), s) in enumerate(zip(spec.fields, shapes)):
        if (mask >> i) & 1 and s is not None:
            res.append(torch.empty(batch + s[len(s) - nt :], dtype=dtype, device=device))
        else:
            res.append(torch.empty(0, dtype=dtype, device=device))
    return res


def _all_ones(g: torch.Tensor) -> bool:
    # (a sum's cotangent: skip the product; inside a compiled graph, always multiply)
    if torch.compiler.is_compiling():
        return False
    return bool(g.numel()) and bool((g == 1).all())


def register(spec: OpSpec):
    """Defines ``jaxstab::<spec.name>`` with its fake (shape) function and autograd formula;
    returns the op, called as ``op(*tensors, mask, key)``, ``mask`` the bits of the fields
    whose gradient the forward pass takes, ``key`` the statics' key
    (:func:`~jaxstab.torch._convert.static_key`)."""
    n = len(spec.fields)
    n_out = len(spec.outputs)
    schema = "(" + ", ".join(f"Tensor? {f}" for f, _ in spec.fields)
    schema += ", int mask, str key) -> Tensor[]"

    def impl(*args):
        return _forward(spec, list(args[:n]), int(args[n]), str(args[n + 1]))

    op = torch.library.custom_op(f"jaxstab::{spec.name}", impl, mutates_args=(), schema=schema)

    def fake(*args):
        return _fake(spec, list(args[:n]), int(args[n]), str(args[n + 1]))

    op.register_fake(fake)

    def setup_context(ctx, inputs, output):
        ctx.shapes = [None if t is None else tuple(t.shape) for t in inputs[:n]]
        ctx.mask = int(inputs[n])
        ctx.save_for_backward(*output[n_out:])
        # only the margin has a gradient: no zero gradients are made for the other outputs
        # (at 10^4 problems, filling them cost more than the rest of the backward pass)
        ctx.mark_non_differentiable(*output[1:])
        ctx.set_materialize_grads(False)

    def backward(ctx, grads):
        g = grads[0]
        out: list = [None] * (n + 2)
        if g is None:
            return tuple(out)
        jacs = ctx.saved_tensors
        ones = _all_ones(g)
        for i, ((_, nt), shape) in enumerate(zip(spec.fields, ctx.shapes)):
            if shape is None or not (ctx.mask >> i) & 1:
                continue
            j = jacs[i]
            gi = j if ones else g.reshape(tuple(g.shape) + (1,) * nt) * j
            if tuple(gi.shape) != shape:
                gi = gi.sum_to_size(shape)
            out[i] = gi
        return tuple(out)

    op.register_autograd(backward, setup_context=setup_context)
    return op


def call(op, spec: OpSpec, tensors, grad: bool, *key_values):
    """Runs ``op`` on ``tensors``: the gradient is taken for every tensor that requires one
    (``grad`` and autograd on); returns the op's main outputs, the margin first, the others
    detached (they carry no gradient)."""
    mask = 0
    if grad and torch.is_grad_enabled():
        for i, t in enumerate(tensors):
            if t is not None and t.requires_grad:
                mask |= 1 << i
    key = _key(*key_values)
    outs = op(*tensors, mask, key)
    n_out = len(spec.outputs)
    return [outs[0]] + [o.detach() for o in outs[1:n_out]]


@torch.compiler.assume_constant_result
def _key(*values) -> str:
    # (a compiled graph keeps the key of the statics it was traced with)
    return static_key(*values)


def split_last(a, sizes: Sequence[int]):
    """``a (..., sum(sizes))`` split along its last axis (a JAX array)."""
    cuts = np.cumsum([0] + list(sizes))
    return tuple(a[..., int(cuts[i]) : int(cuts[i + 1])] for i in range(len(sizes)))
