"""The ``jaxstab`` command line: ``demo``, ``screen``, ``refine``, ``check``, ``show``, ``bench``.

Run ``jaxstab --help`` (or ``python -m jaxstab --help``). Exit codes: 0 success; 2 bad usage
(bad arguments, an output path that cannot be written, a missing or bad scene file, a
``--from`` file that does not fit the scene) or a failed benchmark, with one ``error: ...`` line
on stderr and no traceback. Arguments and output paths are checked before any work starts.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from jaxstab.cli.commands import (
    PICTURE_TYPES,
    BENCHES,
    cmd_bench,
    cmd_check,
    cmd_demo,
    cmd_screen,
    cmd_show,
)
from jaxstab.cli import distributed as _distributed
from jaxstab.cli.pipeline import MAX_REFINE, NEAR_MISS
from jaxstab.cli.refine_command import cmd_refine
from jaxstab.cli.progress import Progress, UsageError
from jaxstab.compilation_cache import enable_compilation_cache


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one ``error: ...`` line (a UsageError), no usage block."""

    def error(self, message):
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except for flags and options without one."""

    def _get_help_string(self, action):
        if (
            action.default is None
            or action.default is False
            or action.default is argparse.SUPPRESS
            or "%(default)" in (action.help or "")
        ):
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    """The parser of the ``jaxstab`` command and its subcommands."""
    ap = _Parser(
        prog="jaxstab",
        description="Screen candidate grasps of one or more robot arms for stability under a "
        "forceful operation, and refine the near misses.",
    )
    ap.add_argument("--version", action="store_true", help="print the version and exit")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    _add_demo(sub)
    _add_screen(sub)
    _add_refine(sub)
    _add_check_and_show(sub)
    _add_bench(sub)
    return ap


def _subcommand(sub, name: str, help: str) -> argparse.ArgumentParser:
    """A subcommand's parser, its help also its description, defaults shown."""
    return sub.add_parser(name, help=help, description=help, formatter_class=_Formatter)


def _common(p, scene: bool) -> None:
    """The options every subcommand has (``--quiet``), and with ``scene`` the scene file
    argument and ``--operation``."""
    if scene:
        p.add_argument("scene", metavar="SCENE.toml", help="scene file (docs/scene_files.md)")
        p.add_argument(
            "--operation",
            default=None,
            metavar="NAME",
            help="operation of the scene file (default: its default_operation)",
        )
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _add_demo(sub) -> None:
    """``jaxstab demo``."""
    d = _subcommand(sub, "demo", "screen the shipped default scene, print a summary, write plots")
    d.add_argument("--n", type=int, default=2000, help="candidates to draw")
    d.add_argument("--out", default="out", help="folder for the PNG plots")
    d.add_argument("--seed", type=int, default=0, help="seed of the candidate draw")
    _common(d, False)


def _add_screen(sub) -> None:
    """``jaxstab screen``, with the options of a distributed screen."""
    s = _subcommand(sub, "screen", "screen random candidates of a scene file")
    _common(s, True)
    s.add_argument("--n", type=int, default=1000, help="candidates to draw")
    s.add_argument("--seed", type=int, default=0, help="seed of the candidate draw")
    s.add_argument(
        "--certify",
        action="store_true",
        help="exact verdicts: borderline margins re-solved by HiGHS",
    )
    s.add_argument(
        "--out",
        default="results.npz",
        help="arrays (.npz); the JSON summary goes next to it with the same stem",
    )
    s.add_argument("--csv", default=None, help="also write one CSV row per candidate here")
    s.add_argument(
        "--model",
        choices=("grasp", "contacts", "hybrid"),
        default=None,
        help="stability model (default: grasp; hybrid for a scene with [[support]])",
    )
    _distributed.add_arguments(s)


def _add_refine(sub) -> None:
    """``jaxstab refine``."""
    r = _subcommand(
        sub,
        "refine",
        "refine the near misses of a screen by gradient ascent (the screen's "
        "result with --from, else a new certified screen of --n candidates)",
    )
    _common(r, True)
    r.add_argument(
        "--from",
        dest="from_",
        default=None,
        metavar="RESULTS.npz",
        help="take the candidates and margins of this 'jaxstab screen' output "
        "instead of sampling and screening again",
    )
    r.add_argument("--n", type=int, default=1000, help="candidates to draw (without --from)")
    r.add_argument(
        "--seed", type=int, default=0, help="seed of the candidate draw (without --from)"
    )
    r.add_argument(
        "--window", type=float, default=NEAR_MISS, help="near misses: -WINDOW <= margin < 0"
    )
    r.add_argument(
        "--max",
        type=int,
        default=MAX_REFINE,
        help="refine at most this many near misses, the closest to stable first "
        "(how many are skipped is reported)",
    )
    r.add_argument("--steps", type=int, default=100, help="optimizer steps")
    r.add_argument(
        "--out",
        default="refined.npz",
        help="arrays (.npz); the JSON summary goes next to it with the same stem",
    )
    r.add_argument("--csv", default=None, help="also write one CSV row per refined candidate")


def _add_check_and_show(sub) -> None:
    """``jaxstab check`` and ``jaxstab show``."""
    c = _subcommand(
        sub,
        "check",
        "check a scene file on a few sampled grips: reachability of each face, "
        "the tool frames against the face normals, torque-limit sources, "
        "gravity, stability (warnings printed, exit 0)",
    )
    _common(c, True)
    c.add_argument("--n", type=int, default=16, help="grips to sample")
    c.add_argument("--seed", type=int, default=0, help="seed of the grip draw")

    w = _subcommand(
        sub,
        "show",
        "draw a scene file (arms at the best of a few sampled candidates, the "
        "object and its faces, grip regions, tool frames, the force cone)",
    )
    _common(w, True)
    w.add_argument("--out", default="scene.png", help=f"image file ({', '.join(PICTURE_TYPES)})")
    w.add_argument("--n", type=int, default=16, help="grips to sample")
    w.add_argument("--seed", type=int, default=0, help="seed of the grip draw")


def _add_bench(sub) -> None:
    """``jaxstab bench``."""
    b = _subcommand(sub, "bench", "run benchmarks/{kinematics,solver,screening}.py")
    b.add_argument(
        "--quick",
        action="store_true",
        help="small sizes, a few minutes; results go to a temporary folder",
    )
    b.add_argument(
        "--only",
        default=None,
        metavar="NAMES",
        help=f"comma list of benchmarks to run ({', '.join(BENCHES)})",
    )
    _common(b, False)


@contextlib.contextmanager
def _sanity_warnings_as_lines():
    """Physical sanity warnings (``jaxstab.PhysicalSanityWarning``) printed as one
    ``warning:`` line each on stderr, without the Python source line under it."""
    import warnings

    from jaxstab.problems.sanity import PhysicalSanityWarning

    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, PhysicalSanityWarning):
            print(f"warning: {message}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = shown


def run() -> None:
    """The ``jaxstab`` console script and ``python -m jaxstab``: :func:`main`, then the
    process ends at once with its exit status. Every output is written and closed by then
    (JAX's compilation cache writes its entries when it compiles); ending this way skips the
    interpreter's teardown of JAX's runtime, about 0.4 s of every command on a 2-core
    machine. An exception still propagates with its traceback."""
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv=None) -> int:
    """The command line: parses ``argv`` (default ``sys.argv[1:]``), runs the command and
    returns its exit status (:func:`run` is the console script's entry point)."""
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:  # argparse: --help (0)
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
    args.argv = list(sys.argv[1:] if argv is None else argv)  # (--processes restarts it)
    prog = Progress(enabled=not args.quiet)
    enable_compilation_cache()
    handler = dict(
        demo=cmd_demo,
        screen=lambda a, p: (_distributed.cmd_screen if _distributed.requested(a) else cmd_screen)(
            a, p
        ),
        refine=cmd_refine,
        check=cmd_check,
        show=cmd_show,
        bench=cmd_bench,
    )
    try:
        with _sanity_warnings_as_lines():
            return handler[args.command](args, prog)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
