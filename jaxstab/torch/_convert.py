"""Torch <-> JAX conversion for the bridge: the checks of a problem's tensors, DLPack both
ways, the statics (scenes, options) that ride through the custom ops as content keys."""

from __future__ import annotations

from typing import Any, Optional, Sequence

import jax
import torch

from jaxstab.values import fingerprint

FLOATS = (torch.float32, torch.float64)

# Static arguments of the custom ops (scenes, operations, options), by a key of their
# contents: a custom op's arguments are tensors and plain values, and a key that follows the
# contents keeps torch.compile's graphs valid across calls with equal statics.
_STATICS: dict[str, Any] = {}
_KEYS: dict[Any, str] = {}


def _token(v):
    """``v``'s contents as a hashable token: its fingerprint, else ``v`` itself where it
    hashes by its contents (a Scene), else its identity (the value is kept alive here)."""
    try:
        return fingerprint(v)
    except TypeError:
        pass
    try:
        hash(v)
        return ("value", v)
    except TypeError:
        return ("id", id(v))


def static_key(*values) -> str:
    """A key for ``values`` (equal contents, equal key), kept for :func:`statics`."""
    token = tuple(_token(v) for v in values)
    key = _KEYS.get(token)
    if key is None:
        key = f"statics{len(_KEYS)}"
        _KEYS[token] = key
        _STATICS[key] = values
    return key


def statics(key: str) -> tuple:
    return _STATICS[key]


def check_fields(named: Sequence[tuple[str, Any]]):
    """Checks the tensors of one problem (``(field name, tensor or None)`` pairs) and brings
    them to one floating dtype.

    Returns ``(tensors, dtype, device)``: the tensors (integer ones cast to ``dtype``), the
    problem's floating dtype and its device.

    Raises:
      ValueError: naming the field: not a tensor, not dense (sparse, nested, MKL-DNN
        layouts: nothing DLPack carries), a complex or unsupported dtype, ``requires_grad``
        on a dtype that the margin is not differentiable in (anything but float32 and
        float64), float32 and float64 mixed in one problem (no silent promotion), fields on
        different devices, or float64 while JAX's 64-bit mode is off.
    """
    dtype: Optional[torch.dtype] = None
    device: Optional[torch.device] = None
    first = ""
    for name, t in named:
        if t is None:
            continue
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
        if t.layout != torch.strided:
            raise ValueError(
                f"{name}: expected a dense (strided) tensor, got layout {t.layout}: DLPack "
                "carries dense tensors only (call .to_dense() first)"
            )
        if t.requires_grad and t.dtype not in FLOATS:
            raise ValueError(
                f"{name}: requires_grad on dtype {t.dtype}; the margin is differentiable in "
                "float32 and float64 tensors only"
            )
        if t.is_complex() or not (t.is_floating_point() or t.dtype in (torch.int32, torch.int64)):
            raise ValueError(
                f"{name}: expected a float32 or float64 tensor (or an integer one, cast), got "
                f"dtype {t.dtype}"
            )
        if device is None:
            device, first = t.device, name
        elif t.device != device:
            raise ValueError(
                f"{name}: every tensor of one problem must be on one device; {first} is on "
                f"{device}, {name} on {t.device}"
            )
        if t.is_floating_point():
            if t.dtype not in FLOATS:
                raise ValueError(
                    f"{name}: expected float32 or float64, got dtype {t.dtype} (cast it first)"
                )
            if dtype is None:
                dtype = t.dtype
            elif t.dtype != dtype:
                raise ValueError(
                    f"{name}: expected dtype {dtype} like the problem's other floating fields, "
                    f"got {t.dtype} (no silent promotion: cast one of them)"
                )
    if dtype is None:
        dtype = torch.float32
    out = [None if t is None else (t if t.dtype == dtype else t.to(dtype)) for _, t in named]
    return out, dtype, device if device is not None else torch.device("cpu")


def check_x64(dtype: torch.dtype) -> None:
    """Raises ``ValueError`` for float64 while JAX's 64-bit mode is off (checked when the op
    runs: a compiled graph does not read JAX's configuration)."""
    if (
        dtype == torch.float64
        and not jax.dtypes.canonicalize_dtype(jax.numpy.float64) == jax.numpy.float64
    ):
        raise ValueError(
            "dtype: float64 tensors need JAX's 64-bit mode: call "
            "jax.config.update('jax_enable_x64', True) first (or pass float32 tensors)"
        )


def _jax_device_for(t: torch.Tensor):
    """The JAX device that can read ``t`` in place, or ``None`` (then it goes through the
    host)."""
    if t.device.type == "cpu":
        return "cpu"
    if t.device.type == "cuda":
        try:
            gpus = jax.devices("gpu")
        except RuntimeError:
            return None
        return "gpu" if gpus else None
    return None


def to_jax(name: str, t: Optional[torch.Tensor], host: bool = False):
    """``t`` as a JAX array through DLPack: no copy for a contiguous tensor on a device JAX
    has (a CPU tensor, a CUDA one where JAX has the GPU); a non-contiguous tensor (a
    slice with a step, a broadcast view) is copied to a contiguous one first, and a CUDA
    tensor that JAX cannot see goes through the host (a copy each way).

    ``host=True``: a CPU tensor becomes a numpy view of its memory instead (no copy either),
    for the calls that read host data in place (jaxstab's eager native kernels): making a
    JAX array costs about 0.1 ms per field (DLPack or ``device_put``), a view microseconds."""
    if t is None:
        return None
    t = t.detach()
    if t.is_conj():
        t = t.resolve_conj()
    if t.is_neg():
        t = t.resolve_neg()
    if _jax_device_for(t) is None:
        t = t.cpu()
    if not t.is_contiguous():
        t = t.contiguous()
    if host and t.device.type == "cpu":
        return t.numpy()
    try:
        return jax.dlpack.from_dlpack(t)
    except Exception as e:  # what no copy can fix (an exotic storage)
        raise ValueError(
            f"{name}: DLPack refused the tensor (shape {tuple(t.shape)}, strides "
            f"{tuple(t.stride())}, device {t.device}): {' '.join(str(e).split())[:200]}"
        ) from None


def to_torch(a, device: torch.device) -> torch.Tensor:
    """A JAX array as a torch tensor on ``device`` (DLPack; no copy where it is there)."""
    t = torch.from_dlpack(a)
    return t if t.device == device else t.to(device)
