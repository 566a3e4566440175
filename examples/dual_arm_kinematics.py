"""Batched kinematics of the shipped dual Panda: poses, Jacobians, gravity torques, timing.

    python examples/dual_arm_kinematics.py [--n 10000]

The two arms are two ``jaxstab.Robot`` objects built from one MuJoCo model, so both are in the
same world frame (bases at y = -0.6 and y = +0.6, facing each other). ``Robot.with_base`` moves
a robot's world frame, e.g. to place the whole dual-arm rig in a larger scene.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxstab


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10_000)
    args = ap.parse_args()

    left, right = jaxstab.load_dual_arm()
    print(left)
    print(right)
    print(
        "joint limits (left):", np.round(left.joint_limits[0], 3), np.round(left.joint_limits[1], 3)
    )
    print("torque limits (left):", left.torque_limits[1])

    rng = np.random.default_rng(0)
    lo, hi = left.joint_limits
    ql = jnp.asarray(rng.uniform(lo, hi, size=(args.n, 7)), dtype=jnp.float32)
    qr = jnp.asarray(rng.uniform(lo, hi, size=(args.n, 7)), dtype=jnp.float32)

    both = jax.jit(lambda a, b: (left.kinematics(a), right.kinematics(b)))
    t0 = time.perf_counter()
    jax.block_until_ready(both(ql, qr))
    t1 = time.perf_counter()
    (pl, rl, jl, gl), (pr, rr, jr, gr) = jax.block_until_ready(both(ql, qr))
    t2 = time.perf_counter()
    print(
        f"compile + first run: {t1 - t0:.2f} s; steady: {(t2 - t1) / args.n * 1e6:.2f} us/config (both arms)"
    )

    for i in range(3):
        print(
            f"config {i}: left tool {np.round(np.asarray(pl[i]), 3)}  right tool {np.round(np.asarray(pr[i]), 3)}"
        )
        print(
            f"          left z axis {np.round(np.asarray(rl[i][:, 2]), 3)}  gravity {np.round(np.asarray(gl[i]), 2)}"
        )
    print("Jacobian shape:", jl.shape, " (rows: linear xyz, angular xyz; world frame)")

    # Distance between the two tools, and the same rig moved to a new place in a larger world.
    print("mean tool-to-tool distance:", float(jnp.mean(jnp.linalg.norm(pl - pr, axis=-1))))
    yaw = np.pi / 2
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    moved = left.with_base([1.0, 0.0, 0.75], rot)
    print(
        "left tool, rig moved to (1, 0, 0.75) and turned 90 deg:",
        np.round(np.asarray(moved.fk(ql[0])[0]), 3),
    )


if __name__ == "__main__":
    main()
