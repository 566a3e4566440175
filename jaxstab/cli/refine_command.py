"""The ``refine`` command: the near misses of a screen (read back with ``--from``, or a new
certified screen) refined by gradient ascent, certified again, and written out."""

from __future__ import annotations

import csv
import json
import math
import os
import time

import numpy as np

from jaxstab.cli.files import candidate_arrays, candidate_columns, read_screen
from jaxstab.cli.pipeline import (
    checked_count,
    device_line,
    load_scene_operation,
    op_json,
    output_paths,
    quantile_values,
    run_refine,
    count_statuses,
    version_info,
    writable_file,
    sample,
    screen_chunked,
    settle_certified,
    status_name,
)
from jaxstab.cli.progress import Progress, UsageError


def cmd_refine(args, prog: Progress) -> int:
    """``jaxstab refine``: the near misses in ``--window`` (at most ``--max``, the closest to
    stable first) refined for ``--steps`` steps and certified; the arrays, the JSON summary and
    ``--csv`` written, a summary printed."""
    from jaxstab.cli.plots import grip_face_coordinates

    npz, js = _checked_outputs(args)
    t_start = time.perf_counter()
    scene, name, op, cands, margin, times, source = _refine_source(args, prog)
    found, near, skipped = _near_misses(margin, args.window, args.max)
    if near.size == 0:
        print(_no_near_miss_line(cands.n, margin, args.window))
        return 0
    if skipped:
        prog.note(
            f"refining the {near.size} near misses closest to stable; {skipped} more in "
            f"the window skipped (--max {args.max})"
        )
    out, times["refine"] = run_refine(scene, cands, op, near, prog, steps=args.steps)
    rc = out.candidates
    fin, settled, times["certify"] = _certified(scene, rc, op, prog)
    params = grip_face_coordinates(scene, rc.grip_pos, rc.grip_rot)
    arrays = _refined_arrays(rc, params, near, out, fin)
    np.savez(npz, **arrays)
    times["total"] = time.perf_counter() - t_start
    counts = dict(in_window=int(found.size), refined=int(near.size), skipped=int(skipped))
    summary = _refine_summary(args, name, op, source, cands.n, counts, out, fin, settled, times)
    summary["arrays"] = {k: list(np.shape(v)) for k, v in arrays.items()}
    summary.update(device=device_line(), versions=version_info())
    with open(js, "w") as f:
        json.dump(summary, f, indent=2)
    written = [npz, js]
    if args.csv:
        _write_refined_csv(args.csv, rc, params, near, out, fin)
        written.append(args.csv)
    skip_note = f" ({skipped} more near misses skipped: --max {args.max})" if skipped else ""
    print(
        f"refined {near.size} of {found.size} near misses{skip_note} in {times['refine']:.1f} s: "
        f"{summary['stable']} now stable (certified); median margin "
        f"{np.median(out.initial_margin):+.3f} -> {np.median(fin.margin):+.3f}"
    )
    print("wrote " + ", ".join(written))
    return 0


def _checked_outputs(args) -> tuple[str, str]:
    """The arguments of ``jaxstab refine`` checked (a UsageError naming the option), and its
    ``(npz, json)`` output paths checked writable (``--csv`` too, when given)."""
    if args.from_ is None:
        checked_count("--n", args.n)
    checked_count("--steps", args.steps)
    checked_count("--max", args.max)
    if not (math.isfinite(args.window) and args.window > 0):
        raise UsageError(f"--window: expected a positive number, got {args.window}")
    npz, js = output_paths(args.out)
    if args.csv:
        writable_file(args.csv, "--csv")
    return npz, js


def _refine_source(args, prog: Progress):
    """``(scene, op_name, op, candidates, margin, times, source)``: the candidates to refine
    from, read back from ``--from`` or sampled and screened (certified); ``times`` holds the
    seconds of sampling and screening, ``source`` the summary's description of them."""
    if args.from_ is not None:
        scene, _, _, ops = load_scene_operation(args.scene, None)
        cands, margin, name, from_certified = read_screen(args.from_, scene, args.operation, ops)
        op = ops[name]
        t_ik = t_screen = 0.0
        source = dict(kind="from", path=os.path.abspath(args.from_), certified=from_certified)
    else:
        scene, name, op, _ = load_scene_operation(args.scene, args.operation)
        cands, t_ik = sample(scene, args.n, args.seed, prog)
        res, tim = screen_chunked(scene, cands, op, certify=True, prog=prog)
        margin, t_screen = res.margin, tim["total"]
        source = dict(kind="sampled", seed=args.seed, requested=cands.n_requested, certified=True)
    return scene, name, op, cands, margin, dict(sampling_ik=t_ik, screen=t_screen), source


def _near_misses(margin, window: float, most: int):
    """``(found, near, skipped)``: the indices of the margins in ``[-window, 0)``, the closest
    to stable first; the first ``most`` of them; how many more were left out."""
    found = np.flatnonzero((margin < 0) & (margin >= -window))
    found = found[np.argsort(-margin[found], kind="stable")]  # closest to stable first
    return found, found[:most], max(0, found.size - most)


def _no_near_miss_line(n: int, margin, window: float) -> str:
    """The message of a refine without near misses, with the ``--window`` that would reach
    the closest unstable candidate (when there is one with a finite margin)."""
    below = margin[margin < -window]
    hint = (
        f"; the closest unstable one has margin {below.max():+.3f}: --window "
        f"{math.ceil(-below.max() * 100) / 100:g} would include it"
        if below.size and np.isfinite(below.max()) and below.max() > -1e30
        else ""
    )
    return (
        f"no near misses to refine: none of the {n} candidates has "
        f"-{window:g} <= margin < 0{hint}; widen the window with --window "
        f"(nothing written)"
    )


def _certified(scene, rc, op, prog: Progress):
    """``(result, settled, seconds)``: the verdict of the refined candidates, certified like
    the screen's (HiGHS settles the margins in doubt, and the candidates whose status is only a
    bound)."""
    from jaxstab.screening import screen

    t0 = time.perf_counter()
    with prog.stage("certifying", None):
        fin = screen(scene, rc, op, certify=True, progress=False)
        fin, settled = settle_certified(scene, rc, op, fin)
    return fin, settled, time.perf_counter() - t0


def _refined_arrays(rc, params, near, out, fin) -> dict:
    """The arrays of the ``.npz`` of ``jaxstab refine``: the refined candidates, their index
    in the screen, their margins before and after, verdicts and refinement history."""
    arrays = candidate_arrays(rc, params)
    arrays.update(
        index=near,
        initial_margin=np.asarray(out.initial_margin),
        refined_margin=np.asarray(out.margin),
        margin=fin.margin,
        stable=fin.stable,
        status=fin.status,
        history=np.asarray(out.history),
        improved=np.asarray(out.improved),
        steps_taken=np.asarray(out.steps_taken),
    )
    return arrays


def _refine_summary(args, name, op, source, n_cands, counts, out, fin, settled, times) -> dict:
    """The JSON summary of ``jaxstab refine`` (without its ``arrays``, ``device`` and
    ``versions``)."""
    n_now = int(np.sum(fin.stable))
    return dict(
        scene=os.path.abspath(args.scene),
        operation=op_json(name, op),
        source=source,
        window=args.window,
        max=args.max,
        steps=args.steps,
        candidates=n_cands,
        near_misses=counts,
        stable=n_now,
        stable_fraction=n_now / counts["refined"],
        improved=int(np.sum(out.improved)),
        initial_margin_quantiles=quantile_values(out.initial_margin),
        margin_quantiles=quantile_values(fin.margin),
        status_counts=count_statuses(fin.status),
        settled_by_highs=settled,
        timings={k: times[k] for k in ("sampling_ik", "screen", "refine", "certify", "total")},
    )


def _write_refined_csv(path, rc, params, near, out, fin) -> None:
    """The ``--csv`` of ``jaxstab refine``: one row per refined candidate."""
    head = ["index", "stable", "margin", "status", "initial_margin", "improved", "steps_taken"]
    grip_head, grip_cells = candidate_columns(rc, params)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head + grip_head)
        for j in range(near.size):
            w.writerow(
                [
                    int(near[j]),
                    int(fin.stable[j]),
                    f"{fin.margin[j]:.6g}",
                    status_name(fin.status[j]),
                    f"{out.initial_margin[j]:.6g}",
                    int(out.improved[j]),
                    int(out.steps_taken[j]),
                ]
                + grip_cells[j]
            )
