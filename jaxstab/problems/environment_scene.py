"""Scenes with an environment: :class:`EnvironmentScene`, its candidates (object placements plus
grips) and the problems of its three models (:mod:`jaxstab.problems.environment_models`)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.kinematics.ik import solve_ik
from jaxstab.problems.environment import TOUCH_TOL, Environment, pad_points
from jaxstab.problems.environment_batch import (
    penetration_depths,
    placed_contacts,
    placements_ok,
)
from jaxstab.problems.environment_models import MODELS, contacts_problem, hybrid_problem
from jaxstab.problems.grasp import GraspProblem
from jaxstab.problems.operations import check_operation
from jaxstab.problems.sampling import COLLISIONS, with_collisions
from jaxstab.problems.scene import Scene
from jaxstab.problems.scene_tree import scene_flatten, scene_unflatten
from jaxstab.problems.scene_parts import Candidates, check_finite_rows
from jaxstab.values import fingerprint, to_device


class EnvironmentScene(Scene):
    """A :class:`~jaxstab.Scene` whose object rests on supports and bears on fixtures.

    Takes the :class:`~jaxstab.Scene` arguments plus ``environment``. The object's pose of
    ``obj`` is only a nominal one: every candidate carries its own placement
    (``Candidates.obj_pos``, ``obj_rot``), drawn by :meth:`sample_candidates` within the
    environment's :class:`~jaxstab.Placement`, and the object's faces, centre of mass,
    reference point and the operation stay in the object frame.

    Args:
      environment: the :class:`~jaxstab.Environment`.

    Raises:
      ValueError: naming the argument (as :class:`~jaxstab.Scene`), or a bad environment.
    """

    environment: Environment

    def __init__(self, arms, obj, grips, arm_faces, *, environment: Environment, **kwargs):
        if not isinstance(environment, Environment):
            raise ValueError(
                f"environment: expected an Environment, got {type(environment).__name__}"
            )
        super().__init__(arms, obj, grips, arm_faces, **kwargs)
        object.__setattr__(self, "environment", environment)
        object.__setattr__(self, "_digest", fingerprint(self._digest, environment))

    def __reduce__(self):
        state = dict(self.__dict__, ik_options=dict(self.ik_options))
        state.pop("_structure", None)  # (made again on first use)
        return _env_scene_from_state, (state,)

    def _content_digest(self) -> bytes:
        return fingerprint(super()._content_digest(), self.environment)

    def __repr__(self) -> str:
        env = self.environment
        return (
            f"EnvironmentScene(k={self.k}, supports={[s.name for s in env.supports]}, "
            f"fixtures={[f.name for f in env.fixtures]}, digest={self._digest.hex()[:12]})"
        )

    def replace(self, **changes) -> "EnvironmentScene":
        """:meth:`Scene.replace`, ``environment=`` included."""
        env = changes.pop("environment", self.environment)
        plain = Scene.replace(self, **changes)
        return EnvironmentScene(
            plain.arms,
            plain.obj,
            plain.grips,
            plain.arm_faces,
            environment=env,
            gravity=plain.gravity,
            gravity_vector=plain.gravity_vector,
            ik_options=dict(plain.ik_options),
            operation=plain._operation,
        )

    # ------------------------------------------------------------------ candidates

    def check_candidates(self, candidates: Candidates) -> int:
        """:meth:`Scene.check_candidates`, and the placements: ``obj_pos (n, 3)``,
        ``obj_rot (n, 3, 3)``, finite."""
        n = super().check_candidates(candidates)
        if candidates.obj_pos is None or candidates.obj_rot is None:
            raise ValueError(
                "candidates.obj_pos: expected object placements (a scene with an environment; "
                "draw candidates with scene.sample_candidates), got None"
            )
        for name, want in (("obj_pos", (n, 3)), ("obj_rot", (n, 3, 3))):
            x = getattr(candidates, name)
            if tuple(jnp.shape(x)) != want:
                raise ValueError(f"candidates.{name}: expected shape {want}, got {jnp.shape(x)}")
            check_finite_rows(f"candidates.{name}", x)
        return n

    def sample_candidates(
        self,
        n: int,
        key,
        *,
        fill: bool = False,
        max_rounds: int = 20,
        ik_tol: Optional[float] = None,
        collisions: str = "flag",
        block: Optional[int] = None,
    ) -> Candidates:
        """Random placements (:class:`~jaxstab.Placement`) and grips on the placed object's
        faces, with joint angles from batched DLS IK; arguments as
        :meth:`Scene.sample_candidates`. Candidates whose IK missed or whose joints leave
        their limits are dropped (counted as there), and so are those whose placement
        intersects a support or fixture or touches none (``n_dropped_placement``).
        ``collisions`` as there: the check (:func:`jaxstab.check_collisions`) places the
        object per candidate and takes the supports and fixtures as obstacles
        (:mod:`jaxstab.problems.environment_collision`). The draws are made at once
        (``block`` takes ``None`` only)."""
        if block is not None:
            raise ValueError(f"block: a scene with an environment draws at once, got {block!r}")
        if collisions not in COLLISIONS:
            raise ValueError(f"collisions: expected one of {COLLISIONS}, got {collisions!r}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n: expected an integer >= 1, got {n!r}")
        opts = dict(self.ik_options)
        tol = float(ik_tol if ik_tol is not None else opts.pop("tol", 1e-5))
        opts.pop("tol", None)
        opts.pop("seed_table", None)  # (the object moves: no table of fixed grip poses)
        parts, kept = [], 0
        for _ in range(max_rounds if fill else 1):
            key, sub = jax.random.split(key)
            part = self._sample_placed(int(n) - kept if kept else int(n), sub, tol, opts)
            if collisions != "off":
                part = with_collisions(self, part, drop=collisions == "drop")
            parts.append(part)
            kept += part.n
            if kept >= n:
                break
        out = Candidates.concatenate(parts) if len(parts) > 1 else parts[0]
        if fill and out.n > n:
            out = dataclasses.replace(
                out[:n],
                n_requested=out.n_requested,
                n_dropped_ik=out.n_dropped_ik,
                n_dropped_limits=out.n_dropped_limits,
                n_dropped_placement=out.n_dropped_placement,
                n_dropped_collision=out.n_dropped_collision,
            )
        return out

    def _sample_once(self, n, k_params, k_ik, tol, opts, detail: bool = False):
        """One round of :meth:`sample_candidates` (as :meth:`Scene._sample_once`, placements
        drawn too; ``k_params`` draws the placements and grips)."""
        k_place, k_grip = jax.random.split(k_params)
        return self._sample_placed(n, None, tol, opts, detail, keys=(k_place, k_grip, k_ik))

    def _sample_placed(self, n, key, tol, opts, detail=False, keys=None):
        k_place, k_grip, k_ik = jax.random.split(key, 3) if keys is None else keys
        opts = {k: v for k, v in opts.items() if k != "seed_table"}
        seed = int(np.asarray(jax.random.randint(k_place, (), 0, 2**31 - 1)))
        env = self.environment
        pos, rot = env.placement_poses(env.sample_placement_params(n, np.random.default_rng(seed)))
        params = self.sample_grip_params(n, k_grip)
        gp, gr = (np.asarray(a) for a in self.grip_poses(params, pose=(pos, rot)))
        qs, ok_ik, ok_lim, per_arm = [], np.ones(n, bool), np.ones(n, bool), []
        for i, (arm, ki) in enumerate(zip(self.arms, jax.random.split(k_ik, self.k))):
            q, pe, re, conv = solve_ik(arm, gp[:, i], gr[:, i], ki, tol=tol, **opts)
            lo, hi = arm.joint_limits
            lim = np.all((q >= lo - 1e-6) & (q <= hi + 1e-6), axis=-1)
            ok_lim &= lim
            ok_ik &= np.asarray(conv)
            qs.append(np.asarray(q))
            per_arm.append(dict(q=q, pos_err=pe, rot_err=re, converged=conv, within_limits=lim))
        ok_place = placements_ok(env, pos, rot)
        idx = np.flatnonzero(ok_ik & ok_lim & ok_place)
        dt = self._dtype()
        cands = Candidates(
            q=tuple(to_device(q[idx], dt) for q in qs),
            grip_pos=to_device(gp[idx], dt),
            grip_rot=to_device(gr[idx], dt),
            n_requested=n,
            n_dropped_ik=int(np.sum(~ok_ik)),
            n_dropped_limits=int(np.sum(ok_ik & ~ok_lim)),
            n_dropped_placement=int(np.sum(ok_ik & ok_lim & ~ok_place)),
            obj_pos=to_device(pos[idx], dt),
            obj_rot=to_device(rot[idx], dt),
        )
        return (cands, per_arm, (gp, gr)) if detail else cands

    # ------------------------------------------------------------------ problems

    def reference_points(self, candidates: Candidates) -> np.ndarray:
        """``(n, 3)``: the reference point of every placed object (world)."""
        pos, rot = np.asarray(candidates.obj_pos), np.asarray(candidates.obj_rot)
        return pos + rot @ self.obj.ref_point

    def placed_arrays(self, candidates: Candidates):
        """``(G (n, 6, 6k), J^T (n, N, 6k), tau_offset (n, N))`` about each candidate's
        reference point."""
        self.check_candidates(candidates)
        dt = self._dtype()
        kin = self.kinematics(candidates)
        return _assemble_placed(
            self,
            kin,
            jnp.asarray(candidates.grip_pos, dt),
            jnp.asarray(candidates.grip_rot, dt),
            jnp.asarray(self.reference_points(candidates), dt),
        )

    def placed_wrenches(self, candidates: Candidates, operation, apex: bool) -> np.ndarray:
        """``(n, Q, 6)`` external wrenches (the operation's forces, then with ``apex`` the
        weight alone) about each candidate's reference point (numpy float64)."""
        check_operation(operation)
        pose = (np.asarray(candidates.obj_pos), np.asarray(candidates.obj_rot))
        w = np.asarray(self.external_wrenches(operation, pose=pose), np.float64)
        if apex:
            w = np.concatenate([w, np.asarray(self.weight_wrench(pose), np.float64)[:, None]], 1)
        return w

    def contact_groups(self, candidates: Candidates, pads: bool):
        """The candidates' contacts from geometry, grouped by their layout.

        Returns:
          A list of ``(idx, points (m, c, 3), normals (m, c, 3), friction (m, c),
          max_normal_force (m, c))`` (numpy; ``inf`` where unbounded), one per distinct set
          of contact regions; ``idx`` the candidates' indices. With ``pads`` the grips' pad
          points follow the environment's.

        Raises:
          ValueError: a placement that intersects a support or fixture, or touches none
            (naming the candidate).
        """
        pos, rot = np.asarray(candidates.obj_pos), np.asarray(candidates.obj_rot)
        env = self.environment
        n = pos.shape[0]
        depth = penetration_depths(env, pos, rot)
        if np.any(depth > TOUCH_TOL):
            j, b = np.argwhere(depth > TOUCH_TOL)[0]
            raise ValueError(
                f"candidates: candidate {j} (obj_pos {np.round(pos[j], 6).tolist()}) intersects "
                f"{env.bodies[b].name!r} by {depth[j, b]:.3g} m"
            )
        pieces = placed_contacts(env, pos, rot)
        M = np.stack([p[0] for p in pieces], 1) if pieces else np.zeros((n, 0), bool)
        if n and not M.any(1).all():
            j = int(np.flatnonzero(~M.any(1))[0])
            raise ValueError(
                f"candidates: candidate {j} (obj_pos {np.round(pos[j], 6).tolist()}) floats: "
                f"touches no support or fixture"
            )
        if pads:
            pp, pn = pad_points(env.pads, candidates.grip_pos, candidates.grip_rot)  # (n, k, 4, 3)
        out = []
        rows, inv = np.unique(M, axis=0, return_inverse=True)
        for r, row in enumerate(rows):
            idx = np.flatnonzero(inv.reshape(-1) == r)
            sel = [pieces[i] for i in np.flatnonzero(row)]
            P = [p[1][idx] for p in sel]
            N = [np.broadcast_to(p[2], x.shape) for p, x in zip(sel, P)]
            mu = [np.full(x.shape[:2], p[3]) for p, x in zip(sel, P)]
            fm = [np.full(x.shape[:2], np.inf if p[4] is None else p[4]) for p, x in zip(sel, P)]
            if pads:
                m = len(idx)
                P.append(pp[idx].reshape(m, -1, 3))
                N.append(pn[idx].reshape(m, -1, 3))
                mu.append(np.full((m, 4 * self.k), env.pads.friction))
                fm.append(np.full((m, 4 * self.k), env.pads.max_normal_force / 4))
            out.append((idx,) + tuple(np.concatenate(x, 1) for x in (P, N, mu, fm)))
        return out

    def model_problems(self, candidates: Candidates, operation, model: str, apex: bool):
        """The problems of ``model`` for every candidate and force.

        Returns:
          A list of ``(idx, problem)``: ``problem`` a :class:`~jaxstab.GraspProblem`
          (``"grasp"``) or :class:`~jaxstab.ContactProblem` with batch ``(m, Q)`` for the
          candidates ``idx`` (``Q`` the operation's forces, plus the apex with ``apex``).
        """
        if model not in MODELS:
            raise ValueError(f"model: expected one of {MODELS}, got {model!r}")
        wext = self.placed_wrenches(candidates, operation, apex)  # (n, Q, 6)
        ref = self.reference_points(candidates)
        if model == "contacts":
            out = []
            for idx, P, N, mu, fm in self.contact_groups(candidates, pads=True):
                b = (len(idx), wext.shape[1])
                out.append(
                    (
                        idx,
                        contacts_problem(  # type: ignore[call-arg]
                            *(np.broadcast_to(x[:, None], b + x.shape[1:]) for x in (P, N, mu, fm)),
                            wext[idx],
                            np.broadcast_to(ref[idx][:, None], b + (3,)),
                        ),
                    )
                )
            return out
        arrays = tuple(np.asarray(a, np.float64) for a in self.placed_arrays(candidates))
        if model == "grasp":
            n = wext.shape[0]
            return [(np.arange(n), self.placed_grasp_problem(arrays, wext))]
        out = []
        for idx, P, N, mu, fm in self.contact_groups(candidates, pads=False):
            b = (len(idx), wext.shape[1])
            G, JT, off = (np.broadcast_to(a[idx][:, None], b + a.shape[1:]) for a in arrays)
            out.append(
                (
                    idx,
                    hybrid_problem(  # type: ignore[call-arg]
                        *(np.broadcast_to(x[:, None], b + x.shape[1:]) for x in (P, N, mu)),  # type: ignore[arg-type]
                        np.broadcast_to(fm[:, None], b + fm.shape[1:]),
                        wext[idx],
                        np.broadcast_to(ref[idx][:, None], b + (3,)),
                        G,
                        JT,
                        off,
                        self.limits(),
                    ),
                )
            )
        return out

    def placed_grasp_problem(self, arrays, wext) -> GraspProblem:
        """The grasp model's :class:`~jaxstab.GraspProblem`, batch ``(n, Q)``, from
        :meth:`placed_arrays` and per-candidate wrenches ``(n, Q, 6)``."""
        G, JT, off = (np.asarray(a) for a in arrays)
        b = tuple(np.shape(wext)[:2])
        bc = lambda a: np.broadcast_to(a[:, None], b + a.shape[1:])
        tlo, thi, wlo, whi = self.limits()
        return GraspProblem(
            grasp_matrix=jnp.asarray(bc(G)),
            jacobian_t=jnp.asarray(bc(JT)),
            torque_lo=jnp.asarray(tlo),
            torque_hi=jnp.asarray(thi),
            wrench_lo=jnp.asarray(wlo),
            wrench_hi=jnp.asarray(whi),
            external_wrench=jnp.asarray(np.asarray(wext, G.dtype)),
            torque_offset=jnp.asarray(bc(off)),
        )


def _env_scene_from_state(state: dict):
    import types

    scene = object.__new__(EnvironmentScene)
    for name, value in state.items():
        if name == "_structure":
            continue
        if name == "ik_options":
            value = types.MappingProxyType(dict(value))
        object.__setattr__(scene, name, value)
    return scene


# A pytree as a Scene is (the environment is part of its structure).
jax.tree_util.register_pytree_node(EnvironmentScene, scene_flatten, scene_unflatten)


@functools.partial(jax.jit, static_argnums=0)
def _assemble_placed(scene, kin, grip_pos, grip_rot, ref):
    return scene._assemble_impl(kin, grip_pos, grip_rot, ref)
