"""The native contact kernel (``csrc/contact_socp.h``), called through XLA's foreign function
interface.

The handlers live in the same compiled library as the grasp LP's
(:mod:`jaxstab.solvers.lp.native` loads it); they are registered with
:func:`jax.ffi.register_ffi_target` on first use and called with :func:`jax.ffi.ffi_call`
(``vmap_method="broadcast_all"``: a vmapped call is one call over the whole batch), so ``jit``,
``vmap`` and, through the solver's custom JVP rule (which stays in JAX), ``grad`` and ``jvp``
all work.

:func:`contact_margin` solves the contact problem of a flat batch in double precision (float32
input is widened in the kernel and its outputs rounded back): a primal-dual interior point
with Nesterov-Todd scaling for the exact cones, the same method on the inscribed pyramid's LP,
four problems at a time in SIMD lanes (each lane with its own steps and stopping, so an answer
does not depend on the problems beside it), the batch split over the host's cores. Its
outputs are those of the JAX kernel (:func:`jaxstab.solvers.socp.solve._solve`), the
primal-dual point included, in the same layout, so the envelope-theorem JVP rule reads
either.
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab import native_library as _lib
from jaxstab.solvers import driver
from jaxstab.solvers.driver import Kernel

_TARGETS = {
    np.dtype(np.float32): ("jaxstab_contact_margin_f32", "JaxstabContactMarginF32"),
    np.dtype(np.float64): ("jaxstab_contact_margin_f64", "JaxstabContactMarginF64"),
}

# The certificate tolerance when none is given: the kernel computes in float64 for either
# input dtype.
DEFAULT_TOLERANCE = 1e-8


def default_threads() -> int:
    """Threads a native call uses by default: the cores this process may run on."""
    return _lib.default_threads()


@functools.lru_cache(maxsize=None)
def _register():
    lib = _lib.load()  # raises NativeUnavailable with instructions when not built
    for name, symbol in _TARGETS.values():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib


def contact_margin(
    arrays: dict,
    *,
    sides: int,
    max_iterations: int,
    tol: float,
    threads: Optional[int] = None,
    count=None,
):
    """The contact problem of a flat batch.

    Args:
      arrays: the flat batch-first arrays of :func:`jaxstab.problems.contact.flat_arrays`
        (``None`` where a field is absent; ``reference_point`` and, with torque rows,
        ``torque_offset`` present), all of one dtype, float32 or float64.
      sides: ``0`` for the exact cones, ``p >= 3`` for inscribed pyramids of ``p`` faces.
      max_iterations: interior-point iterations at most per problem.
      tol: the certificate's tolerance (``CONVERGED``: the bounds meet within
        ``tol * (1 + |s|)``).
      threads: threads of the call (``None``: the cores this process may run on).
      count: int32 scalar (may be traced): solve only the first ``count`` problems, the rest
        being padding whose outputs are zero; ``None``: all of them.

    Returns:
      ``(s, forces, wrenches, status, iterations, x, y, lam)`` as the JAX kernel's ``_solve``:
      batch-first, ``x`` and ``lam`` dicts keyed by the problem's blocks.
    """
    _register()
    pts = arrays["points"]
    dtype = np.dtype(pts.dtype)
    if dtype not in _TARGETS:
        raise ValueError(f"native kernel: expected float32 or float64 data, got {dtype}")
    B, c = pts.shape[0], pts.shape[1]
    grips = arrays["grasp_matrix"] is not None
    torques = grips and arrays["jacobian_t"] is not None and arrays["jacobian_t"].shape[-2] > 0
    has_fmax = arrays["max_normal_force"] is not None
    m = arrays["grasp_matrix"].shape[-1] if grips else 0
    n = arrays["jacobian_t"].shape[-2] if torques else 0
    z = lambda *shape: jnp.zeros((B,) + shape, dtype)
    inputs = (
        pts,
        arrays["normals"],
        arrays["friction"],
        arrays["external_wrench"],
        arrays["reference_point"],
        arrays["max_normal_force"] if has_fmax else z(c),
        arrays["grasp_matrix"] if grips else z(6, 0),
        arrays["wrench_lo"] if grips else z(0),
        arrays["wrench_hi"] if grips else z(0),
        arrays["jacobian_t"] if torques else z(0, m),
        arrays["torque_lo"] if torques else z(0),
        arrays["torque_hi"] if torques else z(0),
        arrays["torque_offset"] if torques else z(0),
    )
    kc = sides if sides else 3
    f = lambda *shape: jax.ShapeDtypeStruct((B,) + shape, dtype)
    i = jax.ShapeDtypeStruct((B,), jnp.int32)
    out_types = (
        f(),
        f(c, 3),
        f(m),
        i,
        i,
        f(3 * c + m + 1),
        f(6),
        f(kc, c),
        f(c + 1 + 2 * m + 2 * n),
    )
    call = jax.ffi.ffi_call(_TARGETS[dtype][0], out_types, vmap_method="broadcast_all")
    nthreads = _lib.default_threads() if threads is None else int(threads)
    count = jnp.asarray(B if count is None else count, jnp.int32)
    s, forces, wrenches, status, iters, xs, y, lam_cone, rows = call(
        *inputs,
        count,
        sides=np.int64(sides),
        max_iterations=np.int64(max_iterations),
        tol=np.float64(tol),
        threads=np.int64(nthreads),
        has_fmax=np.int64(has_fmax),
    )
    x, lam = _primal_dual(xs, lam_cone, rows, c, m, n, sides, has_fmax, grips)
    return s, forces, wrenches, status, iters, x, y, lam


def _primal_dual(xs, lam_cone, rows, c, m, n, sides, has_fmax, grips):
    """The kernel's packed primal point and multipliers as the JAX kernel's dicts."""
    x = dict(n=xs[:, :c], u1=xs[:, c : 2 * c], u2=xs[:, 2 * c : 3 * c], s=xs[:, -1])
    if grips:
        x["w"] = xs[:, 3 * c : 3 * c + m]
    lam: dict = {}
    if sides:
        lam["pyr"] = lam_cone
    else:
        lam["soc"] = [lam_cone[:, 0], lam_cone[:, 1], lam_cone[:, 2]]
    if has_fmax:
        lam["fmax"] = rows[:, :c]
    lam["cap"] = rows[:, c]
    if grips:
        lam["bu"] = rows[:, c + 1 : c + 1 + m]
        lam["bl"] = rows[:, c + 1 + m : c + 1 + 2 * m]
    if n:
        o = c + 1 + 2 * m
        lam["tu"] = rows[:, o : o + n]
        lam["tl"] = rows[:, o + n : o + 2 * n]
    return x, lam


def kernel(sides, max_it, tol, threads, count=None) -> Kernel:
    """:func:`contact_margin` as a :class:`~jaxstab.solvers.driver.Kernel`: one foreign call
    solves the chunk."""
    return driver.foreign_kernel(
        lambda a: contact_margin(
            a, sides=sides, max_iterations=max_it, tol=tol, threads=threads, count=count
        )
    )


# The eager native path pads each call's batch to a power of two (at least NATIVE_MIN_BUCKET;
# the padding is not solved) and cuts batches above NATIVE_MAX_CALL into calls of that size, so
# a long-lived process compiles one small program per bucket (as the grasp LP's native path).
NATIVE_MIN_BUCKET = 64
NATIVE_MAX_CALL = 65536


def native_bucket(total: int) -> int:
    """The padded batch size of an eager native call of ``total`` problems."""
    return max(NATIVE_MIN_BUCKET, 1 << max(0, int(total) - 1).bit_length())


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _eager_jit(sides, max_it, tol, threads, count, arrays):
    """The native solve of one padded batch (its first ``count`` problems), without the
    primal-dual point."""
    return driver.run_whole(kernel(sides, max_it, tol, threads, count), arrays)[:5]


def eager_calls(arrays, total: int, c: int, m: int, dtype, sides: int, max_it: int, tol, threads):
    """The eager solve of the flat host ``arrays`` (``total`` problems, ``c`` contacts, ``m``
    grip-wrench components): one compiled call per bucket of batch sizes
    (:func:`native_bucket`); the five outputs ``(s, forces, wrenches, status, iterations)`` as
    NumPy arrays."""
    parts = []
    for start in range(0, total, NATIVE_MAX_CALL):
        k = min(NATIVE_MAX_CALL, total - start)
        size = native_bucket(k)
        piece = {}
        for name, a in arrays.items():
            if a is not None:
                a = a[start : start + k]
                if size > k:
                    a = np.concatenate([a, np.zeros((size - k,) + a.shape[1:], a.dtype)])
            piece[name] = a
        outs = _eager_jit(sides, int(max_it), float(tol), threads, np.int32(k), piece)
        parts.append([np.asarray(o)[:k] for o in outs])
    if parts:
        s, f, wr, status, iters = (np.concatenate(p) for p in zip(*parts))
    else:
        s, f, wr = (np.zeros((0,) + t, dtype) for t in ((), (c, 3), (m,)))
        status, iters = np.zeros(0, np.int32), np.zeros(0, np.int32)
    return s, f, wr, status, iters
