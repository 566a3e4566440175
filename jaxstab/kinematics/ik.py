"""Batched damped-least-squares inverse kinematics in JAX, for placing grips.

For a target tool pose ``(p*, R*)`` and the current pose ``(p, R)`` the error is

    e = [p* - p ;  (1/2) sum_i  r_i x r*_i]          (r_i, r*_i: columns of R, R*)

whose angular part is ``sin(theta) k`` for a rotation error of angle ``theta`` about ``k``
(world frame). Each iteration takes the damped least-squares step::

    dq = J^T (J J^T + lambda^2 I)^{-1} e,     lambda^2 = (1/2) |e|^2 + lambda_min^2

(Sugihara's error-dependent damping: large steps are tamed far from the target, the step
becomes Gauss-Newton near it), scaled down to at most ``max_step`` rad, and the joints are
clipped to their limits. An attempt runs in two stages: every instance takes
``FIRST_STAGE`` iterations (most targets of a reachable workspace converge in 10-20 from the
middle of the limits), then only the instances still above the tolerance continue from where
they stopped for the rest of the attempt's iterations, gathered into small batches. Instances
that did not reach the tolerance are restarted from random configurations inside the limits,
only those (in batches), so continuations and restarts cost in proportion to the failures.
Within a stage an instance stops as soon as both its errors are below ``stop_tol`` (far below
the tolerance: :func:`default_stop_tol`), so a converged instance costs no further steps.
The iteration count is an argument of the compiled program, not a constant: the stages and
the restarts share it.

The iterations run in the arm's root frame (:func:`jaxstab.kinematics.native.in_root_frame`:
the step is the same in any frame), so arms of the same make share one compiled program. On a
CPU they run by default in the native library instead (``csrc/ik_dls.cc``: the same
iteration in float64, on all cores, nothing to compile; :func:`solve_ik`'s ``backend``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.kinematics import native as _native
from jaxstab.values import host_array, to_device

Array = jax.Array


def pose_error(pos, rot, target_pos, target_rot):
    """Position and orientation errors of tool poses against targets.

    Args:
      pos: Shape ``(..., 3)``. rot: Shape ``(..., 3, 3)``.
      target_pos: Shape ``(..., 3)``. target_rot: Shape ``(..., 3, 3)``.

    Returns:
      ``(e (..., 6), pos_err (...), rot_err (...))``: the 6-vector error, the position error
      norm (m) and the orientation error (rad; ``sin(theta)`` below 90 degrees, which equals
      ``theta`` to 1e-10 at the tolerances used here, and ``2 - sin(theta)`` beyond 90
      degrees so that a flipped tool is never accepted).
    """
    ep = target_pos - pos
    er = 0.5 * jnp.sum(jnp.cross(rot, target_rot, axisa=-2, axisb=-2, axisc=-1), axis=-2)
    cos_sum = jnp.sum(rot * target_rot, axis=(-2, -1))  # trace(R^T R*) = 1 + 2 cos(theta)
    s = jnp.linalg.norm(er, axis=-1)
    rot_err = jnp.where(cos_sum >= 1.0, s, 2.0 - s)
    return jnp.concatenate([ep, er], axis=-1), jnp.linalg.norm(ep, axis=-1), rot_err


@jax.jit
def dls_steps(
    robot, q0, target_pos, target_rot, lo, hi, iterations, damping_min, max_step, stop_tol=0.0
):
    """Up to ``iterations`` (an int32 scalar, traced) DLS steps from ``q0``; returns ``(q,
    pos_err, rot_err)``. An instance whose errors are both below ``stop_tol`` (checked before
    each step) takes no further step, as in the native twin; the loop ends when every instance
    has stopped."""
    stop_tol = jnp.asarray(stop_tol, q0.dtype)

    def step(q, done):
        pos, rot, jac, _g = robot.kinematics(q)
        e, pe, re = pose_error(pos, rot, target_pos, target_rot)
        done = done | ((pe < stop_tol) & (re < stop_tol))
        lam2 = 0.5 * jnp.sum(e * e, axis=-1) + damping_min**2
        eye = jnp.eye(6, dtype=q.dtype).reshape((1,) * (jac.ndim - 2) + (6, 6))
        jjt = jac @ jnp.swapaxes(jac, -1, -2) + lam2[..., None, None] * eye
        y = jnp.linalg.solve(jjt, e[..., None])[..., 0]
        dq = jnp.einsum("...ij,...i->...j", jac, y)
        norm = jnp.max(jnp.abs(dq), axis=-1, keepdims=True)
        dq = dq * jnp.minimum(1.0, max_step / jnp.maximum(norm, 1e-30))
        lim = (1,) * (q.ndim - 1) + (-1,)
        moved = jnp.clip(q + dq, lo.reshape(lim), hi.reshape(lim))
        return jnp.where(done[..., None], q, moved), done

    def cond(carry):
        it, _, done = carry
        return (it < iterations) & ~jnp.all(done)

    def body(carry):
        it, q, done = carry
        q, done = step(q, done)
        return it + 1, q, done

    done0 = jnp.zeros(q0.shape[:-1], bool)
    _, q, _ = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), q0, done0))
    pos, rot = robot.fk(q)
    _, pe, re = pose_error(pos, rot, target_pos, target_rot)
    return q, pe, re


def _ik_backend(backend, robot) -> str:
    """``"native"`` or ``"jax"`` for :func:`solve_ik` (its ``backend`` argument)."""
    if backend not in (None, "native", "jax"):
        raise ValueError(f"backend: expected None, 'native' or 'jax', got {backend!r}")
    if backend == "jax":
        return "jax"
    if backend == "native":
        if not _native.usable(robot):
            why = (
                "the native library is not built in this installation"
                if not _native.available()
                else f"the robot's backend is {robot.backend!r} (native IK follows the unrolled "
                f"JAX chain) or it is longer than {_native.MAX_DOF} joints"
            )
            raise ValueError(f"backend='native': {why}; use backend='jax' or None")
        return "native"
    return "native" if jax.default_backend() == "cpu" and _native.usable(robot) else "jax"


def solve_ik(
    robot,
    target_pos,
    target_rot,
    key,
    *,
    q_init=None,
    iterations: int = 80,
    restarts: int = 4,
    tol: float = 1e-5,
    damping_min: float = 1e-4,
    max_step: float = 0.4,
    chunk_size: int = 4096,
    backend=None,
    stop_tol=None,
):
    """Batched damped-least-squares IK with random restarts.

    Args:
      robot: a :class:`~jaxstab.Robot`.
      target_pos: Shape ``(n, 3)``, world frame.
      target_rot: Shape ``(n, 3, 3)``, world frame.
      key: a ``jax.random`` key for the restarts.
      q_init: Shape ``(dof,)`` or ``(n, dof)``: the first attempt's start (default: the middle
        of the joint limits, or ``robot.q_ref`` for unlimited joints).
      iterations: DLS iterations per attempt: ``FIRST_STAGE`` for every instance, the rest
        for the instances still above ``tol`` after them.
      restarts: Random restarts for instances that missed the tolerance after the first try.
      tol: Convergence tolerance on both the position error (m) and orientation error (rad).
      damping_min: The damping floor ``lambda_min``.
      max_step: Largest joint step per iteration (rad or m).
      chunk_size: Instances per jitted call (the JAX backend).
      backend: ``"native"`` (the iterations in the compiled library, ``csrc/ik_dls.cc``,
        float64 whatever the targets' dtype, on all cores, nothing to compile), ``"jax"``
        (:func:`dls_steps`, jitted; the GPU's), or ``None``: native on a CPU where the library is
        built and the robot uses the JAX chain (``backend="jax"`` robots), else JAX. Both run
        the same iteration; their answers agree to round-off (``tests/test_ik_native.py``).
      stop_tol: An instance stops iterating once both its errors are below this (default
        :func:`default_stop_tol`: far below ``tol``, so that the answers keep the residuals of
        a converged Gauss-Newton iteration, while converged instances cost no further steps);
        ``0`` runs every step.

    Returns:
      ``(q (n, dof), pos_err (n,), rot_err (n,), converged (n,) bool)`` as numpy arrays;
      ``q`` is the best attempt for every instance, within the joint limits; ``q`` and the
      errors in the targets' dtype.
    """
    use_native = _ik_backend(backend, robot) == "native"
    target_pos = to_device(target_pos)
    work_dtype = np.float64 if use_native else np.dtype(target_pos.dtype)
    stop = default_stop_tol(tol, work_dtype) if stop_tol is None else float(stop_tol)
    if not stop >= 0.0:
        raise ValueError(f"stop_tol: expected a number >= 0, got {stop_tol!r}")
    target_rot = to_device(target_rot, target_pos.dtype)
    n = target_pos.shape[0]
    dtype = target_pos.dtype
    chain, targets = _root_frame_targets(robot, target_pos, target_rot, use_native)
    mid, lo, hi, span_lo, span_hi = _joint_ranges(robot, dtype)
    if q_init is None:
        q_init = mid
    q_init = np.broadcast_to(np.asarray(q_init, dtype=np.float64), (n, robot.dof))
    params = (damping_min, max_step, stop)
    runs = _Runs(use_native, chain, targets, (lo, hi), params, dtype, chunk_size)
    q, pe, re, err = runs.attempt(q_init, np.arange(n), iterations, tol)
    for _ in range(restarts):
        todo = np.flatnonzero(~(err < tol))
        if todo.size == 0:
            break
        key, sub = jax.random.split(key)
        u = np.asarray(
            jax.random.uniform(sub, (todo.size, robot.dof), dtype=jnp.float32), dtype=np.float64
        )
        q0 = span_lo + u * (span_hi - span_lo)
        q2, pe2, re2, err2 = runs.attempt(q0, todo, iterations, tol)
        better = ~(err2 >= err[todo])
        sel = todo[better]
        q[sel], pe[sel], re[sel], err[sel] = q2[better], pe2[better], re2[better], err2[better]
    converged = (pe < tol) & (re < tol)
    return q, pe, re, converged


def _root_frame_targets(robot, target_pos, target_rot, use_native: bool):
    """``(chain, [pos, rot])``: the arm's chain in its root frame and the targets moved into
    it, in the working dtype (float64 for the native library); numpy arrays where the targets
    live on the host (no compiled gather per chunk size), device arrays otherwise."""
    hosted = [host_array(target_pos), host_array(target_rot)]
    targets = [t if h is None else h for t, h in zip((target_pos, target_rot), hosted)]
    # The iterations run in the arm's root frame (one program for arms of the same make).
    chain, p0, r0 = _native.in_root_frame(robot)
    xp = np if hosted[0] is not None and hosted[1] is not None else jnp
    work = np.float64 if use_native else target_pos.dtype
    targets = [xp.asarray(t, work) for t in targets]
    r0t, p0 = xp.asarray(r0.T, work), xp.asarray(p0, work)
    return chain, [
        xp.einsum("ij,nj->ni", r0t, targets[0] - p0[None]),
        xp.einsum("ij,njk->nik", r0t, targets[1]),
    ]


def _joint_ranges(robot, dtype):
    """``(mid, lo, hi, span_lo, span_hi)``: the default start (the middle of the limits,
    ``q_ref`` for unlimited joints), the limits the iterations clip to (``+-1e9`` for none, in
    ``dtype``), and the box the random restarts sample: the middle 90% of each limited range,
    ``+-pi`` around ``q_ref`` otherwise."""
    lo_np, hi_np = robot.joint_limits
    finite = np.isfinite(lo_np) & np.isfinite(hi_np)
    mid = np.where(
        finite, 0.5 * (np.where(finite, lo_np, 0) + np.where(finite, hi_np, 0)), robot.q_ref
    )
    lo = np.asarray(np.where(np.isfinite(lo_np), lo_np, -1e9), dtype)
    hi = np.asarray(np.where(np.isfinite(hi_np), hi_np, 1e9), dtype)
    lo_f, hi_f = np.where(finite, lo_np, 0.0), np.where(finite, hi_np, 0.0)  # no inf - inf
    span_lo = np.where(finite, lo_f + 0.05 * (hi_f - lo_f), robot.q_ref - np.pi)
    span_hi = np.where(finite, hi_f - 0.05 * (hi_f - lo_f), robot.q_ref + np.pi)
    return mid, lo, hi, span_lo, span_hi


class _Runs:
    """The DLS iterations of one :func:`solve_ik` call: runs of chosen instances from chosen
    starts (in the native library, or in jitted chunks of ``chunk_size``), and attempts of
    two stages made of them."""

    def __init__(self, use_native, chain, targets, limits, params, dtype, chunk_size: int):
        """``limits``: ``(lo, hi)`` the joints are clipped to; ``params``: ``(damping_min,
        max_step, stop_tol)``."""
        self.use_native, self.chain, self.targets = use_native, chain, targets
        self.lo, self.hi = limits
        self.damping_min, self.max_step, self.stop = params
        self.dtype, self.chunk_size = dtype, chunk_size
        self.first_size: list = []  # the first pass's padded size, reused by the restarts

    def attempt(self, q0, idx, iterations: int, tol: float):
        """One attempt for the instances ``idx`` from ``q0``: the two stages."""
        first = min(iterations, FIRST_STAGE)
        q, pe, re = self.run(q0, idx, first)
        err = np.maximum(pe, re)
        late = np.flatnonzero(~(err < tol))
        if iterations > first and late.size:
            q2, pe2, re2 = self.run(q[late], idx[late], iterations - first)
            q[late], pe[late], re[late] = q2, pe2, re2
            err[late] = np.maximum(pe2, re2)
        return q, pe, re, err

    def run(self, q0, idx, iters):
        """``(q, pos_err, rot_err)`` after ``iters`` iterations of the instances ``idx`` from
        ``q0``."""
        targets, dtype = self.targets, self.dtype
        if self.use_native:  # the whole batch in one call, no padding
            out = _native.dls(
                self.chain, q0, targets[0][idx], targets[1][idx], self.lo, self.hi, iters,
                self.damping_min, self.max_step, self.stop,
            )  # fmt: skip
            return tuple(np.asarray(a, dtype) for a in out)
        out_q, out_pe, out_re = [], [], []
        for s in range(0, len(idx), self.chunk_size):
            sl = idx[s : s + self.chunk_size]
            m = len(sl)
            pad = self._padded_size(m, len(idx))
            take = np.concatenate([sl, np.full(pad - m, sl[-1])])
            qs = np.asarray(
                np.concatenate([q0[s : s + m], np.repeat(q0[s + m - 1 : s + m], pad - m, 0)]), dtype
            )
            q, pe, re = dls_steps(
                self.chain,
                qs,
                targets[0][take],
                targets[1][take],
                self.lo,
                self.hi,
                np.int32(iters),
                np.asarray(self.damping_min, dtype),
                np.asarray(self.max_step, dtype),
                np.asarray(self.stop, dtype),
            )
            out_q.append(np.asarray(q)[:m])
            out_pe.append(np.asarray(pe)[:m])
            out_re.append(np.asarray(re)[:m])
        return np.concatenate(out_q), np.concatenate(out_pe), np.concatenate(out_re)

    def _padded_size(self, m: int, total: int) -> int:
        """The compiled batch size of a chunk of ``m`` of a run of ``total`` instances.
        Restarts (a varying number of failures) run at the first pass's size or at
        RESTART_BATCH: at most two compiled programs per arm, whatever fails."""
        pad = self.chunk_size if total > self.chunk_size else _bucket(m)
        first_size = self.first_size
        if first_size and pad != first_size[0]:
            pad = (
                first_size[0]
                if m > min(RESTART_BATCH, first_size[0])
                else min(RESTART_BATCH, first_size[0])
            )
        if not first_size:
            first_size.append(pad)
        return pad


# Where an IK instance stops iterating, in float64 (solve_ik's stop_tol): Gauss-Newton steps
# converge quadratically, so stopping this far below the tolerance costs little more than
# stopping at it. On the shipped scene's seeded grips (50,000 draws): 2.01 steps per grip at
# 1e-12 (residuals p99 2e-13, max 1e-12), 2.09 at 1e-14 (p99 9e-15, max 1e-14; the plain
# IK's 20 fixed steps: p99 4e-16, max 5e-13).
STOP_TOL_F64 = 1e-14


def default_stop_tol(tol: float, dtype) -> float:
    """:func:`solve_ik`'s default ``stop_tol``: ``min(tol, 1e-14)`` in float64; in a narrower
    dtype a tenth of ``tol`` but at least ten times that dtype's round-off (and at most
    ``tol``)."""
    if np.dtype(dtype) == np.float64:
        return min(float(tol), STOP_TOL_F64)
    return min(float(tol), max(0.1 * float(tol), 10 * float(np.finfo(dtype).eps)))


def default_start(robot) -> np.ndarray:
    """Shape ``(dof,)``: the first IK attempt's start, the middle of each joint's limits
    (``robot.q_ref`` for an unlimited joint)."""
    lo, hi = robot.joint_limits
    finite = np.isfinite(lo) & np.isfinite(hi)
    return np.where(finite, 0.5 * (np.where(finite, lo, 0) + np.where(finite, hi, 0)), robot.q_ref)


def joint_limit_arrays(robot, dtype):
    """``(lo, hi)`` of the robot's joints as JAX arrays of ``dtype``; unlimited joints get
    ``-+1e9`` (what the DLS iteration clips to)."""
    lo, hi = robot.joint_limits
    xp = jnp if isinstance(lo, jax.core.Tracer) or isinstance(hi, jax.core.Tracer) else np
    return (
        jnp.asarray(xp.where(xp.isfinite(lo), lo, -1e9), dtype),
        jnp.asarray(xp.where(xp.isfinite(hi), hi, 1e9), dtype),
    )


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def project(robot, iterations: int, q0, target_pos, target_rot):
    r"""Warm-started DLS IK from ``q0`` to the targets, differentiable: ``Pi(q0, p*, R*)``.

    ``iterations`` damped-least-squares steps (the module docstring's, clipped to the joint
    limits) from ``q0`` towards the tool pose ``(p*, R*)``. Its JVP is that of the projection
    onto the manifold ``fk(q) = (p*, R*)`` by the implicit function theorem, at the returned
    ``q``::

        d Pi = N dq0 + J^+ [d p* ; omega(dR*)],     J^+ = J^T (J J^T + mu^2 I)^{-1},
        N = I - J^+ J,     [omega]_x = dR* R*^T  (omega = 1/2 sum_i r*_i x dr*_i)

    with ``J`` the tool Jacobian at ``q`` and ``mu^2`` a regularization that keeps the solve
    finite at singular configurations: ``1e-6`` in float32, ``1e-10`` in float64 (it biases
    the derivative by about ``mu^2 / sigma_min(J)^2`` relative). The joints follow the target's
    twist through ``J^+``, and a change of the warm start moves them only along the null
    space (the self-motion of a redundant arm, which keeps the tool in place). It is the
    derivative of the converged map: exact where the IK converged (``pos_err``, ``rot_err``
    at round-off) with the joints strictly inside their limits and ``J`` of full row rank.

    Args:
      robot: a :class:`~jaxstab.Robot` (a pytree: its leaves may be traced, and carry no
        derivative here; move targets into the model frame to differentiate by the base).
      iterations: DLS steps (static).
      q0: Shape ``(c, dof)``. Warm starts.
      target_pos: Shape ``(c, 3)``. target_rot: Shape ``(c, 3, 3)``. Robot's world frame.

    Returns:
      ``(q (c, dof), pos_err (c,), rot_err (c,))``; the errors carry no derivative.
    """
    lo, hi = joint_limit_arrays(robot, q0.dtype)
    return dls_steps(
        robot,
        q0,
        target_pos,
        target_rot,
        lo,
        hi,
        np.int32(iterations),
        jnp.asarray(1e-4, q0.dtype),
        jnp.asarray(0.4, q0.dtype),
    )


@project.defjvp
def _project_jvp(iterations, primals, tangents):
    robot, q0, tp, tr = primals  # (the robot's leaves carry no derivative through the IK)
    _, dq0, dtp, dtr = tangents
    q, pe, re = project(robot, iterations, q0, tp, tr)
    jac = robot.jacobian(q)  # (c, 6, dof)
    mu2 = jnp.asarray(1e-10 if q.dtype == jnp.float64 else 1e-6, q.dtype)
    jjt = jac @ jnp.swapaxes(jac, -1, -2) + mu2 * jnp.eye(6, dtype=q.dtype)[None]

    def pinv(x):  # J^+ x, x (c, 6)
        y = jnp.linalg.solve(jjt, x[..., None])[..., 0]
        return jnp.einsum("cij,ci->cj", jac, y)

    # Angular velocity of the target frame: dR* = [omega]_x R*  =>  omega = 1/2 sum r_i x dr_i.
    omega = 0.5 * jnp.sum(jnp.cross(tr, dtr, axisa=-2, axisb=-2, axisc=-1), axis=-2)
    dq = dq0 - pinv(jnp.einsum("cij,cj->ci", jac, dq0)) + pinv(jnp.concatenate([dtp, omega], -1))
    return (q, pe, re), (dq, jnp.zeros_like(pe), jnp.zeros_like(re))


# Restarts of at most this many instances run in a batch of this size (one compilation).
RESTART_BATCH = 256

# Iterations of an attempt's first stage, taken by every instance (module docstring). On the
# default scene's 10,000 grips from the middle of the Panda's limits: 95% / 27% of the two
# arms' instances converge to 1e-5 in 10 iterations, 100% / 99.93% in 15, all in 20.
FIRST_STAGE = 20


def _bucket(m: int) -> int:
    """The smallest power of two >= m (at least 64): a few compiled sizes only."""
    b = 64
    while b < m:
        b *= 2
    return b
