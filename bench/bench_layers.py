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


def audit(net, inputs: dict, fp) -> dict:
    """Which layers fall out of the fast path's dtype or memory format: one forward under ``fp``
    with a hook on every layer, recording each top's dtype and, for 4-D tops with more than one
    pixel, whether it is channels-last. Returns the counts per (type, dtype, format) and the
    layers whose top left the path (a float32 top under autocast, an NCHW top under
    channels_last)."""
    from collections import Counter

    want = fp.amp_dtype
    seen, out_of_path, hooks = Counter(), [], []

    def fmt(t):
        if t.dim() == 4 and t.shape[2] * t.shape[3] > 1:
            return "channels_last" if (t.is_contiguous(memory_format=torch.channels_last)
                                       and not t.is_contiguous()) else "NCHW"
        return "-"

    for name, layer in zip(net.layer_names, net.layers):
        def hook(mod, args, out, name=name):
            for t in (out if isinstance(out, (tuple, list)) else (out,)):
                if not torch.is_tensor(t) or t.dim() == 0:
                    continue
                f, d = fmt(t), str(t.dtype).replace("torch.", "")
                seen[(mod.TYPE, d, f)] += 1
                if (fp.channels_last and f == "NCHW") or (want is not None and t.dtype != want
                                                          and "Loss" not in mod.TYPE):
                    out_of_path.append({"layer": name, "type": mod.TYPE, "dtype": d, "format": f})
        hooks.append(layer.register_forward_hook(hook))
    try:
        run = fp.apply(net)
        with torch.no_grad(), fp.autocast():
            run(**fp.inputs(inputs))
    finally:
        for h in hooks:
            h.remove()
    return {"path": fp.describe(), "tops": [{"type": t, "dtype": d, "format": f, "count": n}
                                            for (t, d, f), n in sorted(seen.items())],
            "out_of_path": out_of_path}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--top", type=int, default=10)
    p.add_argument("--audit", action="store_true",
                   help="also list the layers that leave the channels-last + bf16 fast path")
    a = p.parse_args(argv)
    keep_freed_memory()   # as the posenet-euler command does
    res = run(a.batch, a.iterations, a.top)
    if a.audit:
        from posenet_euler.fastpath import FastPath
        net = Net(netdefs.input_net(1), phase="TRAIN")
        x = {"data": torch.randn(1, 3, 224, 224) * 60.0, "label": torch.randn(1, 6)}
        res["fast_path_audit"] = audit(net, x, FastPath(channels_last=True, amp="bf16"))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
