"""Refining grasps in PyTorch: torch.optim.Adam on the grips, jaxstab's margin through the bridge.

A PyTorch pipeline (a grasp synthesizer, a cuRobo-style planner) keeps its robots as
pytorch-kinematics chains and its variables as tensors. This example is such a loop, written
entirely in torch except for the margin itself:

* the two Pandas of the shipped scene (:func:`jaxstab.scenes.dual_arm_board`) as
  pytorch-kinematics chains read from the shipped MJCF (``left_tool`` and ``right_tool``);
* the grips' parameters ``(a, b, roll)`` on the board's end faces as a torch parameter (kept
  on the faces' rectangles and roll ranges after every step), the grip frames computed from
  them in torch;
* the arms put on their grips by damped least squares in torch with the chains' Jacobians
  (from the previous step's joints), then one differentiable Gauss-Newton step
  ``q = q* + J^+ e(grip)``: its value is the converged ``q*``, and its derivative the
  implicit function's, ``dq = J^+ d(grip pose)``;
* the grasp matrix and ``J^T R`` blocks of every candidate, from the chains' Jacobians
  (``chain.jacobian``), in torch, under every force that jaxstab's screen checks (the conic
  drilling operation's primitives and its apex, the weight alone);
* the objective: jaxstab's smooth margin (``jaxstab.torch.smooth_margin``) of every LP, a
  soft minimum over the forces, raised by ``torch.optim.Adam``.

The arms' gravity torques come from jaxstab's own robots (a pytorch-kinematics chain has no
masses) at each step's joints and are held fixed within the step. At the end the torch
pipeline's exact margins are checked against :func:`jaxstab.grasp_margin`, which builds the
same LPs in JAX from the grips alone (its own IK, kinematics and grasp matrix).

Usage::

    python examples/torch_refinement.py [--n 16] [--steps 30] [--lr 0.01]
"""

from __future__ import annotations

import argparse
import importlib.resources
import time

import jax
import numpy as np
import pytorch_kinematics as pk
import torch

import jaxstab
import jaxstab.torch as jt

# pytorch-kinematics 0.10 looks MuJoCo's joint types up by enum member, and recent mujoco
# releases give plain integers: its MJCF reader needs the integer codes too.
pk.mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in pk.mjcf.JOINT_TYPE_MAP.items()}

DT = torch.float64


def skew(v):
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)],
        -2,
    )


def grip_frames(scene, grip):
    """World grip frames ``(pos (n, k, 3), rot (n, k, 3, 3))`` from ``grip (n, k, 3)``, as
    :meth:`jaxstab.Face.grip_frames` and :meth:`jaxstab.Scene.grip_poses` define them."""
    po = torch.tensor(scene.obj.pos, dtype=DT)
    Ro = torch.tensor(scene.obj.rot, dtype=DT)
    ps, rs = [], []
    for i, fi in enumerate(scene.arm_faces):
        f = scene.obj.faces[fi]
        c, n, u = (torch.tensor(x, dtype=DT) for x in (f.centre, f.normal, f.u))
        v = torch.linalg.cross(n, u)
        a, b, roll = grip[:, i, 0:1], grip[:, i, 1:2], grip[:, i, 2:3]
        p = c + a * u + b * v
        x = torch.cos(roll) * u - torch.sin(roll) * v
        z = (-n).expand_as(x)
        y = torch.linalg.cross(z, x)
        ps.append(po + p @ Ro.T)
        rs.append(Ro @ torch.stack([x, y, z], dim=-1))
    return torch.stack(ps, 1), torch.stack(rs, 1)


def pose_error(p_t, R_t, p, R):
    """``[p_t - p; w]`` with ``w`` the rotation vector of ``R_t R^T`` to first order."""
    M = R_t @ R.transpose(-1, -2)
    w = 0.5 * torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                           M[..., 1, 0] - M[..., 0, 1]], -1)  # fmt: skip
    return torch.cat([p_t - p, w], -1)


def fk(chain, q):
    m = chain.forward_kinematics(q).get_matrix()
    return m[:, :3, 3], m[:, :3, :3]


def solve_ik(chain, q, p_t, R_t, lo, hi, iterations=20, damping=1e-3):
    """Damped least squares from ``q`` (no gradient)."""
    with torch.no_grad():
        for _ in range(iterations):
            p, R = fk(chain, q)
            e = pose_error(p_t, R_t, p, R)
            J = chain.jacobian(q)
            A = J @ J.transpose(-1, -2) + damping**2 * torch.eye(6, dtype=DT)
            q = torch.clamp(
                q + (J.transpose(-1, -2) @ torch.linalg.solve(A, e[..., None]))[..., 0], lo, hi
            )
    return q


def implicit_step(chain, q_star, p_t, R_t):
    """``q* + J^+ e``: the converged joints, with the implicit function's derivative."""
    with torch.no_grad():
        p, R = fk(chain, q_star)
        J = chain.jacobian(q_star)
        pinv = torch.linalg.pinv(J)
    return q_star + (pinv @ pose_error(p_t, R_t, p, R)[..., None])[..., 0]


def problems(scene, chains, arms, grip, q_warm, wext, limits):
    """The torch GraspProblem ``(n, P)`` of every candidate under every checked force, and
    the converged joints."""
    p_t, R_t = grip_frames(scene, grip)
    ref = torch.tensor(scene.obj.to_world(scene.obj.ref_point), dtype=DT)
    n = grip.shape[0]
    blocks_g, blocks_jt, offs, qs = [], [], [], []
    for i, (chain, arm) in enumerate(zip(chains, arms)):
        lo, hi = (torch.tensor(x, dtype=DT) for x in arm.joint_limits)
        q_star = solve_ik(chain, q_warm[i], p_t[:, i].detach(), R_t[:, i].detach(), lo, hi)
        q = implicit_step(chain, q_star, p_t[:, i], R_t[:, i])
        J = chain.jacobian(q)  # (n, 6, dof), world frame, at the tool point
        R, p = R_t[:, i], p_t[:, i]
        zero = torch.zeros(n, 3, 3, dtype=DT)
        blocks_g.append(
            torch.cat([torch.cat([R, zero], -1), torch.cat([skew(p - ref) @ R, R], -1)], -2)
        )
        jt_i = torch.cat([J[:, :3].transpose(-1, -2) @ R, J[:, 3:].transpose(-1, -2) @ R], -1)
        row = [torch.zeros(n, arm.dof, 6, dtype=DT) for _ in arms]
        row[i] = jt_i
        blocks_jt.append(torch.cat(row, -1))
        g = arm.gravity_torque(q_star.detach().numpy()) if scene.gravity else np.zeros((n, arm.dof))
        offs.append(torch.tensor(np.asarray(g), dtype=DT))
        qs.append(q_star.detach())
    tlo, thi, wlo, whi = limits
    problem = jaxstab.GraspProblem(
        grasp_matrix=torch.cat(blocks_g, -1)[:, None],  # (n, 1, 6, 12): shared by the forces
        jacobian_t=torch.cat(blocks_jt, -2)[:, None],
        torque_lo=tlo,
        torque_hi=thi,
        wrench_lo=wlo,
        wrench_hi=whi,
        external_wrench=wext,  # (P, 6): shared by the candidates
        torque_offset=torch.cat(offs, -1)[:, None],
    )
    return problem, qs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16, help="near misses to refine")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--temperature", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    scene = jaxstab.scenes.dual_arm_board()
    op = scene.default_operation()
    cands = scene.sample_candidates(16 * args.n, jax.random.PRNGKey(args.seed))
    m0 = np.asarray(jaxstab.screen(scene, cands, op, progress=False).margin)
    near = cands[np.flatnonzero((m0 >= -0.3) & (m0 < 0))[: args.n]]
    params = jaxstab.GraspParams.from_candidates(scene, near)
    print(f"{near.n} near misses (margin in [-0.3, 0)) out of {cands.n} sampled grasps")

    xml = importlib.resources.files("jaxstab").joinpath("assets", "dual_panda.xml").read_text()
    chains = [
        pk.build_serial_chain_from_mjcf(xml, f"{side}_tool").to(dtype=DT)
        for side in ("left", "right")
    ]
    arms = scene.arms
    q_warm = [torch.tensor(np.asarray(q), dtype=DT) for q in near.q]
    for chain, arm, q in zip(chains, arms, q_warm):  # the chains are the scene's arms
        p, _ = fk(chain, q)
        assert np.allclose(p.numpy(), np.asarray(arm.fk(q.numpy())[0]), atol=1e-6)

    # every force the screen checks: the primitives, and the apex (the weight alone)
    wext = torch.tensor(
        np.concatenate([scene.external_wrenches(op), scene.weight_wrench()[None]]), dtype=DT
    )
    limits = tuple(torch.tensor(x, dtype=DT) for x in scene.limits())
    grip = torch.tensor(np.asarray(params.grip), dtype=DT, requires_grad=True)
    opt = torch.optim.Adam([grip], lr=args.lr)
    faces = [scene.obj.faces[fi] for fi in scene.arm_faces]
    box_lo = torch.tensor(
        [[-f.half_size[0], -f.half_size[1], f.roll_range[0]] for f in faces], dtype=DT
    )
    box_hi = torch.tensor(
        [[f.half_size[0], f.half_size[1], f.roll_range[1]] for f in faces], dtype=DT
    )
    T = args.temperature

    def exact(problem):
        with torch.no_grad():
            return jt.solve_margin(problem).margin.min(dim=-1).values

    t0 = time.perf_counter()
    problem, q_warm = problems(scene, chains, arms, grip, q_warm, wext, limits)
    start = exact(problem)
    for step in range(args.steps):
        S = jt.smooth_margin(problem, T)  # (n, P)
        F = -T * torch.logsumexp(-S / T, dim=-1)  # soft minimum over the forces
        opt.zero_grad()
        (-F.sum()).backward()
        opt.step()
        with torch.no_grad():  # the grips stay on their faces' rectangles and roll ranges
            grip.copy_(torch.minimum(torch.maximum(grip, box_lo), box_hi))
        if step % 10 == 0:
            print(f"step {step:3d}: mean smooth objective {float(F.detach().mean()):+.4f}")
        problem, q_warm = problems(scene, chains, arms, grip, q_warm, wext, limits)
    end = exact(problem)
    print(f"{args.steps} Adam steps in {time.perf_counter() - t0:.1f} s")
    print(
        f"exact margin (min over the forces): median {float(start.median()):+.4f} -> "
        f"{float(end.median()):+.4f}; stable {int((start >= 0).sum())} -> "
        f"{int((end >= 0).sum())} of {near.n}"
    )

    # jaxstab's own pipeline on the final grips (its IK warm-started at the torch joints)
    ref = jaxstab.grasp_margin(
        scene, jaxstab.GraspParams(grip=grip.detach().numpy(), q=[q.numpy() for q in q_warm]), op
    )
    diff = np.abs(np.asarray(ref) - end.numpy())
    print(
        f"torch pipeline vs jaxstab.grasp_margin on the final grips: max |difference| {diff.max():.2e}"
    )


if __name__ == "__main__":
    main()
