"""``kinematics_demo``: what ``make demo`` runs until screening exists."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxstab.kinematics.robot import load_dual_arm


def kinematics_demo(n: int = 10_000, seed: int = 0, verbose: bool = True) -> str:
    """Loads the default dual Panda and runs FK + Jacobian + gravity for ``n`` random configs.

    Configurations are drawn uniformly within the joint limits, one per arm. The report gives
    the time of the first call (trace + compile + run) and of a second, steady-state call.

    Args:
      n: Number of configurations (each one joint vector per arm).
      seed: Seed of the random configurations.
      verbose: Print the report as well as returning it.

    Returns:
      The report, a few lines of text.
    """
    if n < 1:
        raise ValueError(f"n: expected a positive number of configurations, got {n}")
    left, right = load_dual_arm()
    rng = np.random.default_rng(seed)
    lo, hi = left.joint_limits
    ql = jnp.asarray(rng.uniform(lo, hi, size=(n, left.dof)), dtype=jnp.float32)
    qr = jnp.asarray(rng.uniform(lo, hi, size=(n, right.dof)), dtype=jnp.float32)
    f = jax.jit(lambda a, b: (left.kinematics(a), right.kinematics(b)))
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(ql, qr))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(ql, qr))
    steady = time.perf_counter() - t0
    (pl, rl, jl, gl), (pr, rr, jr, gr) = out
    lines = [
        f"jaxstab default dual arm: 2 x Panda ({left.dof} joints each), tools "
        f"{left.tool!r} / {right.tool!r}",
        f"{n} random configurations within joint limits, float32, on {jax.devices()[0]}",
        f"first call (compile + run): {first:.2f} s; steady state: {steady * 1e3:.1f} ms "
        f"= {steady / n * 1e6:.2f} us per configuration (FK + Jacobian + gravity, both arms)",
        f"config 0, left tool  at {np.round(np.asarray(pl[0], np.float64), 4).tolist()}, "
        f"gravity torque {np.round(np.asarray(gl[0], np.float64), 2).tolist()} N m",
        f"config 0, right tool at {np.round(np.asarray(pr[0], np.float64), 4).tolist()}, "
        f"gravity torque {np.round(np.asarray(gr[0], np.float64), 2).tolist()} N m",
        f"max |gravity torque| / limit over the batch: "
        f"{float(jnp.max(jnp.abs(gl) / left.torque_limits[1])):.2f} (left), "
        f"{float(jnp.max(jnp.abs(gr) / right.torque_limits[1])):.2f} (right)",
    ]
    report = "\n".join(lines)
    if verbose:
        print(report)
    return report
