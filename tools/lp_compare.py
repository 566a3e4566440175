"""Compares two answer files of tools/lp_harness.cc (the same problems, two kernels).

    python tools/lp_compare.py A.out B.out M N

Prints the largest |margin difference| / (1 + |margin|) over the problems with a finite
margin in both, the status mismatches, the step-count changes, and how many problems have
other wrenches (another optimal vertex) beyond 1e-9 relative.
"""

import sys

import numpy as np


def load(path, m, n):
    p = n + m
    rec = 3 + m + n + 2 * p + 6
    a = np.fromfile(path, np.float64).reshape(-1, rec)
    return dict(
        margin=a[:, 0],
        status=a[:, 1].astype(int),
        steps=a[:, 2].astype(int),
        w=a[:, 3 : 3 + m],
        torques=a[:, 3 + m : 3 + m + n],
        pu=a[:, 3 + m + n : 3 + m + n + p],
        pl=a[:, 3 + m + n + p : 3 + m + n + 2 * p],
        y=a[:, 3 + m + n + 2 * p :],
    )


def main():
    A, B = (
        load(sys.argv[1], int(sys.argv[3]), int(sys.argv[4])),
        load(sys.argv[2], int(sys.argv[3]), int(sys.argv[4])),
    )
    ma, mb = A["margin"], B["margin"]
    fin = np.isfinite(ma) & np.isfinite(mb) & (ma > -1e300) & (mb > -1e300)
    same_floor = np.sum((~fin) & (ma == mb))
    rel = np.abs(ma - mb)[fin] / (1 + np.abs(ma[fin]))
    st = A["status"] != B["status"]
    wscale = 1 + np.max(np.abs(A["w"]), axis=1)
    wdiff = np.max(np.abs(A["w"] - B["w"]), axis=1) / wscale
    ident = np.all(
        [
            np.all((A[k] == B[k]) | (np.isnan(A[k]) & np.isnan(B[k])), axis=-1)
            if A[k].ndim > 1
            else (A[k] == B[k]) | (np.isnan(A[k]) & np.isnan(B[k]))
            for k in A
        ],
        axis=0,
    )
    print(
        f"{len(ma)} problems, {ident.sum()} bit-identical: max rel margin diff {rel.max() if rel.size else 0:.2e} "
        f"(median {np.median(rel) if rel.size else 0:.1e}), floors equal {same_floor}/{np.sum(~fin)}, "
        f"status mismatches {st.sum()}, steps changed {np.sum(A['steps'] != B['steps'])}, "
        f"wrenches differ >1e-9 {np.sum(wdiff > 1e-9)}, statuses {np.bincount(A['status'], minlength=6)}"
    )
    if st.any():
        idx = np.nonzero(st)[0][:10]
        print("  mismatched:", [(int(i), int(A["status"][i]), int(B["status"][i])) for i in idx])
    return 0


if __name__ == "__main__":
    sys.exit(main())
