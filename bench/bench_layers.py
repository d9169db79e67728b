"""Per-layer forward/backward times of the full net: what ``posenet-euler time`` reports.

The same code path as the command (``posenet_euler.profile.benchmark``, random Input blobs) on the
train_val net with an Input layer (``make bench``: batch 64), TRAIN phase. Layer backward times
are measured one layer at a time (each replayed on its bottoms), so their sum exceeds the whole
backward pass. Each layer type's operations (posenet_euler/flops.py) and achieved GFLOP/s come
with it.

``python bench/bench_layers.py [--batch 8] [--iterations 2] [--top 10]`` prints JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

import netdefs  # noqa: E402
from posenet_euler.flops import by_type as flops_by_type  # noqa: E402
from posenet_euler.malloc import keep_freed_memory  # noqa: E402
from posenet_euler.net import Net  # noqa: E402
from posenet_euler.profile import benchmark  # noqa: E402


def run(batch: int = 8, iterations: int = 2, top: int = 10, size: int = 224) -> dict:
    torch.manual_seed(0)
    net = Net(netdefs.input_net(batch, size), phase="TRAIN")
    g = torch.Generator().manual_seed(0)
    inputs = {"data": torch.randn(batch, 3, size, size, generator=g) * 60.0,
              "label": torch.randn(batch, 6, generator=g)}
    # One discarded pass first: the per-layer backward replay has no warm-up of its own, so the
    # first layer it times (a loss) would carry the one-time costs of the whole backward.
    benchmark(net, 1, inputs, warmup=0)
    res = benchmark(net, iterations, inputs)
    layers = [dict(l, total_ms=l["forward_ms"] + l["backward_ms"]) for l in res["layers"]]
    by_type: dict[str, dict] = {}
    for l in layers:
        t = by_type.setdefault(l["type"], {"count": 0, "forward_ms": 0.0, "backward_ms": 0.0})
        t["count"] += 1
        t["forward_ms"] += l["forward_ms"]
        t["backward_ms"] += l["backward_ms"]
    total = sum(l["total_ms"] for l in layers) or 1.0
    slow = sorted(layers, key=lambda l: -l["total_ms"])[:top]
    r = lambda v: round(v, 2)  # noqa: E731
    counted = flops_by_type(res["layers"])
    return {
        "batch": batch, "iterations": iterations,
        "forward_gflop": round(sum(l["forward_flops"] or 0 for l in layers) / 1e9, 3),
        "backward_gflop": round(sum(l["backward_flops"] or 0 for l in layers) / 1e9, 3),
        "gflops_by_type": {k: {"forward_gflop": round(v["forward_flops"] / 1e9, 3),
                               "backward_gflop": round(v["backward_flops"] / 1e9, 3),
                               "forward_gflops": v["forward_gflops"],
                               "backward_gflops": v["backward_gflops"], "counted": v["counted"]}
                           for k, v in counted.items()},
        "forward_ms": r(res["forward_ms"]), "backward_ms": r(res["backward_ms"]),
        "forward_backward_ms": r(res["forward_backward_ms"]),
        "top_layers": [{"name": l["name"], "type": l["type"], "forward_ms": r(l["forward_ms"]),
                        "backward_ms": r(l["backward_ms"]),
                        "share_of_layer_sum": round(l["total_ms"] / total, 3)} for l in slow],
        "by_type": {k: {"count": v["count"], "forward_ms": r(v["forward_ms"]),
                        "backward_ms": r(v["backward_ms"]),
                        "share_of_layer_sum": round((v["forward_ms"] + v["backward_ms"]) / total, 3)}
                    for k, v in sorted(by_type.items(),
                                       key=lambda kv: -(kv[1]["forward_ms"] + kv[1]["backward_ms"]))},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--top", type=int, default=10)
    a = p.parse_args(argv)
    keep_freed_memory()   # as the posenet-euler command does
    print(json.dumps(run(a.batch, a.iterations, a.top)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
