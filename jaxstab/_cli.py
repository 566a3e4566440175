"""The ``jaxstab`` command line: ``demo``, ``screen``, ``refine``, ``check``, ``show``, ``bench``.

Run ``jaxstab --help`` (or ``python -m jaxstab --help``). Exit codes: 0 success; 2 bad usage
(bad arguments, an output path that cannot be written, a missing or bad scene file, a
``--from`` file that does not fit the scene) or a failed benchmark, with one ``error: ...`` line
on stderr and no traceback. Arguments and output paths are checked before any work starts.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from typing import Optional

import numpy as np

NEAR_MISS = 0.25          # demo: candidates with -NEAR_MISS <= margin < 0 are near misses
MAX_REFINE = 64           # demo: at most this many near misses are refined
REFINE_STEPS = 60         # demo: optimizer steps of the refinement
SCREEN_CHUNK = 512        # candidates per screening call: progress per chunk, one compilation


class UsageError(Exception):
    """A problem with the command line or a scene file: printed as ``error: ...``, exit 2."""


# --------------------------------------------------------------------------------- progress

class Progress:
    """Progress of long steps on stderr: a bar on a terminal, plain lines otherwise, or nothing.

    ``with progress.stage("screening", total=n) as st: ... st.update(done)``. On a terminal a
    thread redraws the bar (or a spinner when ``total`` is None) with the elapsed time, so that
    long compilations show that work is going on. Off a terminal: one line when a stage starts,
    a line per update at most every ``every`` seconds, one when it ends.
    """

    def __init__(self, enabled: bool = True, stream=None, every: float = 2.0):
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every = every

    def note(self, text: str):
        if self.enabled:
            print(text, file=self.stream, flush=True)

    @contextlib.contextmanager
    def stage(self, label: str, total: Optional[int] = None):
        st = _Stage(self, label, total)
        st.start()
        try:
            yield st
        finally:
            st.stop()


class _Stage:
    _SPIN = "|/-\\"

    def __init__(self, prog: Progress, label: str, total):
        self.p, self.label, self.total = prog, label, total
        self.done = 0
        self.t0 = time.perf_counter()
        self.last_line = self.t0
        self._stop = threading.Event()
        self._thread = None
        self._lock = threading.Lock()

    def start(self):
        if not self.p.enabled:
            return
        if self.p.tty:
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()
        else:
            what = f" ({self.total})" if self.total else ""
            self.p.note(f"{self.label}{what} ...")

    def update(self, done: int):
        self.done = done
        if self.p.enabled and not self.p.tty:
            now = time.perf_counter()
            if now - self.last_line >= self.p.every and self.total:
                self.last_line = now
                self.p.note(f"{self.label}: {done}/{self.total} "
                            f"({100 * done / self.total:.0f}%), {now - self.t0:.1f} s")

    def _render(self, final=False) -> str:
        el = time.perf_counter() - self.t0
        if self.total:
            frac = min(1.0, self.done / self.total)
            w = 28
            fill = int(round(frac * w))
            bar = "#" * fill + "-" * (w - fill)
            return f"\r{self.label:<24} [{bar}] {100 * frac:3.0f}% {self.done}/{self.total} {el:6.1f} s"
        spin = " " if final else self._SPIN[int(el * 5) % 4]
        return f"\r{self.label:<24} {spin} {el:6.1f} s"

    def _loop(self):
        while not self._stop.wait(0.2):
            with self._lock:
                self.p.stream.write(self._render())
                self.p.stream.flush()

    def stop(self):
        el = time.perf_counter() - self.t0
        if not self.p.enabled:
            return
        if self.p.tty:
            self._stop.set()
            if self._thread is not None:
                self._thread.join()
            if self.total:
                self.done = max(self.done, self.total) if self.done else self.done
            with self._lock:
                self.p.stream.write(self._render(final=True) + "  done\n")
                self.p.stream.flush()
        else:
            self.p.note(f"{self.label}: done in {el:.1f} s")


# --------------------------------------------------------------------------------- checks

def _count(option: str, value: int, lo: int = 1) -> int:
    """``value`` when ``>= lo``, else a UsageError naming ``option``."""
    if value < lo:
        want = "a positive integer" if lo == 1 else f"an integer >= {lo}"
        raise UsageError(f"{option}: expected {want}, got {value}")
    return value


def _writable_file(path: str, option: str) -> str:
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


def _writable_folder(folder: str, option: str) -> str:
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


def _output_paths(out: str, option: str = "--out") -> tuple[str, str]:
    """``(npz, json)`` written for ``--out``: ``out`` (``.npz`` added if missing) and the
    summary with the same stem; both checked writable."""
    if os.path.isdir(out):
        raise UsageError(f"{option}: {out} is a folder; expected a file name such as "
                         f"{os.path.join(out, 'results.npz')}")
    npz = out if out.endswith(".npz") else out + ".npz"
    js = os.path.splitext(npz)[0] + ".json"
    return _writable_file(npz, option), _writable_file(js, f"{option} (its .json summary)")


def _status_name(code) -> str:
    """``jaxstab.Status`` name of a status code (``"CONVERGED"``, ``"CERTIFIED"``, ...)."""
    from jaxstab import Status
    try:
        return Status(int(code)).name
    except ValueError:
        return str(int(code))


def _status_counts(status) -> dict:
    vals, cnt = np.unique(np.asarray(status), return_counts=True)
    return {_status_name(v): int(c) for v, c in zip(vals, cnt)}


# --------------------------------------------------------------------------------- pipeline

def _device_line() -> str:
    import jax
    d = jax.devices()
    dt = "float64" if jax.config.read("jax_enable_x64") else "float32"
    return f"{d[0].platform} ({d[0].device_kind}) x{len(d)}, {dt}"


def _load(path: str, operation: Optional[str]):
    """``(scene, op_name, operation, all_ops)`` from a scene file; UsageError on problems."""
    from jaxstab._scenefile import SceneFileError, load_scene
    try:
        scene, ops = load_scene(path)
    except SceneFileError as e:
        raise UsageError(str(e)) from None
    if operation is None:
        name = next(iter(ops))
    elif operation not in ops:
        raise UsageError(f"{path}: key 'operation': no operation named {operation!r} "
                         f"(names: {', '.join(repr(n) for n in ops)})")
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
    from jaxstab._highs import INFEASIBLE as H_INFEASIBLE
    from jaxstab._highs import OPTIMAL as H_OPTIMAL
    from jaxstab._highs import highs_margin
    from jaxstab._operations import ConicOperation
    from jaxstab._scene import problems_from_arrays

    codes = [int(Status[s]) for s in _BOUND_STATUSES]
    idx = np.flatnonzero(np.isin(res.status, codes))
    if idx.size == 0:
        return res, 0
    conic = isinstance(op, ConicOperation)
    wall = scene.external_wrenches(op)                              # (P, 6)
    if conic:
        wall = np.concatenate([wall, scene.weight_wrench()[None]])  # + the apex
    m = idx.size
    pad = 64 * -(-m // 64)             # a few padded sizes: few compilations
    take = np.concatenate([idx, np.full(pad - m, idx[-1])])
    prob = problems_from_arrays(scene.candidate_arrays(cands[take]), wall, scene.limits())
    prob = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64)[:m], prob)
    h = highs_margin(prob, duals=False)                             # batch (m, Q)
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
    out = dataclasses.replace(res, margin=margin, stable=stable, status=status,
                              per_primitive=per, apex_margin=apex, worst_primitive=wp)
    return out, int(rows.size)


def screen_chunked(scene, cands, op, *, certify: bool, prog: Progress, chunk: int = SCREEN_CHUNK):
    """:func:`jaxstab.screen` chunk by chunk (progress, one compilation), with timings.

    Every chunk has the same size (the last is padded by repeating its last candidate), so the
    solver compiles once, in the first chunk. With ``certify``, the candidates whose status is
    still a bound are then settled by HiGHS (:func:`settle_certified`). Returns
    ``(result, timing)`` with timing keys ``first`` (first chunk: compile + run),
    ``steady_per_candidate`` (the other chunks, or a rerun of the only one), ``compile``
    (first minus its steady-state share), ``settled`` (candidates settled by HiGHS) and
    ``total``.
    """
    from jaxstab._screen import ScreenResult, screen

    n = cands.n
    t_all = time.perf_counter()
    if n == 0:
        raise UsageError("no candidate survived IK: nothing to screen")
    size = n if n <= chunk else chunk
    parts, times = [], []
    with prog.stage("screening", total=n) as st:
        for c0 in range(0, n, size):
            c1 = min(n, c0 + size)
            m = c1 - c0
            idx = np.concatenate([np.arange(c0, c1), np.full(size - m, c1 - 1)])
            sub = cands if (c0 == 0 and c1 == n) else cands[idx]
            t0 = time.perf_counter()
            r = screen(scene, sub, op, certify=certify, progress=False)
            times.append(time.perf_counter() - t0)
            parts.append((r, m))
            st.update(c1)
        rerun = 0.0
        if len(parts) == 1:   # steady state of the only chunk: run it again (compiled now)
            t0 = time.perf_counter()
            screen(scene, sub, op, certify=certify, progress=False)
            rerun = time.perf_counter() - t0
    steady_chunk = float(np.median(times[1:])) if len(times) > 1 else rerun
    per_cand = steady_chunk / size
    cat = lambda f: np.concatenate([getattr(r, f)[:m] for r, m in parts])
    tim = {k: sum(r.timings.get(k, 0.0) for r, _ in parts) for k in parts[0][0].timings}
    res = ScreenResult(margin=cat("margin"), stable=cat("stable"),
                       per_primitive=cat("per_primitive"), worst_primitive=cat("worst_primitive"),
                       apex_margin=cat("apex_margin"), status=cat("status"), timings=tim,
                       n_lps=int(sum(r.n_lps * m / size for r, m in parts)),
                       early_stop=False, robust="polyhedral")
    settled = 0
    if certify:
        res, settled = settle_certified(scene, cands, op, res)
    timing = dict(first=times[0], compile=max(0.0, times[0] - steady_chunk),
                  steady_per_candidate=per_cand, chunk=size, chunks=len(times),
                  settled=settled, total=time.perf_counter() - t_all)
    return res, timing


def _quantiles(m) -> dict:
    m = np.asarray(m, np.float64)
    m = m[np.isfinite(m)]
    if m.size == 0:
        return {}
    qs = dict(min=0.0, p10=0.1, p50=0.5, p90=0.9, max=1.0)
    return {k: float(np.quantile(m, q)) for k, q in qs.items()}


def _quantile_line(q: dict) -> str:
    return " / ".join(f"{q[k]:+.3f}" for k in ("min", "p10", "p50", "p90", "max"))


def _op_desc(name, op) -> str:
    from jaxstab._operations import ConicOperation
    if isinstance(op, ConicOperation):
        return (f"'{name}' (conic: up to {op.magnitude:g} N within {math.degrees(op.half_angle):g} "
                f"deg of {np.round(op.axis, 3).tolist()}, {op.n_primitives} primitives)")
    return f"'{name}' (idealized: {np.round(op.force, 3).tolist()} N)"


def _op_json(name, op) -> dict:
    from jaxstab._operations import ConicOperation
    if isinstance(op, ConicOperation):
        return dict(name=name, type="conic", point=op.point.tolist(), axis=op.axis.tolist(),
                    magnitude=op.magnitude, half_angle_deg=math.degrees(op.half_angle),
                    n_primitives=op.n_primitives)
    return dict(name=name, type="idealized", point=op.point.tolist(), force=op.force.tolist())


def _versions() -> dict:
    import jax

    import jaxstab
    return dict(jaxstab=jaxstab.__version__, jax=jax.__version__,
                python=platform.python_version())


def _table(rows) -> str:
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


def _run_refine(scene, cands, op, idx, prog, steps: int = REFINE_STEPS):
    """Refines candidates ``idx`` with :func:`jaxstab.refine`.

    Returns ``(result, seconds)``; ``result.history`` is ``(steps + 1, m)`` (the smooth lower
    bound of the margin at every iterate), ``result.margin`` the exact final margins.
    """
    import jaxstab
    t0 = time.perf_counter()
    with prog.stage(f"refining {len(idx)} near misses", None):
        out = jaxstab.refine(scene, cands[np.asarray(idx)], op, steps=steps, progress=False)
    return out, time.perf_counter() - t0


# --------------------------------------------------------------------------------- commands

def cmd_demo(args, prog: Progress) -> int:
    from jaxstab import _plots
    from jaxstab._scenefile import default_scene_path

    _count("--n", args.n)
    _writable_folder(args.out, "--out")
    t_start = time.perf_counter()
    path = default_scene_path()
    with prog.stage("loading scene", None):
        import jax  # noqa: F401  (counted in the load time)
        scene, name, op, _ = _load(path, None)
    cands, t_ik = sample(scene, args.n, args.seed, prog)
    res, tim = screen_chunked(scene, cands, op, certify=True, prog=prog)

    near = np.flatnonzero((res.margin < 0) & (res.margin >= -NEAR_MISS))
    near = near[np.argsort(-res.margin[near])][:MAX_REFINE]
    hist = None
    if len(near) == 0:
        refine_line = "skipped (no near misses)"
    else:
        refine_out, t_ref = _run_refine(scene, cands, op, near, prog)
        hist = np.asarray(refine_out.history)
        now = int(np.sum(refine_out.margin >= 0))
        refine_line = (f"{t_ref:.1f} s for {len(near)} near misses ({REFINE_STEPS} steps): "
                       f"{now}/{len(near)} now stable, median margin "
                       f"{np.median(refine_out.initial_margin):+.3f} -> "
                       f"{np.median(refine_out.margin):+.3f}")

    with prog.stage("plots", None):
        pngs = [
            _plots.margin_histogram(res.margin, res.stable, os.path.join(args.out, "margins.png")),
            _plots.face_heatmap(scene, cands.grip_pos, cands.grip_rot, res.stable,
                                os.path.join(args.out, "faces.png")),
            _plots.force_cone(op, os.path.join(args.out, "force_cone.png")),
        ]
        if hist is not None:
            pngs.append(_plots.refinement_curves(hist, os.path.join(args.out, "refinement.png")))

    q = _quantiles(res.margin)
    n_st = int(np.sum(res.stable))
    unstable = ~res.stable
    wp = res.worst_primitive[unstable]
    worst = ""
    if wp.size:
        vals, cnt = np.unique(wp, return_counts=True)
        j = int(np.argmax(cnt))
        worst = ("apex (weight alone)" if vals[j] < 0 else f"primitive {vals[j]}") + \
            f" for {cnt[j]}/{wp.size} failing"
    rows = [
        (f"jaxstab demo: the default scene, 2 x Panda holding a board, operation "
         f"{_op_desc(name, op)}", None),
        (f"device: {_device_line()}", None),
        (None, None),
        ("candidates requested", f"{cands.n_requested}"),
        ("candidates kept", f"{cands.n}  ({cands.n_dropped_ik} IK misses, "
                            f"{cands.n_dropped_limits} joint-limit violations dropped)"),
        ("stable (certified)", f"{n_st}  ({100 * n_st / max(cands.n, 1):.1f}%)"),
        ("margin min/10%/50%/90%/max", _quantile_line(q)),
        ("near misses (-0.25 <= m < 0)", f"{int(np.sum((res.margin < 0) & (res.margin >= -NEAR_MISS)))}"),
        ("most frequent worst force", worst or "-"),
        ("LPs solved", f"{res.n_lps}"),
        (None, None),
        ("timings", None),
        ("sampling + IK", f"{t_ik:.2f} s  ({cands.n_requested} grasps, {scene.k} arms)"),
        ("screening, first chunk", f"{tim['first']:.2f} s  (compile ~{tim['compile']:.2f} s + run; "
                                   f"chunks of {tim['chunk']})"),
        ("screening, steady state", f"{tim['steady_per_candidate'] * 1e6:.0f} us/candidate  "
                                    f"({1 / max(tim['steady_per_candidate'], 1e-12):.0f} candidates/s)"),
        ("refine", refine_line),
        ("total", f"{time.perf_counter() - t_start:.1f} s"),
        (None, None),
        ("plots", None),
    ] + [("", p) for p in pngs]
    print(_table(rows))
    return 0


def _candidate_columns(cands, params) -> tuple[list, list]:
    """CSV header and per-candidate cells of the grips: per arm ``a, b, roll`` on its face,
    the grip point and the joint angles."""
    k = params.shape[1]
    head = []
    for i in range(k):
        head += [f"arm{i}_{c}" for c in ("a", "b", "roll")]
        head += [f"arm{i}_grip_{c}" for c in "xyz"]
        head += [f"arm{i}_q{j}" for j in range(np.shape(cands.q[i])[1])]
    gp = np.asarray(cands.grip_pos)
    qs = [np.asarray(q) for q in cands.q]
    cells = []
    for c in range(cands.n):
        row = []
        for i in range(k):
            row += [f"{x:.6g}" for x in params[c, i]]
            row += [f"{x:.6g}" for x in gp[c, i]]
            row += [f"{x:.6g}" for x in qs[i][c]]
        cells.append(row)
    return head, cells


def _candidate_arrays(cands, params) -> dict:
    arrays = {f"q_{i}": np.asarray(qi) for i, qi in enumerate(cands.q)}
    arrays.update(grip_pos=np.asarray(cands.grip_pos), grip_rot=np.asarray(cands.grip_rot),
                  grip_params=np.asarray(params))
    return arrays


def cmd_screen(args, prog: Progress) -> int:
    from jaxstab._plots import grip_face_coordinates

    _count("--n", args.n)
    npz, js = _output_paths(args.out)
    if args.csv:
        _writable_file(args.csv, "--csv")
    scene, name, op, _ = _load(args.scene, args.operation)
    t_start = time.perf_counter()
    cands, t_ik = sample(scene, args.n, args.seed, prog)
    res, tim = screen_chunked(scene, cands, op, certify=args.certify, prog=prog)
    params = grip_face_coordinates(scene, cands.grip_pos, cands.grip_rot)

    arrays = _candidate_arrays(cands, params)
    arrays.update(margin=res.margin, stable=res.stable,
                  per_primitive=res.per_primitive, worst_primitive=res.worst_primitive,
                  apex_margin=res.apex_margin, status=res.status,
                  forces=np.asarray(op.forces()))
    np.savez(npz, **arrays)
    summary = dict(
        scene=os.path.abspath(args.scene), operation=_op_json(name, op), seed=args.seed,
        certify=bool(args.certify),
        candidates=dict(requested=cands.n_requested, kept=cands.n,
                        dropped_ik=cands.n_dropped_ik, dropped_limits=cands.n_dropped_limits),
        stable=int(np.sum(res.stable)),
        stable_fraction=float(np.mean(res.stable)),
        margin_quantiles=_quantiles(res.margin),
        status_counts=_status_counts(res.status),
        settled_by_highs=tim["settled"],
        n_lps=res.n_lps,
        timings=dict(sampling_ik=t_ik, screen_first_chunk=tim["first"],
                     screen_compile=tim["compile"],
                     screen_steady_per_candidate=tim["steady_per_candidate"],
                     screen_total=tim["total"], total=time.perf_counter() - t_start),
        arrays={k: list(np.shape(v)) for k, v in arrays.items()},
        device=_device_line(),
        versions=_versions(),
    )
    with open(js, "w") as f:
        json.dump(summary, f, indent=2)
    written = [npz, js]
    if args.csv:
        _write_csv(args.csv, cands, res, params)
        written.append(args.csv)
    # the result summary is printed even with --quiet (that silences progress)
    q = summary["margin_quantiles"]
    print(f"{cands.n}/{cands.n_requested} candidates kept; {summary['stable']} stable "
          f"({100 * summary['stable_fraction']:.1f}%) under {_op_desc(name, op)}"
          f"{'' if args.certify else ' (not certified)'}")
    if q:
        print("margin min/10%/50%/90%/max: " + _quantile_line(q))
    print("wrote " + ", ".join(written))
    return 0


def _write_csv(path, cands, res, params):
    P = res.per_primitive.shape[1]
    head = ["index", "stable", "margin", "status", "worst_primitive", "apex_margin"]
    head += [f"prim_{j}" for j in range(P)]
    grip_head, grip_cells = _candidate_columns(cands, params)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head + grip_head)
        for c in range(cands.n):
            row = [c, int(res.stable[c]), f"{res.margin[c]:.6g}", _status_name(res.status[c]),
                   int(res.worst_primitive[c]), f"{res.apex_margin[c]:.6g}"]
            row += [f"{x:.6g}" for x in res.per_primitive[c]]
            w.writerow(row + grip_cells[c])


def _read_screen(path: str, scene, operation: Optional[str], ops: dict):
    """``(candidates, margin, op_name, certified)`` from a ``jaxstab screen`` ``.npz`` (and its
    ``.json`` summary when present); UsageError naming ``--from`` on every problem."""
    from jaxstab import Candidates

    if not os.path.isfile(path):
        raise UsageError(f"--from: {path}: file not found (expected the .npz written by "
                         f"jaxstab screen)")
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:   # zipfile, pickle and value errors alike: not a screen's file
        raise UsageError(f"--from: {path}: cannot read it as .npz ({type(e).__name__}: "
                         f"{' '.join(str(e).split())})") from None
    need = [f"q_{i}" for i in range(scene.k)] + ["grip_pos", "grip_rot", "margin"]
    missing = [k for k in need if k not in data]
    if missing:
        raise UsageError(f"--from: {path}: no array {', '.join(missing)} (expected the .npz "
                         f"written by jaxstab screen for a scene of {scene.k} arms)")
    dt = np.float64 if _x64() else np.float32
    cands = Candidates(q=tuple(np.asarray(data[f"q_{i}"], dt) for i in range(scene.k)),
                       grip_pos=np.asarray(data["grip_pos"], dt),
                       grip_rot=np.asarray(data["grip_rot"], dt))
    try:
        n = scene.check_candidates(cands)
    except ValueError as e:
        raise UsageError(f"--from: {path} does not fit the scene: {e}") from None
    from jaxstab._refine import face_coordinates
    _, off = face_coordinates(scene, cands.grip_pos, cands.grip_rot)
    if n and np.max(off) > 1e-4:
        j, i = np.unravel_index(np.argmax(off), off.shape)
        raise UsageError(f"--from: {path} does not fit the scene: grip {i} of candidate {j} "
                         f"is {np.max(off):.3g} off its face (screened with another scene "
                         f"file?)")
    margin = np.asarray(data["margin"], np.float64)
    if margin.shape != (n,):
        raise UsageError(f"--from: {path}: margin has shape {margin.shape}, expected ({n},) "
                         f"(one per candidate)")
    # The operation the margins were screened under, from the summary next to the file.
    screened, certified = None, False
    js = os.path.splitext(path)[0] + ".json"
    if os.path.isfile(js):
        try:
            with open(js) as f:
                summary = json.load(f)
            screened = summary["operation"]["name"]
            certified = bool(summary.get("certify", False))
        except (OSError, ValueError, KeyError, TypeError):
            screened = None
    if screened is not None and screened in ops:
        if operation is not None and operation != screened:
            raise UsageError(f"--operation: {path} was screened under '{screened}', not "
                             f"'{operation}' (its margins pick the near misses): drop "
                             f"--operation, or screen again under '{operation}'")
        operation = screened
    name = operation if operation is not None else next(iter(ops))
    if name not in ops:
        raise UsageError(f"--operation: no operation named {name!r} (names: "
                         f"{', '.join(repr(k) for k in ops)})")
    return cands, margin, name, certified


def _x64() -> bool:
    import jax
    return bool(jax.config.read("jax_enable_x64"))


def cmd_refine(args, prog: Progress) -> int:
    from jaxstab._plots import grip_face_coordinates
    from jaxstab._screen import screen

    if args.from_ is None:
        _count("--n", args.n)
    _count("--steps", args.steps)
    _count("--max", args.max)
    if not (math.isfinite(args.window) and args.window > 0):
        raise UsageError(f"--window: expected a positive number, got {args.window}")
    npz, js = _output_paths(args.out)
    if args.csv:
        _writable_file(args.csv, "--csv")
    t_start = time.perf_counter()
    if args.from_ is not None:
        scene, _, _, ops = _load(args.scene, None)
        cands, margin, name, from_certified = _read_screen(args.from_, scene, args.operation,
                                                           ops)
        op = ops[name]
        t_ik = t_screen = 0.0
        source = dict(kind="from", path=os.path.abspath(args.from_), certified=from_certified)
    else:
        scene, name, op, _ = _load(args.scene, args.operation)
        cands, t_ik = sample(scene, args.n, args.seed, prog)
        res, tim = screen_chunked(scene, cands, op, certify=True, prog=prog)
        margin, t_screen = res.margin, tim["total"]
        source = dict(kind="sampled", seed=args.seed, requested=cands.n_requested,
                      certified=True)
    window = (margin < 0) & (margin >= -args.window)
    found = np.flatnonzero(window)
    found = found[np.argsort(-margin[found], kind="stable")]   # closest to stable first
    near, skipped = found[:args.max], max(0, found.size - args.max)
    if near.size == 0:
        below = margin[margin < -args.window]
        hint = (f"; the closest unstable one has margin {below.max():+.3f}: --window "
                f"{math.ceil(-below.max() * 100) / 100:g} would include it"
                if below.size and np.isfinite(below.max()) and below.max() > -1e30 else "")
        print(f"no near misses to refine: none of the {cands.n} candidates has "
              f"-{args.window:g} <= margin < 0{hint}; widen the window with --window "
              f"(nothing written)")
        return 0
    if skipped:
        prog.note(f"refining the {near.size} near misses closest to stable; {skipped} more in "
                  f"the window skipped (--max {args.max})")
    out, t_ref = _run_refine(scene, cands, op, near, prog, steps=args.steps)
    rc = out.candidates
    # The verdict of the refined candidates, certified like the screen's (HiGHS settles the
    # margins in doubt, and the candidates whose status is only a bound).
    t0 = time.perf_counter()
    with prog.stage("certifying", None):
        fin = screen(scene, rc, op, certify=True, progress=False)
        fin, settled = settle_certified(scene, rc, op, fin)
    t_cert = time.perf_counter() - t0
    params = grip_face_coordinates(scene, rc.grip_pos, rc.grip_rot)

    arrays = _candidate_arrays(rc, params)
    arrays.update(index=near, initial_margin=np.asarray(out.initial_margin),
                  refined_margin=np.asarray(out.margin), margin=fin.margin, stable=fin.stable,
                  status=fin.status, history=np.asarray(out.history),
                  improved=np.asarray(out.improved), steps_taken=np.asarray(out.steps_taken))
    np.savez(npz, **arrays)
    n_now = int(np.sum(fin.stable))
    summary = dict(
        scene=os.path.abspath(args.scene), operation=_op_json(name, op), source=source,
        window=args.window, max=args.max, steps=args.steps,
        candidates=cands.n,
        near_misses=dict(in_window=int(found.size), refined=int(near.size),
                         skipped=int(skipped)),
        stable=n_now, stable_fraction=n_now / near.size,
        improved=int(np.sum(out.improved)),
        initial_margin_quantiles=_quantiles(out.initial_margin),
        margin_quantiles=_quantiles(fin.margin),
        status_counts=_status_counts(fin.status),
        settled_by_highs=settled,
        timings=dict(sampling_ik=t_ik, screen=t_screen, refine=t_ref, certify=t_cert,
                     total=time.perf_counter() - t_start),
        arrays={k: list(np.shape(v)) for k, v in arrays.items()},
        device=_device_line(),
        versions=_versions(),
    )
    with open(js, "w") as f:
        json.dump(summary, f, indent=2)
    written = [npz, js]
    if args.csv:
        head = ["index", "stable", "margin", "status", "initial_margin", "improved",
                "steps_taken"]
        grip_head, grip_cells = _candidate_columns(rc, params)
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(head + grip_head)
            for j in range(near.size):
                w.writerow([int(near[j]), int(fin.stable[j]), f"{fin.margin[j]:.6g}",
                            _status_name(fin.status[j]), f"{out.initial_margin[j]:.6g}",
                            int(out.improved[j]), int(out.steps_taken[j])] + grip_cells[j])
        written.append(args.csv)
    skip_note = (f" ({skipped} more near misses skipped: --max {args.max})" if skipped else "")
    print(f"refined {near.size} of {found.size} near misses{skip_note} in {t_ref:.1f} s: "
          f"{n_now} now stable (certified); median margin "
          f"{np.median(out.initial_margin):+.3f} -> {np.median(fin.margin):+.3f}")
    print("wrote " + ", ".join(written))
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
        raise UsageError(f"--only: unknown benchmark {', '.join(bad) or repr(args.only)} "
                         f"(choose from {', '.join(BENCHES)})")
    folder = find_benchmarks()
    if folder is None:
        raise UsageError("the benchmarks folder was not found: 'jaxstab bench' runs the "
                         "scripts of a repository checkout (benchmarks/*.py next to the jaxstab "
                         "package), and this is an installed package; clone the repository "
                         "and install it with pip install -e .")
    tmp = tempfile.mkdtemp(prefix="jaxstab-bench-") if args.quick else ""
    failed = []
    for b in only:
        cmd = [sys.executable, os.path.join(folder, f"{b}.py")]
        if args.quick:
            cmd += QUICK_ARGS[b] + ["--out", os.path.join(tmp, f"{b}.json")]
        print(f"==> {b}: {' '.join(os.path.basename(c) if i < 2 else c for i, c in enumerate(cmd))}",
              flush=True)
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
        what = "; ".join(f"{b} (exit {rc}: {last or 'no error output'}; log {log})"
                         for b, rc, last, log in failed)
        raise UsageError(f"benchmark failed: {what}")
    return 0


# --------------------------------------------------------------------------------- check, show

_PICTURE_TYPES = (".png", ".pdf", ".svg")


def _scene_file_extras(path: str, n_arms: int):
    """``(torque_sources, box_size)`` read from a scene file that ``load_scene`` accepted: the
    label ``"scene file (robot[i].torque_max)"`` for each robot table that sets
    ``torque_max`` (``None`` for the others: their limits come from the model file), and
    ``object.size`` (``None`` when absent)."""
    import tomllib

    with open(path, "rb") as f:
        data = tomllib.load(f)
    robots = data.get("robot", [])
    sources = tuple(f"scene file (robot[{i}].torque_max)"
                    if isinstance(r, dict) and "torque_max" in r else None
                    for i, r in enumerate(robots))
    sources = (sources + (None,) * n_arms)[:n_arms]
    size = data.get("object", {}).get("size")
    return sources, (None if size is None else [float(x) for x in size])


def _checked_scene(args, prog: Progress):
    """``(scene, op_name, op, report, box_size)``: the scene file loaded and checked on
    ``--n`` grips drawn with ``--seed``."""
    import jax

    scene, name, op, _ = _load(args.scene, args.operation)
    sources, size = _scene_file_extras(args.scene, scene.k)
    with prog.stage(f"checking {args.n} sampled grips (IK, screening)", None):
        report = scene.check(args.n, jax.random.PRNGKey(args.seed), operation=op,
                             torque_sources=sources)
    return scene, name, op, report, size


def cmd_check(args, prog: Progress) -> int:
    """``jaxstab check SCENE.toml``: what ``Scene.check`` finds, printed; exit 0 even with
    warnings (they are printed), 2 for a bad scene file or argument."""
    _count("--n", args.n)
    scene, name, op, report, _ = _checked_scene(args, prog)
    print(f"{args.scene}: {scene.k} arm{'s' if scene.k > 1 else ''}, operation "
          f"{_op_desc(name, op)}")
    print(report)
    return 0


def cmd_show(args, prog: Progress) -> int:
    """``jaxstab show SCENE.toml --out scene.png``: a picture of the scene at its best sampled
    candidate (``jaxstab._plots.scene_picture``), and the check's warnings."""
    from jaxstab._plots import scene_picture

    _count("--n", args.n)
    ext = os.path.splitext(args.out)[1].lower()
    if ext not in _PICTURE_TYPES:
        raise UsageError(f"--out: expected an image file name ending in "
                         f"{', '.join(_PICTURE_TYPES)}, got {args.out!r}")
    _writable_file(args.out, "--out")
    scene, name, op, report, size = _checked_scene(args, prog)
    best = report.best_candidate()
    margin = float(np.max(report.margins)) if report.margins.size else None
    stable = int(np.sum(report.margins >= 0))
    note = (f"operation {_op_desc(name, op)}; {report.candidates.n} of {args.n} sampled grips "
            f"reachable, {stable} stable; the best drawn")
    if report.warnings:
        note += f"; {len(report.warnings)} warning{'s' if len(report.warnings) > 1 else ''} " \
                f"(jaxstab check)"
    with prog.stage("drawing", None):
        scene_picture(scene, args.out, best, operation=op, box_size=size,
                      title=os.path.basename(args.scene), margin=margin, note=note,
                      warnings=report.warnings)
    what = ("the arms at their reference posture (no sampled grip was reachable)" if best is None
            else f"the best of {report.candidates.n} reachable sampled candidates, margin "
                 f"{margin:+.3f}")
    print(f"wrote {args.out}: {what}")
    for w in report.warnings:
        print(f"warning: {w}")
    return 0


# --------------------------------------------------------------------------------- parser

class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one ``error: ...`` line (a UsageError), no usage block."""

    def error(self, message):
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except for flags and options without one."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False \
                or action.default is argparse.SUPPRESS or "%(default)" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="jaxstab",
        description="Screen candidate grasps of one or more robot arms for stability under a "
                    "forceful operation, and refine the near misses.")
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    def add(name, help):
        return sub.add_parser(name, help=help, description=help, formatter_class=_Formatter)

    def common(p, scene: bool):
        if scene:
            p.add_argument("scene", metavar="SCENE.toml", help="scene file (docs/scene_files.md)")
            p.add_argument("--operation", default=None, metavar="NAME",
                           help="operation of the scene file (default: its default_operation)")
        p.add_argument("--quiet", action="store_true", help="no progress output")

    d = add("demo", "screen the shipped default scene, print a summary, write plots")
    d.add_argument("--n", type=int, default=2000, help="candidates to draw")
    d.add_argument("--out", default="out", help="folder for the PNG plots")
    d.add_argument("--seed", type=int, default=0, help="seed of the candidate draw")
    common(d, False)

    s = add("screen", "screen random candidates of a scene file")
    common(s, True)
    s.add_argument("--n", type=int, default=1000, help="candidates to draw")
    s.add_argument("--seed", type=int, default=0, help="seed of the candidate draw")
    s.add_argument("--certify", action="store_true",
                   help="exact verdicts: borderline margins re-solved by HiGHS")
    s.add_argument("--out", default="results.npz", help="arrays (.npz); the JSON summary goes "
                   "next to it with the same stem")
    s.add_argument("--csv", default=None, help="also write one CSV row per candidate here")

    r = add("refine", "refine the near misses of a screen by gradient ascent (the screen's "
                      "result with --from, else a new certified screen of --n candidates)")
    common(r, True)
    r.add_argument("--from", dest="from_", default=None, metavar="RESULTS.npz",
                   help="take the candidates and margins of this 'jaxstab screen' output "
                        "instead of sampling and screening again")
    r.add_argument("--n", type=int, default=1000, help="candidates to draw (without --from)")
    r.add_argument("--seed", type=int, default=0, help="seed of the candidate draw (without "
                   "--from)")
    r.add_argument("--window", type=float, default=NEAR_MISS,
                   help="near misses: -WINDOW <= margin < 0")
    r.add_argument("--max", type=int, default=MAX_REFINE,
                   help="refine at most this many near misses, the closest to stable first "
                        "(how many are skipped is reported)")
    r.add_argument("--steps", type=int, default=100, help="optimizer steps")
    r.add_argument("--out", default="refined.npz", help="arrays (.npz); the JSON summary goes "
                   "next to it with the same stem")
    r.add_argument("--csv", default=None, help="also write one CSV row per refined candidate")

    c = add("check", "check a scene file on a few sampled grips: reachability of each face, "
                     "the tool frames against the face normals, torque-limit sources, "
                     "gravity, stability (warnings printed, exit 0)")
    common(c, True)
    c.add_argument("--n", type=int, default=16, help="grips to sample")
    c.add_argument("--seed", type=int, default=0, help="seed of the grip draw")

    w = add("show", "draw a scene file (arms at the best of a few sampled candidates, the "
                    "object and its faces, grip regions, tool frames, the force cone)")
    common(w, True)
    w.add_argument("--out", default="scene.png",
                   help=f"image file ({', '.join(_PICTURE_TYPES)})")
    w.add_argument("--n", type=int, default=16, help="grips to sample")
    w.add_argument("--seed", type=int, default=0, help="seed of the grip draw")

    b = add("bench", "run benchmarks/{kinematics,solver,screening}.py")
    b.add_argument("--quick", action="store_true",
                   help="small sizes, a few minutes; results go to a temporary folder")
    b.add_argument("--only", default=None, metavar="NAMES",
                   help=f"comma list of benchmarks to run ({', '.join(BENCHES)})")
    common(b, False)
    return ap


def enable_compilation_cache() -> Optional[str]:
    """Turns on JAX's persistent compilation cache for the commands; returns its folder.

    The folder is ``$XDG_CACHE_HOME/jaxstab/jax`` (``~/.cache/jaxstab/jax`` by default);
    ``JAXSTAB_NO_CACHE=1`` turns the cache off (returns ``None``), and a folder already chosen
    through JAX's own setting (``JAX_COMPILATION_CACHE_DIR``) is kept. Programs that compile
    in more than half a second (kinematics, inverse kinematics, the refinement) are then
    compiled once per machine instead of once per command.
    """
    if os.environ.get("JAXSTAB_NO_CACHE", "").strip() not in ("", "0"):
        return None
    import jax

    path = jax.config.jax_compilation_cache_dir   # type: ignore[attr-defined]  # (a flag)
    if not path:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "jaxstab", "jax")
        jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def main(argv=None) -> int:
    """Entry point of the ``jaxstab`` console script and ``python -m jaxstab``."""
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:   # argparse: --help (0)
        return int(e.code or 0)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.version:
        import jaxstab
        print(f"jaxstab {jaxstab.__version__}")
        return 0
    if args.command is None:
        ap.print_help()
        return 2
    prog = Progress(enabled=not args.quiet)
    enable_compilation_cache()
    handler = dict(demo=cmd_demo, screen=cmd_screen, refine=cmd_refine, check=cmd_check,
                   show=cmd_show, bench=cmd_bench)
    try:
        return handler[args.command](args, prog)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
