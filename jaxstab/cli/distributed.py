"""``jaxstab screen`` over several processes: ``--processes N`` on this machine, or one member
of a multi-host run (``--cluster``, or ``--coordinator/--num-processes/--process-id``).

With ``--processes N`` the command starts N members on this machine and supervises them
(:mod:`jaxstab.cli.launch`: forked, a loopback coordinator on a free port, process ``i``
pinned to its share of the cores this command may use): when one exits with an error or is
killed, the others are stopped and the command exits with one ``error:`` line naming it. Each
member draws its blocks of
candidates (:class:`jaxstab.distributed.BlockDraw`), screens them, optionally writes its
shard (``--shard-out``), and sends it to process 0, which writes ``--out`` (and its JSON
summary, and ``--csv``) under a temporary name and renames it when complete. Exit codes: 0
success, 2 bad usage, 1 a failed run (a process died, hung past ``--timeout``, or failed).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

import numpy as np

from jaxstab.cli.pipeline import (
    checked_count,
    device_line,
    load_scene_operation,
    op_json,
    output_paths,
    quantile_values,
    count_statuses,
    version_info,
    writable_file,
    print_screen_summary,
    settle_certified,
)
from jaxstab.cli.progress import Progress, UsageError

_PLACEHOLDER = "{process}"


def add_arguments(p) -> None:
    """The ``screen`` command's options of a run over several processes."""
    g = p.add_argument_group("several processes or hosts (candidates drawn in blocks)")
    g.add_argument(
        "--processes",
        type=int,
        default=None,
        metavar="N",
        help="screen in N processes started on this machine (1: the same draw in this one)",
    )
    g.add_argument(
        "--cluster",
        action="store_true",
        help="be one process of a multi-host run, joined from the cluster's environment "
        "(SLURM's srun, Open MPI)",
    )
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address")
    g.add_argument("--num-processes", type=int, default=None, help="processes in the run")
    g.add_argument("--process-id", type=int, default=None, help="this process's index")
    g.add_argument(
        "--block",
        type=int,
        default=None,
        help="draws per block (default 4096): block b is drawn from the seed and b, so the "
        "candidates do not depend on the number of processes",
    )
    g.add_argument(
        "--shard-out",
        default=None,
        metavar="PATTERN",
        help="each process also writes its share here ('{process}' replaced by its index)",
    )
    g.add_argument(
        "--resume",
        action="store_true",
        help="a process whose --shard-out file of the same run exists takes it instead of "
        "screening again",
    )
    g.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="seconds a process may go without finishing a block (hung; default 300, four "
        "times as long for its first block, which compiles) or without a heartbeat (dead; "
        "at most 30) before the others stop with an error",
    )


def requested(args) -> bool:
    """Whether ``args`` ask for a run over processes (any of :func:`add_arguments`' options;
    ``--block``, ``--shard-out`` alone: the block draw in this one process)."""
    return bool(
        args.processes is not None
        or args.block is not None
        or args.shard_out is not None
        or args.resume
        or args.timeout is not None
        or args.cluster
        or args.coordinator is not None
        or args.num_processes is not None
        or args.process_id is not None
    )


def _check_args(args) -> None:
    if args.block is None:
        args.block = 4096
    if args.timeout is None:
        args.timeout = 300.0
    checked_count("--n", args.n)
    checked_count("--block", args.block)
    if args.processes is not None:
        checked_count("--processes", args.processes)
    if not (np.isfinite(args.timeout) and args.timeout > 0):
        raise UsageError(f"--timeout: expected a positive number of seconds, got {args.timeout}")
    explicit = [args.coordinator, args.num_processes, args.process_id]
    if any(v is not None for v in explicit) and any(v is None for v in explicit):
        raise UsageError(
            "--coordinator, --num-processes, --process-id: expected all three or none, got "
            + ", ".join(
                f"{k}={v}"
                for k, v in zip(("--coordinator", "--num-processes", "--process-id"), explicit)
            )
        )
    if args.num_processes is not None:
        checked_count("--num-processes", args.num_processes)
        if not 0 <= args.process_id < args.num_processes:
            raise UsageError(
                f"--process-id: expected 0 <= id < --num-processes = {args.num_processes}, "
                f"got {args.process_id}"
            )
    if args.processes is not None and (args.cluster or args.coordinator is not None):
        raise UsageError(
            "--processes: starts the processes on this machine; with --cluster or "
            "--coordinator each process is started by you (or the cluster): drop it"
        )
    if args.cluster and args.coordinator is not None:
        raise UsageError("--cluster: takes the run from the environment; drop --coordinator")
    if args.resume and args.shard_out is None:
        raise UsageError("--resume: needs --shard-out (the shards it resumes from)")
    if getattr(args, "model", None) not in (None, "grasp"):
        raise UsageError(
            f"--model {args.model}: the multi-process screen runs the grasp model only so far "
            "(drop --processes/--cluster/--coordinator, or --model)"
        )


def cmd_screen(args, prog: Progress) -> int:
    """``jaxstab screen`` with any of the options of :func:`add_arguments`."""
    _check_args(args)
    member = args.cluster or args.coordinator is not None
    if args.processes is not None and args.processes > 1 and not member:
        from jaxstab.cli.launch import launch

        return launch(args, prog, _check_run, _member)
    return _member(args, prog)


def _check_run(args) -> None:
    """The checks of a run made once, before its members start their work: one error line,
    not one per process."""
    output_paths(args.out)
    if args.csv:
        writable_file(args.csv, "--csv")
    _no_environment(load_scene_operation(args.scene, args.operation)[0])


def _no_environment(scene) -> None:
    if getattr(scene, "environment", None) is not None:
        raise UsageError(
            "--processes/--cluster: a scene with an environment (supports) is screened in one "
            "process so far (drop the multi-process options)"
        )


# ------------------------------------------------------------------------------- a member


def _shard_path(pattern: str, i: int) -> str:
    if _PLACEHOLDER in pattern:
        return pattern.replace(_PLACEHOLDER, str(i))
    stem, ext = os.path.splitext(pattern)
    return f"{stem}.{i}{ext or '.npz'}"


def _atomic_write(path: str, write, by_path: bool = False) -> None:
    """``write(file)`` (``write(name)`` with ``by_path``) into ``path``'s folder under a
    temporary name, renamed to ``path`` once complete: a reader never sees a partial file
    under ``path``."""
    tmp = os.path.join(
        os.path.dirname(os.path.abspath(path)),
        f".{os.path.basename(path)}.partial-{os.getpid()}",
    )
    try:
        if by_path:
            write(tmp)
        else:
            with open(tmp, "wb") as f:
                write(f)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


class _Clock:
    """Where a member's time goes: marks (seconds since the command started, ``t0``) and the
    compilation events JAX reports (:mod:`jax.monitoring`): tracing and lowering (paid in every
    process, cache or not), backend compilations (``compile_s``, cache misses) and cache
    loads (``cache_load_s``, hits)."""

    _DURATIONS = {
        "/jax/core/compile/jaxpr_trace_duration": "trace_s",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
        "/jax/core/compile/backend_compile_duration": "backend_s",
        "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s",
    }

    def __init__(self, t0=None):
        import jax.monitoring as mon

        self.t0 = time.time() if t0 is None else float(t0)
        self.marks: dict = {}
        self.cpu: dict = {}  # this process's CPU seconds (all its threads) at each mark
        self.sums = dict.fromkeys(self._DURATIONS.values(), 0.0)
        self.requests = self.hits = 0
        self._mon = mon
        mon.register_event_duration_secs_listener(self._duration)
        mon.register_event_listener(self._event)

    def _duration(self, event: str, duration_secs: float, **kwargs: str | int) -> None:
        key = self._DURATIONS.get(event)
        if key is not None:
            self.sums[key] += float(duration_secs)

    def _event(self, event: str, **kwargs: str | int) -> None:
        if event == "/jax/compilation_cache/compile_requests_use_cache":
            self.requests += 1
        elif event == "/jax/compilation_cache/cache_hits":
            self.hits += 1

    def mark(self, name: str) -> None:
        self.marks[name] = round(time.time() - self.t0, 4)
        self.cpu[name] = round(time.process_time(), 4)

    def report(self) -> dict:
        s = self.sums
        return dict(
            marks=dict(self.marks),
            cpu=dict(self.cpu),
            trace_s=round(s["trace_s"], 4),
            lower_s=round(s["lower_s"], 4),
            compile_s=round(max(0.0, s["backend_s"] - s["cache_load_s"]), 4),
            cache_load_s=round(s["cache_load_s"], 4),
            cache_hits=self.hits,
            cache_misses=self.requests - self.hits,
        )

    def close(self) -> None:
        self._mon.unregister_event_duration_listener(self._duration)
        self._mon.unregister_event_listener(self._event)


def _member(args, prog: Progress) -> int:
    from jaxstab import distributed as dist
    from jaxstab.cli.launch import process_start_time

    clock = _Clock(getattr(args, "launch_t0", None) or process_start_time())
    try:
        return _member_joined(args, prog, dist, clock)
    finally:
        clock.close()


def _member_joined(args, prog, dist, clock) -> int:
    member = args.cluster or args.coordinator is not None
    # stopped by the launcher (or a scheduler): unwind, so no temporary file stays behind
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if member:
        try:
            dist.initialize(
                args.coordinator,
                args.num_processes,
                args.process_id,
                heartbeat_timeout=min(30.0, args.timeout),
            )
        except Exception as e:
            print(f"error: joining the run: {type(e).__name__}: {e}", file=sys.stderr)
            return 1
    try:
        group = dist.ProcessGroup(
            "cli-screen", timeout=args.timeout, heartbeat_timeout=min(30.0, args.timeout)
        )
    except Exception as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    clock.mark("joined")
    me, count = group.index, group.count
    tag = f"process {me}/{count}: " if count > 1 else ""
    try:
        return _member_run(args, prog, dist, group, tag, clock)
    except UsageError as e:
        print(f"error: {tag}{e}", file=sys.stderr, flush=True)
        _post(group, f"usage error: {e}")
        return 2
    except dist.DistributedError as e:
        print(f"error: {tag}{e}", file=sys.stderr, flush=True)
        return 1
    except Exception as e:
        _post(group, f"{type(e).__name__}: {e}")
        raise


def _post(group, message: str) -> None:
    try:
        group.fail(message)
    except Exception:
        pass


def _run_config(args, scene, name: str, count: int) -> dict:
    """What every member must agree on (and a resumed shard must have been written with)."""
    import hashlib

    with open(args.scene, "rb") as f:
        file_digest = hashlib.sha256(f.read()).hexdigest()
    return dict(
        scene_file=file_digest,
        scene=repr(scene),
        operation=name,
        n=args.n,
        seed=args.seed,
        block=args.block,
        certify=bool(args.certify),
        processes=count,
    )


def _resumed(args, dist, group, run: dict, shard, lo: int, hi: int, prog, tag: str):
    """The payload of this member's shard of the same run (``--resume``), or ``None``."""
    me = group.index
    if not (shard and args.resume and os.path.isfile(shard)):
        return None
    try:
        with open(shard, "rb") as f:
            data = f.read()
        _, meta = dist.unpack(data)
    except Exception as e:
        raise UsageError(f"--resume: {shard}: cannot read it as a shard ({e})") from None
    if meta.get("run") != run or meta.get("process") != me:
        raise UsageError(
            f"--resume: {shard} was written by another run (process {meta.get('process')}, "
            f"{meta.get('run')}); remove it or choose another --shard-out"
        )
    prog.note(f"{tag}blocks {lo}..{hi - 1} taken from {shard} (--resume)")
    for _ in range(lo, hi):
        group.progress()
    return data


def _screen_share(args, prog, group, scene, op, draw, lo: int, hi: int, tag: str, clock):
    """Draws and screens blocks ``lo..hi-1``: ``(arrays, meta)`` of this member's share."""
    from jaxstab.cli.files import screened_arrays
    from jaxstab.cli.plots import grip_face_coordinates
    from jaxstab.screening import screen

    parts, counts, n_lps, settled = [], np.zeros(3, int), 0, 0
    spent = np.zeros(4)  # wall and CPU seconds: drawing + IK, screening
    for b in range(lo, hi):
        t0 = np.array([time.perf_counter(), time.process_time()])
        cands = draw.block_candidates(scene, b)
        spent[:2] += np.array([time.perf_counter(), time.process_time()]) - t0
        counts += [cands.n_requested, cands.n_dropped_ik, cands.n_dropped_limits]
        if cands.n:
            t0 = np.array([time.perf_counter(), time.process_time()])
            res = screen(scene, cands, op, certify=args.certify, progress=False)
            if args.certify:
                res, s = settle_certified(scene, cands, op, res)
                settled += s
            spent[2:] += np.array([time.perf_counter(), time.process_time()]) - t0
            n_lps += res.n_lps
            params = grip_face_coordinates(scene, cands.grip_pos, cands.grip_rot)
            arrays = screened_arrays(cands, params, res)
            parts.append({k: np.asarray(v) for k, v in arrays.items()})
        if b == lo:
            clock.mark("first_block")
        group.progress()
        prog.note(f"{tag}block {b - lo + 1}/{hi - lo} ({b}) screened, {cands.n} candidates")
    clock.mark("screened")
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    meta = dict(
        blocks=[lo, hi],
        requested=int(counts[0]),
        dropped_ik=int(counts[1]),
        dropped_limits=int(counts[2]),
        screen_seconds=float(spent[2]),
        sample_seconds=float(spent[0]),
        screen_cpu_seconds=float(spent[3]),
        sample_cpu_seconds=float(spent[1]),
        n_lps=n_lps,
        settled=settled,
    )
    return arrays, meta


def _member_run(args, prog, dist, group, tag: str, clock) -> int:
    me, count = group.index, group.count
    if me == 0:
        output_paths(args.out)
        if args.csv:
            writable_file(args.csv, "--csv")
    scene, name, op, _ = load_scene_operation(args.scene, args.operation)
    _no_environment(scene)
    clock.mark("loaded")
    draw = dist.BlockDraw(args.n, args.seed, args.block)
    run = _run_config(args, scene, name, count)
    group.agree(run)
    lo, hi = dist.share(draw.n_blocks, me, count)
    shard = _shard_path(args.shard_out, me) if args.shard_out else None
    payload = _resumed(args, dist, group, run, shard, lo, hi, prog, tag)
    if payload is None:
        arrays, meta = _screen_share(args, prog, group, scene, op, draw, lo, hi, tag, clock)
        meta.update(run=run, process=me, timings=clock.report())
        payload = dist.pack(arrays, meta)
        if shard:
            os.makedirs(os.path.dirname(os.path.abspath(shard)), exist_ok=True)
            _atomic_write(shard, lambda f: f.write(payload))
    clock.mark("sent")
    got = group.gather(payload)
    if got is None:  # not process 0: process 0 wrote the output
        return 0
    clock.mark("gathered")
    shares = [dist.unpack(g) for g in got]
    return _write_outputs(args, scene, name, op, group, shares, clock)


def _summary(args, name: str, op, merged: dict, metas: list, count: int) -> dict:
    n_kept = int(merged["margin"].shape[0])
    stable = merged["stable"]
    return dict(
        scene=os.path.abspath(args.scene),
        operation=op_json(name, op),
        seed=args.seed,
        certify=bool(args.certify),
        candidates=dict(
            requested=sum(m["requested"] for m in metas),
            kept=n_kept,
            dropped_ik=sum(m["dropped_ik"] for m in metas),
            dropped_limits=sum(m["dropped_limits"] for m in metas),
        ),
        stable=int(np.sum(stable)),
        stable_fraction=float(np.mean(stable)),
        margin_quantiles=quantile_values(merged["margin"]),
        status_counts=count_statuses(merged["status"]),
        settled_by_highs=sum(m["settled"] for m in metas),
        n_lps=sum(m["n_lps"] for m in metas),
        distributed=dict(
            processes=count,
            block=args.block,
            blocks=[m["blocks"] for m in metas],
            screen_seconds=[m["screen_seconds"] for m in metas],
            sample_seconds=[m["sample_seconds"] for m in metas],
            screen_cpu_seconds=[m.get("screen_cpu_seconds") for m in metas],
            sample_cpu_seconds=[m.get("sample_cpu_seconds") for m in metas],
            # per process: marks in seconds since the command started (and its CPU seconds
            # then), compilation sums; forked members: the launcher's CPU before the fork
            timings=[m.get("timings") for m in metas],
            launcher_cpu_seconds=getattr(args, "launch_cpu", None),
        ),
        arrays={k: list(np.shape(v)) for k, v in merged.items()},
        device=device_line(),
        versions=version_info(),
    )


def _write_outputs(args, scene, name, op, group, shares, clock) -> int:
    """Process 0: the merged npz, its JSON summary and ``--csv``, each complete or absent."""
    from jaxstab.cli.files import write_csv

    npz, js = output_paths(args.out)
    keys = next((list(a) for a, _ in shares if a), [])
    if not keys:
        raise UsageError("no candidate survived IK: nothing to screen")
    merged = {k: np.concatenate([a[k] for a, _ in shares if a]) for k in keys}
    merged["forces"] = np.asarray(op.forces())
    metas = [m for _, m in shares]
    summary = _summary(args, name, op, merged, metas, group.count)
    _atomic_write(npz, lambda f: np.savez(f, **merged))  # type: ignore[arg-type]
    clock.mark("written")
    if metas[0].get("timings") is not None:  # (not a resumed shard) its own, up to date
        metas[0]["timings"]["marks"].update(clock.marks)
        metas[0]["timings"]["cpu"].update(clock.cpu)
    _atomic_write(js, lambda f: f.write(json.dumps(summary, indent=2).encode()))
    written = [npz, js]
    if args.csv:
        from jaxstab import Candidates
        from jaxstab.results import ScreenResult

        cands = Candidates(
            q=tuple(merged[f"q_{i}"] for i in range(scene.k)),
            grip_pos=merged["grip_pos"],
            grip_rot=merged["grip_rot"],
        )
        res = ScreenResult(
            margin=merged["margin"],
            stable=merged["stable"],
            per_primitive=merged["per_primitive"],
            worst_primitive=merged["worst_primitive"],
            apex_margin=merged["apex_margin"],
            status=merged["status"],
            timings={},
            n_lps=0,
            early_stop=False,
            robust="polyhedral",
        )
        params = merged["grip_params"]
        _atomic_write(args.csv, lambda p: write_csv(p, cands, res, params), by_path=True)
        written.append(args.csv)
    group.finish()
    print_screen_summary(summary, name, op, args.certify, written, processes=group.count)
    return 0
