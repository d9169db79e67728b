"""The ``posenet-euler`` command: one table of subcommands, each a module in ``commands/``."""
from __future__ import annotations

import argparse
import sys

from .commands import (baseline, demo, eval, lmdb, plot_log, poses, predict, real_baselines, run,
                       proxy_study, sweep, synth, table1, table1_proxy, test, time,
                       train)
from .errors import PosenetEulerError, TrainingStopped, UsageError
from .files import describe_os_error

# The command table, in --help order; each module has register(subparsers) and imports what it
# needs only when it runs, so `posenet-euler --help` stays fast.
COMMANDS = (train, test, time, lmdb, synth, run, baseline, demo, sweep, eval, table1, predict,
            plot_log, poses, real_baselines, table1_proxy, proxy_study)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posenet-euler",
        description="Caffe-faithful PoseNet / Euler-loss camera relocalization in PyTorch.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for mod in COMMANDS:
        mod.register(sub)
    return parser


def main(argv=None) -> int:
    """Run one command. Argument errors print the command's usage (argparse's, and
    :class:`~posenet_euler.errors.UsageError`); any other error is one ``error:`` line, exit 2; a
    run stopped by a signal prints where it stopped and how to resume, exit 130."""
    if argv is None:    # this process is the command (tests pass argv): reuse freed memory
        from .malloc import keep_freed_memory
        keep_freed_memory()
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = f"posenet-euler {args.command}"
    try:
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


if __name__ == "__main__":
    sys.exit(main())
