#!/usr/bin/env python3
"""Caffe's compute_image_mean: LMDB → mean .binaryproto (1 x C x H x W, float)."""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout uninstalled

from posenet_euler.data.lmdb_reader import LmdbReader, compute_mean  # noqa: E402
from posenet_euler.data.lmdb_writer import Progress, write_mean  # noqa: E402
from posenet_euler.errors import PosenetEulerError  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="compute_mean.py", description=__doc__)
    p.add_argument("lmdb", help="LMDB folder")
    p.add_argument("out", nargs="?", help="output .binaryproto (default: print the channel means)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        with LmdbReader(args.lmdb) as r:
            n = len(r)
        prog = Progress(n, Path(args.lmdb).name, enabled=not args.quiet)
        mean = compute_mean(args.lmdb, prog)
        prog.close()
        if args.out:
            write_mean(args.out, mean)
        chans = " ".join(f"{v:.4f}" for v in mean[0].reshape(mean.shape[1], -1).mean(1))
        print(f"mean of {n} images, shape {'x'.join(map(str, mean.shape))}, channel means {chans}")
    except PosenetEulerError as exc:
        print(f"compute_mean.py: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
