"""The commands: ``demo``, ``screen``, ``bench``, ``check``, ``show`` (``refine``:
``jaxstab.cli.refine_command``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from typing import Optional
import numpy as np
from jaxstab.cli.pipeline import (
    MAX_REFINE,
    NEAR_MISS,
    REFINE_STEPS,
    checked_count,
    device_line,
    load_scene_operation,
    op_desc,
    op_json,
    output_paths,
    quantile_line,
    quantile_values,
    run_refine,
    count_statuses,
    text_table,
    version_info,
    writable_file,
    writable_folder,
    print_screen_summary,
    sample,
    screen_chunked,
)
from jaxstab.cli.progress import Progress, UsageError
from jaxstab.cli.files import screened_arrays, write_csv


def cmd_demo(args, prog: Progress) -> int:
    """``jaxstab demo``: the shipped scene screened (certified), its near misses refined, a
    summary table printed and the plots written in ``--out``."""
    from jaxstab.io.scenefile import default_scene_path

    checked_count("--n", args.n)
    writable_folder(args.out, "--out")
    t_start = time.perf_counter()
    path = default_scene_path()
    with prog.stage("loading scene", None):
        import jax  # noqa: F401  (counted in the load time)

        scene, name, op, _ = load_scene_operation(path, None)
    cands, t_ik = sample(scene, args.n, args.seed, prog)
    res, tim = screen_chunked(scene, cands, op, certify=True, prog=prog)
    hist, refine_line = _demo_refine(scene, cands, op, res, prog)
    with prog.stage("plots", None):
        pngs = _demo_plots(args.out, scene, cands, op, res, hist)
    rows = _demo_rows(scene, name, op, cands, res, tim, t_ik, refine_line)
    rows += [("total", f"{time.perf_counter() - t_start:.1f} s"), (None, None), ("plots", None)]
    print(text_table(rows + [("", p) for p in pngs]))
    return 0


def _demo_refine(scene, cands, op, res, prog: Progress):
    """``(history, line)``: the demo's near misses (at most ``MAX_REFINE``, the closest to
    stable first) refined, their margin history (``None`` without near misses) and the
    summary's ``refine`` line."""
    near = np.flatnonzero((res.margin < 0) & (res.margin >= -NEAR_MISS))
    near = near[np.argsort(-res.margin[near])][:MAX_REFINE]
    if len(near) == 0:
        return None, "skipped (no near misses)"
    refine_out, t_ref = run_refine(scene, cands, op, near, prog)
    now = int(np.sum(refine_out.margin >= 0))
    line = (
        f"{t_ref:.1f} s for {len(near)} near misses ({REFINE_STEPS} steps): "
        f"{now}/{len(near)} now stable, median margin "
        f"{np.median(refine_out.initial_margin):+.3f} -> "
        f"{np.median(refine_out.margin):+.3f}"
    )
    return np.asarray(refine_out.history), line


def _demo_plots(out: str, scene, cands, op, res, hist) -> list:
    """The demo's PNG plots written in the folder ``out`` (margins, faces, force cone, and the
    refinement when ``hist`` is not ``None``): their paths."""
    from jaxstab.cli import plots

    pngs = [
        plots.margin_histogram(res.margin, res.stable, os.path.join(out, "margins.png")),
        plots.face_heatmap(
            scene, cands.grip_pos, cands.grip_rot, res.stable, os.path.join(out, "faces.png")
        ),
        plots.force_cone(op, os.path.join(out, "force_cone.png")),
    ]
    if hist is not None:
        pngs.append(plots.refinement_curves(hist, os.path.join(out, "refinement.png")))
    return pngs


def _worst_force_line(res) -> str:
    """The primitive force (or the apex) that is the worst for most failing candidates, and
    for how many; ``""`` when every candidate is stable."""
    wp = res.worst_primitive[~res.stable]
    if not wp.size:
        return ""
    vals, cnt = np.unique(wp, return_counts=True)
    j = int(np.argmax(cnt))
    name = "apex (weight alone)" if vals[j] < 0 else f"primitive {vals[j]}"
    return name + f" for {cnt[j]}/{wp.size} failing"


def _demo_rows(scene, name, op, cands, res, tim, t_ik, refine_line) -> list:
    """The rows of the demo's summary table up to its ``refine`` line: the scene, the device,
    the candidates and their verdicts, the timings."""
    q = quantile_values(res.margin)
    n_st = int(np.sum(res.stable))
    steady = tim["steady_per_candidate"]
    return [
        (
            f"jaxstab demo: the default scene, 2 x Panda holding a board, operation "
            f"{op_desc(name, op)}",
            None,
        ),
        (f"device: {device_line()}", None),
        (None, None),
        ("candidates requested", f"{cands.n_requested}"),
        (
            "candidates kept",
            f"{cands.n}  ({cands.n_dropped_ik} IK misses, "
            f"{cands.n_dropped_limits} joint-limit violations dropped)",
        ),
        ("stable (certified)", f"{n_st}  ({100 * n_st / max(cands.n, 1):.1f}%)"),
        (
            "colliding (arms, object, table)",
            "-" if cands.collision is None else f"{int(np.sum(cands.collision))}",
        ),
        ("margin min/10%/50%/90%/max", quantile_line(q)),
        (
            "near misses (-0.25 <= m < 0)",
            f"{int(np.sum((res.margin < 0) & (res.margin >= -NEAR_MISS)))}",
        ),
        ("most frequent worst force", _worst_force_line(res) or "-"),
        ("LPs solved", f"{res.n_lps}"),
        (None, None),
        ("timings", None),
        ("sampling + IK", f"{t_ik:.2f} s  ({cands.n_requested} grasps, {scene.k} arms)"),
        (
            "screening, first chunk",
            f"{tim['first']:.2f} s  (compile ~{tim['compile']:.2f} s + run; "
            f"chunks of {tim['chunk']})",
        ),
        (
            "screening, steady state",
            f"{steady * 1e6:.0f} us/candidate  "
            f"({1 / max(steady, 1e-12):.0f} candidates/s; one chunk of "
            f"{tim['chunk']} at a time, certification included: not the benchmark's "
            f"10,000-candidate figure)",
        ),
        ("refine", refine_line),
    ]


def cmd_screen(args, prog: Progress) -> int:
    checked_count("--n", args.n)
    npz, js = output_paths(args.out)
    if args.csv:
        writable_file(args.csv, "--csv")
    scene, name, op, _ = load_scene_operation(args.scene, args.operation)
    if getattr(scene, "environment", None) is not None:
        return _cmd_screen_at_once(args, prog, scene, name, op, npz, js)
    from jaxstab.cli.stream import stream_screen

    t_start = time.perf_counter()
    tot = stream_screen(scene, op, args.n, args.seed, certify=args.certify, prog=prog, npz=npz,
                        csv_path=args.csv, model=getattr(args, "model", None))  # fmt: skip
    c = tot["counts"]
    coll = (
        dict(colliding=tot["colliding"], stable_and_colliding=tot["stable_and_colliding"])
        if tot["collisions"]
        else None
    )
    summary = dict(
        scene=os.path.abspath(args.scene),
        operation=op_json(name, op),
        seed=args.seed,
        certify=bool(args.certify),
        candidates=dict(
            requested=c.drawn, kept=c.kept, dropped_ik=c.dropped_ik, dropped_limits=c.dropped_limits
        ),  # fmt: skip
        stable=tot["stable"],
        stable_fraction=tot["stable"] / c.kept,
        collisions=coll,
        margin_quantiles=tot["margin_quantiles"],
        status_counts=tot["status_counts"],
        settled_by_highs=tot["settled"],
        n_lps=tot["n_lps"],
        timings=dict(tot["timings"], total=time.perf_counter() - t_start),
        stream=tot["stream"],
        arrays=tot["arrays"],
        device=device_line(),
        versions=version_info(),
    )
    with open(js, "w") as f:
        json.dump(summary, f, indent=2)
    written = [npz, js] + ([args.csv] if args.csv else [])
    print_screen_summary(summary, name, op, args.certify, written)
    return 0


def _cmd_screen_at_once(args, prog, scene, name, op, npz, js) -> int:
    """``jaxstab screen`` of a scene with an environment: every candidate drawn first (its
    placements are drawn with the grips), then screened in chunks."""
    from jaxstab.cli.plots import grip_face_coordinates

    t_start = time.perf_counter()
    cands, t_ik = sample(scene, args.n, args.seed, prog)
    res, tim = screen_chunked(
        scene, cands, op, certify=args.certify, prog=prog, model=getattr(args, "model", None)
    )
    params = grip_face_coordinates(scene, cands.grip_pos, cands.grip_rot)

    arrays = screened_arrays(cands, params, res)
    arrays["forces"] = np.asarray(op.forces())
    coll = None if cands.collision is None else np.asarray(cands.collision, bool)
    if coll is not None:
        arrays["collision"] = coll
    np.savez(npz, **arrays)
    summary = dict(
        scene=os.path.abspath(args.scene),
        operation=op_json(name, op),
        seed=args.seed,
        certify=bool(args.certify),
        candidates=dict(
            requested=cands.n_requested,
            kept=cands.n,
            dropped_ik=cands.n_dropped_ik,
            dropped_limits=cands.n_dropped_limits,
        ),
        stable=int(np.sum(res.stable)),
        stable_fraction=float(np.mean(res.stable)),
        collisions=None
        if coll is None
        else dict(colliding=int(coll.sum()), stable_and_colliding=int(np.sum(coll & res.stable))),
        margin_quantiles=quantile_values(res.margin),
        status_counts=count_statuses(res.status),
        settled_by_highs=tim["settled"],
        n_lps=res.n_lps,
        timings=dict(
            sampling_ik=t_ik,
            screen_first_chunk=tim["first"],
            screen_compile=tim["compile"],
            screen_steady_per_candidate=tim["steady_per_candidate"],
            screen_total=tim["total"],
            total=time.perf_counter() - t_start,
        ),
        arrays={k: list(np.shape(v)) for k, v in arrays.items()},
        device=device_line(),
        versions=version_info(),
    )
    with open(js, "w") as f:
        json.dump(summary, f, indent=2)
    written = [npz, js]
    if args.csv:
        write_csv(args.csv, cands, res, params)
        written.append(args.csv)
    print_screen_summary(summary, name, op, args.certify, written)
    return 0


BENCHES = ("kinematics", "solver", "screening")


QUICK_ARGS = {
    "kinematics": ["--n", "2000", "--n-mjx", "50", "--n-c", "200", "--repeat", "2", "--skip", "pk"],
    "solver": ["--n", "500", "--subset", "100", "--peers", "jaxstab32,highs"],
    "screening": ["--n", "300", "--seq-n", "30", "--exact-n", "100"],
}


def find_benchmarks() -> Optional[str]:
    """The repository's ``benchmarks`` folder next to the package, or None (installed package)."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    folder = os.path.join(here, "benchmarks")
    if all(os.path.isfile(os.path.join(folder, f"{b}.py")) for b in BENCHES):
        return folder
    return None


def _last_line(text: str) -> str:
    lines = [l.strip() for l in text.strip().splitlines() if l.strip()]
    return lines[-1] if lines else ""


def cmd_bench(args, prog: Progress) -> int:
    only = BENCHES if not args.only else tuple(s.strip() for s in args.only.split(",") if s.strip())
    bad = [b for b in only if b not in BENCHES]
    if bad or not only:
        raise UsageError(
            f"--only: unknown benchmark {', '.join(bad) or repr(args.only)} "
            f"(choose from {', '.join(BENCHES)})"
        )
    folder = find_benchmarks()
    if folder is None:
        raise UsageError(
            "the benchmarks folder was not found: 'jaxstab bench' runs the "
            "scripts of a repository checkout (benchmarks/*.py next to the jaxstab "
            "package), and this is an installed package; clone the repository "
            "and install it with pip install -e ."
        )
    tmp = tempfile.mkdtemp(prefix="jaxstab-bench-") if args.quick else ""
    failed = []
    for b in only:
        cmd = [sys.executable, os.path.join(folder, f"{b}.py")]
        if args.quick:
            cmd += QUICK_ARGS[b] + ["--out", os.path.join(tmp, f"{b}.json")]
        print(
            f"==> {b}: {' '.join(os.path.basename(c) if i < 2 else c for i, c in enumerate(cmd))}",
            flush=True,
        )
        t0 = time.perf_counter()
        with prog.stage(f"benchmark {b}", None):
            p = subprocess.run(cmd, cwd=os.path.dirname(folder), capture_output=True, text=True)
        sys.stdout.write(p.stdout)
        if p.returncode != 0:
            # Its error output goes to a log file; the command ends with one error line.
            log = os.path.join(tempfile.mkdtemp(prefix="jaxstab-bench-log-"), f"{b}.log")
            with open(log, "w") as f:
                f.write(p.stderr)
            failed.append((b, p.returncode, _last_line(p.stderr), log))
            print(f"<== {b}: FAILED (exit {p.returncode})")
        else:
            print(f"<== {b}: {time.perf_counter() - t0:.1f} s")
        sys.stdout.flush()
    if args.quick:
        print(f"(--quick: small sizes; results written under {tmp}, benchmarks/results untouched)")
    if failed:
        what = "; ".join(
            f"{b} (exit {rc}: {last or 'no error output'}; log {log})"
            for b, rc, last, log in failed
        )
        raise UsageError(f"benchmark failed: {what}")
    return 0


PICTURE_TYPES = (".png", ".pdf", ".svg")


def _scene_file_extras(path: str, n_arms: int):
    """``(torque_sources, box_size)`` read from a scene file that ``load_scene`` accepted: the
    label ``"scene file (robot[i].torque_max)"`` for each robot table that sets
    ``torque_max`` (``None`` for the others: their limits come from the model file), and
    ``object.size`` (``None`` when absent)."""
    import tomllib

    with open(path, "rb") as f:
        data = tomllib.load(f)
    robots = data.get("robot", [])
    sources = tuple(
        f"scene file (robot[{i}].torque_max)" if isinstance(r, dict) and "torque_max" in r else None
        for i, r in enumerate(robots)
    )
    sources = (sources + (None,) * n_arms)[:n_arms]
    size = data.get("object", {}).get("size")
    return sources, (None if size is None else [float(x) for x in size])


def _checked_scene(args, prog: Progress):
    """``(scene, op_name, op, report, box_size)``: the scene file loaded and checked on
    ``--n`` grips drawn with ``--seed``."""
    import jax

    from jaxstab.scene_check import check_scene

    scene, name, op, _ = load_scene_operation(args.scene, args.operation)
    sources, size = _scene_file_extras(args.scene, scene.k)
    with prog.stage(f"checking {args.n} sampled grips (IK, screening)", None):
        report = check_scene(
            scene, args.n, jax.random.PRNGKey(args.seed), operation=op, torque_sources=sources
        )
    return scene, name, op, report, size


def cmd_check(args, prog: Progress) -> int:
    """``jaxstab check SCENE.toml``: what ``jaxstab.check_scene`` finds, printed; exit 0 even with
    warnings (they are printed), 2 for a bad scene file or argument."""
    checked_count("--n", args.n)
    scene, name, op, report, _ = _checked_scene(args, prog)
    print(f"{args.scene}: {scene.k} arm{'s' if scene.k > 1 else ''}, operation {op_desc(name, op)}")
    print(report)
    return 0


def cmd_show(args, prog: Progress) -> int:
    """``jaxstab show SCENE.toml --out scene.png``: a picture of the scene at its best sampled
    candidate (``jaxstab.cli.plots.scene_picture``), and the check's warnings."""
    from jaxstab.cli.plots import scene_picture

    checked_count("--n", args.n)
    ext = os.path.splitext(args.out)[1].lower()
    if ext not in PICTURE_TYPES:
        raise UsageError(
            f"--out: expected an image file name ending in "
            f"{', '.join(PICTURE_TYPES)}, got {args.out!r}"
        )
    writable_file(args.out, "--out")
    scene, name, op, report, size = _checked_scene(args, prog)
    best = report.best_candidate()
    margin = float(np.max(report.margins)) if report.margins.size else None
    stable = int(np.sum(report.margins >= 0))
    note = (
        f"operation {op_desc(name, op)}; {report.candidates.n} of {args.n} sampled grips "
        f"reachable, {stable} stable; the best drawn"
    )
    if report.warnings:
        note += (
            f"; {len(report.warnings)} warning{'s' if len(report.warnings) > 1 else ''} "
            f"(jaxstab check)"
        )
    with prog.stage("drawing", None):
        scene_picture(
            scene,
            args.out,
            best,
            operation=op,
            box_size=size,
            title=os.path.basename(args.scene),
            margin=margin,
            note=note,
            warnings=report.warnings,
        )
    what = (
        "the arms at their reference posture (no sampled grip was reachable)"
        if best is None
        else f"the best of {report.candidates.n} reachable sampled candidates, margin {margin:+.3f}"
    )
    print(f"wrote {args.out}: {what}")
    for w in report.warnings:
        print(f"warning: {w}")
    return 0
