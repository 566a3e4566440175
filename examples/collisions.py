"""Collisions of candidate grasps: two UR5s (example-robot-data) holding the default board.

The UR5s stand on the floor (z = 0) at y = -0.6 and +0.6, facing each other; the board and the
drilling operation are those of the default scene. The URDF's collision geometry is meshes,
which the loader drops, so the check puts capsules along the links. The script samples
candidates with the collision check off (what ``screen`` reported before it existed), then
flags and drops the colliding ones, and prints how many collide with what, the stable
fractions with and without them, and what the check costs per candidate.

Usage (needs the test extra's example-robot-data)::

    python examples/collisions.py [--n 2000] [--seed 0]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import time

import jax
import numpy as np

import jaxstab
from jaxstab.scenes import dual_arm_board


def ur5_path() -> str:
    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith("ur_description/urdf/ur5_robot.urdf"):
            return str(dist.locate_file(f))
    raise FileNotFoundError("example-robot-data's ur5_robot.urdf")


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ur5_scene() -> jaxstab.Scene:
    path = ur5_path()
    left = jaxstab.Robot.from_file(path, tool="tool0").with_base(
        [0.0, -0.6, 0.0], rot_z(math.pi / 2)
    )
    right = jaxstab.Robot.from_file(path, tool="tool0").with_base(
        [0.0, 0.6, 0.0], rot_z(-math.pi / 2)
    )
    return dual_arm_board().replace(arms=(left, right))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scene = ur5_scene()
    key = jax.random.PRNGKey(args.seed)
    cands = scene.sample_candidates(args.n, key, collisions="off")
    res = jaxstab.screen(scene, cands, progress=False)
    print(f"{cands.n} candidates, {100 * res.stable_fraction:.1f}% stable by the LP alone")
    jaxstab.check_collisions(scene, cands[:8])  # builds the collision model (timed apart)
    t0, c0 = time.perf_counter(), time.process_time()
    coll = jaxstab.check_collisions(scene, cands)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    print(f"collision check: {coll.summary()}")
    print(
        f"  {1e6 * dt / max(cands.n, 1):.1f} us per candidate ({dt:.3f} s wall, "
        f"{1e6 * dc / max(cands.n, 1):.1f} us of CPU time per candidate)"
    )
    flagged = jaxstab.screen(scene, cands, progress=False, collisions=True)
    print(
        f"stable and clear: {100 * np.mean(flagged.clear_and_stable):.1f}% "
        f"({int(np.sum(flagged.stable & flagged.collision))} stable candidates collide)"
    )
    kept = scene.sample_candidates(args.n, key, collisions="drop")
    print(
        f"sample_candidates(collisions='drop'): {kept.n} kept, "
        f"{kept.n_dropped_collision} dropped for collisions"
    )
    # the shipped dual Panda for comparison (its capsule geometry, its table)
    board = dual_arm_board()
    bc = board.sample_candidates(args.n, key, collisions="off")
    jaxstab.check_collisions(board, bc[:8])
    t0, c0 = time.perf_counter(), time.process_time()
    bcoll = jaxstab.check_collisions(board, bc)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"default dual Panda: {bcoll.summary()}; {1e6 * dt / max(bc.n, 1):.1f} us per "
        f"candidate ({1e6 * dc / max(bc.n, 1):.1f} us of CPU time)"
    )


if __name__ == "__main__":
    main()
