"""Solver options (what is solved: the backend, tolerances, one object per solution method),
execution options (how a batch is run), the backend choice, and the chunk size a call uses (its
defaults live in :mod:`jaxstab.defaults`)."""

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


def _check_count(name: str, value) -> None:
    if int(value) < 1:
        raise ValueError(f"{name}: expected >= 1, got {value}")


@dataclasses.dataclass(frozen=True)
class InteriorPoint:
    """The primal-dual interior-point method: the grasp LP's JAX kernel (Mehrotra's
    predictor-corrector, :mod:`jaxstab.solvers.lp`) and both contact kernels (Nesterov-Todd
    scaling, JAX and native). Static: hashable.

    Attributes:
      max_iterations: iterations at most per problem; a problem that reaches it ends
        ``MAX_ITERATIONS`` with its last primal-feasible iterate's margin.
    """

    max_iterations: int = 40

    def __post_init__(self):
        _check_count("max_iterations", self.max_iterations)


@dataclasses.dataclass(frozen=True)
class ActiveSet:
    """The native grasp-LP kernel's active-set method (a primal simplex on the explicit basis
    inverse, ``csrc/margin_lp.h``), in float64. Static: hashable.

    Attributes:
      max_steps: active-set steps at most per problem; a problem that reaches it ends
        ``MAX_ITERATIONS`` with a feasible point's margin. Random dual-arm problems take 5-30.
    """

    max_steps: int = 1000

    def __post_init__(self):
        _check_count("max_steps", self.max_steps)


@dataclasses.dataclass(frozen=True)
class SmoothNewton:
    """The damped Newton method of :func:`~jaxstab.smooth_margin` (soft-min margin), started
    at the LP's solution, on either backend. Static: hashable.

    Attributes:
      newton_iterations: Newton iterations at most per problem.
    """

    newton_iterations: int = 50


# The method objects a SolverOptions holds, by field name, and the old keyword of each.
_METHODS = (
    ("interior_point", InteriorPoint, "max_iterations"),
    ("active_set", ActiveSet, "max_steps"),
    ("smooth_newton", SmoothNewton, "newton_iterations"),
)


@dataclasses.dataclass(frozen=True, init=False)
class SolverOptions:
    """Options of the solvers (:func:`solve_margin`, :func:`smooth_margin`,
    :func:`~jaxstab.solve_contact_margin`; static: hashable): the backend, the tolerances,
    one method object per solution method (each with only its own fields), and how the batch
    is run (``execution``).

    Which method a call runs follows from the problem and the backend: the grasp LP runs
    :class:`ActiveSet` on ``backend="native"`` and :class:`InteriorPoint` on ``"jax"``; the
    contact solver runs :class:`InteriorPoint` on either; :func:`smooth_margin` runs
    :class:`SmoothNewton` after the LP.

    The keywords of earlier versions still work and map onto those objects:
    ``SolverOptions(max_iterations=...)`` sets ``interior_point``, ``max_steps=...`` sets
    ``active_set``, ``newton_iterations=...`` sets ``smooth_newton`` (and they read back as
    attributes); ``chunk_size=..., compact_after=..., shard=..., threads=...`` set the fields
    of ``execution``. A keyword and the object it maps onto may not both be given.

    Attributes:
      tolerance: duality-gap tolerance in margin units, relative to ``1 + |margin|``;
        ``None`` picks ``1e-5`` in float32 and ``1e-10`` in float64. A problem is
        ``CONVERGED`` only with a rigorous certificate (weak duality, the dual residual
        accounted for) that the margin is within ``10 * tolerance * (1 + |margin|)``.
      backend: ``"native"``: the compiled C++ kernel (``csrc/``, through XLA's FFI): an
        active-set method in float64 whatever the input dtype, the batch split over the
        host's cores (``threads``); CPU only. ``"jax"``: the interior-point method written in
        JAX, for GPUs and TPUs. ``None`` (default): ``"native"`` when JAX's default backend
        is the CPU and the kernel is built, else ``"jax"``. :func:`smooth_margin` follows the
        same choice (the native kernel runs the same Newton method in float64), and so does
        :func:`~jaxstab.solve_contact_margin` (its native kernel: the same interior point as
        the JAX kernel's, in float64 whatever the input dtype, ``csrc/contact_socp.h``).
      certify_tolerance: with ``certify=True``, every problem with ``|margin|`` below this is
        re-solved exactly.
      interior_point: :class:`InteriorPoint`.
      active_set: :class:`ActiveSet`.
      smooth_newton: :class:`SmoothNewton`.
      execution: :class:`ExecutionOptions`: chunks, packing, devices and host threads.
    """

    tolerance: Optional[float] = None
    backend: Optional[str] = None
    certify_tolerance: float = 1e-3
    interior_point: InteriorPoint = InteriorPoint()
    active_set: ActiveSet = ActiveSet()
    smooth_newton: SmoothNewton = SmoothNewton()
    execution: ExecutionOptions = ExecutionOptions()

    def __init__(
        self,
        tolerance: Optional[float] = None,
        backend: Optional[str] = None,
        certify_tolerance: float = 1e-3,
        interior_point: Optional[InteriorPoint] = None,
        active_set: Optional[ActiveSet] = None,
        smooth_newton: Optional[SmoothNewton] = None,
        execution: Optional[ExecutionOptions] = None,
        **keywords,
    ):
        legacy = {old for _, _, old in _METHODS}
        unknown = set(keywords) - set(_EXECUTION) - legacy
        if unknown:
            raise TypeError(f"SolverOptions: unexpected keyword arguments {sorted(unknown)}")
        given = dict(
            interior_point=interior_point,
            active_set=active_set,
            smooth_newton=smooth_newton,
            execution=execution,
        )
        for name, cls, old in _METHODS + (("execution", ExecutionOptions, None),):
            value = given[name]
            if value is not None and not isinstance(value, cls):
                raise ValueError(f"{name}: expected a {cls.__name__}, got {type(value).__name__}")
            fields = (
                {k: keywords[k] for k in _EXECUTION if k in keywords}
                if old is None
                else ({old: keywords[old]} if old in keywords else {})
            )
            if value is None:
                value = cls(**fields)
            elif fields and old is not None:
                raise TypeError(f"SolverOptions: {old}= and {name}= given together")
            elif fields:
                value = dataclasses.replace(value, **fields)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "tolerance", tolerance)
        object.__setattr__(self, "backend", backend)
        object.__setattr__(self, "certify_tolerance", certify_tolerance)
        self.__post_init__()

    def with_execution(self, **changes) -> "SolverOptions":
        """A copy with fields of ``execution`` changed (``chunk_size``, ``threads``, ...)."""
        return dataclasses.replace(self, execution=dataclasses.replace(self.execution, **changes))

    # The old keywords read back from the method objects, and the execution options as the
    # solver options' own (the solvers read them so).
    max_iterations = property(lambda self: self.interior_point.max_iterations)
    max_steps = property(lambda self: self.active_set.max_steps)
    newton_iterations = property(lambda self: self.smooth_newton.newton_iterations)
    chunk_size = property(lambda self: self.execution.chunk_size)
    compact_after = property(lambda self: self.execution.compact_after)
    shard = property(lambda self: self.execution.shard)
    threads = property(lambda self: self.execution.threads)

    def __post_init__(self):
        if self.backend not in (None, "native", "jax"):
            raise ValueError(f"backend: expected None, 'native' or 'jax', got {self.backend!r}")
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
    _native.load_library()  # raises NativeUnavailable with instructions when not built
    return "native"
