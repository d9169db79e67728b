"""``posenet-euler time``: per-layer forward/backward times, like ``caffe time``."""
from __future__ import annotations

import numpy as np

from .. import fastpath, log, threads
from ..errors import UsageError
from . import add_python_path


def register(sub):
    p = sub.add_parser("time", help="benchmark a net's forward and backward passes per layer",
                       description="Time forward and backward passes layer by layer (caffe time).")
    p.add_argument("--model", required=True, help="net prototxt")
    p.add_argument("--weights", help="optional .caffemodel to load first")
    p.add_argument("--iterations", type=int, default=50, help="timed iterations (default 50)")
    p.add_argument("--phase", default="TRAIN", choices=["TRAIN", "TEST"], help="net phase (TRAIN)")
    p.add_argument("--batch", type=int, help="override the batch size of Input blobs")
    p.add_argument("--gpu", help="GPU id to run on (default: CPU)")
    fastpath.add_arguments(p)   # --compile is refused: per-layer times need the eager layers
    add_python_path(p)
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    if args.iterations < 1:
        raise UsageError("--iterations must be at least 1")
    from ..devices import select_device
    from ..net import Net
    from ..flops import by_type
    from ..profile import benchmark

    fast = fastpath.FastPath.from_args(args)
    if fast.compile:
        raise UsageError("time: --compile fuses the layers, so there are no per-layer times to "
                          "report; time a compiled net with bench/bench_train.py")
    device = select_device(args.gpu)
    net = Net(args.model, weights=args.weights, phase=args.phase).to(device)
    fast.apply(net)
    rng = np.random.default_rng(0)
    inputs = {}
    for name in net.inputs:
        shape = list(net.blob_shapes[name])
        if args.batch and shape:
            shape[0] = args.batch
        inputs[name] = rng.standard_normal(shape).astype(np.float32)
    first = next(iter(inputs.values()), None)
    scale = (args.batch / net.blob_shapes[net.inputs[0]][0]) if args.batch and first is not None \
        else 1.0
    threads.configure_for_net(net, scale)
    log.info("*** Benchmark begins ***")
    log.info(f"Testing for {args.iterations} iterations.")
    with fast.autocast():
        res = benchmark(net, args.iterations, inputs)
    for i, ms in enumerate(res["per_iteration_ms"], 1):
        log.info(f"Iteration: {i} forward-backward time: {ms:.4g} ms.")
    log.info("Average time per layer: ")
    width = max(len(l["name"]) for l in res["layers"])
    for l in res["layers"]:
        log.info(f"{l['name']:>{width}}\tforward: {l['forward_ms']:.5g} ms.")
        log.info(f"{l['name']:>{width}}\tbackward: {l['backward_ms']:.5g} ms.")
    log.info(f"Average Forward pass: {res['forward_ms']:.5g} ms.")
    log.info(f"Average Backward pass: {res['backward_ms']:.5g} ms.")
    log.info(f"Average Forward-Backward: {res['forward_backward_ms']:.5g} ms.")
    log.info(f"Total Time: {res['forward_backward_ms'] * args.iterations:.5g} ms.")
    # Not in caffe time: achieved GFLOP/s per layer type (posenet_euler/flops.py's closed forms;
    # a type without one prints "not counted").
    log.info("Achieved GFLOP/s per layer type (forward / backward):")
    types = by_type(res["layers"])
    tw = max(len(t) for t in types)
    for t, v in sorted(types.items(), key=lambda kv: -(kv[1]["forward_ms"] + kv[1]["backward_ms"])):
        if not v["counted"]:
            log.info(f"{t:>{tw}}\t{v['layers']} layers: not counted")
            continue
        rate = " / ".join("-" if g is None else f"{g:.4g}"
                          for g in (v["forward_gflops"], v["backward_gflops"]))
        log.info(f"{t:>{tw}}\t{v['layers']} layers, {v['forward_flops'] / 1e9:.4g} / "
                 f"{v['backward_flops'] / 1e9:.4g} GFLOP, {rate} GFLOP/s.")
    total = sum(v["forward_flops"] + v["backward_flops"] for v in types.values() if v["counted"])
    log.info(f"Forward-Backward: {total / 1e9:.4g} GFLOP counted, "
             f"{total / res['forward_backward_ms'] / 1e6:.4g} GFLOP/s.")
    log.info("*** Benchmark ends ***")
    return 0
