"""The ``posenet-euler`` command: one table of subcommands, each a module in ``commands/``."""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import PosenetEulerError

# name -> module under posenet_euler.commands; each module has register(subparsers).
COMMANDS = (
    "train", "test", "time", "lmdb", "synth", "run", "baseline", "demo", "sweep", "eval",
    "table1", "predict", "plot_log", "poses",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posenet-euler",
        description="Caffe-faithful PoseNet / Euler-loss camera relocalization in PyTorch.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"{__package__}.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{__package__}.commands.{name}":
                continue
            raise
        mod.register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (PosenetEulerError, FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
        msg = exc if isinstance(exc, PosenetEulerError) else f"{exc.strerror}: {exc.filename}"
        print(f"posenet-euler {args.command}: error: {msg}", file=sys.stderr)
        sub = getattr(args, "_parser", None)
        if sub is not None:
            sub.print_usage(sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"posenet-euler {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
