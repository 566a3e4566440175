"""The steps the commands share: argument and path checks, loading a scene, sampling, screening
in chunks with progress, settling certified verdicts, summaries."""

from __future__ import annotations

import math
import os
import platform
import tempfile
import time
from typing import Optional

import numpy as np

from jaxstab.defaults import CLI_SCREEN_CHUNK
from jaxstab.cli.progress import Progress, UsageError

NEAR_MISS = 0.25  # demo: candidates with -NEAR_MISS <= margin < 0 are near misses


MAX_REFINE = 64  # demo: at most this many near misses are refined


REFINE_STEPS = 60  # demo: optimizer steps of the refinement


SCREEN_CHUNK = CLI_SCREEN_CHUNK  # candidates per screening call (jaxstab.defaults)


def checked_count(option: str, value: int, lo: int = 1) -> int:
    """``value`` when ``>= lo``, else a UsageError naming ``option``."""
    if value < lo:
        want = "a positive integer" if lo == 1 else f"an integer >= {lo}"
        raise UsageError(f"{option}: expected {want}, got {value}")
    return value


def writable_file(path: str, option: str) -> str:
    """``path`` when a file can be written there (its folder is created), else a UsageError.

    Tried for real (a temporary file next to it, or opening an existing file for appending),
    so that permissions, read-only file systems and file-for-folder mistakes are all caught
    before any work is done.
    """
    if os.path.isdir(path):
        raise UsageError(f"{option}: {path} is a folder; expected a file name")
    folder = os.path.dirname(os.path.abspath(path))
    _no_file_above(folder, path, option)
    try:
        os.makedirs(folder, exist_ok=True)
        if os.path.exists(path):
            with open(path, "ab"):
                pass
        else:
            with tempfile.NamedTemporaryFile(dir=folder, prefix=".jaxstab-write-test-"):
                pass
    except OSError as e:
        raise UsageError(f"{option}: cannot write {path}: {e.strerror or e}") from None
    return path


def _no_file_above(folder: str, path: str, option: str) -> None:
    """UsageError when the nearest existing ancestor of ``folder`` is a file, not a folder."""
    f = folder
    while f and not os.path.exists(f) and os.path.dirname(f) != f:
        f = os.path.dirname(f)
    if os.path.exists(f) and not os.path.isdir(f):
        raise UsageError(f"{option}: cannot write {path}: {f} is a file, not a folder")


def writable_folder(folder: str, option: str) -> str:
    """``folder`` when files can be written in it (it is created), else a UsageError."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise UsageError(f"{option}: {folder} is a file; expected a folder")
    _no_file_above(os.path.abspath(folder), folder, option)
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".jaxstab-write-test-"):
            pass
    except OSError as e:
        raise UsageError(f"{option}: cannot write in {folder}: {e.strerror or e}") from None
    return folder


def output_paths(out: str, option: str = "--out") -> tuple[str, str]:
    """``(npz, json)`` written for ``--out``: ``out`` (``.npz`` added if missing) and the
    summary with the same stem; both checked writable."""
    if os.path.isdir(out):
        raise UsageError(
            f"{option}: {out} is a folder; expected a file name such as "
            f"{os.path.join(out, 'results.npz')}"
        )
    npz = out if out.endswith(".npz") else out + ".npz"
    js = os.path.splitext(npz)[0] + ".json"
    return writable_file(npz, option), writable_file(js, f"{option} (its .json summary)")


def status_name(code) -> str:
    """``jaxstab.Status`` name of a status code (``"CONVERGED"``, ``"CERTIFIED"``, ...)."""
    from jaxstab.solvers.status import name

    return name(code)


def count_statuses(status) -> dict:
    vals, cnt = np.unique(np.asarray(status), return_counts=True)
    return {status_name(v): int(c) for v, c in zip(vals, cnt)}


def device_line() -> str:
    import jax

    d = jax.devices()
    dt = "float64" if jax.config.read("jax_enable_x64") else "float32"
    return f"{d[0].platform} ({d[0].device_kind}) x{len(d)}, {dt}"


def load_scene_operation(path: str, operation: Optional[str]):
    """``(scene, op_name, operation, all_ops)`` from a scene file; UsageError on problems."""
    from jaxstab.io.scenefile import SceneFileError, load_scene

    try:
        scene, ops = load_scene(path)
    except SceneFileError as e:
        raise UsageError(str(e)) from None
    if operation is None:
        name = next(iter(ops))
    elif operation not in ops:
        raise UsageError(
            f"{path}: key 'operation': no operation named {operation!r} "
            f"(names: {', '.join(repr(n) for n in ops)})"
        )
    else:
        name = operation
    return scene, name, ops[name], ops


def sample(scene, n: int, seed: int, prog: Progress):
    import jax

    t0 = time.perf_counter()
    with prog.stage("sampling + IK", None):
        cands = scene.sample_candidates(n, jax.random.PRNGKey(seed))
    return cands, time.perf_counter() - t0


# Statuses whose margin is only a bound of the exact one (a feasible point, or the last finite
# iterate): a certified screen settles these candidates with HiGHS (settle_certified).
_BOUND_STATUSES = ("MAX_ITERATIONS", "RANK_DEFICIENT", "NUMERICAL_ERROR")


def settle_certified(scene, cands, op, res):
    """Exact answers for the candidates of a certified screen whose status is still a bound.

    ``certify=True`` re-solves with HiGHS every LP whose verdict is in doubt, but a candidate
    keeps the status of an LP that was not in doubt (a margin ``>= tolerance`` that stopped at
    ``MAX_ITERATIONS`` is feasible, so stable, but only a lower bound). Those candidates (any
    status in ``_BOUND_STATUSES``) get all their LPs (every force, and the apex for a conic
    operation) solved by HiGHS: their margins become exact and their status ``CERTIFIED``
    (``INFEASIBLE`` where HiGHS proves an LP infeasible). Where HiGHS fails, the candidate is
    left as it was.

    Returns:
      ``(result, settled)``: the updated :class:`~jaxstab.ScreenResult` and how many
      candidates were settled.
    """
    import dataclasses

    import jax

    from jaxstab import Status
    from jaxstab.problems.operations import ConicOperation
    from jaxstab.problems.grasp import problems_from_arrays
    from jaxstab.solvers.reference.highs import INFEASIBLE as H_INFEASIBLE
    from jaxstab.solvers.reference.highs import OPTIMAL as H_OPTIMAL
    from jaxstab.solvers.reference.highs import highs_margin

    codes = [int(Status[s]) for s in _BOUND_STATUSES]
    idx = np.flatnonzero(np.isin(res.status, codes))
    if idx.size == 0:
        return res, 0
    conic = isinstance(op, ConicOperation)
    wall = scene.external_wrenches(op)  # (P, 6)
    if conic:
        wall = np.concatenate([wall, scene.weight_wrench()[None]])  # + the apex
    m = idx.size
    pad = 64 * -(-m // 64)  # a few padded sizes: few compilations
    take = np.concatenate([idx, np.full(pad - m, idx[-1])])
    prob = problems_from_arrays(scene.candidate_arrays(cands[take]), wall, scene.limits())
    prob = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64)[:m], prob)
    h = highs_margin(prob, duals=False)  # batch (m, Q)
    solved = np.all((h.status == H_OPTIMAL) | (h.status == H_INFEASIBLE), axis=1)
    rows, hs = idx[solved], h.status[solved]
    lowest = np.finfo(np.asarray(res.margin).dtype).min
    hm = np.where(hs == H_INFEASIBLE, lowest, np.maximum(h.margin[solved], lowest))
    margin, status, stable = res.margin.copy(), res.status.copy(), res.stable.copy()
    per, apex, wp = res.per_primitive.copy(), res.apex_margin.copy(), res.worst_primitive.copy()
    infeasible = np.any(hs == H_INFEASIBLE, axis=1)
    margin[rows] = hm.min(axis=1)
    status[rows] = np.where(infeasible, int(Status.INFEASIBLE), int(Status.CERTIFIED))
    stable[rows] = (hm.min(axis=1) >= 0) & ~infeasible
    P = per.shape[1]
    per[rows] = hm[:, :P]
    wp[rows] = np.argmin(hm[:, :P], axis=1)
    if conic:
        apex[rows] = hm[:, P]
        wp[rows] = np.where(hm[:, P] < hm[:, :P].min(axis=1), -1, wp[rows])
    out = dataclasses.replace(
        res,
        margin=margin,
        stable=stable,
        status=status,
        per_primitive=per,
        apex_margin=apex,
        worst_primitive=wp,
    )
    return out, int(rows.size)


def screen_chunked(
    scene, cands, op, *, certify: bool, prog: Progress, chunk: int = SCREEN_CHUNK, model=None,
    rerun: bool = True,
):  # fmt: skip
    """:func:`jaxstab.screen` chunk by chunk (progress, one compilation), with timings.

    Every chunk has the same size (the last is padded by repeating its last candidate), so the
    solver compiles once, in the first chunk. With ``certify``, the candidates whose status is
    still a bound are then settled by HiGHS (:func:`settle_certified`). Returns
    ``(result, timing)`` with timing keys ``first`` (first chunk: compile + run),
    ``steady_per_candidate`` (the other chunks, or a rerun of the only one), ``compile``
    (first minus its steady-state share), ``settled`` (candidates settled by HiGHS) and
    ``total``; ``rerun=False`` skips the rerun of a single chunk (its steady state is then its
    own time).
    """
    from jaxstab.screening import ScreenResult, screen

    n = cands.n
    t_all = time.perf_counter()
    if n == 0:
        raise UsageError("no candidate survived IK: nothing to screen")
    if getattr(scene, "environment", None) is not None:
        # as many candidates as fill the native contact solver's padded batch (a power of two)
        # with their problems (the forces and the apex): 455 of 9 forces, not 512 (8192)
        from jaxstab.environment_screening import default_chunk
        from jaxstab.problems.operations import ConicOperation

        q = op.n_forces + int(isinstance(op, ConicOperation))  # (and the apex)
        chunk = min(chunk, default_chunk(q) * chunk // 2048 or 1)
    size = n if n <= chunk else chunk
    parts, times = [], []
    with prog.stage("screening", total=n) as st:
        for c0 in range(0, n, size):
            c1 = min(n, c0 + size)
            m = c1 - c0
            idx = np.concatenate([np.arange(c0, c1), np.full(size - m, c1 - 1)])
            sub = cands if (c0 == 0 and c1 == n) else cands[idx]
            t0 = time.perf_counter()
            r = screen(scene, sub, op, certify=certify, progress=False, model=model)
            times.append(time.perf_counter() - t0)
            parts.append((r, m))
            st.update(c1)
        rerun_t = 0.0
        if len(parts) == 1 and rerun:  # steady state of the only chunk: run it again
            t0 = time.perf_counter()
            screen(scene, sub, op, certify=certify, progress=False, model=model)
            rerun_t = time.perf_counter() - t0
    steady_chunk = float(np.median(times[1:])) if len(times) > 1 else (rerun_t or times[0])
    per_cand = steady_chunk / size
    cat = lambda f: np.concatenate([getattr(r, f)[:m] for r, m in parts])
    tim = {k: sum(r.timings.get(k, 0.0) for r, _ in parts) for k in parts[0][0].timings}
    res = ScreenResult(
        margin=cat("margin"),
        stable=cat("stable"),
        per_primitive=cat("per_primitive"),
        worst_primitive=cat("worst_primitive"),
        apex_margin=cat("apex_margin"),
        status=cat("status"),
        timings=tim,
        n_lps=int(sum(r.n_lps * m / size for r, m in parts)),
        early_stop=False,
        robust="polyhedral",
    )
    settled = 0
    if certify and getattr(scene, "environment", None) is None:  # (grasp LPs only)
        res, settled = settle_certified(scene, cands, op, res)
    timing = dict(
        first=times[0],
        compile=max(0.0, times[0] - steady_chunk),
        steady_per_candidate=per_cand,
        chunk=size,
        chunks=len(times),
        settled=settled,
        total=time.perf_counter() - t_all,
    )
    return res, timing


def quantile_values(m) -> dict:
    m = np.asarray(m, np.float64)
    m = m[np.isfinite(m)]
    if m.size == 0:
        return {}
    qs = dict(min=0.0, p10=0.1, p50=0.5, p90=0.9, max=1.0)
    return {k: float(np.quantile(m, q)) for k, q in qs.items()}


def quantile_line(q: dict) -> str:
    return " / ".join(f"{q[k]:+.3f}" for k in ("min", "p10", "p50", "p90", "max"))


def op_desc(name, op) -> str:
    from jaxstab.problems.operations import ConicOperation

    if isinstance(op, ConicOperation):
        return (
            f"'{name}' (conic: up to {op.magnitude:g} N within {math.degrees(op.half_angle):g} "
            f"deg of {np.round(op.axis, 3).tolist()}, {op.n_primitives} primitives)"
        )
    return f"'{name}' (idealized: {np.round(op.force, 3).tolist()} N)"


def op_json(name, op) -> dict:
    from jaxstab.problems.operations import ConicOperation

    if isinstance(op, ConicOperation):
        return dict(
            name=name,
            type="conic",
            point=op.point.tolist(),
            axis=op.axis.tolist(),
            magnitude=op.magnitude,
            half_angle_deg=math.degrees(op.half_angle),
            n_primitives=op.n_primitives,
        )
    return dict(name=name, type="idealized", point=op.point.tolist(), force=op.force.tolist())


def version_info() -> dict:
    import jax

    import jaxstab

    return dict(jaxstab=jaxstab.__version__, jax=jax.__version__, python=platform.python_version())


def text_table(rows) -> str:
    w = max(len(k) for k, v in rows if k and v is not None) + 2
    out = []
    for k, v in rows:
        if k is None:
            out.append("-" * (w + 40))
        elif v is None:
            out.append(k)
        else:
            out.append(f"  {k:<{w}}{v}")
    return "\n".join(out)


def run_refine(scene, cands, op, idx, prog, steps: int = REFINE_STEPS):
    """Refines candidates ``idx`` with :func:`jaxstab.refine`.

    Returns ``(result, seconds)``; ``result.history`` is ``(steps + 1, m)`` (the smooth lower
    bound of the margin at every iterate), ``result.margin`` the exact final margins.
    """
    import jaxstab

    t0 = time.perf_counter()
    with prog.stage(f"refining {len(idx)} near misses", None):
        out = jaxstab.refine(scene, cands[np.asarray(idx)], op, steps=steps, progress=False)
    return out, time.perf_counter() - t0


def print_screen_summary(summary: dict, name, op, certify: bool, written, processes=None) -> None:
    """The result lines of ``jaxstab screen`` from its JSON ``summary``: kept and stable
    candidates, the collisions (when the summary counts them), the margin quantiles and the
    files ``written``. ``processes``: the process count of a distributed screen (added to the
    first line). Printed even with --quiet, which silences progress."""
    q, cand = summary["margin_quantiles"], summary["candidates"]
    line = (
        f"{cand['kept']}/{cand['requested']} candidates kept; {summary['stable']} stable "
        f"({100 * summary['stable_fraction']:.1f}%) under {op_desc(name, op)}"
        f"{'' if certify else ' (not certified)'}"
    )
    if processes is not None:
        line += f"; {processes} process{'es' if processes > 1 else ''}"
    print(line)
    if summary.get("collisions") is not None:
        c = summary["collisions"]
        print(
            f"collisions: {c['colliding']} of {cand['kept']} candidates put an arm through the "
            f"object, another arm, the base plane or the environment "
            f"({c['stable_and_colliding']} of them stable; arrays: collision)"
        )
    if q:
        print("margin min/10%/50%/90%/max: " + quantile_line(q))
    print("wrote " + ", ".join(written))
