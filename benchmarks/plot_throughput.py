"""Plot solver throughput against batch size from benchmarks/gpu.py JSON files.

    python benchmarks/plot_throughput.py results/gpu_h100.json results/gpu_h100_chunk131k.json \
        --out results/throughput.png
"""

from __future__ import annotations

import argparse
import json
import os


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", help="JSON files written by benchmarks/gpu.py")
    ap.add_argument("--out", default="throughput.png")
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for path in args.files:
        with open(path) as f:
            data = json.load(f)
        rows = data.get("solver") or []
        if not rows or isinstance(rows, dict):
            continue
        chunks = sorted({r["chunk"] for r in rows})
        label = f"{data.get('device_kind') or data.get('device')} ({os.path.basename(path)})"
        if len(chunks) == 1:
            label += f", chunk {chunks[0]:,}"
        elif all(r["chunk"] == min(r["n"], chunks[-1]) for r in rows):
            label += f", chunk = min(n, {chunks[-1]:,})"
        else:
            label += ", chunks " + "/".join(f"{c:,}" for c in chunks)
        ax.plot([r["n"] for r in rows], [r["lps_per_s"] / 1e6 for r in rows], "o-", label=label)
    ax.axhline(10, color="grey", ls="--", lw=1, label="goal: 10 M LPs/s")
    ax.set_xscale("log")
    ax.set_xlabel("batch size (LPs)")
    ax.set_ylabel("million grasp-margin LPs per second")
    ax.set_title("jaxstab.solve_margin throughput (float32)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
