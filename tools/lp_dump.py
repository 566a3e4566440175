"""Writes grasp-margin problems to a flat binary file for the C++ harness (tools/lp_harness.cc).

    python tools/lp_dump.py OUT.bin [--seed S] [--n N] [--grips K] [--dofs D] [--asym]
                                    [--no-offset] [--dtype float32|float64]

Layout (little endian): int32 magic 0x4c504231 ('LPB1'), int32 bytes per value (4 or 8),
int64 batch, int64 m, int64 n; then the arrays of the FFI call in its order, batch-first,
row-major: G (N, 6, m), JT (N, n, m), tlo, thi (N, n), wlo, whi (N, m), wext (N, 6),
toff (N, n) (zeros where the generator draws none).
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
    ap.add_argument("--grips", type=int, default=2)
    ap.add_argument("--dofs", type=int, default=7)
    ap.add_argument("--asym", action="store_true", help="asymmetric limits")
    ap.add_argument("--no-offset", action="store_true", help="no torque offsets")
    ap.add_argument("--dtype", default="float32")
    a = ap.parse_args()
    p = jaxstab.testing.random_grasp_problems(
        a.seed,
        a.n,
        n_grips=a.grips,
        dofs=(a.dofs,) * a.grips,
        symmetric_limits=not a.asym,
        torque_offset=not a.no_offset,
        dtype=a.dtype,
    )
    dt = np.dtype(a.dtype)
    N, _, m = p.grasp_matrix.shape
    n = p.jacobian_t.shape[-2]
    toff = p.torque_offset if p.torque_offset is not None else np.zeros((N, n), dt)
    with open(a.out, "wb") as f:
        np.array([0x4C504231, dt.itemsize], np.int32).tofile(f)
        np.array([N, m, n], np.int64).tofile(f)
        for x in (
            p.grasp_matrix,
            p.jacobian_t,
            p.torque_lo,
            p.torque_hi,
            p.wrench_lo,
            p.wrench_hi,
            p.external_wrench,
            toff,
        ):
            np.ascontiguousarray(x, dt).tofile(f)


if __name__ == "__main__":
    main()
