"""``posenet-euler test``: score a model over N batches, like ``caffe test``.

Logs ``Batch i, <output> = <value>`` for every output element of every batch, then ``Loss: X`` and
each output's mean (``loss = 0.41 (* 1 = 0.41 loss)``).
"""
from __future__ import annotations

import numpy as np

from .. import log
from ..errors import ConfigError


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
    p.set_defaults(func=run, _parser=p)
    return p


def run(args) -> int:
    import torch

    from ..devices import parse_gpus, select_device
    from ..net import Net

    if args.iterations < 1:
        raise ConfigError(f"--iterations must be at least 1, got {args.iterations}")
    gpus = parse_gpus(args.gpu)
    while len(gpus) > 1:
        log.info(f"Not using GPU #{gpus[-1]} for single-GPU function")
        gpus.pop()
    device = select_device(str(gpus[0]) if gpus else None)
    stages = [s for s in args.stage.split(",") if s]
    net = Net(args.model, phase="TEST", stages=stages, level=args.level).to(device)
    for w in args.weights.split(","):
        net.copy_from(w)
    log.info(f"Running for {args.iterations} iterations.")
    weights = {}
    scores, loss = None, np.float32(0.0)
    for i in range(args.iterations):
        with torch.no_grad():
            outs = net.forward()
        if net.loss is not None:
            loss += np.float32(float(net.loss))
        flat = [np.asarray(t.detach().cpu(), np.float32).ravel() for t in outs.values()]
        for name, values in zip(outs, flat):
            for v in values:
                log.info(f"Batch {i}, {name} = {log.fmt(v)}")
        if scores is None:
            scores = [f.copy() for f in flat]
            weights = {n: w for n, (_, w) in net.loss_outputs().items()}
        else:
            for s, f in zip(scores, flat):
                s += f
    loss /= np.float32(args.iterations)
    log.info(f"Loss: {log.fmt(loss)}")
    for name, s in zip(net.outputs, scores or []):
        w = weights.get(name, 0.0)
        for v in s / np.float32(args.iterations):
            extra = f" (* {log.fmt(w)} = {log.fmt(np.float32(w) * v)} loss)" if w else ""
            log.info(f"{name} = {log.fmt(v)}{extra}")
    return 0
