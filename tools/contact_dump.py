"""Writes contact-margin problems to a flat binary file for the C++ harness
(tools/contact_harness.cc).

    python tools/contact_dump.py OUT.bin [--seed S] [--n N] [--contacts C] [--grips K]
                                         [--torque-rows R] [--fmax] [--sides P]
                                         [--mu-max F] [--frictionless-every K]
                                         [--dtype float32|float64]

Layout (little endian): int32 magic 0x43504231 ('CPB1'), int32 bytes per value (4 or 8),
int64 batch, c, m, n, has_fmax, sides; then the arrays of the FFI call in its order,
batch-first, row-major: points, normals (N, c, 3), friction (N, c), external_wrench (N, 6),
reference_point (N, 3), max_normal_force (N, c), grasp_matrix (N, 6, m), wrench_lo,
wrench_hi (N, m), jacobian_t (N, n, m), torque_lo, torque_hi, torque_offset (N, n) (zeros
where the generator draws none).
"""

from __future__ import annotations

import argparse

import numpy as np

import jaxstab


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--contacts", type=int, default=8)
    ap.add_argument("--grips", type=int, default=2)
    ap.add_argument("--torque-rows", type=int, default=0)
    ap.add_argument("--fmax", action="store_true")
    ap.add_argument("--sides", type=int, default=0, help="0: exact cones; p >= 3: pyramids")
    ap.add_argument("--mu-max", type=float, default=None, help="friction drawn in [0.05, F]")
    ap.add_argument("--frictionless-every", type=int, default=0)
    ap.add_argument("--dtype", default="float32")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    kw = jaxstab.testing.random_contact_problems(
        rng, a.n, c=a.contacts, grips=a.grips, fmax=a.fmax, torque_rows=a.torque_rows
    )
    if a.mu_max is not None:
        kw["friction"] = rng.uniform(0.05, a.mu_max, kw["friction"].shape)
    if a.frictionless_every:
        kw["friction"][:, :: a.frictionless_every] = 0.0
    dt = np.dtype(a.dtype)
    N, c = kw["friction"].shape
    m = kw["grasp_matrix"].shape[-1] if "grasp_matrix" in kw else 0
    n = kw["jacobian_t"].shape[-2] if "jacobian_t" in kw else 0
    z = lambda *shape: np.zeros((N,) + shape)  # noqa: E731
    arrays = [
        kw["points"],
        kw["normals"],
        kw["friction"],
        kw["external_wrench"],
        kw["reference_point"],
        kw.get("max_normal_force", z(c)),
        kw.get("grasp_matrix", z(6, 0)),
        kw.get("wrench_lo", z(0)),
        kw.get("wrench_hi", z(0)),
        kw.get("jacobian_t", z(n, m)),
        kw.get("torque_lo", z(n)),
        kw.get("torque_hi", z(n)),
        kw.get("torque_offset", z(n)),
    ]
    with open(a.out, "wb") as f:
        np.array([0x43504231, dt.itemsize], np.int32).tofile(f)
        np.array([N, c, m, n, int(a.fmax), a.sides], np.int64).tofile(f)
        for x in arrays:
            np.ascontiguousarray(x, dt).tofile(f)


if __name__ == "__main__":
    main()
