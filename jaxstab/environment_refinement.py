"""Refinement of candidates of a scene with an environment: :func:`refine_environment`
(:func:`jaxstab.refine` with an :class:`~jaxstab.EnvironmentScene`)."""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from typing import Any


import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxstab.environment_objective import EnvironmentParams, environment_margin
from jaxstab.environment_screening import screen_environment
from jaxstab.problems.environment_scene import EnvironmentScene
from jaxstab.problems.scene_parts import Candidates
from jaxstab.refinement_parts import improve, refine_result, where_rows
from jaxstab.results import RefineResult


def _clip(scene: EnvironmentScene, p: EnvironmentParams) -> EnvironmentParams:
    """The placement within the placement's ranges, each grip within its face and roll range."""
    pl = scene.environment.placement
    lo = jnp.asarray([pl.x_range[0], pl.y_range[0], pl.yaw_range[0]], p.placement.dtype)
    hi = jnp.asarray([pl.x_range[1], pl.y_range[1], pl.yaw_range[1]], p.placement.dtype)
    cols = []
    for i, fi in enumerate(scene.arm_faces):
        f = scene.obj.faces[fi]
        glo = jnp.asarray([-f.half_size[0], -f.half_size[1], f.roll_range[0]], p.grip.dtype)
        ghi = jnp.asarray([f.half_size[0], f.half_size[1], f.roll_range[1]], p.grip.dtype)
        cols.append(jnp.clip(p.grip[:, i], glo[None], ghi[None]))
    return dataclasses.replace(
        p, placement=jnp.clip(p.placement, lo[None], hi[None]), grip=jnp.stack(cols, 1)
    )


def refine_environment(
    scene: EnvironmentScene,
    candidates: Candidates,
    operation=None,
    *,
    model: str = "hybrid",
    cone: str = "exact",
    steps: int = 50,
    learning_rate: float = 0.005,
    temperature: float = 0.01,
    ik_tol: float = 1e-5,
    progress: bool = True,
    options=None,
) -> RefineResult:
    r"""Gradient ascent of a soft minimum of the margins over the forces,
    ``F = -T log sum_f exp(-margin_f / T)`` (:func:`jaxstab.environment_margin`), over the
    object's placement on its support (``x``, ``y``, ``yaw``; the placement stays on its
    support, against its fixture, by construction, and within the placement's ranges) and the
    grips on their faces, with Adam (``learning_rate`` in m and rad). Each candidate keeps its
    best accepted iterate (IK within ``ik_tol``, joints within limits); the exact margins of
    the results are then screened (contacts recomputed from the geometry) and where one is
    below the input's, the input is kept: ``result.margin >= result.initial_margin``.

    Candidates whose contact layouts differ are refined group by group.
    """
    t_start = time.perf_counter()
    if operation is None:
        operation = scene.default_operation()
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps: expected an integer >= 0, got {steps!r}")
    if not temperature > 0:
        raise ValueError(f"temperature: expected a value > 0, got {temperature!r}")
    kw = dict(model=model, cone=cone, options=options, progress=False)
    first = screen_environment(scene, candidates, operation, **kw)
    t_init = time.perf_counter() - t_start
    run = _Run(scene, operation, model, cone, options, steps, learning_rate, float(temperature),
               ik_tol, progress, np.full((steps + 1, candidates.n), np.nan))  # fmt: skip
    objective = np.full(candidates.n, np.nan)
    fields: dict[str, list[Any]] = {
        k: [None] * candidates.n for k in ("q", "grip_pos", "grip_rot", "obj_pos", "obj_rot")
    }
    for idx in _layout_groups(scene, candidates):
        objective[idx], best_info = _refine_group(run, candidates[idx], idx)
        for j, c in enumerate(idx):
            for k in fields:
                v = best_info[k]
                fields[k][c] = tuple(x[j] for x in v) if k == "q" else v[j]
    refined = _stacked(fields, scene.k, jnp.result_type(candidates.grip_pos))
    t1 = time.perf_counter()
    final = screen_environment(scene, refined, operation, **kw)
    better = final.margin > first.margin
    keep = functools.partial(where_rows, better, xp=jnp)
    out = Candidates(
        q=tuple(keep(a, b) for a, b in zip(refined.q, candidates.q)),
        grip_pos=keep(refined.grip_pos, candidates.grip_pos),
        grip_rot=keep(refined.grip_rot, candidates.grip_rot),
        obj_pos=keep(refined.obj_pos, candidates.obj_pos),
        obj_rot=keep(refined.obj_rot, candidates.obj_rot),
    )
    t_end = time.perf_counter()
    seconds = (t_init, t1 - t_start - t_init, t_end - t1)
    return refine_result(
        out, better, final.margin, first.margin, run.history, objective,
        np.full(candidates.n, steps), seconds, t_start,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class _Run:
    """What every group of a refinement runs with: :func:`refine_environment`'s arguments
    and the ``history (steps + 1, n)`` of ``F`` it fills in."""

    scene: EnvironmentScene
    operation: Any
    model: str
    cone: str
    options: Any
    steps: int
    learning_rate: float
    temperature: float
    ik_tol: float
    progress: bool
    history: np.ndarray


def _refine_group(run: _Run, sub: Candidates, idx):
    """Adam on the candidates ``sub`` (rows ``idx`` of the refinement, one contact layout):
    ``run.steps`` steps, the history of ``F``, each candidate's best accepted iterate.
    Returns ``(best F (len(idx),), -inf where none was accepted; the best iterates' info)``."""
    p = EnvironmentParams.from_candidates(run.scene, sub)
    opt = optax.adam(run.learning_rate)
    with jax.numpy_dtype_promotion("standard"):
        state = opt.init((p.placement, p.grip))
    best: Any = None
    best_info: Any = None
    for step in range(run.steps + 1):
        (_, (soft, info)), g = _step(
            run.scene, run.model, run.cone, run.options, run.temperature, p, run.operation
        )
        soft = np.asarray(soft)
        ok = np.asarray(info["within_limits"]) & (np.asarray(info["ik_error"]) < run.ik_tol)
        val = np.where(ok, soft, -np.inf)
        run.history[step, idx] = soft
        if best is None:
            best, best_info = val, jax.tree_util.tree_map(np.asarray, info)
        else:
            take = val > best
            best = np.where(take, val, best)
            best_info = improve(best_info, info, take)
        if step == run.steps:
            break
        with jax.numpy_dtype_promotion("standard"):  # optax's step count is an int
            upd, state = opt.update((g.placement, g.grip), state)
            pl, gr = optax.apply_updates((p.placement, p.grip), upd)
        p = _clip(run.scene, dataclasses.replace(p, placement=pl, grip=gr, q=info["q"]))
        if run.progress and step % 10 == 0:
            print(
                f"refine ({run.model}): step {step}/{run.steps}, median F {np.median(soft):+.4f}",
                file=sys.stderr,
                flush=True,
            )
    return best, best_info


def _stacked(fields: dict, k: int, dt) -> Candidates:
    """The :class:`~jaxstab.Candidates` of the per-candidate rows ``fields`` (``q``: a tuple per
    candidate of its ``k`` arms' joints), as arrays of ``dt``."""
    n = len(fields["q"])
    stacked = {f: jnp.asarray(np.stack(fields[f]), dt) for f in fields if f != "q"}
    return Candidates(
        q=tuple(jnp.asarray(np.stack([fields["q"][c][i] for c in range(n)]), dt) for i in range(k)),
        grip_pos=stacked["grip_pos"],
        grip_rot=stacked["grip_rot"],
        obj_pos=stacked["obj_pos"],
        obj_rot=stacked["obj_rot"],
    )


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _step(scene, model, cone, options, temperature, params, operation):
    """The objective ``-sum F``, ``(F, info)`` and its gradient (one compiled program per
    scene, model, cone, options, temperature and layout)."""

    def objective_of(pp):
        _, per, info = environment_margin(
            scene, pp, operation, model=model, cone=cone, options=options
        )
        soft = -temperature * jax.nn.logsumexp(-per / temperature, axis=-1)
        return -jnp.sum(soft), (soft, info)

    return jax.value_and_grad(objective_of, has_aux=True)(params)


def _layout_groups(scene: EnvironmentScene, candidates: Candidates) -> list:
    """Index arrays of the candidates sharing a contact layout."""
    from jaxstab.problems.environment_batch import layout_of

    pos, rot = np.asarray(candidates.obj_pos), np.asarray(candidates.obj_rot)
    keys: dict = {}
    for j in range(candidates.n):
        keys.setdefault(layout_of(scene.environment, pos[j : j + 1], rot[j : j + 1]), []).append(j)
    return [np.asarray(v) for v in keys.values()]
