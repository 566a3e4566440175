"""The ``jaxstab`` command line: ``demo``, ``screen``, ``refine``, ``bench``.

Run ``jaxstab --help`` (or ``python -m jaxstab --help``). Exit codes: 0 success, 2 bad usage or
a bad scene file (one ``error: ...`` line on stderr, no traceback), 1 a benchmark failed.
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
    with prog.stage(f"sampling + IK", None):
        cands = scene.sample_candidates(n, jax.random.PRNGKey(seed))
    return cands, time.perf_counter() - t0


def screen_chunked(scene, cands, op, *, certify: bool, prog: Progress, chunk: int = SCREEN_CHUNK):
    """:func:`jaxstab.screen` chunk by chunk (progress, one compilation), with timings.

    Every chunk has the same size (the last is padded by repeating its last candidate), so the
    solver compiles once, in the first chunk. Returns ``(result, timing)`` with timing keys
    ``first`` (first chunk: compile + run), ``steady_per_candidate`` (the other chunks, or a
    rerun of the only one), ``compile`` (first minus its steady-state share) and ``total``.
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
        rerun = None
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
    timing = dict(first=times[0], compile=max(0.0, times[0] - steady_chunk),
                  steady_per_candidate=per_cand, chunk=size, chunks=len(times),
                  total=time.perf_counter() - t_all)
    return res, timing


def _quantiles(m) -> dict:
    m = np.asarray(m, np.float64)
    m = m[np.isfinite(m)]
    if m.size == 0:
        return {}
    qs = dict(min=0.0, p10=0.1, p50=0.5, p90=0.9, max=1.0)
    return {k: float(np.quantile(m, q)) for k, q in qs.items()}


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


def _refine_available() -> bool:
    import jaxstab
    return hasattr(jaxstab, "refine")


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

    t_start = time.perf_counter()
    path = default_scene_path()
    with prog.stage("loading scene", None):
        import jax  # noqa: F401  (counted in the load time)
        scene, name, op, _ = _load(path, None)
    cands, t_ik = sample(scene, args.n, args.seed, prog)
    res, tim = screen_chunked(scene, cands, op, certify=True, prog=prog)

    near = np.flatnonzero((res.margin < 0) & (res.margin >= -NEAR_MISS))
    near = near[np.argsort(-res.margin[near])][:MAX_REFINE]
    hist, refine_line, refine_out = None, None, None
    if len(near) == 0:
        refine_line = "skipped (no near misses)"
    elif not _refine_available():
        refine_line = "skipped: jaxstab.refine is not available in this version"
        prog.note(f"note: {len(near)} near misses not refined ({refine_line})")
    else:
        refine_out, t_ref = _run_refine(scene, cands, op, near, prog)
        hist = np.asarray(refine_out.history)
        now = int(np.sum(refine_out.margin >= 0))
        refine_line = (f"{t_ref:.1f} s for {len(near)} near misses ({REFINE_STEPS} steps): "
                       f"{now}/{len(near)} now stable, median margin "
                       f"{np.median(refine_out.initial_margin):+.3f} -> "
                       f"{np.median(refine_out.margin):+.3f}")

    os.makedirs(args.out, exist_ok=True)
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
        ("margin min/10%/50%/90%/max",
         " / ".join(f"{q[k]:+.3f}" for k in ("min", "p10", "p50", "p90", "max"))),
        ("near misses (-0.25 <= m < 0)", f"{int(np.sum((res.margin < 0) & (res.margin >= -NEAR_MISS)))}"),
        ("most frequent worst force", worst or "-"),
        ("LPs solved", f"{res.n_lps}"),
        (None, None),
        ("timings", None),
        ("sampling + IK", f"{t_ik:.2f} s  ({cands.n_requested} grasps, 2 arms)"),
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


def cmd_screen(args, prog: Progress) -> int:
    import jax
    import jaxstab

    scene, name, op, _ = _load(args.scene, args.operation)
    if args.n < 1:
        raise UsageError(f"--n: expected a positive number of candidates, got {args.n}")
    t_start = time.perf_counter()
    cands, t_ik = sample(scene, args.n, args.seed, prog)
    res, tim = screen_chunked(scene, cands, op, certify=args.certify, prog=prog)
    from jaxstab._plots import grip_face_coordinates
    params = grip_face_coordinates(scene, cands.grip_pos, cands.grip_rot)

    out = args.out
    stem = os.path.splitext(out)[0]
    if os.path.dirname(out):
        os.makedirs(os.path.dirname(out), exist_ok=True)
    arrays = {f"q_{i}": np.asarray(qi) for i, qi in enumerate(cands.q)}
    arrays.update(grip_pos=np.asarray(cands.grip_pos), grip_rot=np.asarray(cands.grip_rot),
                  grip_params=params, margin=res.margin, stable=res.stable,
                  per_primitive=res.per_primitive, worst_primitive=res.worst_primitive,
                  apex_margin=res.apex_margin, status=res.status,
                  forces=np.asarray(op.forces()))
    np.savez(out if out.endswith(".npz") else out + ".npz", **arrays)
    npz = out if out.endswith(".npz") else out + ".npz"
    summary = dict(
        scene=os.path.abspath(args.scene), operation=_op_json(name, op), seed=args.seed,
        certify=bool(args.certify),
        candidates=dict(requested=cands.n_requested, kept=cands.n,
                        dropped_ik=cands.n_dropped_ik, dropped_limits=cands.n_dropped_limits),
        stable=int(np.sum(res.stable)),
        stable_fraction=float(np.mean(res.stable)),
        margin_quantiles=_quantiles(res.margin),
        status_counts={str(int(k)): int(v) for k, v in zip(*np.unique(res.status, return_counts=True))},
        n_lps=res.n_lps,
        timings=dict(sampling_ik=t_ik, screen_first_chunk=tim["first"],
                     screen_compile=tim["compile"],
                     screen_steady_per_candidate=tim["steady_per_candidate"],
                     screen_total=tim["total"], total=time.perf_counter() - t_start),
        arrays={k: list(np.shape(v)) for k, v in arrays.items()},
        device=_device_line(),
        versions=dict(jaxstab=jaxstab.__version__, jax=jax.__version__,
                      python=platform.python_version()),
    )
    with open(stem + ".json", "w") as f:
        json.dump(summary, f, indent=2)
    written = [npz, stem + ".json"]
    if args.csv:
        _write_csv(args.csv, cands, res, params)
        written.append(args.csv)
    if True:   # the result summary is printed even with --quiet (that silences progress)
        q = summary["margin_quantiles"]
        print(f"{cands.n}/{cands.n_requested} candidates kept; {summary['stable']} stable "
              f"({100 * summary['stable_fraction']:.1f}%) under {_op_desc(name, op)}"
              f"{'' if args.certify else ' (not certified)'}")
        if q:
            print("margin min/10%/50%/90%/max: " +
                  " / ".join(f"{q[k]:+.3f}" for k in ("min", "p10", "p50", "p90", "max")))
        print("wrote " + ", ".join(written))
    return 0


def _write_csv(path, cands, res, params):
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    k = params.shape[1]
    P = res.per_primitive.shape[1]
    head = ["index", "stable", "margin", "status", "worst_primitive", "apex_margin"]
    head += [f"prim_{j}" for j in range(P)]
    for i in range(k):
        head += [f"arm{i}_{c}" for c in ("a", "b", "roll")]
        head += [f"arm{i}_grip_{c}" for c in "xyz"]
        head += [f"arm{i}_q{j}" for j in range(np.shape(cands.q[i])[1])]
    gp = np.asarray(cands.grip_pos)
    qs = [np.asarray(q) for q in cands.q]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for c in range(cands.n):
            row = [c, int(res.stable[c]), f"{res.margin[c]:.6g}", int(res.status[c]),
                   int(res.worst_primitive[c]), f"{res.apex_margin[c]:.6g}"]
            row += [f"{x:.6g}" for x in res.per_primitive[c]]
            for i in range(k):
                row += [f"{x:.6g}" for x in params[c, i]]
                row += [f"{x:.6g}" for x in gp[c, i]]
                row += [f"{x:.6g}" for x in qs[i][c]]
            w.writerow(row)


def cmd_refine(args, prog: Progress) -> int:
    if not _refine_available():
        print("error: 'jaxstab refine' is not available in this version (jaxstab.refine is "
              "not part of this installation yet)", file=sys.stderr)
        return 2
    scene, name, op, _ = _load(args.scene, args.operation)
    cands, t_ik = sample(scene, args.n, args.seed, prog)
    res, tim = screen_chunked(scene, cands, op, certify=True, prog=prog)
    near = np.flatnonzero((res.margin < 0) & (res.margin >= -args.window))
    near = near[np.argsort(-res.margin[near])][:args.max]
    if len(near) == 0:
        print("no near misses to refine")
        return 0
    out, dt = _run_refine(scene, cands, op, near, prog, steps=args.steps)
    rc = out.candidates
    arrays = {f"q_{i}": np.asarray(qi) for i, qi in enumerate(rc.q)}
    arrays.update(index=near, grip_pos=np.asarray(rc.grip_pos), grip_rot=np.asarray(rc.grip_rot),
                  margin=np.asarray(out.margin), initial_margin=np.asarray(out.initial_margin),
                  history=np.asarray(out.history), improved=np.asarray(out.improved),
                  steps_taken=np.asarray(out.steps_taken))
    np.savez(args.out, **arrays)
    print(f"refined {len(near)} near misses in {dt:.1f} s: {int(np.sum(out.margin >= 0))} now "
          f"stable; median margin {np.median(out.initial_margin):+.3f} -> "
          f"{np.median(out.margin):+.3f}; wrote {args.out}")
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


def cmd_bench(args, prog: Progress) -> int:
    folder = find_benchmarks()
    if folder is None:
        print("error: the benchmarks folder was not found: 'jaxstab bench' runs the scripts of a "
              "repository checkout (benchmarks/*.py next to the jaxstab package), and this is an "
              "installed package. Clone the repository and install it with pip install -e .",
              file=sys.stderr)
        return 2
    only = BENCHES if not args.only else tuple(s.strip() for s in args.only.split(",") if s.strip())
    bad = [b for b in only if b not in BENCHES]
    if bad:
        raise UsageError(f"--only: unknown benchmark {', '.join(bad)} (choose from "
                         f"{', '.join(BENCHES)})")
    import tempfile
    tmp = tempfile.mkdtemp(prefix="jaxstab-bench-") if args.quick else None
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
            failed.append(b)
            sys.stdout.write(p.stderr[-4000:])
            print(f"<== {b}: FAILED (exit {p.returncode})")
        else:
            print(f"<== {b}: {time.perf_counter() - t0:.1f} s")
        sys.stdout.flush()
    if args.quick:
        print(f"(--quick: small sizes; results written under {tmp}, benchmarks/results untouched)")
    return 1 if failed else 0


# --------------------------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="jaxstab",
        description="Screen candidate dual-arm grasps for stability under a forceful operation.")
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    def common(p, scene: bool):
        if scene:
            p.add_argument("scene", metavar="SCENE.toml", help="scene file (docs/scene_files.md)")
            p.add_argument("--operation", default=None, metavar="NAME",
                           help="operation of the scene file (default: its default_operation)")
            p.add_argument("--seed", type=int, default=0, help="seed of the candidate draw")
        p.add_argument("--quiet", action="store_true", help="no progress output")

    d = sub.add_parser("demo", help="screen the shipped default scene, print a summary, write plots")
    d.add_argument("--n", type=int, default=2000, help="candidates to draw (default 2000)")
    d.add_argument("--out", default="out", help="folder for the PNG plots (default ./out)")
    d.add_argument("--seed", type=int, default=0)
    common(d, False)

    s = sub.add_parser("screen", help="screen random candidates of a scene file")
    common(s, True)
    s.add_argument("--n", type=int, default=1000, help="candidates to draw (default 1000)")
    s.add_argument("--certify", action="store_true",
                   help="exact verdicts: borderline margins re-solved by HiGHS")
    s.add_argument("--out", default="results.npz", help="arrays (.npz); the JSON summary goes "
                   "next to it with the same stem (default results.npz)")
    s.add_argument("--csv", default=None, help="also write one CSV row per candidate here")

    r = sub.add_parser("refine", help="screen, then refine the near misses by gradient ascent")
    common(r, True)
    r.add_argument("--n", type=int, default=1000)
    r.add_argument("--window", type=float, default=NEAR_MISS,
                   help=f"near misses: -WINDOW <= margin < 0 (default {NEAR_MISS})")
    r.add_argument("--max", type=int, default=MAX_REFINE, help="at most this many refined")
    r.add_argument("--steps", type=int, default=100, help="optimizer steps (default 100)")
    r.add_argument("--out", default="refined.npz")

    b = sub.add_parser("bench", help="run benchmarks/{kinematics,solver,screening}.py")
    b.add_argument("--quick", action="store_true",
                   help="small sizes, a few minutes; results go to a temporary folder")
    b.add_argument("--only", default=None, metavar="NAMES",
                   help=f"comma list of benchmarks to run ({', '.join(BENCHES)})")
    common(b, False)
    return ap


def main(argv=None) -> int:
    """Entry point of the ``jaxstab`` console script and ``python -m jaxstab``."""
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:   # argparse: --help (0) or bad usage (2)
        return int(e.code or 0)
    if args.version:
        import jaxstab
        print(f"jaxstab {jaxstab.__version__}")
        return 0
    if args.command is None:
        ap.print_help()
        return 2
    prog = Progress(enabled=not args.quiet)
    handler = dict(demo=cmd_demo, screen=cmd_screen, refine=cmd_refine, bench=cmd_bench)
    try:
        return handler[args.command](args, prog)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
