"""Runs each test module in a pytest process of its own, several at a time (``make test``).

A fresh process per module: after many compilations in one process, XLA's CPU compiler has
twice ended in a segmentation fault (each module alone passes). Several at a time: most of a
module's time is single-threaded XLA compilation, so on a machine of N cores N modules run
side by side in about the time of one. The slowest modules start first. Each module's output
is printed whole when it finishes; the exit status is non-zero if any module failed.

The modules share one JAX persistent compilation cache (a temporary folder, removed at the
end, unless ``JAX_COMPILATION_CACHE_DIR`` is set): most of the suite's time is XLA compiling
the solvers, and modules compile many of the same functions at the same shapes. (Measured:
``tests/test_screen.py`` 229 s with an empty cache, 34 s with the cache it had filled.)

The tests compile their XLA programs quickly rather than well (``tests/conftest.py``,
``TEST_XLA_FLAGS``), except the modules of ``DEFAULT_XLA``, which keep XLA's defaults, so that
the default build of the JAX kernels is tested too.

    python tools/run_test_modules.py [--jobs N] [pytest args --] tests/test_a.py tests/test_b.py ...
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

# The slowest modules, slowest first (measured in benchmarks/RESULTS.md, "Test suite"), so
# that the longest ones never start last; the others follow by name.
SLOW_FIRST = (
    "test_contact.py",
    "test_solver.py",
    "test_contact_layout.py",
    "test_contact_native.py",
    "test_native.py",
    "test_grasp_margin.py",
    "test_refine.py",
    "test_kinematics.py",
    "test_lp_default_xla.py",
)


# Modules run with XLA's default compiler flags (JAXSTAB_TEST_XLA=default): the JAX contact
# kernel against the native one, the JAX LP interior point against a reference.
DEFAULT_XLA = ("test_contact_native.py", "test_lp_default_xla.py")


def _order(modules):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    return sorted(modules, key=lambda m: (rank.get(os.path.basename(m), len(rank)), m))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=0, help="processes at a time (0: the CPU count)")
    ap.add_argument("modules", nargs="+")
    args, pytest_args = ap.parse_known_args(argv)
    jobs = args.jobs or os.cpu_count() or 1
    pending = _order(args.modules)
    running, failed = [], []
    start = time.perf_counter()
    env = dict(os.environ)
    cache = None
    if not env.get("JAX_COMPILATION_CACHE_DIR"):
        cache = tempfile.TemporaryDirectory(prefix="jaxstab-xla-cache-")
        env["JAX_COMPILATION_CACHE_DIR"] = cache.name
    # Cache every compilation worth a fifth of a second (JAX's default is one second).
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    print(
        f"running {len(pending)} test modules, {jobs} at a time "
        f"(XLA compilation cache {env['JAX_COMPILATION_CACHE_DIR']}; XLA's default flags "
        f"for {', '.join(DEFAULT_XLA)}, the tests' quick flags for the others)",
        flush=True,
    )
    while pending or running:
        while pending and len(running) < jobs:
            mod = pending.pop(0)
            log = tempfile.TemporaryFile(mode="w+")
            # --durations: each module's slowest tests are printed, for the CI log.
            cmd = [
                sys.executable,
                "-m",
                "pytest",
                "-q",
                "-p",
                "no:cacheprovider",
                "--durations=5",
                *pytest_args,
                mod,
            ]
            menv = dict(env)
            if os.path.basename(mod) in DEFAULT_XLA:
                menv["JAXSTAB_TEST_XLA"] = "default"
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=menv)
            running.append((mod, proc, log, time.perf_counter()))
        time.sleep(0.5)
        for item in list(running):
            mod, proc, log, t0 = item
            if proc.poll() is None:
                continue
            running.remove(item)
            log.seek(0)
            status = "ok" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
            print(f"== {mod}: {status} in {time.perf_counter() - t0:.0f} s", flush=True)
            print(log.read().rstrip(), flush=True)
            log.close()
            if proc.returncode != 0:
                failed.append(mod)
    print(
        f"== {len(args.modules) - len(failed)} of {len(args.modules)} modules passed "
        f"in {time.perf_counter() - start:.0f} s",
        flush=True,
    )
    if failed:
        print("failed: " + " ".join(failed), flush=True)
    if cache is not None:
        cache.cleanup()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
