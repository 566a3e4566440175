"""Gradient-based refinement of candidate grasps: :func:`~jaxstab.refine`.

A candidate that almost holds is moved, by gradient ascent with an optax optimizer, to one
that holds. What moves, per candidate:

* each grip's placement on its face, through unconstrained parameters ``u`` mapped into the
  face (so that no step can leave it)::

      a = h_a tanh(u_a),   b = h_b tanh(u_b),   roll = c + h_r tanh(u_r)

  with ``h_a, h_b`` the face's half sizes and ``[c - h_r, c + h_r]`` its roll range (a full
  turn, ``hi - lo >= 2 pi``, leaves ``roll = u_r`` free);
* the arms' joint angles ``q``, kept consistent with the grips by a projection ``Pi``
  (``jaxstab.kinematics.ik.project``, shared with :func:`jaxstab.grasp_margin`): a few
  warm-started damped-least-squares IK iterations from the current ``q`` to the grip pose,
  clipped to the joint limits. Its derivative is that of the projection onto the manifold
  ``fk(q) = grip``, by the implicit function theorem::

      d Pi = N dq + J^+ [d p* ; omega(dR*)],     J^+ = J^T (J J^T + mu^2 I)^{-1},
      N = I - J^+ J

  so the gradient with respect to ``u`` follows the arm along (``J^+`` times the grip's
  twist) and the gradient with respect to ``q`` is its null-space (self-motion) part, the
  only motion of a redundant arm that keeps the grip in place.

The objective of a candidate is a smooth lower bound of its margin as :func:`jaxstab.screen`
computes it (the minimum over the operation's forces and, for a conic operation, the apex)::

    F = -T log sum_f exp(-S_f / T),     S_f = smooth_margin(problem_f, T)

a soft minimum over the forces of the solver's smooth margin (itself a soft minimum over the
limits). Since both soft minima lie below the minima they replace, ``F <= margin``.

Each candidate keeps its best iterate by ``F``, among the iterates whose IK met the tolerance
(tool pose equal to the grip pose to ``ik_tol``, joints inside their limits). At the end the
exact margin of the kept iterate and of the input is computed by :func:`jaxstab.screen`, and
where the kept iterate's is lower (possible, since ``F`` is only a bound) the input candidate
is returned unchanged: the result's margin is never below the input's.

Work is batched over candidates in chunks of fixed size: one jitted evaluation (``F``, its
gradient, the projected iterate) per chunk and step, shared by every optimizer, and a small
jitted optimizer update. With ``target`` set, candidates whose ``F`` reached it are dropped
from the chunks, so the remaining steps cost in proportion to the candidates still moving.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxstab.defaults import REFINE_LPS_PER_CHUNK
from jaxstab.kinematics.ik import joint_limit_arrays, project
from jaxstab.objective import evaluate
from jaxstab.problems.operations import ConicOperation, check_operation
from jaxstab.problems.scene import Scene
from jaxstab.problems.scene_parts import Candidates, face_coordinates
from jaxstab.solvers.options import SolverOptions
from jaxstab.refinement_parts import hold_last, refine_result, where_rows
from jaxstab.results import RefineResult  # noqa: F401  (re-exported: its home until now)

Array = jax.Array

_FLOOR = -10.0  # smooth margins are clamped below here (infeasible problems give -huge)


# ------------------------------------------------------------------------------ optimizer


@functools.lru_cache(maxsize=16)
def default_optimizer(
    steps: int = 100, learning_rate: float = 0.05
) -> optax.GradientTransformation:
    """The default optimizer: gradient clipping, then Adam with a cosine-decayed step.

    ``optax.chain(clip_by_global_norm(1), adam(cosine_decay(learning_rate, steps, alpha=0.1)))``;
    applied to each candidate separately (its own global norm and moments).

    Args:
      steps: Length of the schedule.
      learning_rate: Initial step (in ``u`` units and radians).
    """
    sched = optax.cosine_decay_schedule(learning_rate, max(int(steps), 1), alpha=0.1)
    return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(sched))


# ------------------------------------------------------------------------------ face maps


def face_specs(scene: Scene):
    """Per arm: ``(h_a, h_b, roll_centre, roll_half, roll_free)`` as floats."""
    specs = []
    for fi in scene.arm_faces:
        f = scene.obj.faces[fi]
        lo, hi = f.roll_range
        free = (hi - lo) >= 2 * math.pi - 1e-9
        specs.append(
            (
                float(f.half_size[0]),
                float(f.half_size[1]),
                0.5 * (lo + hi),
                0.5 * (hi - lo),
                bool(free),
            )
        )
    return tuple(specs)


def params_to_face(specs, u):
    """``u (..., k, 3)`` -> face coordinates ``(a, b, roll)`` ``(..., k, 3)``."""
    cols = []
    for i, (ha, hb, rc, rh, free) in enumerate(specs):
        a = ha * jnp.tanh(u[..., i, 0])
        b = hb * jnp.tanh(u[..., i, 1])
        roll = u[..., i, 2] if free else rc + rh * jnp.tanh(u[..., i, 2])
        cols.append(jnp.stack([a, b, roll], axis=-1))
    return jnp.stack(cols, axis=-2)


def face_to_params(specs, params):
    """Inverse of :func:`params_to_face` (numpy), clipped just inside the boundary."""
    u = np.zeros_like(params)
    edge = 1.0 - 1e-6
    for i, (ha, hb, rc, rh, free) in enumerate(specs):
        u[:, i, 0] = np.arctanh(np.clip(params[:, i, 0] / ha, -edge, edge)) if ha > 0 else 0.0
        u[:, i, 1] = np.arctanh(np.clip(params[:, i, 1] / hb, -edge, edge)) if hb > 0 else 0.0
        if free:
            u[:, i, 2] = params[:, i, 2]
        elif rh > 0:
            u[:, i, 2] = np.arctanh(np.clip((params[:, i, 2] - rc) / rh, -edge, edge))
    return u


# ------------------------------------------------------------------------------ projection

# The projection Pi and its implicit-function JVP live in jaxstab.kinematics.ik (shared with
# jaxstab.grasp_margin); the old private names stay for callers of this module.
_limits = joint_limit_arrays
_project = project


# ------------------------------------------------------------------------------ one step


@dataclasses.dataclass(frozen=True)
class Config:
    specs: tuple
    temperature: float
    ik_iterations: int
    options: SolverOptions


def _objective(scene: Scene, cfg: Config, wall, u, qs):
    """Per-candidate objective ``F (c,)`` and the projected iterate (the grips, IK and smooth
    margins of :func:`jaxstab.objective.evaluate`, soft minimum over the forces here)."""
    face = params_to_face(cfg.specs, u)
    ev = evaluate(
        scene,
        face,
        qs,
        wall,
        ik_iterations=cfg.ik_iterations,
        temperature=cfg.temperature,
        options=cfg.options,
    )
    sm = jnp.maximum(ev.values, _FLOOR)  # batch (c, Q)
    T = cfg.temperature
    f = -T * jax.nn.logsumexp(-sm / T, axis=-1)
    ok = jnp.isfinite(f) & jnp.all(ev.within_limits, axis=-1)
    err = jnp.max(ev.ik_error, axis=-1)
    return f, (ev.q, ev.grip_pos, ev.grip_rot, jnp.where(ok, err, jnp.inf))


@functools.partial(jax.jit, static_argnames=("scene", "cfg"))
def evaluate_step(scene, cfg: Config, wall, u, qs):
    """``F``, the projected iterate, its pose error, and ``-dF/d(u, q)`` (NaN-free)."""

    def total(params):
        f, aux = _objective(scene, cfg, wall, *params)
        return jnp.sum(f), (f, aux)

    (_, (f, (qp, gp, gr, err))), g = jax.value_and_grad(total, has_aux=True)((u, qs))

    def clean(x):  # optax minimizes: hand it the gradient of -F, zero where not finite
        fin = jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), -1)
        return jnp.where(fin.reshape((-1,) + (1,) * (x.ndim - 1)), -x, 0.0)

    return f, qp, gp, gr, err, jax.tree_util.tree_map(clean, g)


@functools.partial(jax.jit, static_argnames=("scene", "optimizer"))
def _update(scene, optimizer, grads, opt_state, u, qs):
    """One optimizer step per candidate (``vmap``: its own norm and moments), joints clipped.

    The optimizer is the caller's (optax) code: it runs under JAX's standard dtype promotion
    whatever the process's setting (optax's Adam raises ``1 - b1 ** count`` with an int32
    count, which strict promotion refuses)."""
    with jax.numpy_dtype_promotion("standard"):
        upd, opt_state = jax.vmap(optimizer.update)(grads, opt_state, (u, qs))
        nu, nq = optax.apply_updates((u, qs), upd)
    nq = tuple(
        jnp.clip(q, *(x[None] for x in _limits(arm, q.dtype))) for q, arm in zip(nq, scene.arms)
    )
    return nu, nq, opt_state


@functools.partial(jax.jit, static_argnames=("optimizer",))
def _init(optimizer, u, qs):
    with jax.numpy_dtype_promotion("standard"):  # the caller's optax code, as in _update
        return jax.vmap(optimizer.init)((u, qs))


# ------------------------------------------------------------------------------ public


def _check_int(name, value, lo):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name}: expected an integer >= {lo}, got {value!r}")
    return int(value)


def refine(
    scene: Scene,
    candidates: Candidates,
    operation=None,
    *,
    steps: int = 100,
    optimizer: Optional[optax.GradientTransformation] = None,
    temperature: Optional[float] = None,
    progress: bool = True,
    target: Optional[float] = None,
    chunk_size: Optional[int] = None,
    ik_iterations: int = 6,
    ik_tol: float = 1e-5,
    options: Optional[SolverOptions] = None,
    model: Optional[str] = None,
) -> RefineResult:
    r"""Refines candidate grasps by gradient ascent on a smooth lower bound of their margin.

    For each candidate, the grip placements on their faces and the arm configurations move
    (see the module docstring: grip parameters ``u`` mapped into the faces, joints projected
    back onto the grips by warm-started DLS IK, implicit-function gradient) to increase::

        F(u, q) = -T log sum_f exp(-S_f / T)  <=  min_f margin_f

    over the forces ``f`` that :func:`jaxstab.screen` checks (the primitives and, for a conic
    operation, the apex), ``S_f`` the solver's :func:`~jaxstab.smooth_margin` at temperature
    ``T``. ``optimizer`` is applied to each candidate separately (``vmap`` over candidates).

    Each candidate keeps its best iterate by ``F`` among the accepted ones (IK reached the grip
    pose to ``ik_tol`` in position (m) and orientation (rad), joints within limits). Its exact
    margin is then computed by :func:`jaxstab.screen`; where it is below the input's, the input
    is kept, so ``result.margin >= result.initial_margin`` always.

    Args:
      scene: the :class:`~jaxstab.Scene`.
      candidates: :class:`~jaxstab.Candidates` with ``n`` entries; grips on their faces.
      operation: a :class:`~jaxstab.ForcefulOperation` or :class:`~jaxstab.ConicOperation`;
        ``None`` takes ``scene.default_operation()``.
      steps: Optimizer steps (``steps + 1`` objective evaluations per candidate).
      optimizer: any ``optax.GradientTransformation`` (it receives the gradient of ``-F``);
        default :func:`~jaxstab.refinement.default_optimizer` ``(steps)``: clipping + Adam, cosine schedule.
      temperature: ``T > 0`` (margin units); default ``0.01``.
      progress: print a line every 10 steps to stderr.
      target: stop refining a candidate once its best ``F`` reaches this (``F`` is a lower
        bound of the margin, so ``target >= 0`` means the candidate is already stable);
        ``None`` runs every candidate for all ``steps``.
      chunk_size: candidates per jitted chunk (default: as many as fill one solver chunk of
        1024 LPs, at most the padded ``n``).
      ik_iterations: DLS iterations of the projection per step.
      ik_tol: IK acceptance tolerance (m and rad).
      options: :class:`~jaxstab.SolverOptions` of the smooth margin (default: the solver's,
        with ``chunk_size`` set to one chunk of candidates) and of the screens before and
        after the optimization (default: :func:`~jaxstab.screen`'s).
      model: for an :class:`~jaxstab.EnvironmentScene`: ``"grasp"``, ``"contacts"`` or
        ``"hybrid"`` (default); the placement moves too (``refine_environment`` in
        ``jaxstab/environment_refinement.py`` says how).

    Returns:
      A :class:`RefineResult`.

    Raises:
      ValueError: naming the argument (wrong candidate shapes, grips off their faces, bad
        ``steps``, ``temperature``, ``optimizer``, ``target``, ``chunk_size``).
    """
    if getattr(scene, "environment", None) is not None:
        from jaxstab.environment_refinement import refine_environment

        return refine_environment(
            scene,  # type: ignore[arg-type]
            candidates,
            operation,
            model=model or "hybrid",
            steps=steps,
            temperature=0.01 if temperature is None else temperature,
            ik_tol=ik_tol,
            progress=progress,
            options=options,
        )
    t_start = time.perf_counter()
    from jaxstab.screening import screen

    operation, n, steps, ik_iterations, temperature, optimizer = _checked(
        scene, candidates, operation, steps, ik_iterations, temperature, optimizer, target, ik_tol
    )
    wall = _forces_checked(scene, operation)
    Q = wall.shape[0]
    chunk_size = _check_int(
        "chunk_size", _default_chunk(n, Q) if chunk_size is None else chunk_size, 1
    )
    screen_options = options  # the caller's options, for the screens before and after too
    if options is None:
        options = SolverOptions(chunk_size=chunk_size * Q)
    dt = jnp.result_type(float)
    specs = face_specs(scene)
    face0 = _faces_of(scene, candidates, n)
    t0 = time.perf_counter()
    init = screen(scene, candidates, operation, progress=False, options=screen_options)
    t_init = time.perf_counter() - t0
    if n == 0:
        return _empty_result(candidates, steps, t_init, t_start)
    cfg = Config(
        specs=specs, temperature=float(temperature), ik_iterations=ik_iterations, options=options
    )
    loop = _Loop(scene, cfg, optimizer, jnp.asarray(wall, dt), dt, steps, chunk_size, ik_tol)
    it = _Iterates(loop, candidates, face_to_params(specs, face0))
    t0 = time.perf_counter()
    _optimize(loop, it, np.inf if target is None else float(target), progress, t_start)
    t_opt = time.perf_counter() - t0
    return _finish(loop, it, operation, init, screen_options, (t_init, t_opt), progress, t_start)


def _finish(loop, it, operation, init, screen_options, seconds, progress, t_start):
    """The result: the best iterates screened exactly (timed as ``final_screen``; before
    them ``seconds``: ``(initial_screen, optimize)``), each kept where it moved and its
    margin is not below the input's (``init``, the input's screen), else the input; a
    progress line."""
    from jaxstab.screening import screen

    dt = loop.dt
    best = Candidates(
        q=tuple(jnp.asarray(q, dt) for q in it.best_q),
        grip_pos=jnp.asarray(it.best_gp, dt),
        grip_rot=jnp.asarray(it.best_gr, dt),
    )
    t0 = time.perf_counter()
    final = screen(loop.scene, best, operation, progress=False, options=screen_options)
    t_final = time.perf_counter() - t0
    keep_new = (it.best_step > 0) & (final.margin >= init.margin)
    res = refine_result(
        it.chosen(keep_new, dt), keep_new, final.margin, init.margin, it.history, it.best_f,
        it.n_steps, (*seconds, t_final), t_start,
    )  # fmt: skip
    if progress:
        print(
            f"refine: {res.n} candidates, stable {np.mean(init.margin >= 0) * 100:.1f}% -> "
            f"{np.mean(res.margin >= 0) * 100:.1f}%, {res.timings['total']:.1f} s",
            file=sys.stderr,
            flush=True,
        )
    return res


def _checked(scene, candidates, operation, steps, ik_iterations, temperature, optimizer,
             target, ik_tol):  # fmt: skip
    """:func:`~jaxstab.refine`'s arguments checked, with their defaults: ``(operation, n, steps,
    ik_iterations, temperature, optimizer)``; a ``ValueError`` naming a bad one."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
    if operation is None:
        operation = scene.default_operation()
    check_operation(operation)
    n = scene.check_candidates(candidates)
    steps = _check_int("steps", steps, 0)
    ik_iterations = _check_int("ik_iterations", ik_iterations, 1)
    if temperature is None:
        temperature = 0.01
    if (
        isinstance(temperature, bool)
        or not isinstance(temperature, (int, float))
        or not (math.isfinite(temperature) and temperature > 0)
    ):
        raise ValueError(f"temperature: expected a positive float, got {temperature!r}")
    if optimizer is None:
        optimizer = default_optimizer(max(steps, 1))
    if not (hasattr(optimizer, "init") and hasattr(optimizer, "update")):
        raise ValueError(
            f"optimizer: expected an optax.GradientTransformation, got {type(optimizer).__name__}"
        )
    if target is not None and not (isinstance(target, (int, float)) and math.isfinite(target)):
        raise ValueError(f"target: expected a finite float or None, got {target!r}")
    if not (isinstance(ik_tol, (int, float)) and ik_tol > 0):
        raise ValueError(f"ik_tol: expected a positive float, got {ik_tol!r}")
    return operation, n, steps, ik_iterations, temperature, optimizer


def _forces_checked(scene: Scene, operation) -> np.ndarray:
    """Shape ``(Q, 6)``: the forces :func:`jaxstab.screen` checks: the primitives, and the
    apex (the weight alone) last for a conic operation."""
    wall = scene.external_wrenches(operation)
    if isinstance(operation, ConicOperation):
        wall = np.concatenate([wall, scene.weight_wrench()[None]])
    return wall


def _default_chunk(n: int, forces: int) -> int:
    """Candidates per jitted chunk: as many as fill one solver chunk of
    ``REFINE_LPS_PER_CHUNK`` LPs with their ``forces`` each, at most ``n`` padded to a power
    of two (at least 8)."""
    chunk_size = max(1, REFINE_LPS_PER_CHUNK // forces)
    b = 8
    while b < n and b < chunk_size:
        b *= 2
    return min(chunk_size, b)


def _faces_of(scene: Scene, candidates: Candidates, n: int) -> np.ndarray:
    """The candidates' grips as face coordinates ``(n, k, 3)``; a ``ValueError`` naming a
    grip off its face."""
    face0, off = face_coordinates(scene, candidates.grip_pos, candidates.grip_rot)
    if n and np.max(off) > 1e-4:
        jc, ig = np.unravel_index(np.argmax(off), off.shape)
        raise ValueError(
            f"candidates: grip {ig} of candidate {jc} is {np.max(off):.3g} off its "
            f"face (expected grips on the scene's faces, e.g. from "
            f"scene.sample_candidates)"
        )
    return face0


def _empty_result(candidates: Candidates, steps: int, t_init: float, t_start: float):
    """The :class:`~jaxstab.RefineResult` of no candidates."""
    z = np.zeros(0)
    timings = dict(initial_screen=t_init, optimize=0.0, final_screen=0.0)
    timings["total"] = time.perf_counter() - t_start
    return RefineResult(
        candidates, z, z, np.zeros((steps + 1, 0)), z, np.zeros(0, bool), np.zeros(0, int),
        timings,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class _Loop:
    """What every step of a refinement runs with: the scene, the objective's configuration,
    the optimizer, the forces ``wall (Q, 6)`` (``dt``), the number of steps, the candidates
    per jitted chunk and the IK acceptance tolerance."""

    scene: Scene
    cfg: Config
    optimizer: optax.GradientTransformation
    wall: Array
    dt: Any
    steps: int
    chunk_size: int
    ik_tol: float


class _Iterates:
    """Every candidate's host-side state (numpy) during a refinement: its iterate ``(u,
    qs)`` and optimizer state, its best accepted iterate (``best_f``, ``best_q``,
    ``best_gp``, ``best_gr``, found at ``best_step``), its steps taken, whether it still
    moves (``active``) and the ``history`` of ``F``. The active candidates are gathered
    into chunks of fixed size (one compilation) at every step."""

    def __init__(self, loop: _Loop, candidates: Candidates, u0):
        n, dt = candidates.n, loop.dt
        self.q_in = tuple(np.asarray(q, np.float64) for q in candidates.q)
        self.gp_in = np.asarray(candidates.grip_pos, np.float64)
        self.gr_in = np.asarray(candidates.grip_rot, np.float64)
        self.u = u0.copy()
        self.qs = [q.copy() for q in self.q_in]
        self.best_f = np.full(n, -np.inf)
        self.best_q = [q.copy() for q in self.q_in]
        self.best_gp, self.best_gr = self.gp_in.copy(), self.gr_in.copy()
        self.best_step = np.zeros(n, np.int64)
        self.n_steps = np.zeros(n, np.int64)
        self.active = np.ones(n, bool)
        self.opt = jax.tree_util.tree_map(
            lambda x: np.array(x),
            _init(
                loop.optimizer, jnp.asarray(u0, dt), tuple(jnp.asarray(q, dt) for q in self.q_in)
            ),
        )
        self.history = np.full((loop.steps + 1, n), np.nan)

    def keep_best(self, t: int, idx, f, accepted, qp, gp, gr) -> None:
        """Takes the iterate of step ``t`` of the candidates ``idx`` (its ``F`` ``f``, its
        projected joints and grips, the first ``idx.size`` rows) as their best where it is
        ``accepted`` (IK within tolerance) and raises ``F``; the input (``t == 0``) always."""
        if t == 0:
            self.best_f[idx] = f  # the input itself is the first best iterate
            return
        m = idx.size
        better = accepted & (f > self.best_f[idx])
        bi = idx[better]
        self.best_f[bi] = f[better]
        self.best_step[bi] = t
        for i, q in enumerate(qp):
            self.best_q[i][bi] = np.asarray(q, np.float64)[:m][better]
        self.best_gp[bi] = np.asarray(gp, np.float64)[:m][better]
        self.best_gr[bi] = np.asarray(gr, np.float64)[:m][better]

    def step(self, loop: _Loop, idx, take, grads, uj, qp) -> None:
        """One optimizer step of the candidates ``idx`` (gathered as ``take``, padded), from
        their projected iterate ``(uj, qp)`` along ``grads``."""
        m = idx.size
        st = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x[take]) if np.ndim(x) else jnp.asarray(x), self.opt
        )
        nu, nq, st = _update(loop.scene, loop.optimizer, grads, st, uj, qp)
        self.u[idx] = np.asarray(nu, np.float64)[:m]
        for i in range(loop.scene.k):
            self.qs[i][idx] = np.asarray(nq[i], np.float64)[:m]

        def put(full, part):
            if np.ndim(full):
                full[idx] = np.asarray(part)[:m]
            return full

        self.opt = jax.tree_util.tree_map(put, self.opt, st)
        self.n_steps[idx] += 1

    def chosen(self, keep_new, dt) -> Candidates:
        """The best iterates where ``keep_new``, the input candidates elsewhere (``dt``)."""
        return Candidates(
            q=tuple(
                jnp.asarray(where_rows(keep_new, a, b), dt) for a, b in zip(self.best_q, self.q_in)
            ),
            grip_pos=jnp.asarray(where_rows(keep_new, self.best_gp, self.gp_in), dt),
            grip_rot=jnp.asarray(where_rows(keep_new, self.best_gr, self.gr_in), dt),
        )


def _refine_chunk(loop: _Loop, it: _Iterates, t: int, idx) -> None:
    """Step ``t`` of the candidates ``idx`` (at most one chunk): ``F`` and its gradient at
    their iterate (padded to the chunk size), the history and best iterates, then (before
    the last step) the optimizer step."""
    m = idx.size
    take = np.concatenate([idx, np.full(loop.chunk_size - m, idx[-1])])
    uj = jnp.asarray(it.u[take], loop.dt)
    qj = tuple(jnp.asarray(q[take], loop.dt) for q in it.qs)
    f, qp, gp, gr, err, g = evaluate_step(loop.scene, loop.cfg, loop.wall, uj, qj)
    f = np.asarray(f, np.float64)[:m]
    err = np.asarray(err, np.float64)[:m]
    it.history[t, idx] = f
    it.keep_best(t, idx, f, err < loop.ik_tol, qp, gp, gr)
    if t != loop.steps:
        it.step(loop, idx, take, g, uj, qp)


def _optimize(loop: _Loop, it: _Iterates, target: float, progress: bool, t_start: float):
    """The optimization: ``loop.steps`` steps of every active candidate, chunk by chunk; a
    candidate whose best ``F`` reached ``target`` stops (its history holds its last value),
    a progress line every 10 steps."""
    steps = loop.steps
    for t in range(steps + 1):
        idx_all = np.flatnonzero(it.active)
        if idx_all.size == 0:
            break
        for c0 in range(0, idx_all.size, loop.chunk_size):
            _refine_chunk(loop, it, t, idx_all[c0 : c0 + loop.chunk_size])
        it.active &= ~(it.best_f >= target)
        if progress and (t % 10 == 0 or t == steps or not it.active.any()):
            print(
                f"refine: step {t}/{steps}, {idx_all.size} candidates refined, "
                f"best F >= 0: {np.mean(it.best_f >= 0) * 100:.1f}%, "
                f"{time.perf_counter() - t_start:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    hold_last(it.history)  # stopped candidates: hold their last value
