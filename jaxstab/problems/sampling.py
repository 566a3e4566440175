"""Sampling candidate grasps of a scene: grip parameters on the faces, joint angles from batched IK
(:meth:`Scene.sample_candidates <jaxstab.Scene.sample_candidates>`)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from jaxstab.defaults import SAMPLE_BLOCK
from jaxstab.kinematics.ik import solve_ik
from jaxstab.problems.collision import check_collisions
from jaxstab.problems.ik_seeds import seeded_ik
from jaxstab.problems.scene_parts import Candidates
from jaxstab.values import host_array, to_device


COLLISIONS = ("off", "flag", "drop")


def _check_args(n, collisions, block):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    if collisions not in COLLISIONS:
        raise ValueError(f"collisions: expected one of {COLLISIONS}, got {collisions!r}")
    if block is not None and (
        isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1
    ):
        raise ValueError(f"block: expected None or an integer >= 1, got {block!r}")
    return int(n), int(SAMPLE_BLOCK if block is None else block)


def _ik_settings(scene, ik_tol):
    """``(tol, opts)``: the IK tolerance and the remaining IK options of the scene (the
    ``seed_table`` switch among them, checked)."""
    opts = dict(scene.ik_options)
    tol = float(ik_tol if ik_tol is not None else opts.pop("tol", 1e-5))
    opts.pop("tol", None)
    if opts.get("seed_table", True) not in (True, False):
        raise ValueError(
            f"ik_options['seed_table']: expected True or False, got {opts['seed_table']!r}"
        )
    return tol, opts


def sample_blocks(scene, n, key, ik_tol=None, collisions="flag", block=None):
    """The candidates of ``sample_candidates(n, key)`` (one round, ``fill=False``) block by
    block: a generator of :class:`~jaxstab.Candidates`, one per block of ``block`` draws (default
    :data:`jaxstab.defaults.SAMPLE_BLOCK`; the last block holds the rest), each with its own
    counts. Their concatenation is ``sample_candidates``' answer, bit for bit: block ``b``
    draws with the round's keys folded with ``b`` (block 0 with the round's keys themselves),
    so a block's draws do not depend on how many blocks follow, and memory stays bounded by a
    block whatever ``n``."""
    n, block = _check_args(n, collisions, block)
    tol, opts = _ik_settings(scene, ik_tol)
    _, k_params, k_ik = jax.random.split(key, 3)
    for b, start in enumerate(range(0, n, block)):
        kp = k_params if b == 0 else jax.random.fold_in(k_params, b)
        ki = k_ik if b == 0 else jax.random.fold_in(k_ik, b)
        # (a last, partial block takes the first draws of a whole one: one compiled draw)
        m = min(block, n - start)
        part = sample_once(scene, m, kp, ki, tol, opts, draw=block if b else m)
        if collisions != "off":
            part = with_collisions(scene, part, drop=collisions == "drop")
        yield part


def join_blocks(parts, device: bool = True) -> Candidates:
    """Blocks of :func:`sample_blocks` (no object poses) as one :class:`~jaxstab.Candidates`, joined in
    numpy where they live on the host (an eager ``jnp.concatenate`` compiles a program for
    every combination of sizes), moved to the device (``device``) or left in numpy."""
    hosted = [[host_array(x) for x in (*p.q, p.grip_pos, p.grip_rot)] for p in parts]
    if any(h is None for row in hosted for h in row) or any(p.obj_pos is not None for p in parts):
        return Candidates.concatenate(parts) if len(parts) > 1 else parts[0]
    k = len(parts[0].q)
    put = to_device if device else (lambda a: a)
    cat = lambda j: put(np.concatenate([row[j] for row in hosted]))  # noqa: E731
    coll = [p.collision for p in parts]
    return Candidates(
        q=tuple(cat(i) for i in range(k)),
        grip_pos=cat(k),
        grip_rot=cat(k + 1),
        n_requested=sum(p.n_requested for p in parts)
        if all(p.n_requested >= 0 for p in parts)
        else -1,
        n_dropped_ik=sum(p.n_dropped_ik for p in parts),
        n_dropped_limits=sum(p.n_dropped_limits for p in parts),
        n_dropped_collision=sum(p.n_dropped_collision for p in parts),
        collision=None
        if any(c is None for c in coll)
        else np.concatenate([np.asarray(c) for c in coll]),
    )


def _round(scene, n, key, tol, collisions, block):
    """One round of :func:`sample_candidates`: the blocks of :func:`sample_blocks`, joined."""
    parts = list(sample_blocks(scene, n, key, tol, collisions, block))
    return join_blocks(parts) if len(parts) > 1 else parts[0]


def sample_candidates(
    scene, n, key, fill, max_rounds, ik_tol, collisions="flag", block=None
) -> Candidates:
    """:meth:`~jaxstab.Scene.sample_candidates` (its docstring says what this does)."""
    n, block = _check_args(n, collisions, block)
    _ik_settings(scene, ik_tol)  # (checked before any work)
    parts: list[Candidates] = []
    kept = 0
    for rnd in range(max_rounds if fill else 1):
        round_key = key
        key, _, _ = jax.random.split(key, 3)  # (the next round's; the same split as the round's)
        want = n - kept
        draw = (
            want
            if not fill or rnd == 0
            else int(
                min(4 * want, max(want * parts[0].n_requested / max(parts[0].n, 1) * 1.2 + 8, want))
            )
        )
        part = _round(scene, draw, round_key, ik_tol, collisions, block)
        if fill and part.n > want:
            part = dataclasses.replace(
                part[:want],
                n_requested=part.n_requested,
                n_dropped_ik=part.n_dropped_ik,
                n_dropped_limits=part.n_dropped_limits,
                n_dropped_collision=part.n_dropped_collision,
            )
        parts.append(part)
        kept += part.n
        if kept >= n:
            break
    return Candidates.concatenate(parts) if len(parts) > 1 else parts[0]


def with_collisions(scene, part: Candidates, drop: bool) -> Candidates:
    """``part`` with its ``collision`` flags (:func:`~jaxstab.check_collisions`), or without the
    candidates that collide (counted in ``n_dropped_collision``)."""
    flags = check_collisions(scene, part).collides
    if not drop:
        return dataclasses.replace(part, collision=flags)
    keep = np.flatnonzero(~flags)
    return dataclasses.replace(
        part[keep],
        n_requested=part.n_requested,
        n_dropped_ik=part.n_dropped_ik,
        n_dropped_limits=part.n_dropped_limits,
        n_dropped_placement=part.n_dropped_placement,
        n_dropped_collision=int(np.sum(flags)),
        collision=np.zeros(keep.size, bool),
    )


@functools.partial(jax.jit, static_argnums=(0, 1))
def _draw_grips(scene, n, key):
    """``(params, grip_pos, grip_rot)`` of ``n`` uniform draws of the scene's grip parameters
    (world poses): one compiled program (the eager operations would compile one small program
    each)."""
    params = scene.sample_grip_params(n, key)
    return (params,) + tuple(scene.grip_poses(params))


def sample_once(scene, n, k_params, k_ik, tol, opts, detail: bool = False, draw=None):
    """One round of :func:`sample_candidates`; with ``detail`` also each arm's IK answers
    for every drawn grip (``q``, ``pos_err``, ``rot_err``, ``converged``,
    ``within_limits``, numpy) and the grip poses ``(gp, gr)``. ``draw >= n``: the grips are
    the first ``n`` of ``draw`` draws."""
    params, gp, gr = _draw_grips(scene, n if draw is None else draw, k_params)
    if draw is not None and draw != n:
        params, gp, gr = (np.asarray(a)[:n] for a in (params, gp, gr))
    # per-arm slices on the host where the draws live there (no compiled slice per arm)
    gp_h, gr_h = host_array(gp), host_array(gr)
    if gp_h is not None and gr_h is not None:
        gp, gr = gp_h, gr_h
    opts = dict(opts)
    use_table = opts.pop("seed_table", True)
    params = np.asarray(params, np.float64)
    qs, ok_ik, ok_lim = [], np.ones(n, bool), np.ones(n, bool)
    per_arm = []
    keys = jax.random.split(k_ik, scene.k)
    if not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):  # raw uint32 keys
        keys_h = host_array(keys)
        keys = keys if keys_h is None else keys_h
    for i, arm in enumerate(scene.arms):
        if use_table:
            q, pe, re, conv = seeded_ik(
                scene, i, params[:, i], gp[:, i], gr[:, i], keys[i], tol, opts
            )
        else:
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
        q=tuple(to_device(q[idx], dt) for q in qs),
        grip_pos=to_device(np.asarray(gp)[idx], dt),
        grip_rot=to_device(np.asarray(gr)[idx], dt),
        n_requested=n,
        n_dropped_ik=int(np.sum(~ok_ik)),
        n_dropped_limits=int(np.sum(ok_ik & ~ok_lim)),
    )
    if detail:
        return cands, per_arm, (np.asarray(gp), np.asarray(gr))
    return cands
