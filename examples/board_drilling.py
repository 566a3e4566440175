"""Drilling a row of holes into a board that rests on a table, braced against a stop, held by one
Panda: where to place the board and grip it so that the whole row needs the fewest re-placements.

The shipped second-scenario scene (``jaxstab.scenes.board_on_table()``): the board lies on the
table, slid against the stop block, and the arm grips its near end. A candidate is a placement
(where along the table the board lies) plus a grip and the arm's posture. Every hole is a
conic drilling operation at another point of the top face, pressing down and towards the stop;
each is screened with the ``"hybrid"`` model (the table's and the stop's friction cones and the
arm's torque limits and grip wrench box in one conic program). A candidate can stay for a run
of consecutive holes as long as it is stable for each; the plan covers the sequence with the
fewest candidates (greedy interval covering, optimal for this: from the current hole, take the
candidate whose stable run reaches furthest), each change being a re-placement (and regrasp).

Usage::

    python examples/board_drilling.py [--n 2000] [--force 95] [--out board_drilling.png]
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import numpy as np

import jaxstab
from jaxstab import ConicOperation
from jaxstab.scenes import BOARD_SIZE


def holes(n_holes: int, force: float):
    """Drill points along a zig-zag from the near end (by the gripper) to the far end; the
    drill is tilted outwards (towards the nearer long edge) and away from the stop, so that
    the table's friction alone does not hold the board."""
    w, l, t = BOARD_SIZE
    ys = np.linspace(-0.8 * l / 2, 0.8 * l / 2, n_holes)
    side = np.where(np.arange(n_holes) % 2 == 0, 1.0, -1.0)
    xs = 0.6 * (w / 2) * side
    axes = [np.array([0.7 * sx, -0.4, -1.0]) for sx in side]
    return [
        ConicOperation(
            point=[x, y, t / 2],
            axis=a / np.linalg.norm(a),
            magnitude=force,
            half_angle=math.radians(12.0),
            n_primitives=8,
        )
        for x, y, a in zip(xs, ys, axes)
    ]


def plan(stable: np.ndarray):
    """Fewest candidates covering every hole: a list of ``(candidate, first, last)``, or
    ``None`` where some hole has no stable candidate."""
    T = stable.shape[1]
    t, segments = 0, []
    while t < T:
        run = np.zeros(stable.shape[0], int)
        alive = np.ones(stable.shape[0], bool)
        for u in range(t, T):
            alive &= stable[:, u]
            run += alive
        best = int(np.argmax(run))
        if run[best] == 0:
            return None
        segments.append((best, t, t + run[best] - 1))
        t += run[best]
    return segments


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="candidates to draw")
    ap.add_argument("--holes", type=int, default=8)
    ap.add_argument("--force", type=float, default=95.0, help="largest drilling force (N)")
    ap.add_argument("--model", default="hybrid", choices=("grasp", "contacts", "hybrid"))
    ap.add_argument("--out", default="board_drilling.png")
    args = ap.parse_args()

    scene = jaxstab.scenes.board_on_table()
    t0 = time.perf_counter()
    cands = scene.sample_candidates(args.n, jax.random.PRNGKey(0))
    print(f"{cands.n} candidates (placements + grips + IK) in {time.perf_counter() - t0:.1f} s")
    ops = holes(args.holes, args.force)
    stable = np.zeros((cands.n, len(ops)), bool)
    margin = np.zeros((cands.n, len(ops)))
    for j, op in enumerate(ops):
        r = jaxstab.screen(scene, cands, op, model=args.model, progress=False)
        stable[:, j], margin[:, j] = r.stable, r.margin
        print(
            f"hole {j} at ({op.point[0]:+.3f}, {op.point[1]:+.3f}): {100 * r.stable_fraction:5.1f}% "
            f"stable, {r.timings['total']:.2f} s"
        )
    segments = plan(stable)
    if segments is None:
        print("some hole has no stable candidate: fewer newtons (--force) or more --n")
        return
    x_of = np.asarray(cands.obj_pos)[:, 0]
    print(f"plan: {len(segments)} placement(s), {len(segments) - 1} re-placement(s)")
    for c, a, b in segments:
        print(
            f"  holes {a}..{b}: candidate {c}, board centre x = {x_of[c]:.3f} m, worst margin "
            f"{margin[c, a : b + 1].min():+.3f}"
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax1.bar(range(len(ops)), 100 * stable.mean(0), color="0.7")
    ax1.set_xlabel("hole")
    ax1.set_ylabel(f"stable candidates (%), model {args.model!r}")
    w, l, _ = BOARD_SIZE
    ax2.add_patch(plt.Rectangle((-w / 2, -l / 2), w, l, fill=False, color="0.3"))
    colours = plt.cm.tab10(np.arange(len(segments)) % 10)
    for (c, a, b), col in zip(segments, colours):
        pts = np.array([ops[j].point for j in range(a, b + 1)])
        ax2.scatter(pts[:, 0], pts[:, 1], color=col, s=60, label=f"placement {c}: holes {a}-{b}")
        ax1.bar(range(a, b + 1), 100 * stable[:, a : b + 1].mean(0), color=col)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x on the board (m)")
    ax2.set_ylabel("y on the board (m; the stop at +y, the grip at -y)")
    ax2.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle(f"{args.holes} holes, up to {args.force:g} N: {len(segments)} placement(s)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
