"""Refining near-miss grasps by gradient: margin trajectories.

Samples grasps in the default dual-arm scene, keeps those that almost hold under the default
drilling operation (margin in [-0.3, 0)), refines them with :func:`jaxstab.refine` and plots
the objective (a smooth lower bound of the margin) along the optimizer steps, with each
candidate's exact margin before and after.

Usage::

    python examples/refine.py [--n 64] [--steps 40] [--out refine.png]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

import jaxstab
from jaxstab.scenes import dual_arm_board


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64, help="near misses to refine")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="refine.png")
    args = ap.parse_args(argv)

    scene = dual_arm_board()
    op = scene.default_operation()
    cand = scene.sample_candidates(max(16 * args.n, 256), jax.random.PRNGKey(args.seed))
    m = jaxstab.screen(scene, cand, op, progress=False).margin
    near = cand[np.flatnonzero((m >= -0.3) & (m < 0))[: args.n]]
    print(f"{near.n} near misses out of {cand.n} sampled grasps")
    res = jaxstab.refine(scene, near, op, steps=args.steps)
    print(
        f"stable: {np.mean(res.initial_margin >= 0):.0%} -> {res.stable_fraction:.0%}; "
        f"median margin {np.median(res.initial_margin):.3f} -> {np.median(res.margin):.3f}; "
        f"{res.timings['total']:.1f} s"
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw=dict(width_ratios=[2, 1]))
    steps = np.arange(res.history.shape[0])
    for j in range(res.n):
        ax.plot(
            steps,
            res.history[:, j],
            lw=0.8,
            alpha=0.6,
            color="tab:green" if res.margin[j] >= 0 else "tab:red",
        )
    ax.axhline(0.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("objective F (smooth lower bound of the margin)")
    ax.set_title(f"{res.n} near-miss grasps, Adam on grip placement + arm null space")
    bx.scatter(res.initial_margin, res.margin, s=12)
    lim = [min(res.initial_margin.min(), 0) - 0.02, max(res.margin.max(), 0) + 0.02]
    bx.plot(lim, lim, color="0.6", lw=0.8)
    bx.axhline(0.0, color="k", lw=0.8, ls="--")
    bx.set_xlabel("exact margin before")
    bx.set_ylabel("exact margin after")
    bx.set_title("exact margins (as screen computes them)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
