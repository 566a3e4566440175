"""Values: content fingerprints (equality and hashing of immutable values by what they hold),
and whether values are concrete or traced.

A :class:`~jaxstab.Scene` (and the :class:`~jaxstab.Robot` objects in it) is a static argument
of compiled functions. ``jax.jit`` keys its cache of programs on the static arguments' hash and
equality, so both must follow the contents: two scenes with the same contents share a program,
and a scene that differs in anything (a gravity flag, a face, one joint limit) never reuses
another's. :func:`fingerprint` condenses a value into a SHA-256 digest of an unambiguous
encoding of everything it holds (arrays by dtype, shape and bytes; floats exactly); the
immutable classes compute it once and compare and hash by it.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np


def fingerprint(*values) -> bytes:
    """SHA-256 digest (32 bytes) of the contents of ``values``.

    Handles ``None``, ``bool``, ``int``, ``float``, ``complex``, ``str``, ``bytes``, NumPy and
    concrete JAX arrays and scalars, tuples and lists, mappings (keys sorted by their
    encoding), dataclass instances (class name and every field), and objects with a
    ``_fingerprint()`` method returning bytes (their own digest).

    Raises:
      TypeError: a value of another type, or a traced JAX value (which holds no contents).
    """
    h = hashlib.sha256()
    for v in values:
        h.update(_encode(v))
    return h.digest()


def _tagged(tag: bytes, payload: bytes) -> bytes:
    return tag + len(payload).to_bytes(8, "little") + payload


def _encode(v) -> bytes:
    if v is None:
        return b"N"
    if isinstance(v, (bool, np.bool_)):
        return b"T" if v else b"F"
    if isinstance(v, (int, np.integer)):
        return _tagged(b"i", str(int(v)).encode())
    if isinstance(v, (float, np.floating)):
        return _tagged(b"f", float(v).hex().encode())
    if isinstance(v, complex):
        return _tagged(b"z", (v.real.hex() + "," + v.imag.hex()).encode())
    if isinstance(v, str):
        return _tagged(b"s", v.encode())
    if isinstance(v, bytes):
        return _tagged(b"y", v)
    if isinstance(v, jax.core.Tracer):
        raise TypeError(
            "fingerprint: a traced value has no contents to fingerprint; scenes, "
            "robots and their parts hold concrete (host) data"
        )
    if isinstance(v, (np.ndarray, jax.Array)):
        a = np.ascontiguousarray(np.asarray(v))
        if a.dtype == object:
            raise TypeError("fingerprint: arrays of Python objects are not supported")
        head = f"{a.dtype.str}{a.shape}".encode()
        return _tagged(b"a", _tagged(b"h", head) + a.tobytes())
    if isinstance(v, (tuple, list)):
        return _tagged(b"t" if isinstance(v, tuple) else b"l", b"".join(_encode(x) for x in v))
    if isinstance(v, Mapping):
        items = sorted((_encode(k), _encode(x)) for k, x in v.items())
        return _tagged(b"d", b"".join(k + x for k, x in items))
    own = getattr(v, "_fingerprint", None)
    if callable(own):
        return _tagged(b"o", _type_name(v) + own())
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        fields = b"".join(
            _encode(f.name) + _encode(getattr(v, f.name)) for f in dataclasses.fields(v)
        )
        return _tagged(b"c", _type_name(v) + fields)
    raise TypeError(f"fingerprint: cannot fingerprint a value of type {type(v).__name__}")


def _type_name(v) -> bytes:
    t = type(v)
    return _tagged(b"n", f"{t.__module__}.{t.__qualname__}".encode())


class ValueEquality:
    """Mixin for frozen dataclasses holding host data: ``==`` and ``hash`` by the contents of
    every field (:func:`fingerprint`, computed on first use and kept)."""

    def _fingerprint(self) -> bytes:
        d = self.__dict__.get("_digest")
        if d is None:
            fields = dataclasses.fields(cast(Any, self))  # the subclass is a dataclass
            d = fingerprint(*((f.name, getattr(self, f.name)) for f in fields))
            object.__setattr__(self, "_digest", d)
        return d

    def __eq__(self, other) -> bool:
        if self is other:
            return True
        if type(other) is not type(self):
            return NotImplemented
        return self._fingerprint() == other._fingerprint()

    def __hash__(self) -> int:
        return hash(self._fingerprint())


# The fast path of under_trace; another JAX release may move these: then the probe alone.
_EvalTrace: Any = None
_trace_ctx: Any = None
try:
    from jax._src import core as _jax_core

    _EvalTrace, _trace_ctx = _jax_core.EvalTrace, _jax_core.trace_ctx
except (ImportError, AttributeError):  # pragma: no cover
    pass


def under_trace() -> bool:
    """True while a JAX transformation stages operations out here (inside ``jit``): then even
    operations on concrete arrays give tracers, which must not cross into other threads (nor
    be turned into Python booleans). At the top level (JAX's eval trace) it answers at once;
    elsewhere it probes with an operation (about 40 us: a dispatched ``jnp.zeros``)."""
    if _trace_ctx is not None and type(_trace_ctx.trace) is _EvalTrace:
        return False
    return isinstance(jnp.zeros(()), jax.core.Tracer)


def host_array(x):
    """``x`` as a numpy array (no copy) when its data is on the host: a numpy array, or a
    concrete JAX array on a CPU device; ``None`` otherwise (a tracer, or an accelerator's
    array). Host-side indexing and checks of such data run in numpy, with no program to
    compile (an eager ``jnp`` operation compiles one of its own for every shape)."""
    if isinstance(x, np.ndarray):
        return x
    if isinstance(x, jax.core.Tracer) or not isinstance(x, jax.Array):
        return None
    try:
        if all(d.platform == "cpu" for d in x.devices()):
            return np.asarray(x)
    except Exception:  # deleted or not addressable here: leave it to JAX
        return None
    return None


def to_device(x, dtype=None):
    """``jnp.asarray(x, dtype)``, but host data (numpy, Python numbers) is transferred with
    ``jax.device_put``: ``jnp.asarray`` of a numpy array compiles a small copy program for
    every new shape, a transfer compiles nothing."""
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(x, dtype)
    a = np.asarray(x)
    want = jax.dtypes.canonicalize_dtype(dtype if dtype is not None else a.dtype)
    return jax.device_put(np.asarray(a, want))


def is_concrete(tree) -> bool:
    """True when no leaf of ``tree`` is a tracer and nothing is being traced here: only then
    can the batch be split across host threads."""
    leaves = jax.tree_util.tree_leaves(tree)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves) and not under_trace()
