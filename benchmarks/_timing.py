"""Shared timing helper of every benchmark (issue 23): interleaved rounds, equal cores, spreads.

The rules it enforces, so that a ratio in README or RESULTS.md means what it says:

* **Interleaved rounds.** Every entry (jaxstab configurations and peers) is first called once
  on its own (the *first call*: for a JAX program, trace + compile + one run; reported apart
  from the steady state, never mixed into it). Then ``rounds`` rounds (at least 5 by default)
  each time every entry once, in turn; the order is rotated by one entry each round, so that
  no entry always runs first or last after another. A slow spell of a shared machine thus hits
  every entry of the same round, and the per-round ratios show it.
* **Statistics of every entry**: median, min, max, quartiles and IQR of the per-round times;
  every per-round time is written to the JSON (nothing is reduced to a minimum).
* **Ratios**: ``peer median / jaxstab median`` per item (an entry may run on fewer items than
  another: ratios are of the time per item), plus the spread of the per-round ratios
  ``peer_r / jaxstab_r`` (both from the same round ``r``), for every pair of a peer and a
  jaxstab entry.
* **Equal cores.** A peer that is a single-threaded Python loop runs over a pool of
  ``os.cpu_count()`` worker processes (:class:`ProcessPool`; each process builds its solver
  object once and holds one contiguous part of the instances), and is also timed on one core
  (in this process, the same class on all instances): two entries, ``NAME`` and ``NAME_1core``,
  labelled so in the table's ``cores`` column.
* **Model building apart from solving**: an entry function may return :class:`Timed` with the
  seconds of its phases (``build``: the peer's own arrays from the problem data; ``solve``);
  each phase gets its own statistics and the ratios are given for the total and for the
  ``solve`` phase alone.
* **Machine state**: ``os.getloadavg()`` at start, after every round and at the end,
  ``os.cpu_count()``, the CPU model from ``/proc/cpuinfo``, the versions of jax, jaxlib, numpy,
  mujoco, highspy, daqp and python (and whatever a script adds) go into the JSON; a warning is
  printed when the 1-minute load is above 0.5 per core at start.
* **The host**: :func:`host_check` before the first calls and after the rounds: a fixed
  single-threaded workload alone and in ``os.cpu_count()`` processes at once. A slowdown
  above ``HOST_SLOWDOWN_OK`` means the host runs this machine's cores on fewer cores of its
  own (the load average does not show it); the table's header says so and the JSON's
  ``host_ok`` is false: such a run's figures on all cores do not count.
* ``jax.block_until_ready`` on every output of a timed call (JAX dispatch is asynchronous).

Usage::

    bench = Bench("grasp-margin LP", unit="LP", rounds=args.rounds)
    bench.add("jaxstab32", lambda: solve(q), n=N, kind="jaxstab", cores="2 threads", x64=False)
    bench.add_loop_peer("highs", HighsLoop, data, n=N, take=take)
    bench.run()
    bench.refuse("daqp", "answers disagree with HiGHS ...")     # optional, after checking outputs
    bench.report(reference="jaxstab32", one_core_reference="jaxstab32_1t")
    bench.write(path, extra={...})
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata
import json
import multiprocessing
import os
import platform
import sys
import time
import traceback
from typing import Any, Callable, Optional, Sequence

import numpy as np

DEFAULT_ROUNDS = 5
LOAD_WARN_PER_CORE = 0.5
VERSION_DISTS = ("jax", "jaxlib", "numpy", "mujoco", "highspy", "daqp")


# ---------------------------------------------------------------------------------------------
# Machine and versions.


def version(dist: str) -> Optional[str]:
    """The installed version of distribution ``dist``, or None when it is not installed."""
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo`` (or what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_per_core() -> float:
    return os.getloadavg()[0] / (os.cpu_count() or 1)


# The host check: a virtual machine's load average does not show a host that runs its cores on
# fewer physical cores than it has (shared with other machines, or as hyperthreads of one
# core); then a call on every core runs up to os.cpu_count() times slower than the cores
# promise. The check times a fixed single-threaded workload (small float64 matrix products,
# the kind of arithmetic the kernels do) in one process alone, then in os.cpu_count()
# processes started together.
HOST_SLOWDOWN_OK = 1.15  # slowest of the processes together / the one alone, at most
HOST_CHECK_REPEATS = 3
HOST_CHECK_TIMEOUT_S = 60.0
# before each check the benchmark's own worker threads (XLA's, torch's OpenMP pool) get this
# long to stop spinning and park, so that the check sees the host rather than this process
HOST_CHECK_SETTLE_S = 1.0
_HOST_PROBE = """
import sys, time
import numpy as np
start = float(sys.argv[1])
a = np.random.default_rng(0).random((64, 64))
while time.time() < start:
    pass
t0, w0 = time.perf_counter(), time.time()
for _ in range(16000):
    a = a @ a
    a /= np.abs(a).max()
print(w0, time.perf_counter() - t0)
"""


def host_check() -> dict:
    """The host check (above), ``HOST_CHECK_REPEATS`` times alternated: seconds of the workload
    alone and of the slowest of ``os.cpu_count()`` processes at once, the ratios, their median
    ``slowdown`` and ``ok``: slowdown at most ``HOST_SLOWDOWN_OK`` (every core ran about as
    fast as one alone), the processes started within 0.1 s of each other, and no process
    failed. The slowest process against one alone reads a little high by construction, and
    dedicated hardware whose all-core clock is well below its one-core clock fails it too: it
    tells of the cores a benchmark on all of them gets, whatever the cause. Never raises: a
    failure (no numpy for ``sys.executable``, a timeout) gives ``ok`` false and ``error``.
    About 5 s on two cores."""
    import subprocess

    time.sleep(HOST_CHECK_SETTLE_S)
    k = os.cpu_count() or 1
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")

    def run(n):
        start = repr(time.time() + 1.0)  # every process past its imports when they start
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", _HOST_PROBE, start],
                stdout=subprocess.PIPE,
                env=env,
                text=True,
            )
            for _ in range(n)
        ]
        starts, secs = [], []
        for p in procs:
            out = p.communicate(timeout=HOST_CHECK_TIMEOUT_S)[0]
            if p.returncode != 0:
                raise RuntimeError(f"host check process exited with {p.returncode}")
            w0, dt = out.split()[-2:]
            starts.append(float(w0))
            secs.append(float(dt))
        return secs, max(starts) - min(starts)

    alone, together, spread = [], [], 0.0
    try:
        for _ in range(HOST_CHECK_REPEATS):  # alternated; the median pair counts
            alone.append(run(1)[0][0])
            secs, sp = run(k)
            together.append(max(secs))
            spread = max(spread, sp)
    except (OSError, ValueError, RuntimeError, subprocess.TimeoutExpired) as err:
        return dict(processes=k, slowdown=float("nan"), ok=False, error=repr(err))
    slowdowns = [t / a for a, t in zip(alone, together)]
    slowdown = float(np.median(slowdowns))
    return dict(
        processes=k,
        alone_s=alone,
        together_max_s=together,
        start_spread_s=spread,
        slowdowns=slowdowns,
        slowdown=slowdown,
        ok=bool(slowdown <= HOST_SLOWDOWN_OK and spread <= 0.1),
    )


def host_line(check: dict) -> str:
    """One line on a host check."""
    if "error" in check:
        return f"host check failed ({check['error']}): the cores this run got are unknown"
    if check["ok"]:
        verdict = "every core its own"
    elif check["slowdown"] > HOST_SLOWDOWN_OK:
        verdict = (
            f"> {HOST_SLOWDOWN_OK}: the host shares this machine's cores; "
            "timings on all cores are slow"
        )
    else:
        verdict = f"not valid: the processes started {check['start_spread_s']:.2f} s apart"
    return (
        f"host check: {check['processes']} processes at once ran {check['slowdown']:.2f}x the "
        f"time of one alone ({verdict})"
    )


def machine_info(extra_dists: Sequence[str] = ()) -> dict:
    """CPU, core count, versions, the JAX devices and compilation-cache setting."""
    info = dict(
        cpu=cpu_model(),
        cpu_count=os.cpu_count(),
        usable_cores=(
            len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        ),
        platform=platform.platform(),
        machine=platform.machine(),
        versions=dict(
            python=platform.python_version(),
            **{d: version(d) for d in tuple(VERSION_DISTS) + tuple(extra_dists)},
        ),
    )
    if "jax" in sys.modules:
        import jax

        info["jax_devices"] = [str(d) for d in jax.devices()]
        info["jax_default_backend"] = jax.default_backend()
        # whether JAX's persistent compilation cache is on (then a first call may load a
        # compiled program instead of compiling); the path itself is not recorded
        info["jax_compilation_cache"] = bool(getattr(jax.config, "jax_compilation_cache_dir", None))
    return info


# ---------------------------------------------------------------------------------------------
# Statistics.


def stats(xs) -> dict:
    """Median, min, max, quartiles and IQR of a list of numbers (NaN-free)."""
    a = np.asarray(xs, np.float64)
    if a.size == 0:
        return dict(n=0)
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return dict(
        n=int(a.size),
        median=float(med),
        min=float(a.min()),
        max=float(a.max()),
        q1=float(q1),
        q3=float(q3),
        iqr=float(q3 - q1),
        mean=float(a.mean()),
    )


def error_stats(values, reference, *, tol: float = 1e-6) -> dict:
    """``|values - reference|`` (``-inf == -inf`` counts as 0, any other non-finite as inf):
    median, 99th percentile, max, the fraction beyond ``tol`` and of sign disagreements
    (``>= 0`` verdicts)."""
    v = np.asarray(values, np.float64).reshape(-1)
    r = np.asarray(reference, np.float64).reshape(-1)
    if v.shape != r.shape:
        raise ValueError(f"values: expected shape {r.shape} like the reference, got {v.shape}")
    with np.errstate(invalid="ignore"):
        err = np.abs(v - r)
    err = np.where(np.isfinite(err), err, np.where(v == r, 0.0, np.inf))
    return dict(
        n=int(v.size),
        median_abs_err=float(np.median(err)),
        p99_abs_err=float(np.quantile(err, 0.99)),
        max_abs_err=float(np.max(err)),
        tol=tol,
        beyond_tol=int(np.sum(err > tol)),
        beyond_tol_fraction=float(np.mean(err > tol)),
        sign_disagree=int(np.sum((v >= 0) != (r >= 0))),
        sign_disagree_fraction=float(np.mean((v >= 0) != (r >= 0))),
    )


# ---------------------------------------------------------------------------------------------
# Entries.


@dataclasses.dataclass
class Timed:
    """What an entry function may return: its output and the seconds of its phases (e.g.
    ``{"build": 0.01, "solve": 0.2}``); the harness still times the whole call itself."""

    output: Any
    phases: dict


@dataclasses.dataclass
class Entry:
    name: str
    fn: Callable[[], Any]
    n: int  # items (LPs, candidates, configurations) one call handles
    kind: str  # "jaxstab" or "peer"
    cores: str  # how many cores it uses, for the table: "2 threads", "pool 2", ...
    x64: Optional[bool] = None  # jax_enable_x64 during its calls (None: leave as is)
    note: str = ""
    one_core: bool = False  # a one-core time (compared with the one-core jaxstab entry)
    reference: Optional[str] = None  # the jaxstab entry its table row is compared with
    first_call_s: Optional[float] = None
    first_phases: Optional[dict] = None
    times: list = dataclasses.field(default_factory=list)
    phases: dict = dataclasses.field(default_factory=dict)
    output: Any = None
    refused: Optional[str] = None
    info: dict = dataclasses.field(default_factory=dict)


def _block(out):
    """Waits for every JAX array in ``out`` (a pytree, or a :class:`Timed`'s output)."""
    if "jax" in sys.modules:
        import jax

        target = out.output if isinstance(out, Timed) else out
        for leaf in jax.tree_util.tree_leaves(target):
            if hasattr(leaf, "block_until_ready"):
                leaf.block_until_ready()
    return out


@contextlib.contextmanager
def _x64(flag):
    if flag is None:
        yield
        return
    import jax

    old = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", bool(flag))
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", old)


# ---------------------------------------------------------------------------------------------
# Process pool for single-threaded loop peers.


def contiguous_slices(n: int, parts: int) -> list:
    """``parts`` contiguous slices covering ``range(n)``, sizes differing by at most one."""
    bounds = np.linspace(0, n, max(1, min(parts, n)) + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def take_rows(data, sl):
    """The rows ``sl`` of every array of a dict (``None`` values stay ``None``)."""
    return {k: (None if v is None else v[sl]) for k, v in data.items()}


def concat_outputs(outs):
    """Concatenates the parts' outputs: arrays, or dicts / tuples of arrays."""
    first = outs[0]
    if isinstance(first, dict):
        return {k: concat_outputs([o[k] for o in outs]) for k in first}
    if isinstance(first, tuple):
        return tuple(concat_outputs([o[i] for o in outs]) for i in range(len(first)))
    return np.concatenate([np.asarray(o) for o in outs])


def _worker(conn, factory, part):
    try:
        t0 = time.perf_counter()
        obj = factory(part)
        conn.send(("ready", time.perf_counter() - t0, None))
    except BaseException:  # report, do not hang the parent
        conn.send(("error", 0.0, traceback.format_exc()))
        return
    while True:
        method = conn.recv()
        if method is None:
            break
        try:
            t0 = time.perf_counter()
            out = getattr(obj, method)()
            conn.send(("ok", time.perf_counter() - t0, out))
        except BaseException:
            conn.send(("error", 0.0, traceback.format_exc()))


class ProcessPool:
    """Persistent worker processes, each holding one contiguous part of the instances.

    ``factory(part)`` runs once in each worker (build the solver object there, once); then
    :meth:`call` runs a method of that object in every worker at once and returns the wall time
    of the whole call (all parts done), each worker's own seconds and the outputs in part order.
    Workers are started with ``spawn`` (never ``fork`` a process that runs JAX threads).
    """

    def __init__(self, factory, parts: Sequence[Any]):
        ctx = multiprocessing.get_context("spawn")
        self.conns, self.procs = [], []
        t0 = time.perf_counter()
        for part in parts:
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, factory, part), daemon=True)
            p.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(p)
        replies = [c.recv() for c in self.conns]
        self.start_s = time.perf_counter() - t0
        self.init_s = [r[1] for r in replies]
        bad = [r[2] for r in replies if r[0] == "error"]
        if bad:
            self.close()
            raise RuntimeError(f"a pool worker failed to start:\n{bad[0]}")

    def call(self, method: str):
        t0 = time.perf_counter()
        for c in self.conns:
            c.send(method)
        replies = [c.recv() for c in self.conns]
        wall = time.perf_counter() - t0
        bad = [r[2] for r in replies if r[0] == "error"]
        if bad:
            raise RuntimeError(f"a pool worker failed in {method}():\n{bad[0]}")
        return wall, [r[1] for r in replies], [r[2] for r in replies]

    def close(self):
        for c in self.conns:
            try:
                c.send(None)
            except (OSError, BrokenPipeError):
                pass
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
        self.conns, self.procs = [], []


# ---------------------------------------------------------------------------------------------
# The harness.


class Bench:
    """Interleaved-round timing of jaxstab entries and peers; see the module docstring."""

    def __init__(
        self,
        title: str,
        *,
        unit: str,
        rounds: int = DEFAULT_ROUNDS,
        extra_dists: Sequence[str] = (),
    ):
        if rounds < 1:
            raise ValueError(f"rounds: expected >= 1, got {rounds}")
        self.title, self.unit, self.rounds = title, unit, int(rounds)
        self.entries: list[Entry] = []
        self.pools: list[ProcessPool] = []
        self.extra_dists = tuple(extra_dists)
        self.load_start = os.getloadavg()
        self.load_rounds: list = []
        self.host_start: Optional[dict] = None  # host_check() before and after run()
        self.host_end: Optional[dict] = None
        self.started = time.time()
        per_core = self.load_start[0] / (os.cpu_count() or 1)
        if per_core > LOAD_WARN_PER_CORE:
            print(
                f"WARNING: machine load {self.load_start[0]:.2f} on {os.cpu_count()} cores "
                f"({per_core:.2f} per core > {LOAD_WARN_PER_CORE}) at start: timings will be "
                f"noisy; rerun on an idle machine for figures to report",
                file=sys.stderr,
                flush=True,
            )
        if rounds < DEFAULT_ROUNDS:
            print(
                f"note: {rounds} rounds (< {DEFAULT_ROUNDS}): not enough for figures to report",
                file=sys.stderr,
                flush=True,
            )

    # -- entries ---------------------------------------------------------------------------
    def add(
        self,
        name: str,
        fn: Callable[[], Any],
        *,
        n: int,
        kind: str,
        cores: str,
        x64: Optional[bool] = None,
        note: str = "",
        one_core: bool = False,
        reference: Optional[str] = None,
        **info,
    ) -> Entry:
        if kind not in ("jaxstab", "peer"):
            raise ValueError(f"kind: expected 'jaxstab' or 'peer', got {kind!r}")
        if any(e.name == name for e in self.entries):
            raise ValueError(f"name: {name!r} added twice")
        e = Entry(
            name=name,
            fn=fn,
            n=int(n),
            kind=kind,
            cores=cores,
            x64=x64,
            note=note,
            one_core=one_core,
            reference=reference,
            info=dict(info),
        )
        self.entries.append(e)
        return e

    def add_loop_peer(
        self,
        name: str,
        cls,
        data,
        *,
        n: int,
        take=take_rows,
        combine=concat_outputs,
        processes: Optional[int] = None,
        note: str = "",
        one_core: bool = True,
        reference: Optional[str] = None,
        one_core_reference: Optional[str] = None,
        **info,
    ):
        """A single-threaded loop peer, twice: ``name`` over a pool of ``processes``
        (default ``os.cpu_count()``) worker processes and ``name_1core`` on one core here.

        ``cls(part)`` builds the solver object once (in each worker, and once here on all the
        data); ``obj.build()`` makes the peer's model arrays (timed: phase ``build``) and
        ``obj.solve()`` returns the outputs for its part (phase ``solve``). ``take(data, sl)``
        cuts a contiguous part; ``combine`` joins the parts' outputs. ``reference`` and
        ``one_core_reference``: the jaxstab entries the two rows are compared with in the
        table (default: those given to :meth:`report`).
        """
        processes = int(processes or os.cpu_count() or 1)
        slices = contiguous_slices(n, processes)
        pool = ProcessPool(cls, [take(data, sl) for sl in slices])
        self.pools.append(pool)

        def pooled():
            wb, _, _ = pool.call("build")
            ws, per_worker, outs = pool.call("solve")
            return Timed(
                combine(outs), dict(build=wb, solve=ws, solve_slowest_worker=max(per_worker))
            )

        self.add(
            name,
            pooled,
            n=n,
            kind="peer",
            cores=f"pool {len(slices)} procs",
            note=note,
            reference=reference,
            pool_start_s=pool.start_s,
            pool_init_s=pool.init_s,
            part_sizes=[s.stop - s.start for s in slices],
            **info,
        )
        if one_core:
            t0 = time.perf_counter()
            obj = cls(data)
            init_s = time.perf_counter() - t0

            def single():
                t0 = time.perf_counter()
                obj.build()
                t1 = time.perf_counter()
                out = obj.solve()
                t2 = time.perf_counter()
                return Timed(out, dict(build=t1 - t0, solve=t2 - t1))

            self.add(
                name + "_1core",
                single,
                n=n,
                kind="peer",
                cores="1 core",
                note=note,
                one_core=True,
                reference=one_core_reference,
                init_s=init_s,
                **info,
            )

    def entry(self, name: str) -> Entry:
        for e in self.entries:
            if e.name == name:
                return e
        raise KeyError(name)

    def output(self, name: str):
        """The output of ``name``'s last timed call (a :class:`Timed`'s ``output``)."""
        return self.entry(name).output

    # -- running ---------------------------------------------------------------------------
    def _call(self, e: Entry):
        with _x64(e.x64):
            t0 = time.perf_counter()
            out = _block(e.fn())
            dt = time.perf_counter() - t0
        phases = None
        if isinstance(out, Timed):
            phases, out = dict(out.phases), out.output
        return dt, phases, out

    def run(self, *, progress: bool = True):
        """The host check, first calls, the interleaved rounds, the host check again."""
        self.host_start = host_check()
        if progress:
            print(f"  {host_line(self.host_start)}", file=sys.stderr, flush=True)
        for e in self.entries:
            dt, ph, out = self._call(e)
            e.first_call_s, e.first_phases, e.output = dt, ph, out
            if progress:
                print(f"  first call {e.name}: {dt:.3f} s", file=sys.stderr, flush=True)
        k = len(self.entries)
        for r in range(self.rounds):
            order = self.entries[r % k :] + self.entries[: r % k] if k else []
            t_round = time.perf_counter()
            for e in order:
                dt, ph, out = self._call(e)
                e.times.append(dt)
                e.output = out
                for key, v in (ph or {}).items():
                    e.phases.setdefault(key, []).append(v)
            self.load_rounds.append(os.getloadavg())
            if progress:
                print(
                    f"  round {r + 1}/{self.rounds}: {time.perf_counter() - t_round:.1f} s, "
                    f"load {self.load_rounds[-1][0]:.2f}",
                    file=sys.stderr,
                    flush=True,
                )
        self.close()
        self.host_end = host_check()
        if progress:
            print(f"  {host_line(self.host_end)}", file=sys.stderr, flush=True)

    def close(self):
        for p in self.pools:
            p.close()
        self.pools = []

    def refuse(self, name: str, reason: str):
        """Marks an entry as not reported (wrong answers): no statistics or ratios in the
        table or JSON summary; its raw times stay in the JSON for the record."""
        self.entry(name).refused = reason

    # -- summaries -------------------------------------------------------------------------
    def _per_item(self, e: Entry, xs):
        return [x / e.n for x in xs]

    def entry_summary(self, e: Entry) -> dict:
        d = dict(
            name=e.name,
            kind=e.kind,
            cores=e.cores,
            n=e.n,
            unit=self.unit,
            note=e.note,
            x64=e.x64,
            table_reference=e.reference,
            first_call_s=e.first_call_s,
            first_call_phases_s=e.first_phases,
            times_s=list(e.times),
            phases_s={k: list(v) for k, v in e.phases.items()},
            refused=e.refused,
            **e.info,
        )
        if e.refused is None and e.times:
            s = stats(e.times)
            d["seconds"] = s
            d["us_per_item"] = stats([1e6 * t for t in self._per_item(e, e.times)])
            d["phases_us_per_item"] = {
                k: stats([1e6 * t for t in self._per_item(e, v)]) for k, v in e.phases.items()
            }
            if e.first_call_s is not None:
                # the first call minus a steady call: trace + compile for a JAX program (zero
                # when an earlier entry already compiled the same program)
                d["first_call_minus_median_s"] = max(e.first_call_s - s["median"], 0.0)
        return d

    def ratio(self, peer: Entry, ref: Entry, phase: Optional[str] = None) -> Optional[dict]:
        """``peer / ref`` per item: ratio of medians and the per-round ratios' spread."""
        pt = peer.times if phase is None else peer.phases.get(phase)
        if not pt or not ref.times or peer.refused or ref.refused:
            return None
        pr = [(a / peer.n) / (b / ref.n) for a, b in zip(pt, ref.times)]
        return dict(
            peer=peer.name,
            reference=ref.name,
            phase=phase or "total",
            ratio_of_medians=float((np.median(pt) / peer.n) / (np.median(ref.times) / ref.n)),
            per_round=pr,
            per_round_stats=stats(pr),
        )

    def ratios(self) -> list:
        out = []
        refs = [e for e in self.entries if e.kind == "jaxstab"]
        for p in self.entries:
            if p.kind != "peer":
                continue
            for j in refs:
                for phase in (None,) + tuple(k for k in p.phases if k == "solve"):
                    r = self.ratio(p, j, phase)
                    if r is not None:
                        out.append(r)
        return out

    def summary(self) -> dict:
        return dict(
            title=self.title,
            unit=self.unit,
            rounds=self.rounds,
            method=(
                "first call of every entry timed alone (compile for JAX programs), then "
                f"{self.rounds} interleaved rounds (every entry once per round, order rotated "
                "by one each round); statistics over the rounds; ratios = peer / jaxstab "
                "time per item, ratio of medians and the spread of per-round ratios; loop "
                "peers over a pool of os.cpu_count() processes and on one core; first calls run in "
                "the order listed, so an entry that shares a compiled program with an earlier "
                "one shows no compile time"
            ),
            order=[e.name for e in self.entries],
            machine=machine_info(self.extra_dists),
            load_start=list(self.load_start),
            load_after_rounds=[list(x) for x in self.load_rounds],
            load_end=list(os.getloadavg()),
            cpu_count=os.cpu_count(),
            load_warning=bool(self.load_start[0] / (os.cpu_count() or 1) > LOAD_WARN_PER_CORE),
            host_check_start=self.host_start,
            host_check_end=self.host_end,
            host_ok=bool(
                self.host_start is not None
                and self.host_end is not None
                and self.host_start["ok"]
                and self.host_end["ok"]
            ),
            started_unix=self.started,
            wall_s=time.time() - self.started,
            entries=[self.entry_summary(e) for e in self.entries],
            ratios=self.ratios(),
        )

    # -- output ----------------------------------------------------------------------------
    def report(
        self, reference: Optional[str] = None, one_core_reference: Optional[str] = None, file=None
    ):
        """Prints the table: per entry the median time per item with min-max and IQR, the
        phases, and the ratio to the entry's own reference, else ``reference`` (and
        ``one_core_reference`` for one-core entries), with the range of per-round ratios. The
        JSON has the ratios of every peer to every jaxstab entry."""
        file = file or sys.stdout
        u = self.unit
        print(
            f"\n{self.title}: {self.rounds} interleaved rounds, us per {u} "
            f"(median [min-max], IQR); load {self.load_start[0]:.2f} -> {os.getloadavg()[0]:.2f} "
            f"on {os.cpu_count()} cores",
            file=file,
        )
        for when, check in (("start", self.host_start), ("end", self.host_end)):
            if check is not None:
                print(f"{host_line(check)}, at {when}", file=file)
        w = max([22] + [len(e.name) for e in self.entries])
        hdr = (
            f"{'entry':<{w}} {'cores':<20} {'n':>7} {'first s':>8} {'median':>10} "
            f"{'[min-max]':>21} {'IQR':>8} {'build':>9} {'solve':>9}  ratio (rounds)"
        )
        print(hdr, file=file)
        print("-" * len(hdr), file=file)
        by = {e.name: e for e in self.entries}
        for e in self.entries:
            if e.refused:
                print(f"{e.name:<{w}} {e.cores:<20} {e.n:>7} REFUSED: {e.refused}", file=file)
                continue
            us = [1e6 * t / e.n for t in e.times]
            s = stats(us)
            ph = {k: np.median(v) * 1e6 / e.n for k, v in e.phases.items()}
            fmt = lambda x: f"{x:.4g}" if x is not None else "-"
            ratio_txt = ""
            ref = None
            if e.kind == "peer":
                ref = by.get(e.reference) if e.reference else None
                if ref is None and e.one_core and one_core_reference:
                    ref = by.get(one_core_reference)
                ref = ref or by.get(reference)
            if ref is not None:
                r = self.ratio(e, ref)
                if r is not None:
                    ps = r["per_round_stats"]
                    ratio_txt = (
                        f"{r['ratio_of_medians']:.3g}x vs {ref.name} "
                        f"({ps['min']:.3g}-{ps['max']:.3g})"
                    )
                    rs = self.ratio(e, ref, "solve") if "solve" in e.phases else None
                    if rs is not None:
                        ratio_txt += f"; solve only {rs['ratio_of_medians']:.3g}x"
            print(
                f"{e.name:<{w}} {e.cores:<20} {e.n:>7} {fmt(e.first_call_s):>8} "
                f"{fmt(s['median']):>10} {'[' + fmt(s['min']) + '-' + fmt(s['max']) + ']':>21} "
                f"{fmt(s['iqr']):>8} {fmt(ph.get('build')):>9} {fmt(ph.get('solve')):>9}  "
                f"{ratio_txt}",
                file=file,
            )
        print(
            "cores: 'N threads' = jaxstab's host threads; 'pool N procs' = a single-threaded "
            "loop over N worker processes (equal cores); '1 core' = the same loop in one "
            "process. Ratio > 1: the peer is slower per item. 'first s' is the first call "
            "(compile for JAX programs), never part of the median.",
            file=file,
        )

    def write(self, path: str, extra: Optional[dict] = None) -> dict:
        out = self.summary()
        out.update(extra or {})
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as fh:
            json.dump(out, fh, indent=1, default=_json_default)
        print(f"wrote {path}", file=sys.stderr)
        return out


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    return str(o)


def add_common_args(ap, default_json: str):
    """``--rounds`` and ``--json`` (alias ``--out``) for every benchmark script."""
    ap.add_argument(
        "--rounds",
        type=int,
        default=DEFAULT_ROUNDS,
        help=f"interleaved timing rounds (default {DEFAULT_ROUNDS}; at least 5 for "
        "figures to report)",
    )
    ap.add_argument(
        "--json",
        "--out",
        dest="json",
        default=default_json,
        help="where to write the JSON (default: %(default)s)",
    )


def results_path(name: str) -> str:
    """``benchmarks/results/NAME`` relative to this file (no absolute path is stored)."""
    return os.path.join(
        os.path.relpath(os.path.dirname(os.path.abspath(__file__))), "results", name
    )
