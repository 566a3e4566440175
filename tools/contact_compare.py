"""Compares two answer files of tools/contact_harness.cc on the same contact_dump.py input.

    python tools/contact_compare.py IN.bin A.out B.out

Prints the statuses of each, how many differ, the largest margin difference (relative to
1 + |s|) over problems both certify, verdicts (s >= 0) that differ, and the iteration counts.
"""

from __future__ import annotations

import sys

import numpy as np


def main() -> None:
    src, a_path, b_path = sys.argv[1:4]
    N, c, m, n, _fmax, sides = np.fromfile(src, np.int64, count=6, offset=8)
    kc = sides if sides else 3
    width = 3 + 3 * c + m + (3 * c + m + 1) + 6 + kc * c + (c + 1 + 2 * m + 2 * n)
    a = np.fromfile(a_path).reshape(N, width)
    b = np.fromfile(b_path).reshape(N, width)
    st_a, st_b = a[:, 1].astype(int), b[:, 1].astype(int)
    print("statuses A", np.bincount(st_a, minlength=6), "B", np.bincount(st_b, minlength=6))
    print("statuses differ:", int((st_a != st_b).sum()))
    both = (st_a == 0) & (st_b == 0)
    d = np.abs(a[both, 0] - b[both, 0]) / (1 + np.abs(a[both, 0]))
    print(
        f"margins (both CONVERGED, {both.sum()}): max rel diff {d.max():.3g}, "
        f"median {np.median(d):.3g}, bit-identical {(d == 0).mean():.4f}"
    )
    ok = (st_a <= 1) & (st_b <= 1)
    print("verdicts differ:", int(((a[ok, 0] >= 0) != (b[ok, 0] >= 0)).sum()))
    print(
        "mean iterations A %.3f B %.3f; differ on %d"
        % (a[:, 2].mean(), b[:, 2].mean(), int((a[:, 2] != b[:, 2]).sum()))
    )
    full = np.abs(a - b).max(axis=1)
    print("largest difference of any output (all problems): %.3g" % full.max())


if __name__ == "__main__":
    main()
