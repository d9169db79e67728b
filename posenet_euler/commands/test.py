"""``posenet-euler test``: score a model over N batches, like ``caffe test``
(:func:`posenet_euler.training.test`)."""
from __future__ import annotations

from . import add_python_path


def _flag(p, name, **kw):
    p.add_argument(f"--{name}", f"-{name}", dest=name, **kw)


def register(sub):
    p = sub.add_parser("test", help="score a model over a number of batches (caffe test)",
                       description="Run the TEST phase of a net for --iterations batches and "
                                   "print every output per batch and its mean (caffe test).")
    _flag(p, "model", required=True, help="the net prototxt")
    _flag(p, "weights", required=True, help="the trained .caffemodel (or .caffemodel.h5)")
    _flag(p, "iterations", type=int, default=50, help="batches to run (default 50)")
    _flag(p, "gpu", help="GPU device id (default: CPU); of several ids the first is used")
    _flag(p, "level", type=int, default=0, help="net state level (default 0)")
    _flag(p, "stage", default="", help="net state stages, separated by ','")
    add_python_path(p)
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    from ..training import test
    test(args.model, args.weights, args.iterations, gpu=args.gpu, level=args.level,
         stages=args.stage.split(","))
    return 0
