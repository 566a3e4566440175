"""The native CPU kernels (``csrc/``), called through XLA's foreign function interface.

The compiled library (:mod:`jaxstab.native_library` loads it) exports typed XLA FFI
handlers; they are registered with :func:`jax.ffi.register_ffi_target` on first use and
called with :func:`jax.ffi.ffi_call`, so ``jit``, ``vmap`` (one call over the whole batch),
``grad`` and ``jvp`` (through the solver's custom JVP rule, which stays in JAX) and
``shard_map`` over host devices all work.

:func:`margin_lp` solves the grasp-margin LP of a flat batch in double precision with an
active-set method (``csrc/margin_lp.h`` explains it), the batch split over the host's cores.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab import native_library as _lib
from jaxstab.solvers import driver
from jaxstab.solvers.driver import Kernel

_TARGETS = {
    np.dtype(np.float32): ("jaxstab_margin_lp_f32", "JaxstabMarginLpF32"),
    np.dtype(np.float64): ("jaxstab_margin_lp_f64", "JaxstabMarginLpF64"),
}
_FAMILY_TARGETS = {
    np.dtype(np.float32): ("jaxstab_margin_lp_family_f32", "JaxstabMarginLpFamilyF32"),
    np.dtype(np.float64): ("jaxstab_margin_lp_family_f64", "JaxstabMarginLpFamilyF64"),
}


# (the loader is shared with the other bindings: re-exported under the names callers use)
NativeUnavailable = _lib.NativeUnavailable
library_path = _lib.library_path
default_threads = _lib.default_threads


def ffi_target_names() -> tuple:
    """The names of the FFI targets this module registers (what a program calling the kernel
    names in its custom calls: :mod:`jaxstab.program_cache` exports such programs)."""
    return tuple(name for name, _ in (*_TARGETS.values(), *_FAMILY_TARGETS.values()))


@functools.lru_cache(maxsize=None)
def load_library() -> ctypes.CDLL:
    lib = _lib.load()  # raises NativeUnavailable with instructions when not built
    for name, symbol in (*_TARGETS.values(), *_FAMILY_TARGETS.values()):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib


def library() -> ctypes.CDLL:
    """The loaded native library with the grasp LP's FFI targets registered; raises
    :class:`~jaxstab.native_library.NativeUnavailable` where none is built."""
    return load_library()


def available() -> bool:
    """Whether the native kernels can be loaded."""
    try:
        load_library()
    except (NativeUnavailable, OSError):
        return False
    return True


def margin_lp(
    G,
    JT,
    tlo,
    thi,
    wlo,
    whi,
    wext,
    toff,
    *,
    max_steps: int,
    tol: float,
    threads: Optional[int] = None,
    count=None,
    temperature: Optional[float] = None,
    newton_iterations: int = 50,
):
    """The grasp-margin LP of a flat batch (every array batch-first, one dtype).

    Args:
      G: ``(N, 6, m)``; JT: ``(N, n, m)``; tlo, thi, toff: ``(N, n)``; wlo, whi: ``(N, m)``;
        wext: ``(N, 6)``. float32 or float64 (solved in float64 either way).
      max_steps: active-set steps at most per problem.
      tol: certificate tolerance of ``CONVERGED`` (margin units, relative to ``1 + |margin|``).
      threads: threads of the call (``None``: :func:`~jaxstab.native_library.default_threads`).
      count: int32 scalar (may be traced): solve only the first ``count`` problems, the rest
        being padding whose outputs are zero; ``None``: all ``N``.
      temperature: ``None`` for the LP's margin; ``T > 0`` for the smooth margin of
        :func:`jaxstab.smooth_margin` (Newton's method from the LP's solution, at most
        ``newton_iterations``), whose soft-min weights are returned in place of ``pu, pl``.

    Returns:
      ``(margin, wrenches, torques, status, steps, pu, pl, y)``: shapes ``(N,)``, ``(N, m)``,
      ``(N, n)``, ``(N,)`` int32, ``(N,)`` int32, ``(N, n + m)`` twice and ``(N, 6)``: the
      multipliers of the upper and lower limit rows and of the balance (the JVP rule's input).
    """
    load_library()
    dtype = np.dtype(G.dtype)
    if dtype not in _TARGETS:
        raise ValueError(f"native kernel: expected float32 or float64 data, got {dtype}")
    n_batch, _, m = G.shape
    n = JT.shape[-2]
    p = n + m
    f = lambda *shape: jax.ShapeDtypeStruct(shape, dtype)
    i = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.int32)
    out_types = (
        f(n_batch),
        f(n_batch, m),
        f(n_batch, n),
        i(n_batch),
        i(n_batch),
        f(n_batch, p),
        f(n_batch, p),
        f(n_batch, 6),
    )
    call = jax.ffi.ffi_call(_TARGETS[dtype][0], out_types, vmap_method="broadcast_all")
    nthreads = default_threads() if threads is None else int(threads)
    count = jnp.asarray(n_batch if count is None else count, jnp.int32)
    return call(
        G,
        JT,
        tlo,
        thi,
        wlo,
        whi,
        wext,
        toff,
        count,
        max_steps=np.int64(max_steps),
        tol=np.float64(tol),
        threads=np.int64(nthreads),
        temperature=np.float64(0.0 if temperature is None else temperature),
        newton_iterations=np.int64(newton_iterations),
    )


def kernel(
    max_steps: int,
    tol: float,
    threads: Optional[int],
    temperature: Optional[float] = None,
    newton_iterations: int = 50,
) -> Kernel:
    """:func:`margin_lp` as a :class:`~jaxstab.solvers.driver.Kernel` over a chunk of the 8
    flat arrays: ``init`` solves the chunk in one foreign call, and no problem is left
    running. The arguments are :func:`margin_lp`'s."""
    return driver.foreign_kernel(
        lambda inputs: margin_lp(
            *inputs,
            max_steps=max_steps,
            tol=tol,
            threads=threads,
            temperature=temperature,
            newton_iterations=newton_iterations,
        )
    )


def margin_lp_family(
    G, JT, tlo, thi, wlo, whi, wext, toff, *, max_steps: int, tol: float, threads=None
):
    """The grasp-margin LPs of ``C`` candidates under ``q`` external wrenches each, solved per
    candidate as one family (``csrc/margin_lp.cc``, ``SolveFamily``: the setup that does not
    depend on the wrench once, each further wrench by dual simplex steps from the previous
    one's optimal basis; the certificate of :func:`margin_lp`).

    Args:
      G: ``(C, 6, m)``; JT: ``(C, n, m)``; tlo, thi, toff: ``(C, n)``; wlo, whi: ``(C, m)``;
        wext: ``(C, q, 6)``. One dtype, float32 or float64 (solved in float64 either way).
      max_steps, tol, threads: as :func:`margin_lp`'s.

    Returns:
      ``(margin, status, steps)``, each ``(C, q)`` (``status``, ``steps`` int32): what
      :func:`margin_lp` returns for the same LPs, to round-off (``steps``: the simplex steps
      of each, warm or cold).
    """
    load_library()
    dtype = np.dtype(G.dtype)
    if dtype not in _FAMILY_TARGETS:
        raise ValueError(f"native kernel: expected float32 or float64 data, got {dtype}")
    C, q = wext.shape[0], wext.shape[1]
    out_types = (
        jax.ShapeDtypeStruct((C, q), dtype),
        jax.ShapeDtypeStruct((C, q), jnp.int32),
        jax.ShapeDtypeStruct((C, q), jnp.int32),
    )
    call = jax.ffi.ffi_call(_FAMILY_TARGETS[dtype][0], out_types, vmap_method="broadcast_all")
    nthreads = default_threads() if threads is None else int(threads)
    return call(
        G,
        JT,
        tlo,
        thi,
        wlo,
        whi,
        wext,
        toff,
        max_steps=np.int64(max_steps),
        tol=np.float64(tol),
        threads=np.int64(nthreads),
    )


_HOST_DTYPES = {np.dtype(np.float32): 0, np.dtype(np.float64): 1}
_HOST_ERRORS = {1: "unknown dtype", 2: "bad sizes", 3: "max_steps < 1", 4: "a null buffer"}


def margin_lp_host(
    G,
    JT,
    tlo,
    thi,
    wlo,
    whi,
    wext,
    toff,
    *,
    max_steps: int,
    tol: float,
    threads: Optional[int] = None,
    multipliers: bool = True,
):
    """:func:`margin_lp` on numpy arrays, without XLA: one ``ctypes`` call of the kernel on
    the host buffers (the eager path of :func:`jaxstab.solve_margin`; nothing is padded or
    compiled). The arrays are those of :func:`margin_lp` (one dtype, float32 or float64;
    copied only where not C-contiguous). Returns the same eight outputs, as numpy arrays;
    with ``multipliers=False`` the last three (``pu, pl, y``) are ``None``, neither allocated
    nor written. The FFI handler and this entry point run the same code (``csrc/ffi.cc``)."""
    lib = load_library()
    arrays = [np.ascontiguousarray(a) for a in (G, JT, tlo, thi, wlo, whi, wext, toff)]
    dtype = arrays[0].dtype
    if dtype not in _HOST_DTYPES or any(a.dtype != dtype for a in arrays):
        raise ValueError(f"native kernel: expected float32 or float64 data, got {dtype}")
    n_batch, _, m = arrays[0].shape
    n = arrays[1].shape[-2]
    p = n + m
    outs = (
        np.empty(n_batch, dtype),
        np.empty((n_batch, m), dtype),
        np.empty((n_batch, n), dtype),
        np.empty(n_batch, np.int32),
        np.empty(n_batch, np.int32),
    ) + (
        (
            np.empty((n_batch, p), dtype),
            np.empty((n_batch, p), dtype),
            np.empty((n_batch, 6), dtype),
        )
        if multipliers
        else (None, None, None)
    )
    ptr = lambda a: ctypes.c_void_p(None if a is None else a.ctypes.data)  # (data_as: 4x slower)
    fn = lib.jaxstab_margin_lp_host
    fn.restype = ctypes.c_int
    i64 = ctypes.c_int64
    code = fn(
        ctypes.c_int(_HOST_DTYPES[dtype]),
        i64(n_batch),
        i64(m),
        i64(n),
        *[ptr(a) for a in arrays],
        *[ptr(o) for o in outs],
        i64(max_steps),
        ctypes.c_double(tol),
        i64(default_threads() if threads is None else int(threads)),
        ctypes.c_double(0.0),
        i64(0),
    )
    if code != 0:
        raise ValueError(f"native kernel: {_HOST_ERRORS.get(code, code)} (code {code})")
    return outs
