"""The solve front end, written once for every problem kind.

:func:`~jaxstab.solve_margin` (grasp LP) and :func:`~jaxstab.solve_contact_margin` (contact
SOCP or pyramid LP) run the same steps, and this module runs them (:func:`solve`):

1. the eager native path, where the backend is native and the input concrete: the kind's
   host preparation and native call, no XLA program per batch shape (:func:`solve_eager`);
2. otherwise the preparation in JAX; an empty batch answers zeros at once;
3. the flat batch solved by one jitted program (:func:`solve_flat`), host threads around it
   for the JAX backend (:func:`jaxstab.solvers.batching.threaded`), the native kernel's
   thread count a static argument of its own;
4. inside it, limits of zero width eliminated around the kernel (:func:`solve_pinned`, the
   same on the host: :func:`solve_pinned_host`);
5. the answers reshaped to the batch, certified where asked, and the verdict formed
   (:func:`jaxstab.solvers.status.verdict`).

A problem kind plugs in as a :class:`ProblemKind`: an object (hashable: it is a static
argument of the jitted solve) that knows how to prepare its problems, run its kernel on a
flat batch (native kernels as :func:`jaxstab.solvers.driver.foreign_kernel`), name and shape
its outputs and certify them. Statuses follow one priority for every kind
(:func:`jaxstab.solvers.status.status_codes`).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.native_library import default_threads
from jaxstab.solvers import batching
from jaxstab.solvers import pinned
from jaxstab.solvers.options import SolverOptions, backend_of
from jaxstab.solvers.status import Status, verdict
from jaxstab.values import is_concrete

# Outputs of integer type (every other output has the problem's dtype).
INTEGER_OUTPUTS = ("status", "iterations")


class Prepared(NamedTuple):
    """A batch of problems prepared for a kernel.

    Attributes:
      batch: the problem's batch shape.
      dtype: the solve's dtype (NumPy dtype).
      flat: the flat batch, a pytree of batch-first arrays ``(N, ...)`` (``N = prod(batch)``),
        NumPy arrays on the host path, JAX arrays otherwise.
      dims: the kind's sizes (the grasp LP's ``(m, n)``, the contact problem's ``(c, m, n)``).
    """

    batch: tuple
    dtype: Any
    flat: Any
    dims: tuple

    @property
    def total(self) -> int:
        """The number of problems."""
        return int(np.prod(self.batch)) if self.batch else 1


class ProblemKind(Protocol):
    """What a problem kind gives the pipeline (``docs/architecture.md``: how to add one).

    An instance is hashable (a frozen dataclass): the jitted solve takes it as a static
    argument, so it holds the call's static parameters (the contact kind's cone, the grasp
    LP's smoothing temperature). The *answers* are the five flat outputs every kernel returns
    first, ``(value, ..., ..., status, iterations)``, batch-first.
    """

    @property
    def solution(self) -> type:
        """The result dataclass, built from the named outputs and ``stable``."""

    def prepare(self, problem, xp, scan: bool = True) -> Prepared:
        """Validate (eagerly: ``ValueError``), broadcast and flatten the batch; ``xp`` is
        ``numpy`` (the eager native path; ``scan=False``: values left to the kernel's check)
        or ``jax.numpy``."""

    def tolerance(self, opts: SolverOptions, backend: str, dtype) -> float:
        """The certificate tolerance: ``opts.tolerance`` or the kind's default."""

    def chunk_size(self, opts: SolverOptions) -> int:
        """The JAX kernel's chunk (the unit of the host threads' parts)."""

    def may_pin(self, flat, zero_width_limits: Optional[bool]) -> bool:
        """Whether the program must hold the elimination of zero-width limits."""

    def limits(self, flat, xp) -> Optional[tuple]:
        """The 8 arrays of :func:`jaxstab.solvers.pinned.reduce_pinned` (``None``: the kind
        has no box limits in that form)."""

    def with_limits(self, flat, limits):
        """``flat`` with the 8 limit arrays put back."""

    def restore(self, flat, answers: list, elim, some, xp) -> list:
        """The answers of the reduced problems mapped back to the originals where ``some``."""

    def infeasible_value(self, dtype) -> float:
        """The value an infeasible problem answers."""

    def static(self, opts: SolverOptions, backend: str, dtype):
        """The hashable static arguments of :meth:`solve` for a call with ``opts`` on the
        ``backend`` on ``dtype`` data (the native kernel's thread count included:
        :func:`native_threads`)."""

    def solve(self, static, flat):
        """The kernel on the flat batch, traced (with the envelope-theorem JVP); the
        answers first."""

    def solve_host(self, opts: SolverOptions, prep: Prepared, flat) -> tuple:
        """The native kernel on the flat NumPy batch (the eager path): the five answers."""

    def check_host(self, problem, answers) -> None:
        """Raises the eager ``ValueError`` where the kernel flagged invalid input that the
        preparation did not check."""

    def outputs(self, answers, xp) -> dict:
        """The named flat outputs (the solution's fields but ``stable``) of the answers."""

    def output_shapes(self, prep: Prepared) -> dict:
        """Each output's trailing shape."""

    def certify(self, problem, prep: Prepared, outs: dict, opts: SolverOptions) -> dict:
        """The outputs with borderline answers re-solved exactly."""


def solve(
    kind: ProblemKind,
    problem,
    options: Optional[SolverOptions],
    *,
    certify: bool = False,
    zero_width_limits: Optional[bool] = None,
):
    """``problem`` solved: the kind's solution (module docstring: the steps)."""
    opts = options if options is not None else SolverOptions()
    if backend_of(opts) == "native" and is_concrete(problem):
        return solve_eager(kind, problem, opts, certify)
    prep = kind.prepare(problem, jnp)
    if prep.total == 0:
        outs = {
            k: jnp.zeros(prep.batch + shape, jnp.int32 if k in INTEGER_OUTPUTS else prep.dtype)
            for k, shape in kind.output_shapes(prep).items()
        }
        return kind.solution(stable=jnp.zeros(prep.batch, bool), **outs)
    pins = kind.may_pin(prep.flat, zero_width_limits)
    answers = solve_flat(kind, opts, prep.flat, pins)
    outs = _shaped(kind.outputs(answers, jnp), kind.output_shapes(prep), prep.batch)
    if certify:
        outs = kind.certify(problem, prep, outs, opts)
    return kind.solution(stable=verdict(outs["margin"], outs["status"]), **outs)


def solve_eager(kind: ProblemKind, problem, opts: SolverOptions, certify: bool):
    """:func:`solve` on concrete input with the native kernel: host-side preparation and the
    kind's host call (:meth:`ProblemKind.solve_host`), no XLA program per batch shape."""
    prep = kind.prepare(problem, np, scan=False)
    answers = solve_pinned_host(kind, lambda fl: kind.solve_host(opts, prep, fl), prep.flat)
    kind.check_host(problem, answers)
    outs = _shaped(kind.outputs(answers, np), kind.output_shapes(prep), prep.batch)
    if certify:
        outs = {k: np.asarray(v) for k, v in kind.certify(problem, prep, outs, opts).items()}
    outs["stable"] = verdict(outs["margin"], outs["status"])
    # (jax.device_put: jnp.asarray would compile a small copy program for every new shape)
    return kind.solution(**jax.device_put(outs))


def _shaped(outs: dict, shapes: dict, batch: tuple) -> dict:
    return {k: v.reshape(batch + shapes[k]) for k, v in outs.items()}


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def solve_jit(kind: ProblemKind, static, pins: bool, flat) -> tuple:
    """The kind's solve of the flat batch (``static``: :meth:`ProblemKind.static`) around the
    elimination of zero-width limits, its answers only: when no derivative is taken, XLA then
    never computes what only the JVP rule reads."""
    return solve_pinned(kind, lambda fl: kind.solve(static, fl), flat, pins)


def native_threads(opts: SolverOptions) -> int:
    """The native kernel's thread count for ``opts`` (``None``: the usable cores). It is
    compiled into the kernel's call, so a kind's static arguments hold it apart:
    ``SolverOptions`` leaves ``threads`` out of its identity."""
    return default_threads() if opts.threads is None else int(opts.threads)


def solve_flat(kind: ProblemKind, opts: SolverOptions, flat, pins: bool = True) -> tuple:
    """The five answers of the flat batch: one jitted program (:func:`solve_jit`), split
    across host threads where that helps for the JAX backend (concrete input, one CPU
    device, several cores: :func:`jaxstab.solvers.batching.threaded`; the native kernel
    splits its batch over the cores itself)."""
    backend = backend_of(opts)
    dtype = jax.tree_util.tree_leaves(flat)[0].dtype
    static = kind.static(opts, backend, dtype)
    if backend == "native":
        return solve_jit(kind, static, pins, flat)
    return batching.threaded(
        lambda fl: solve_jit(kind, static, pins, fl), flat, kind.chunk_size(opts), opts.threads
    )


def _mapped_back(kind: ProblemKind, flat, answers, elim, pins, xp) -> tuple:
    """The answers of the reduced problems mapped back (:mod:`jaxstab.solvers.pinned`):
    wrenches restored where a limit was pinned, infeasible where the pinned rows contradict
    each other; invalid problems keep their clean outputs."""
    value, status = answers[0], answers[3]
    keep = status != Status.INVALID_INPUT
    answers = kind.restore(flat, list(answers), elim, pins & keep, xp)
    bad = elim.infeasible & keep
    value = xp.where(bad, kind.infeasible_value(value.dtype), value)
    status = xp.where(bad, xp.int32(Status.INFEASIBLE), status)
    if xp is np:
        value, status = value.astype(answers[0].dtype), status.astype(np.int32)
    answers[0], answers[3] = value, status
    return tuple(answers)


def _reduce(limits, xp):
    G, JT, tlo, thi, wlo, whi, wext, toff = limits
    return pinned.reduce_pinned(G, JT, tlo, thi, wlo, whi, wext, toff, xp)


def solve_pinned(kind: ProblemKind, solve_fn, flat, pins: bool = True) -> tuple:
    """``solve_fn(flat)``'s answers with every limit of zero width eliminated first and the
    answers mapped back; a batch without one runs ``solve_fn`` on its data as it is
    (``lax.cond``: the elimination costs nothing there at run time). With ``pins`` false
    (:meth:`ProblemKind.may_pin`) the elimination is left out of the program."""
    limits = kind.limits(flat, jnp) if pins else None
    if limits is None:
        return tuple(solve_fn(flat)[:5])
    found = jnp.any(pinned.has_pinned(limits[2], limits[3], limits[4], limits[5], jnp))
    B, n, m = limits[1].shape
    reduced, elim = jax.lax.cond(
        found,
        lambda lim: _reduce(lim, jnp),
        lambda lim: (lim, pinned.no_elimination(B, n, m, lim[0].dtype, jnp)),
        limits,
    )
    answers = tuple(solve_fn(kind.with_limits(flat, reduced))[:5])
    return jax.lax.cond(
        found, lambda a: _mapped_back(kind, flat, a, elim, elim.any_pin, jnp), lambda a: a, answers
    )


def solve_pinned_host(kind: ProblemKind, solve_fn, flat) -> tuple:
    """:func:`solve_pinned` on NumPy arrays (the eager native path)."""
    limits = kind.limits(flat, np)
    if limits is None:
        return tuple(solve_fn(flat))
    pins = pinned.has_pinned(limits[2], limits[3], limits[4], limits[5], np)
    if not np.any(pins):
        return tuple(solve_fn(flat))
    dtype = limits[0].dtype
    with np.errstate(all="ignore"):  # (invalid problems are flagged by the kernel)
        reduced, elim = _reduce(limits, np)
    reduced = tuple(np.ascontiguousarray(x, dtype) for x in reduced)
    answers = solve_fn(kind.with_limits(flat, reduced))
    with np.errstate(all="ignore"):  # (invalid problems' values are not used)
        return _mapped_back(kind, flat, answers, elim, pins, np)
