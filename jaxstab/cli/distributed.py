"""``jaxstab screen`` over several processes: ``--processes N`` on this machine, or one member
of a multi-host run (``--cluster``, or ``--coordinator/--num-processes/--process-id``).

With ``--processes N`` the command starts N copies of itself on this machine (loopback
coordinator on a free port; process ``i`` pinned to its share of the cores this command may
use) and supervises them: when one exits with an error or is killed, the others are stopped
and the command exits with one ``error:`` line naming it. Each member draws its blocks of
candidates (:class:`jaxstab.distributed.BlockDraw`), screens them, optionally writes its
shard (``--shard-out``), and sends it to process 0, which writes ``--out`` (and its JSON
summary, and ``--csv``) under a temporary name and renames it when complete. Exit codes: 0
success, 2 bad usage, 1 a failed run (a process died, hung past ``--timeout``, or failed).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np

from jaxstab.cli.pipeline import (
    _count,
    _device_line,
    _load,
    _op_desc,
    _op_json,
    _output_paths,
    _quantile_line,
    _quantiles,
    _status_counts,
    _versions,
    _writable_file,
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
    _count("--n", args.n)
    _count("--block", args.block)
    if args.processes is not None:
        _count("--processes", args.processes)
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
        _count("--num-processes", args.num_processes)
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
        # checked before any process starts: one error line, not one per process
        _output_paths(args.out)
        if args.csv:
            _writable_file(args.csv, "--csv")
        _no_environment(_load(args.scene, args.operation)[0])
        return _launch(args, prog)
    return _member(args, prog)


def _no_environment(scene) -> None:
    if getattr(scene, "environment", None) is not None:
        raise UsageError(
            "--processes/--cluster: a scene with an environment (supports) is screened in one "
            "process so far (drop the multi-process options)"
        )


# ------------------------------------------------------------------------------ launcher


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _child_argv(argv, n: int, i: int, port: int) -> list:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--processes":
            skip = True
            continue
        if a.startswith("--processes="):
            continue
        out.append(a)
    return (
        [sys.executable, "-m", "jaxstab"]
        + out
        + [
            "--coordinator",
            f"127.0.0.1:{port}",
            "--num-processes",
            str(n),
            "--process-id",
            str(i),
        ]
    )


def _cores(i: int, n: int) -> set:
    try:
        mine = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux: no pinning
        return set()
    if n >= len(mine):
        return {mine[i % len(mine)]}
    lo, hi = i * len(mine) // n, (i + 1) * len(mine) // n
    return set(mine[lo:hi])


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by signal {-code} ({signal.Signals(-code).name})"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with status {code}"


def _launch(args, prog: Progress) -> int:
    n = args.processes
    port = _free_port()
    argv = list(getattr(args, "argv", None) or sys.argv[1:])
    t0 = time.time()
    children = []
    try:
        for i in range(n):
            c = subprocess.Popen(_child_argv(argv, n, i, port))
            cores = _cores(i, n)
            if cores:
                try:
                    os.sched_setaffinity(c.pid, cores)
                except OSError:
                    pass
            children.append(c)
            prog.note(f"started process {i} (pid {c.pid}, cores {sorted(cores)})")
        failed = None
        while failed is None and any(c.poll() is None for c in children):
            for i, c in enumerate(children):
                if c.poll() not in (None, 0):
                    failed = i
                    break
            time.sleep(0.05)
        if failed is None:
            bad = [i for i, c in enumerate(children) if c.returncode != 0]
            failed = bad[0] if bad else None
        if failed is None:
            return 0
        code = children[failed].returncode
        # the others get a moment to print their own error, then are stopped
        _stop(children, grace=2.0)
        npz = args.out if args.out.endswith(".npz") else args.out + ".npz"
        written = os.path.exists(npz) and os.path.getmtime(npz) >= t0
        print(
            f"error: process {failed} (pid {children[failed].pid}) {_exit_text(code)}; "
            f"stopped the other {n - 1}; "
            + (f"{npz} was written before" if written else f"{npz} not written"),
            file=sys.stderr,
            flush=True,
        )
        return 2 if code == 2 else 1
    except KeyboardInterrupt:
        _stop(children, grace=0.0)
        raise
    finally:
        _stop(children, grace=0.0)


def _stop(children, grace: float) -> None:
    end = time.time() + grace
    while time.time() < end and any(c.poll() is None for c in children):
        time.sleep(0.05)
    for c in children:
        if c.poll() is None:
            c.terminate()
    end = time.time() + 5.0
    for c in children:
        try:
            c.wait(max(0.0, end - time.time()))
        except subprocess.TimeoutExpired:
            c.kill()
            c.wait()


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


def _member(args, prog: Progress) -> int:
    from jaxstab import distributed as dist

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
    me, count = group.index, group.count
    tag = f"process {me}/{count}: " if count > 1 else ""
    try:
        return _member_run(args, prog, dist, group, me, count, tag)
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


def _member_run(args, prog, dist, group, me: int, count: int, tag: str) -> int:
    from jaxstab.cli.plots import grip_face_coordinates
    from jaxstab.cli.files import _candidate_arrays, _write_csv
    from jaxstab.screening import screen

    if me == 0:
        npz, js = _output_paths(args.out)
        if args.csv:
            _writable_file(args.csv, "--csv")
    scene, name, op, _ = _load(args.scene, args.operation)
    _no_environment(scene)
    draw = dist.BlockDraw(args.n, args.seed, args.block)
    with open(args.scene, "rb") as f:
        import hashlib

        file_digest = hashlib.sha256(f.read()).hexdigest()
    run = dict(
        scene_file=file_digest,
        scene=repr(scene),
        operation=name,
        n=args.n,
        seed=args.seed,
        block=args.block,
        certify=bool(args.certify),
        processes=count,
    )
    group.agree(run)
    lo, hi = dist.share(draw.n_blocks, me, count)
    shard = _shard_path(args.shard_out, me) if args.shard_out else None
    payload = None
    if shard and args.resume and os.path.isfile(shard):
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
        payload = data
        prog.note(f"{tag}blocks {lo}..{hi - 1} taken from {shard} (--resume)")
        for _ in range(lo, hi):
            group.progress()
    if payload is None:
        parts, counts, t_screen, t_sample, n_lps, settled = [], np.zeros(3, int), 0.0, 0.0, 0, 0
        for b in range(lo, hi):
            t0 = time.perf_counter()
            cands = draw.block_candidates(scene, b)
            t_sample += time.perf_counter() - t0
            counts += [cands.n_requested, cands.n_dropped_ik, cands.n_dropped_limits]
            if cands.n:
                t0 = time.perf_counter()
                res = screen(scene, cands, op, certify=args.certify, progress=False)
                if args.certify:
                    res, s = settle_certified(scene, cands, op, res)
                    settled += s
                t_screen += time.perf_counter() - t0
                n_lps += res.n_lps
                params = grip_face_coordinates(scene, cands.grip_pos, cands.grip_rot)
                arrays = _candidate_arrays(cands, params)
                arrays.update(
                    margin=res.margin,
                    stable=res.stable,
                    per_primitive=res.per_primitive,
                    worst_primitive=res.worst_primitive,
                    apex_margin=res.apex_margin,
                    status=res.status,
                )
                parts.append({k: np.asarray(v) for k, v in arrays.items()})
            group.progress()
            prog.note(f"{tag}block {b - lo + 1}/{hi - lo} ({b}) screened, {cands.n} candidates")
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
        meta = dict(
            run=run,
            process=me,
            blocks=[lo, hi],
            requested=int(counts[0]),
            dropped_ik=int(counts[1]),
            dropped_limits=int(counts[2]),
            screen_seconds=t_screen,
            sample_seconds=t_sample,
            n_lps=n_lps,
            settled=settled,
        )
        payload = dist.pack(arrays, meta)
        if shard:
            os.makedirs(os.path.dirname(os.path.abspath(shard)), exist_ok=True)
            _atomic_write(shard, lambda f: f.write(payload))
    got = group.gather(payload)
    if got is None:  # not process 0: process 0 wrote the output
        return 0
    shares = [dist.unpack(g) for g in got]
    keys = next((list(a) for a, _ in shares if a), [])
    if not keys:
        raise UsageError("no candidate survived IK: nothing to screen")
    merged = {k: np.concatenate([a[k] for a, _ in shares if a]) for k in keys}
    merged["forces"] = np.asarray(op.forces())
    metas = [m for _, m in shares]
    n_kept = int(merged["margin"].shape[0])
    requested = sum(m["requested"] for m in metas)
    stable = merged["stable"]
    summary = dict(
        scene=os.path.abspath(args.scene),
        operation=_op_json(name, op),
        seed=args.seed,
        certify=bool(args.certify),
        candidates=dict(
            requested=requested,
            kept=n_kept,
            dropped_ik=sum(m["dropped_ik"] for m in metas),
            dropped_limits=sum(m["dropped_limits"] for m in metas),
        ),
        stable=int(np.sum(stable)),
        stable_fraction=float(np.mean(stable)),
        margin_quantiles=_quantiles(merged["margin"]),
        status_counts=_status_counts(merged["status"]),
        settled_by_highs=sum(m["settled"] for m in metas),
        n_lps=sum(m["n_lps"] for m in metas),
        distributed=dict(
            processes=count,
            block=args.block,
            blocks=[m["blocks"] for m in metas],
            screen_seconds=[m["screen_seconds"] for m in metas],
            sample_seconds=[m["sample_seconds"] for m in metas],
        ),
        arrays={k: list(np.shape(v)) for k, v in merged.items()},
        device=_device_line(),
        versions=_versions(),
    )
    _atomic_write(npz, lambda f: np.savez(f, **merged))  # type: ignore[arg-type]
    _atomic_write(js, lambda f: f.write(json.dumps(summary, indent=2).encode()))
    written = [npz, js]
    if args.csv:
        from jaxstab import Candidates
        from jaxstab.screening import ScreenResult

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
        _atomic_write(args.csv, lambda p: _write_csv(p, cands, res, params), by_path=True)
        written.append(args.csv)
    group.finish()
    q = summary["margin_quantiles"]
    print(
        f"{n_kept}/{requested} candidates kept; {summary['stable']} stable "
        f"({100 * summary['stable_fraction']:.1f}%) under {_op_desc(name, op)}"
        f"{'' if args.certify else ' (not certified)'}; {count} process"
        f"{'es' if count > 1 else ''}"
    )
    if q:
        print("margin min/10%/50%/90%/max: " + _quantile_line(q))
    print("wrote " + ", ".join(written))
    return 0
