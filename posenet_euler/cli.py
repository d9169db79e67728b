"""The ``posenet-euler`` command: one table of subcommands, each a module in ``commands/``."""
from __future__ import annotations

import argparse
import os
import sys

from . import threads

# Before any command module imports torch: its OpenMP runtime reads the wait policy once, when it
# loads (PASSIVE: threads with no work sleep; posenet_euler/threads.py has the measurements).
threads.prepare_environment()

from .commands import (baseline, demo, eval, export, lmdb, plot_log, poses,  # noqa: E402
                       predict, proxy_study, real_baselines, run, sweep, synth, table1, table1_proxy, test, time, train)
from .errors import PosenetEulerError, TrainingStopped, UsageError  # noqa: E402
from .files import describe_os_error  # noqa: E402

# The command table, in --help order; each module has register(subparsers) and imports what it
# needs only when it runs, so `posenet-euler --help` stays fast.
COMMANDS = (train, test, time, lmdb, synth, run, baseline, demo, sweep, eval, table1, predict,
            plot_log, poses, real_baselines, table1_proxy, proxy_study, export)


# Flags that name a file or folder: an empty value is a mistake (a shell variable that was not
# set), never "the current folder" or "not given".
PATH_FLAGS = ("weights", "model", "solver", "snapshot", "mean", "out", "lmdb", "data", "runs",
              "json", "png", "euler_model", "quaternion_model", "labels", "scene", "scenes")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posenet-euler",
        description="Caffe-faithful PoseNet / Euler-loss camera relocalization in PyTorch.")
    parser.add_argument("--threads", type=int, metavar="N",
                        help="torch intra-op threads (default: chosen from the cores available, "
                             "their load and the net; OMP_NUM_THREADS or POSENET_EULER_THREADS "
                             "also set it)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for mod in COMMANDS:
        mod.register(sub)
    return parser


def _no_working_directory_imports() -> None:
    """``python -m posenet_euler`` puts the working directory first on sys.path; Caffe's binary
    imports Python layers from PYTHONPATH only, so drop it (unless PYTHONPATH names it): run from
    a downloaded model's folder, its ``*.py`` files are not importable by a prototxt."""
    env = {os.path.abspath(p) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p}
    cwd = os.getcwd()
    if sys.path and sys.path[0] in ("", cwd) and cwd not in env:
        del sys.path[0]


def main(argv=None) -> int:
    """Run one command. Argument errors print the command's usage (argparse's, and
    :class:`~posenet_euler.errors.UsageError`); any other error is one ``error:`` line, exit 2; a
    run stopped by a signal prints where it stopped and how to resume, exit 130."""
    if argv is None:    # this process is the command (tests pass argv): reuse freed memory
        from .malloc import keep_freed_memory
        keep_freed_memory()
        _no_working_directory_imports()
    parser = build_parser()
    args = parser.parse_args(argv)
    # The command line as given (results files record it: posenet_euler.results.command_line).
    args._argv = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
    prog = f"posenet-euler {args.command}"
    empty = next((k for k in PATH_FLAGS if getattr(args, k, None) == ""), None)
    if empty:       # "" would become "." ("is a directory"), or be skipped as not given
        sub = getattr(args, "_parser", None)
        flags = [a.option_strings for a in (sub._actions if sub else []) if a.dest == empty]
        name = flags[0][0] if flags and flags[0] else empty.upper()
        print(f"{prog}: error: {name} is an empty string; give a path", file=sys.stderr)
        return 2
    if args.threads is not None and args.threads < 1:
        parser.error("--threads must be at least 1")
    # The command's own process sets its threads once it knows its net (an in-process caller,
    # e.g. a test passing argv, keeps its own unless it passes --threads).
    if argv is None or args.threads is not None:
        threads.manage(args.threads)
    try:
        if getattr(args, "python_path", None):
            from .layers.python_layer import allow_python_path
            allow_python_path(args.python_path)
        return int(args.func(args) or 0)
    except TrainingStopped as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 130
    except (PosenetEulerError, OSError) as exc:
        # An OSError that no reader or writer turned into a project error (a folder that cannot
        # be created, a full disk) is still one line, never a traceback.
        msg = exc if isinstance(exc, PosenetEulerError) else (
            f"{exc.strerror}: {exc.filename}" if exc.filename else describe_os_error(exc))
        print(f"{prog}: error: {msg}", file=sys.stderr)
        sub = getattr(args, "_parser", None)
        if isinstance(exc, UsageError) and sub is not None:
            sub.print_usage(sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    finally:
        threads.manage(None, off=True)


if __name__ == "__main__":
    sys.exit(main())
