"""Forward + backward of the full PoseNet-Euler GoogLeNet at one batch size in this (fresh) process:
what ``caffe time`` and ``posenet-euler time`` report per iteration, with the peak resident memory.

  * ours: ``Net`` of caffe_models/posenet_euler/train_val.prototxt (its Data layers swapped for one
    Input layer: random 224x224 data, 6-float labels), TRAIN phase, ``net.forward()`` then
    ``net.backward()`` (Caffe's Net::Forward / Backward);
  * handwritten: bench/handwritten_googlenet.py in train mode, the same weights,
    ``loss.backward()``.

Parameter diffs are dropped between iterations (``set_to_none``, as a solver step clears them).
Both models run with the malloc setting of the ``posenet-euler`` command
(:func:`posenet_euler.malloc.keep_freed_memory`) unless ``--system-malloc``.
Peak memory is ``getrusage(RUSAGE_SELF).ru_maxrss`` of this process (what ``/usr/bin/time -v``
prints as "Maximum resident set size"), in MiB.

``python bench/bench_step.py --model ours --batch 64 [--iters 3] [--warmup 1]`` prints JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", choices=["ours", "handwritten"], default="ours")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--system-malloc", action="store_true",
                   help="leave glibc's malloc defaults (default: keep freed memory, as the "
                        "posenet-euler command does; for both models)")
    a = p.parse_args(argv)
    from posenet_euler.malloc import keep_freed_memory
    if a.system_malloc:
        os.environ["POSENET_EULER_MALLOC"] = "system"
    malloc = keep_freed_memory()
    t0 = time.perf_counter()
    import torch

    import netdefs
    from posenet_euler.net import Net

    torch.manual_seed(0)
    net = Net(netdefs.input_net(a.batch), phase="TRAIN")
    g = torch.Generator().manual_seed(0)
    data = torch.randn(a.batch, 3, 224, 224, generator=g) * 60.0
    label = torch.cat([torch.randn(a.batch, 3, generator=g) * 3.0,
                       torch.rand(a.batch, 3, generator=g) * 360.0 - 180.0], 1)
    if a.model == "ours":
        model = net

        def step():
            net.forward(data=data, label=label)
            net.backward()
    else:
        from handwritten_googlenet import PoseNetEulerGoogLeNet

        model = PoseNetEulerGoogLeNet().train()
        model.copy_from_net(net)
        del net

        def step():
            model(data, label)[1].backward()
    build_s = time.perf_counter() - t0
    times, cpu = [], []
    for i in range(a.warmup + a.iters):
        r0, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        step()
        model.zero_grad(set_to_none=True)
        r1, t2 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        if i >= a.warmup:
            times.append(1000.0 * (t2 - t1))
            cpu.append(1000.0 * (r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime))
    res = {"model": a.model, "batch": a.batch, "iterations": a.iters, "warmup": a.warmup,
           "median_ms": round(statistics.median(times), 1), "min_ms": round(min(times), 1),
           "per_iteration_ms": [round(t, 1) for t in times],
           "cpu_ms_per_iteration": round(statistics.median(cpu), 1),
           "images_per_s": round(a.batch / (statistics.median(times) / 1000.0), 2),
           "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0),
           "build_s": round(build_s, 2), "threads": torch.get_num_threads(), "malloc": malloc,
           "loadavg_1min": round(os.getloadavg()[0], 2)}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
