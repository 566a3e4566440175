"""Sampling candidate grasps of a scene: grip parameters on the faces, joint angles from batched IK
(:meth:`Scene.sample_candidates <jaxstab.Scene.sample_candidates>`)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.kinematics.ik import solve_ik
from jaxstab.problems.scene_parts import Candidates


def sample_candidates(scene, n, key, fill, max_rounds, ik_tol) -> Candidates:
    """:meth:`Scene.sample_candidates` (its docstring says what this does)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    n = int(n)
    opts = dict(scene.ik_options)
    tol = float(ik_tol if ik_tol is not None else opts.pop("tol", 1e-5))
    opts.pop("tol", None)
    parts: list[Candidates] = []
    kept = 0
    for rnd in range(max_rounds if fill else 1):
        key, k_params, k_ik = jax.random.split(key, 3)
        want = n - kept
        draw = (
            want
            if not fill or rnd == 0
            else int(
                min(4 * want, max(want * parts[0].n_requested / max(parts[0].n, 1) * 1.2 + 8, want))
            )
        )
        part = sample_once(scene, draw, k_params, k_ik, tol, opts)
        if fill and part.n > want:
            part = dataclasses.replace(
                part[:want],
                n_requested=part.n_requested,
                n_dropped_ik=part.n_dropped_ik,
                n_dropped_limits=part.n_dropped_limits,
            )
        parts.append(part)
        kept += part.n
        if kept >= n:
            break
    return Candidates.concatenate(parts) if len(parts) > 1 else parts[0]


def sample_once(scene, n, k_params, k_ik, tol, opts, detail: bool = False):
    """One round of :func:`sample_candidates`; with ``detail`` also each arm's IK answers
    for every drawn grip (``q``, ``pos_err``, ``rot_err``, ``converged``,
    ``within_limits``, numpy) and the grip poses ``(gp, gr)``."""
    params = scene.sample_grip_params(n, k_params)
    gp, gr = scene.grip_poses(params)
    qs, ok_ik, ok_lim = [], np.ones(n, bool), np.ones(n, bool)
    per_arm = []
    keys = jax.random.split(k_ik, scene.k)
    for i, arm in enumerate(scene.arms):
        q, pe, re, conv = solve_ik(arm, gp[:, i], gr[:, i], keys[i], tol=tol, **opts)
        lo, hi = arm.joint_limits
        lim = np.all((q >= lo - 1e-6) & (q <= hi + 1e-6), axis=-1)
        ok_lim &= lim
        ok_ik &= conv
        qs.append(q)
        per_arm.append(dict(q=q, pos_err=pe, rot_err=re, converged=conv, within_limits=lim))
    keep = ok_ik & ok_lim
    dt = scene._dtype()
    idx = np.flatnonzero(keep)
    cands = Candidates(
        q=tuple(jnp.asarray(q[idx], dt) for q in qs),
        grip_pos=jnp.asarray(np.asarray(gp)[idx], dt),
        grip_rot=jnp.asarray(np.asarray(gr)[idx], dt),
        n_requested=n,
        n_dropped_ik=int(np.sum(~ok_ik)),
        n_dropped_limits=int(np.sum(ok_ik & ~ok_lim)),
    )
    if detail:
        return cands, per_arm, (np.asarray(gp), np.asarray(gr))
    return cands
