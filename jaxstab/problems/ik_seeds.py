"""Seed tables of the candidates' IK: joint angles of reachable grips on a grid of each arm's face.

:meth:`Scene.sample_candidates <jaxstab.Scene.sample_candidates>` draws grips uniformly in
each face's parameters ``(a, b, roll)`` (:meth:`~jaxstab.Scene.grip_poses`). Starting every IK from the
middle of the joint limits costs about twenty damped-least-squares steps per grip (most of
them far from the solution); starting it from the answer of a nearby grip costs two to four
Gauss-Newton-like steps. A seed table holds, for a regular grid over one arm's face
parameters, the IK answers of the grid's grips (solved once, with restarts, by
:func:`~jaxstab.kinematics.ik.solve_ik`), and looks up a drawn grip by its parameters:

* inside a grid cell whose corners were all reached, and reached on one branch (no joint
  differs by more than ``SPREAD`` rad between them), the seed is the multilinear interpolation
  of the corners' joint angles (its pose error is second order in the cell's size);
* else the nearest corner that was reached; a grip with none gets no seed (it is solved as
  without a table).

Nearest neighbours in grip-pose space are neighbours in face-parameter space (the grip pose
is a smooth, one-to-one function of the parameters on a face), so the grid index is the
nearest-neighbour search. The table is built once per scene, arm, tolerance and IK options
(kept in a cache keyed by the scene's contents; scenes are values) and costs as much as
solving its grid, a few thousand grips. A seed changes only where an IK starts: every grip
it does not bring within the tolerance in ``SEEDED_ITERATIONS`` steps is solved again the way
it is without a table (from the middle of the limits, then random restarts), so the table
never loses a grip that the plain IK reaches.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax
import numpy as np

from jaxstab.kinematics.ik import solve_ik

# Grid spacing of the face parameters: position (m) and roll (rad). 4 mm and 2 degrees: the
# Panda's grips of the shipped scene then converge in 2-3 steps from an interpolated seed.
GRID_POSITION = 0.004
GRID_ROLL = math.radians(2.0)
# Largest table per arm (grid points): a larger face gets a coarser grid.
MAX_GRID = 20_000
# Corners of a cell whose joint angles differ by more than this (rad) are on different
# branches of the IK: the seed is then the nearest corner, not their interpolation.
SPREAD = 0.5
# Steps of the seeded attempt; the grips it leaves above the tolerance get the plain IK.
SEEDED_ITERATIONS = 12


@dataclasses.dataclass(frozen=True, eq=False)
class SeedTable:
    """The IK answers of a grid over one arm's face parameters ``(a, b, roll)``.

    Attributes:
      lo: Shape ``(3,)``: the grid's first point.
      step: Shape ``(3,)``: its spacing (``0`` along a parameter of a single point).
      shape: Points along each parameter.
      q: Shape ``(G, dof)``, float64: the joint angles of each grid point (C order over
        ``shape``).
      ok: Shape ``(G,)``, bool: the grid point's IK reached the tolerance within the limits.
    """

    lo: np.ndarray
    step: np.ndarray
    shape: tuple
    q: np.ndarray
    ok: np.ndarray

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @functools.cached_property
    def _cells(self):
        """``(active dims, strides, corner offsets (C,), smooth (G,))``: per grid point, as
        the first corner of a cell, whether all its cell's corners were reached on one
        branch (the spread of their joint angles within ``SPREAD``)."""
        shape = np.asarray(self.shape)
        active = np.flatnonzero(shape > 1)
        strides = np.array([shape[1] * shape[2], shape[2], 1])
        offsets = np.array([sum(b * strides[d] for d, b in zip(active, bits))
                            for bits in itertools.product((0, 1), repeat=active.size)])  # fmt: skip
        first = np.arange(self.size)
        idx = np.stack(np.unravel_index(first, self.shape), 1)
        inside = np.all(idx[:, active] < shape[active] - 1, axis=1)
        c = np.minimum(first[:, None] + offsets[None], self.size - 1)
        qc = self.q[c]
        smooth = inside & self.ok[c].all(1) & (np.max(np.ptp(qc, axis=1), axis=1) <= SPREAD)
        return active, strides, offsets, smooth

    def lookup(self, params) -> tuple[np.ndarray, np.ndarray]:
        """Seeds for grips of parameters ``params (n, 3)``: ``(q0 (n, dof), has (n,) bool)``
        (the module docstring says how; ``q0`` is meaningless where ``has`` is False)."""
        p = np.asarray(params, np.float64)
        n = p.shape[0]
        shape = np.asarray(self.shape)
        active, strides, offsets, smooth = self._cells
        t = (p[:, active] - self.lo[active]) / self.step[active]
        i0 = np.clip(np.floor(t), 0, shape[active] - 2).astype(np.int64)
        f = np.clip(t - i0, 0.0, 1.0)  # (n, d)
        c0 = i0 @ strides[active]
        w = np.ones((n, offsets.size))
        for k, bits in enumerate(itertools.product((0, 1), repeat=active.size)):
            for d, bit in enumerate(bits):
                w[:, k] *= f[:, d] if bit else 1.0 - f[:, d]
        c = c0[:, None] + offsets[None]  # (n, C)
        q0 = np.einsum("nc,ncj->nj", w, self.q[c])
        has = np.ones(n, bool)
        rough = np.flatnonzero(~smooth[c0])
        if rough.size:  # the nearest reached corner
            okc = self.ok[c[rough]]
            nearest = np.argmax(np.where(okc, w[rough], -1.0), axis=1)
            q0[rough] = self.q[c[rough, nearest]]
            has[rough] = okc.any(1)
        return q0, has


def grid_params(face) -> tuple[np.ndarray, np.ndarray, tuple]:
    """``(lo (3,), step (3,), shape)`` of the seed grid over ``face``'s parameters."""
    lo = np.array([-face.half_size[0], -face.half_size[1], face.roll_range[0]])
    hi = np.array([face.half_size[0], face.half_size[1], face.roll_range[1]])
    spacing = np.array([GRID_POSITION, GRID_POSITION, GRID_ROLL])
    span = hi - lo
    for _ in range(60):  # coarsen until the grid fits MAX_GRID
        counts = 1 + np.ceil(span / spacing - 1e-9).astype(int)
        if np.prod(counts) <= MAX_GRID:
            break
        spacing = spacing * 1.1
    step = np.where(counts > 1, span / np.maximum(counts - 1, 1), 0.0)
    return lo, step, tuple(int(c) for c in counts)


@functools.lru_cache(maxsize=32)
def seed_table(scene, arm: int, tol: float, options: tuple, x64: bool) -> SeedTable:
    """The seed table of ``scene``'s arm ``arm`` (cached: scenes are equal by contents), its
    grid solved by :func:`~jaxstab.kinematics.ik.solve_ik` with the scene's IK options ``options`` (sorted items);
    ``x64`` (JAX's float64 mode, in which the grid's poses are computed) is part of the key."""
    face = scene.obj.faces[scene.arm_faces[arm]]
    lo, step, shape = grid_params(face)
    axes = [lo[d] + step[d] * np.arange(shape[d]) for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    gp, gr = world_grip_poses(scene, arm, grid)
    robot = scene.arms[arm]
    q, _, _, conv = solve_ik(
        robot, gp, gr, jax.random.PRNGKey(0), tol=tol,
        **dict(options),
    )  # fmt: skip
    jl, jh = robot.joint_limits
    inside = np.all((q >= jl - 1e-6) & (q <= jh + 1e-6), axis=-1)
    return SeedTable(lo, step, shape, np.asarray(q, np.float64), np.asarray(conv & inside))


def world_grip_poses(scene, arm: int, params: np.ndarray):
    """World grip poses ``(pos (G, 3), rot (G, 3, 3))`` of arm ``arm``'s face parameters
    ``params (G, 3)``, float64 numpy (:meth:`~jaxstab.Face.grip_frames` and :meth:`~jaxstab.Scene.grip_poses`,
    without compiling a program for the table's size)."""
    f, o = scene.obj.faces[scene.arm_faces[arm]], scene.obj
    a, b, roll = params[:, 0:1], params[:, 1:2], params[:, 2:3]
    pos = f.centre[None] + a * f.u[None] + b * f.v[None]
    x = np.cos(roll) * f.u[None] - np.sin(roll) * f.v[None]
    z = np.broadcast_to(-f.normal, x.shape)
    rot = np.stack([x, np.cross(z, x), z], axis=-1)
    return o.pos[None] + pos @ o.rot.T, o.rot[None] @ rot


def seeded_ik(scene, arm: int, params, gp, gr, key, tol: float, opts: dict):
    """:func:`~jaxstab.kinematics.ik.solve_ik` of arm ``arm``'s grips ``(gp (n, 3), gr (n, 3, 3))`` of parameters
    ``params (n, 3)``, started from the arm's seed table: ``(q, pos_err, rot_err, converged)``
    as :func:`~jaxstab.kinematics.ik.solve_ik` returns them. The grips the seeded attempt leaves above ``tol`` are
    solved again by :func:`~jaxstab.kinematics.ik.solve_ik` with ``opts`` alone, and keep the better answer."""
    x64 = bool(np.dtype(jax.numpy.result_type(float)) == np.float64)
    table = seed_table(scene, arm, float(tol), tuple(sorted(opts.items())), x64)
    robot = scene.arms[arm]
    q0, has = table.lookup(params)
    seeded = dict(opts, iterations=SEEDED_ITERATIONS, restarts=0)
    q, pe, re, conv = solve_ik(robot, gp, gr, key, q_init=q0, tol=tol, **seeded)
    miss = np.flatnonzero(~conv | ~has)
    if miss.size:
        q2, pe2, re2, conv2 = solve_ik(robot, gp[miss], gr[miss], key, tol=tol, **opts)
        better = ~(np.maximum(pe2, re2) >= np.maximum(pe[miss], re[miss]))
        sel = miss[better]
        q[sel], pe[sel], re[sel], conv[sel] = q2[better], pe2[better], re2[better], conv2[better]
    return q, pe, re, conv
