"""Inference latency at batch 1 (what a relocalisation user runs per frame): the deploy net
(caffe_models/posenet_euler/deploy.prototxt, through ``Net``) against the hand-written module of the
same architecture (bench/handwritten_googlenet.py, ``heads``: the same six outputs), same weights.

For each path (fp32, the Caffe-faithful default; channels_last; AMP bf16; both) both models are
built, checked against each other, and timed in turns, one frame each, so that load from other
processes hits both alike. Each call is one 1x3x224x224 frame under ``torch.no_grad()``; latency is
its wall time; frames/s is 1 / mean latency. The ratio ours / hand-written compares medians of the
same run.

``python bench/bench_infer.py [--frames 60] [--warmup 8] [--variants fp32,channels_last,...]``
prints a JSON object.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import torch  # noqa: E402

from handwritten_googlenet import PoseNetEulerGoogLeNet  # noqa: E402
from posenet_euler import log  # noqa: E402
from posenet_euler.fastpath import FastPath  # noqa: E402
from posenet_euler.malloc import keep_freed_memory  # noqa: E402
from posenet_euler.net import Net  # noqa: E402

DEPLOY = HERE.parent / "caffe_models" / "posenet_euler" / "deploy.prototxt"
OUTPUTS = ("cls1_fc_xyz", "cls1_fc_rot", "cls2_fc_xyz", "cls2_fc_rot", "cls3_fc_xyz", "cls3_fc_rot")
VARIANTS = {"fp32": FastPath(), "channels_last": FastPath(channels_last=True),
            "bf16": FastPath(amp="bf16"), "channels_last_bf16": FastPath(channels_last=True, amp="bf16")}


class Ours:
    def __init__(self, fp: FastPath, seed: int = 5):
        self.net = Net(str(DEPLOY), phase="TEST", seed=seed)
        self.fp = fp
        self.run = fp.apply(self.net)

    def __call__(self, x):
        with torch.no_grad(), self.fp.autocast():
            out = self.run(data=x)
        return [out[k] for k in OUTPUTS]


class Handwritten:
    def __init__(self, net: Net, fp: FastPath):
        self.model = PoseNetEulerGoogLeNet().eval()
        self.model.copy_from_net(net)
        if fp.channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.fp = fp

    def __call__(self, x):
        with torch.no_grad(), self.fp.autocast("cpu"):
            heads = self.model.heads(x)
        return [t for pair in heads for t in pair]


def stats(ms: list[float]) -> dict:
    q = statistics.quantiles(ms, n=10)
    return {"median_ms": round(statistics.median(ms), 2), "p90_ms": round(q[-1], 2),
            "min_ms": round(min(ms), 2), "frames_per_s": round(1000.0 / statistics.fmean(ms), 1),
            "frames": len(ms)}


def run_variant(name: str, frames: int, warmup: int) -> dict:
    fp = VARIANTS[name]
    stream = log._stream
    log.set_stream(open("/dev/null", "w"))     # FastPath.apply logs what it enables
    try:
        ours = Ours(fp)
    finally:
        log.set_stream(stream)
    hand = Handwritten(ours.net, fp)
    x = fp.inputs({"data": torch.randn(1, 3, 224, 224, generator=torch.Generator().manual_seed(1))
                   * 60.0})["data"]
    a, b = ours(x), hand(x)
    diff = max(float((p.float() - q.float()).abs().max()) / max(float(q.float().abs().max()), 1e-12)
               for p, q in zip(a, b))
    for _ in range(warmup):
        ours(x)
        hand(x)
    times = {"ours": [], "handwritten": []}
    for i in range(frames):
        for key, fn in (("ours", ours), ("handwritten", hand)) if i % 2 == 0 else (
                ("handwritten", hand), ("ours", ours)):
            t0 = time.perf_counter()
            fn(x)
            times[key].append(1000.0 * (time.perf_counter() - t0))
    res = {k: stats(v) for k, v in times.items()}
    res["ours_vs_handwritten_latency"] = round(res["ours"]["median_ms"]
                                               / res["handwritten"]["median_ms"], 3)
    res["outputs_max_rel_diff"] = float(f"{diff:.3g}")
    res["label"] = fp.describe()
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=60, help="timed frames per model and path (60)")
    p.add_argument("--warmup", type=int, default=8)
    p.add_argument("--variants", default=",".join(VARIANTS))
    a = p.parse_args(argv)
    keep_freed_memory()   # as the posenet-euler command does (both models share the process)
    names = [v for v in a.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    torch.manual_seed(0)
    res = {"batch": 1, "threads": torch.get_num_threads(), "torch": torch.__version__,
           "model": str(DEPLOY.relative_to(HERE.parent)), "variants": {}}
    for name in names:
        res["variants"][name] = run_variant(name, a.frames, a.warmup)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
