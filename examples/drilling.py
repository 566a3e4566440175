"""Drilling a row of holes into a board held by two Pandas: which grasps last longest?

The default dual-arm scene holds the board by its end faces while a drill is applied at
several points of the top face in turn (a sequence of conic operations). Every operation
screens the same candidate grasps; the script reports the stable fraction per operation and
then picks grasps that stay stable across the longest runs of consecutive operations, so that
the whole sequence needs the fewest regrasps (greedy interval covering, which is optimal for
this: from the current operation, take the grasp whose stable run reaches furthest).

Usage::

    python examples/drilling.py [--n 10000] [--out drilling.png]
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import numpy as np

import jaxstab
from jaxstab import ConicOperation
from jaxstab.scenes import BOARD_SIZE, dual_arm_board


def drill_sequence(n_holes: int, force: float, half_angle_deg: float):
    """Drill points along a zig-zag over the top face, all pressing along the board's -z."""
    w, l, t = BOARD_SIZE
    ys = np.linspace(-0.8 * l / 2, 0.8 * l / 2, n_holes)
    xs = 0.6 * (w / 2) * np.where(np.arange(n_holes) % 2 == 0, 1.0, -1.0)
    return [
        ConicOperation(
            point=[x, y, t / 2],
            axis=[0.0, 0.0, -1.0],
            magnitude=force,
            half_angle=math.radians(half_angle_deg),
            n_primitives=8,
        )
        for x, y in zip(xs, ys)
    ]


def runs_from(stable: np.ndarray, start: int) -> np.ndarray:
    """For each candidate, the number of consecutive stable operations from ``start``."""
    n, T = stable.shape
    length = np.zeros(n, int)
    alive = np.ones(n, bool)
    for t in range(start, T):
        alive &= stable[:, t]
        length += alive
    return length


def plan(stable: np.ndarray):
    """Fewest grasps covering all operations: list of (candidate, first op, last op)."""
    T = stable.shape[1]
    t, segments = 0, []
    while t < T:
        length = runs_from(stable, t)
        best = int(np.argmax(length))
        if length[best] == 0:  # no candidate holds operation t: skip it, report the gap
            segments.append((-1, t, t))
            t += 1
            continue
        segments.append((best, t, t + int(length[best]) - 1))
        t += int(length[best])
    return segments


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000, help="candidate grasps")
    ap.add_argument("--holes", type=int, default=8, help="drilling operations")
    ap.add_argument("--force", type=float, default=50.0, help="drill force (N)")
    ap.add_argument("--half-angle", type=float, default=12.0, help="force cone (degrees)")
    ap.add_argument("--out", default="drilling.png", help="PNG file to write")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    scene = dual_arm_board()
    t0 = time.perf_counter()
    cands = scene.sample_candidates(args.n, jax.random.PRNGKey(args.seed), fill=True)
    print(
        f"{cands.n} candidate grasps ({cands.n_dropped} of {cands.n_requested} dropped by IK) "
        f"in {time.perf_counter() - t0:.1f} s"
    )

    ops = drill_sequence(args.holes, args.force, args.half_angle)
    stable = np.zeros((cands.n, len(ops)), bool)
    margins = np.zeros((cands.n, len(ops)))
    for t, op in enumerate(ops):
        t0 = time.perf_counter()
        res = jaxstab.screen(scene, cands, op, certify=True, progress=False)
        stable[:, t], margins[:, t] = res.stable, res.margin
        print(
            f"hole {t + 1} at ({op.point[0]:+.3f}, {op.point[1]:+.3f}) m: "
            f"{100 * res.stable_fraction:5.1f}% stable ({time.perf_counter() - t0:.2f} s)"
        )

    segments = plan(stable)
    n_grasps = sum(1 for c, _, _ in segments if c >= 0)
    print(f"\n{n_grasps} grasp(s), {max(n_grasps - 1, 0)} regrasp(s) for {len(ops)} holes:")
    for c, a, b in segments:
        if c < 0:
            print(f"  hole {a + 1}: no candidate holds it")
        else:
            print(
                f"  holes {a + 1}-{b + 1}: candidate {c}, min margin "
                f"{margins[c, a : b + 1].min():.3f}"
            )
    always = np.flatnonzero(stable.all(1))
    print(f"{always.size} candidates ({100 * always.size / cands.n:.1f}%) hold every hole")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    ax.bar(np.arange(1, len(ops) + 1), 100 * stable.mean(0), color="tab:blue")
    ax.set_xlabel("hole (operation in sequence)")
    ax.set_ylabel("stable candidates (%)")
    ax.set_title(f"{cands.n} candidates, conic drill {args.force:.0f} N, {args.half_angle:.0f} deg")

    ax = axes[1]
    longest = np.array([runs_from(stable, t).max() for t in range(len(ops))])
    ax.bar(
        np.arange(1, len(ops) + 1),
        longest,
        color="lightgray",
        label="longest stable run starting at hole",
    )
    for c, a, b in segments:
        if c >= 0:
            ax.barh(-0.4, b - a + 0.8, left=a + 0.6, height=0.5)
            ax.text((a + b) / 2 + 1, -0.4, f"#{c}", ha="center", va="center", fontsize=8)
    ax.set_xlabel("hole")
    ax.set_ylabel("consecutive stable holes")
    ax.set_title(f"plan (bars below 0): {n_grasps} grasp(s), {max(n_grasps - 1, 0)} regrasp(s)")
    ax.set_ylim(-1, max(1, longest.max()) + 0.5)
    ax.legend(fontsize=8)

    ax = axes[2]
    w, l, _ = BOARD_SIZE
    ax.add_patch(plt.Rectangle((-l / 2, -w / 2), l, w, fill=False))
    pts = np.array([op.point for op in ops])
    ax.plot(pts[:, 1], pts[:, 0], "k--", lw=0.8)
    sc = ax.scatter(
        pts[:, 1],
        pts[:, 0],
        c=100 * stable.mean(0),
        cmap="viridis",
        s=80,
        zorder=3,
        vmin=0,
        vmax=100,
    )
    fig.colorbar(sc, ax=ax, label="stable (%)")
    gp = np.asarray(cands.grip_pos)
    local = (gp - scene.obj.pos) @ scene.obj.rot
    for c, a, b in segments:
        if c >= 0:
            ax.plot(local[c, :, 1], local[c, :, 0], "s", ms=9, label=f"#{c}: holes {a + 1}-{b + 1}")
    ax.set_aspect("equal")
    ax.set_xlabel("board y (m)")
    ax.set_ylabel("board x (m)")
    ax.set_title("top view: holes and chosen grip points")
    ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, -0.45), ncol=2)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
