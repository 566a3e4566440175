"""Solver options (what is solved), execution options (how a batch is run), the backend choice,
and the chunk size a call uses (its defaults live in :mod:`jaxstab.defaults`)."""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import numpy as np

from jaxstab.defaults import LP_CHUNK

from jaxstab.solvers.lp import native as _native


@dataclasses.dataclass(frozen=True)
class ExecutionOptions:
    """How a batch is run, the same for every solver (static: hashable; ``threads`` is not part
    of the identity: the compiled program is the same for any thread count). Answers do not
    depend on any of these, bit for bit, except float32 round-off where a slow tail finishes
    in a batch of another size.

    Attributes:
      chunk_size: problems solved together (see ``compact_after`` for how a chunk's slow
        problems finish). ``None`` (default) picks by the default backend: on a CPU 512 for
        the grasp-margin LP and 48 for the contact solver (a chunk's working set stays in
        the core's cache), on a GPU or TPU 131072 and 65536 (enough problems to fill the
        device; measured in ``benchmarks/RESULTS.md``).
      compact_after: the whole chunk iterates at least this many times; after that, once the
        problems still running fit in a quarter of the chunk, they are gathered into a batch
        of that size and finish there, so that a few slow problems do not keep the whole
        chunk iterating. In small chunks, as on a CPU, both solvers instead pack the running
        problems of all the chunks of a call (of a thread's part, of a device's slice) into
        full chunks, after ``compact_after`` iterations once a chunk is down to half its
        problems, and again each time a chunk of them is (the grasp-margin LP from two full
        chunks on and up to chunks of 2048, on any backend, and not for
        :func:`smooth_margin`; the contact solver up to chunks of 1024; otherwise chunks
        shrink as above). Packing holds the whole call's data and state at once, about 3 KB
        per problem for the grasp-margin LP in float32 with two grips.
        ``compact_after >= max_iterations`` turns it off (every problem then
        finishes in its first round). Each problem runs the same iterations either way;
        only float32 round-off differs with the layout.
      shard: spread the batch over every local device (``jax.local_devices()``): several
        GPUs, or several CPU devices made with
        ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before importing jax),
        which lets a multi-core CPU solve chunks in parallel. Answers do not depend on it.
      threads: host threads that solve parts of a batch at once, each part at least two
        whole chunks (on concrete input only: a call traced by ``jit``, ``vmap`` or ``grad``
        is one compiled program). ``None`` (default): one per usable CPU core when JAX runs
        on a CPU, else 1 (one XLA CPU call uses one core; calls from several threads run side
        by side). Ignored (1) when there are several local devices: the batch is sharded
        instead. Answers do not depend on it, bit for bit: every problem sits in the chunk it
        would sit in without threads. Used by :func:`solve_margin`, :func:`smooth_margin`,
        :func:`~jaxstab.solve_contact_margin` and :func:`~jaxstab.screen` (not by the
        gradient solves of ``robust="exact"``, which are traced).
    """

    chunk_size: Optional[int] = None
    compact_after: int = 0
    shard: bool = True
    threads: Optional[int] = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        if self.chunk_size is not None and int(self.chunk_size) < 1:
            raise ValueError(f"chunk_size: expected >= 1, got {self.chunk_size}")
        if int(self.compact_after) < 0:
            raise ValueError(f"compact_after: expected >= 0, got {self.compact_after}")
        if self.threads is not None and (
            isinstance(self.threads, bool)
            or not isinstance(self.threads, (int, np.integer))
            or self.threads < 1
        ):
            raise ValueError(f"threads: expected None or an integer >= 1, got {self.threads!r}")


_EXECUTION = ("chunk_size", "compact_after", "shard", "threads")


@dataclasses.dataclass(frozen=True, init=False)
class SolverOptions:
    """Options of the solvers (:func:`solve_margin`, :func:`smooth_margin`,
    :func:`~jaxstab.solve_contact_margin`; static: hashable): what is solved, and how the
    batch is run (``execution``).

    ``SolverOptions(chunk_size=..., compact_after=..., shard=..., threads=...)`` still works: those
    keywords set the fields of ``execution`` (and read back as attributes of the options).

    Attributes:
      max_iterations: interior-point iterations at most per problem (``backend="jax"``; and
        the contact solver's native kernel).
      backend: ``"native"``: the compiled C++ kernel (``csrc/``, through XLA's FFI): an
        active-set method in float64 whatever the input dtype, the batch split over the
        host's cores (``threads``); CPU only. ``"jax"``: the interior-point method written in
        JAX, for GPUs and TPUs. ``None`` (default): ``"native"`` when JAX's default backend
        is the CPU and the kernel is built, else ``"jax"``. :func:`smooth_margin` follows the
        same choice (the native kernel runs the same Newton method in float64), and so does
        :func:`~jaxstab.solve_contact_margin` (its native kernel: the same interior point as
        the JAX kernel's, in float64 whatever the input dtype, ``csrc/contact_socp.h``).
      max_steps: active-set steps at most per problem (``backend="native"``); a problem
        that reaches it ends ``MAX_ITERATIONS`` with a feasible point's margin. Random
        dual-arm problems take 5-30.
      tolerance: duality-gap tolerance in margin units, relative to ``1 + |margin|``;
        ``None`` picks ``1e-5`` in float32 and ``1e-10`` in float64. A problem is
        ``CONVERGED`` only with a rigorous certificate (weak duality, the dual residual
        accounted for) that the margin is within ``10 * tolerance * (1 + |margin|)``.
      certify_tolerance: with ``certify=True``, every problem with ``|margin|`` below this is
        re-solved exactly.
      newton_iterations: Newton iterations at most for :func:`smooth_margin`.
      execution: :class:`ExecutionOptions`: chunks, packing, devices and host threads.
    """

    max_iterations: int = 40
    tolerance: Optional[float] = None
    backend: Optional[str] = None
    max_steps: int = 1000
    certify_tolerance: float = 1e-3
    newton_iterations: int = 50
    execution: ExecutionOptions = ExecutionOptions()

    def __init__(
        self,
        max_iterations: int = 40,
        tolerance: Optional[float] = None,
        backend: Optional[str] = None,
        max_steps: int = 1000,
        certify_tolerance: float = 1e-3,
        newton_iterations: int = 50,
        execution: Optional[ExecutionOptions] = None,
        **execution_fields,
    ):
        unknown = set(execution_fields) - set(_EXECUTION)
        if unknown:
            raise TypeError(f"SolverOptions: unexpected keyword arguments {sorted(unknown)}")
        if execution is None:
            execution = ExecutionOptions()
        if not isinstance(execution, ExecutionOptions):
            raise ValueError(
                f"execution: expected an ExecutionOptions, got {type(execution).__name__}"
            )
        if execution_fields:
            execution = dataclasses.replace(execution, **execution_fields)
        for name, value in (
            ("max_iterations", max_iterations),
            ("tolerance", tolerance),
            ("backend", backend),
            ("max_steps", max_steps),
            ("certify_tolerance", certify_tolerance),
            ("newton_iterations", newton_iterations),
            ("execution", execution),
        ):
            object.__setattr__(self, name, value)
        self.__post_init__()

    def with_execution(self, **changes) -> "SolverOptions":
        """A copy with fields of ``execution`` changed (``chunk_size``, ``threads``, ...)."""
        return dataclasses.replace(self, execution=dataclasses.replace(self.execution, **changes))

    # The execution options read as the solver options' own (the solvers read them so).
    chunk_size = property(lambda self: self.execution.chunk_size)
    compact_after = property(lambda self: self.execution.compact_after)
    shard = property(lambda self: self.execution.shard)
    threads = property(lambda self: self.execution.threads)

    def __post_init__(self):
        if self.backend not in (None, "native", "jax"):
            raise ValueError(f"backend: expected None, 'native' or 'jax', got {self.backend!r}")
        if int(self.max_steps) < 1:
            raise ValueError(f"max_steps: expected >= 1, got {self.max_steps}")
        if int(self.max_iterations) < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if self.tolerance is not None and not (0 < self.tolerance < 1):
            raise ValueError(f"tolerance: expected in (0, 1), got {self.tolerance}")
        if not self.certify_tolerance >= 0:
            raise ValueError(f"certify_tolerance: expected >= 0, got {self.certify_tolerance}")


# The grasp LP's default chunk sizes (their home and measurement: jaxstab.defaults).
CPU_CHUNK, ACCELERATOR_CHUNK = LP_CHUNK


def chunk_size_of(
    opts: SolverOptions, cpu: int = CPU_CHUNK, accelerator: int = ACCELERATOR_CHUNK
) -> int:
    """``opts.chunk_size``, or when it is ``None`` the default of the default backend."""
    if opts.chunk_size is not None:
        return int(opts.chunk_size)
    return cpu if jax.default_backend() == "cpu" else accelerator


def backend_of(opts: SolverOptions) -> str:
    """The backend a call with ``opts`` uses: ``"native"`` or ``"jax"`` (see
    :class:`SolverOptions`).

    Raises:
      ValueError: ``backend="native"`` where JAX's default backend is not the CPU, or where
        the native library is not built.
    """
    on_cpu = jax.default_backend() == "cpu"
    if opts.backend == "jax" or (opts.backend is None and not on_cpu):
        return "jax"
    if opts.backend == "native" and not on_cpu:
        raise ValueError(
            f"backend='native' runs on the CPU only; JAX's default backend is "
            f"{jax.default_backend()!r}: use backend='jax' or None"
        )
    if opts.backend is None:
        return "native" if _native.available() else "jax"
    _native._library()  # raises NativeUnavailable with instructions when not built
    return "native"
