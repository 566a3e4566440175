"""Traced programs kept across processes (:func:`cached_call`), so that a new process skips
tracing and lowering jaxstab's large programs.

JAX's persistent compilation cache (:func:`jaxstab.enable_compilation_cache`) keys compiled
programs by their lowered module: a new process still traces and lowers a program before the
cache can answer, and for the gradient of :func:`jaxstab.grasp_margin` (thousands of jaxpr
equations: the kinematic chain unrolled at trace time, the IK, the LP's elimination and
envelope rule, their linearization and transpose) that is most of its first call. Here such a
program is exported with :mod:`jax.export` (its StableHLO, serialized) the first time it runs,
stored in a folder beside the compilation cache under a key of everything its tracing read,
and later processes load it and call it: tracing the call is one equation, and compiling it
hits the persistent compilation cache.

A program is used only where nothing is traced around the call: concrete arrays (an eager
call), or the concrete primal of one level of ``jax.grad`` / ``jax.vjp`` (then a forward
program that also returns the residuals of ``jax.vjp`` and a backward program that applies
them, joined by a ``jax.custom_vjp``). Under ``jit``, ``vmap``, forward-mode or higher-order
differentiation, and when the backward pass itself is traced (``jax.jacrev`` maps it), the
caller's own function runs instead: the answers are the same function's, and a staged
program never holds an exported call that a later transformation could not see through.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import re
import sys
import uuid
import threading
import warnings
from typing import Any, Callable, Optional

import jax
import numpy as np
from jax.custom_derivatives import SymbolicZero

from jaxstab.solvers.lp import native as _lp_native

# The folder of the stored programs (set by jaxstab.enable_compilation_cache), or None: off.
_STATE: dict = {"dir": None}
_LOCK = threading.Lock()
# (folder, key, part) -> the programs this process loaded or exported
LOADED: dict = {}
# What this process did, for tests and benchmarks: exports (traced here), loads (from disk).
STATS = {"exported": 0, "loaded": 0, "fallback": 0}
# Bumped when the stored format or the key's contents change.
_FORMAT = "jaxstab-programs-1"
_WARNED: set = set()


def enable(path: Optional[str]) -> None:
    """Stores and loads programs in ``path`` (created on first write); ``None`` turns it off."""
    _STATE["dir"] = None if path is None else str(path)


def folder() -> Optional[str]:
    """The folder in use, or ``None`` when off."""
    return _STATE["dir"]


def package_digest(root: pathlib.Path) -> bytes:
    """SHA-256 of the package's Python sources and native libraries under ``root`` (paths and
    bytes): any change of jaxstab's code makes new keys."""
    h = hashlib.sha256()
    files = sorted(
        p for p in root.rglob("*") if p.is_file() and p.suffix in (".py", ".so", ".dylib", ".pyd")
    )
    for p in files:
        h.update(str(p.relative_to(root)).encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.digest()


_ENV: dict = {}


def environment() -> bytes:
    """The digest of what tracing reads besides a call's own key: the versions of jax,
    jaxlib and jaxstab, jaxstab's code, the JAX settings that tracing reads
    (``jax_enable_x64``, dtype promotion and every other setting of JAX's trace context, read
    at each call: ``jax.enable_x64`` may change them), the default backend, its devices, the
    native library in use and the host threads its calls are compiled for."""
    if "static" not in _ENV:
        import jaxlib

        root = pathlib.Path(__file__).resolve().parent
        parts = [
            _FORMAT,
            jax.__version__,
            jaxlib.__version__,
            getattr(sys.modules.get("jaxstab"), "__version__", "?"),
            package_digest(root).hex(),
            jax.default_backend(),
            repr([(d.platform, d.device_kind) for d in jax.local_devices()]),
            str(_lp_native.library_path()),
            str(_lp_native.default_threads()),
            sys.version,
        ]
        _ENV["static"] = "\n".join(parts)
    h = hashlib.sha256(_ENV["static"].encode())
    h.update(_trace_settings().encode())
    return h.digest()


def _trace_settings() -> str:
    try:  # the settings jit itself keys its traces on (JAX internals)
        from jax._src import config as _config

        # (an object without a repr of its contents, the axis environment, shows its address:
        # left out; a call under named axes is traced, never stored)
        return re.sub(r" at 0x[0-9a-fA-F]+", "", repr(_config.trace_context()))
    except Exception:  # pragma: no cover - another JAX release: the main ones
        names = ("enable_x64", "default_matmul_precision", "numpy_dtype_promotion")
        return repr(tuple(getattr(jax.config, "jax_" + n, None) for n in names))


def _aval(x):
    a = jax.typeof(x)
    return jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)


def _avals(leaves) -> tuple:
    return tuple((a.shape, str(a.dtype), a.weak_type) for a in map(_aval, leaves))


def program_key(name: str, static: bytes, in_tree, leaves) -> str:
    """The hex key of a program: its name, the caller's static key (a scene's fingerprint,
    options), the arguments' tree, shapes, dtypes and weak types, and :func:`environment`."""
    h = hashlib.sha256()
    for part in (name.encode(), static, str(in_tree).encode(), repr(_avals(leaves)).encode()):
        h.update(len(part).to_bytes(8, "little") + part)
    h.update(environment())
    return h.hexdigest()


def _mode(leaves) -> Optional[str]:
    """``"eager"`` (every leaf concrete), ``"vjp"`` (concrete primals under one level of
    reverse-mode differentiation, float leaves), or ``None``: trace the function itself (any
    other tracer, or an array sharded over several devices)."""
    from jax._src.interpreters import ad

    trace = None
    for x in leaves:
        if not isinstance(x, jax.core.Tracer):
            if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
                return None  # (a program is stored for one device)
            continue
        if not isinstance(x, getattr(ad, "LinearizeTracer", ())):
            return None
        if not getattr(x._trace, "is_vjp", False) or isinstance(x.primal, jax.core.Tracer):
            return None
        if trace is not None and x._trace is not trace:
            return None
        trace = x._trace
    if trace is None:
        return "eager"
    if not all(jax.numpy.issubdtype(jax.numpy.result_type(x), np.floating) for x in leaves):
        return None
    return "vjp"


def _custom_call_checks():
    from jax import export

    names = _lp_native.ffi_target_names()
    return [export.DisabledSafetyCheck.custom_call(n) for n in names]


def _path(key: str, part: str) -> Optional[pathlib.Path]:
    d = folder()
    return None if d is None else pathlib.Path(d) / f"{key}.{part}"


def _pack(blobs) -> bytes:
    out = [_FORMAT.encode(), len(blobs).to_bytes(4, "little")]
    for b in blobs:
        out += [len(b).to_bytes(8, "little"), bytes(b)]
    return b"".join(out)


def _unpack(data: bytes) -> list:
    head = _FORMAT.encode()
    if not data.startswith(head):
        raise ValueError("not a stored program")
    i = len(head)
    count = int.from_bytes(data[i : i + 4], "little")
    i += 4
    blobs = []
    for _ in range(count):
        n = int.from_bytes(data[i : i + 8], "little")
        blobs.append(bytearray(data[i + 8 : i + 8 + n]))
        if len(blobs[-1]) != n:
            raise ValueError("truncated")
        i += 8 + n
    if i != len(data):
        raise ValueError("trailing bytes")
    return blobs


def _load(key: str, part: str) -> Optional[list]:
    """The programs of ``part`` this process holds or has stored (one file: a forward and
    backward pair is written and read together), or ``None``: absent, unreadable or of
    another format."""
    from jax import export

    memo = LOADED.get((folder(), key, part))
    if memo is not None:
        return memo
    p = _path(key, part)
    if p is None or not p.exists():
        return None
    try:
        exps = [export.deserialize(b) for b in _unpack(p.read_bytes())]
    except Exception:  # a truncated or foreign file: exported again (and overwritten)
        return None
    STATS["loaded"] += 1
    LOADED[(folder(), key, part)] = exps
    return exps


def _store(key: str, part: str, exps) -> list:
    """Writes the programs (atomically: a concurrent reader sees all of them or none) and
    returns them as read back, so that this process runs what a later one will load."""
    from jax import export

    blobs = [e.serialize() for e in exps]
    p = _path(key, part)
    if p is not None:
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_name(f"{p.name}.{os.getpid()}-{uuid.uuid4().hex}.tmp")
            with open(tmp, "xb") as f:
                f.write(_pack(blobs))
            os.replace(tmp, p)
        except OSError as e:  # a read-only folder: the programs still run, unstored
            _warn_once("store", f"jaxstab: cannot store programs in {p.parent}: {e}")
    STATS["exported"] += 1
    exps = [export.deserialize(b) for b in blobs]
    LOADED[(folder(), key, part)] = exps
    return exps


def _warn_once(tag: str, msg: str) -> None:
    if tag not in _WARNED:
        _WARNED.add(tag)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)


def _export(fn: Callable, specs):
    from jax import export

    return export.export(jax.jit(fn), disabled_checks=_custom_call_checks())(*specs)


def _flat_fun(fun: Callable, in_tree, out_tree) -> Callable:
    def flat(*xs):
        out = fun(*jax.tree_util.tree_unflatten(in_tree, xs))
        leaves, tree = jax.tree_util.tree_flatten(out)
        if tree != out_tree:
            raise _TreeMismatch(f"expected outputs {out_tree}, traced {tree}")
        return tuple(leaves)

    return flat


class _TreeMismatch(Exception):
    """The caller's output tree is not the one its function returns (a bug of the caller)."""


def _primal(key: str, flat: Callable, specs) -> Any:
    exps = _load(key, "primal")
    if exps is None:
        exps = _store(key, "primal", [_export(flat, specs)])
    return exps[0]


def _vjp_pair(key: str, flat: Callable, specs, n_out: int) -> tuple:
    """``(fwd, bwd)``: ``fwd(xs) = (outputs, residuals of jax.vjp)``; ``bwd(residuals,
    cotangents of the float outputs) = cotangents of xs``."""
    exps = _load(key, "vjp")
    if exps is not None:
        return exps[0], exps[1]
    held: dict = {}

    def fwd(*xs):
        out, pull = jax.vjp(flat, *xs)
        res, held["tree"] = jax.tree_util.tree_flatten(pull)
        return (*out, *res)

    fwd_exp = _export(fwd, specs)
    out_avals = fwd_exp.out_avals[:n_out]
    floating = [np.issubdtype(a.dtype, np.inexact) for a in out_avals]
    n_res = len(fwd_exp.out_avals) - n_out

    def bwd(*args):
        pull = jax.tree_util.tree_unflatten(held["tree"], args[:n_res])
        given = iter(args[n_res:])
        cts = tuple(
            next(given) if f else np.zeros(a.shape, jax.dtypes.float0)
            for a, f in zip(out_avals, floating)
        )
        return tuple(pull(cts))

    res_specs = [_aval_spec(a) for a in fwd_exp.out_avals[n_out:]]
    ct_specs = [_aval_spec(a) for a, f in zip(out_avals, floating) if f]
    bwd_exp = _export(bwd, res_specs + ct_specs)
    fwd_exp, bwd_exp = _store(key, "vjp", [fwd_exp, bwd_exp])
    return fwd_exp, bwd_exp


def _aval_spec(a):
    return jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=getattr(a, "weak_type", False))


def _vjp_call(fwd_exp, bwd_exp, flat: Callable, leaves, n_out: int):
    """The outputs, differentiable in reverse mode through the stored programs."""
    out_avals = fwd_exp.out_avals[:n_out]
    floating = [np.issubdtype(a.dtype, np.inexact) for a in out_avals]

    @jax.custom_vjp
    def f(*xs):
        return tuple(fwd_exp.call(*xs)[:n_out])

    def f_fwd(*xs):
        xs = tuple(x.value for x in xs)  # (symbolic_zeros: primals come wrapped)
        out = fwd_exp.call(*xs)
        return tuple(out[:n_out]), (tuple(out[n_out:]), xs)

    def f_bwd(saved, cts):
        res, xs = saved
        # The outputs nothing depends on (the info fields of a margin's gradient) come as
        # symbolic zeros: host zeros for the program (no small zero-filling program each).
        zero = [isinstance(c, SymbolicZero) for c in cts]
        if any(isinstance(c, jax.core.Tracer) for c in cts):
            # a traced backward pass (jax.jacrev maps it): the function's own derivative
            STATS["fallback"] += 1
            cts = [
                np.zeros(a.shape, a.dtype if fl else jax.dtypes.float0) if z else c
                for a, c, z, fl in zip(out_avals, cts, zero, floating)
            ]
            return jax.vjp(flat, *xs)[1](tuple(cts))
        given = [
            np.zeros(a.shape, a.dtype) if z else c
            for a, c, z, fl in zip(out_avals, cts, zero, floating)
            if fl
        ]
        return tuple(bwd_exp.call(*res, *given))

    f.defvjp(f_fwd, f_bwd, symbolic_zeros=True)
    return f(*leaves)


def cached_call(name: str, static: bytes, fun: Callable, args: tuple, out_tree) -> Any:
    """``fun(*args)``, through a stored program where one applies (module docstring).

    Args:
      name: the program's name (part of its key).
      static: bytes identifying everything ``fun`` closes over (a scene's fingerprint, the
        options): two calls with equal ``static`` and arguments of the same tree, shapes and
        dtypes must trace to the same program.
      fun: the function (traceable, jit-able; its arguments a pytree of arrays).
      args: its arguments.
      out_tree: the tree structure of ``fun``'s outputs (known without tracing it).
    """
    if folder() is None:
        return fun(*args)
    leaves, in_tree = jax.tree_util.tree_flatten(args)
    mode = _mode(leaves)
    if mode is None:
        STATS["fallback"] += 1
        return fun(*args)
    primals = [x.primal if isinstance(x, jax.core.Tracer) else x for x in leaves]
    key = program_key(name, static, in_tree, primals)
    specs = [_aval(x) for x in primals]
    flat = _flat_fun(fun, in_tree, out_tree)
    _lp_native.available()  # the FFI targets a loaded program calls, registered
    try:
        with _LOCK:
            progs = (
                (_primal(key, flat, specs),)
                if mode == "eager"
                else _vjp_pair(key, flat, specs, out_tree.num_leaves)
            )
    except Exception as e:  # what jax.export cannot serialize: the function itself
        _warn_once(name, f"jaxstab: {name} runs without a stored program ({type(e).__name__}: {e})")
        STATS["fallback"] += 1
        return fun(*args)
    if mode == "eager":
        outs = progs[0].call(*leaves)
    else:
        outs = _vjp_call(progs[0], progs[1], flat, leaves, out_tree.num_leaves)
    return jax.tree_util.tree_unflatten(out_tree, outs)
