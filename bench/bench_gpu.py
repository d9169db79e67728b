"""End-to-end training throughput on one GPU (bench/gpu.sh runs it): the full train_val net at
batch 64 reading an LMDB through its Data layer, our SGD solver, fp32 and the fast paths.

Variants (each a fresh solver, warm-up then timed iterations, CUDA-synchronised):
  fp32            solver.step(1) exactly as ``posenet-euler train`` runs it
  fp32_cudnn      + cudnn.benchmark
  cl_fp32_cudnn   + channels_last
  cl_bf16_cudnn   + AMP bf16      (the goal: >= 4,000 images/s on one H100)
  cl_fp16_cudnn   + AMP fp16 with dynamic loss scaling
  [compile]       + torch.compile (only with --compile: minutes of compiling)
plus, on random Input data (no LMDB), the best AMP path and ours vs the hand-written model in fp32
so data-pipeline limits and graph overhead can be told apart.  Prints one JSON line.

Runs on the CPU too (``--device cpu --batch 2 --iters 1``) as a smoke test of the script itself.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

import bench_train as bt  # noqa: E402
import netdefs  # noqa: E402
from posenet_euler import log  # noqa: E402
from posenet_euler.fastpath import FastPath  # noqa: E402

VARIANTS = {
    "fp32": FastPath(),
    "fp32_cudnn": FastPath(cudnn_benchmark=True),
    "cl_fp32_cudnn": FastPath(channels_last=True, cudnn_benchmark=True),
    "cl_bf16_cudnn": FastPath(channels_last=True, amp="bf16", cudnn_benchmark=True),
    "cl_fp16_cudnn": FastPath(channels_last=True, amp="fp16", cudnn_benchmark=True),
}


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def lmdb_solver(lmdb_dir: Path, batch: int, device):
    """Our SGD solver on train_val with its TRAIN Data layer reading ``lmdb_dir``."""
    from posenet_euler.caffe import caffe_pb2
    from posenet_euler.solver import get_solver

    src, _ = netdefs.source_net()
    net = caffe_pb2.NetParameter()
    net.CopyFrom(src)
    keep = []
    for lp in net.layer:
        is_data = lp.type == "Data"
        if is_data and any(r.phase == caffe_pb2.TEST for r in lp.include):
            continue                                    # the solver has no test net here
        if is_data:
            lp.data_param.source = str(lmdb_dir / "train_lmdb")
            lp.data_param.batch_size = batch
            lp.transform_param.mean_file = str(lmdb_dir / "mean.binaryproto")
        keep.append(lp)
    del net.layer[:]
    net.layer.extend(keep)
    text = netdefs.solver_text(net, bt.BASE_LR, bt.MOMENTUM, bt.WEIGHT_DECAY)
    stream = log._stream
    log.set_stream(open(os.devnull, "w"))
    try:
        return get_solver(text, device=device)
    finally:
        log.set_stream(stream)


class LmdbRunner:
    def __init__(self, solver, fp: FastPath):
        self.solver, self.fp, self.net = solver, fp, solver.net
        self.params = self.net.learnable_params()
        self.plain = not fp.enabled
        self.run = fp.apply(self.net)
        self.data = next((l for l in self.net.layers if l.IS_DATA_SOURCE), None)

    def step(self):
        if self.plain:
            self.solver.step(1)
            return
        for p in self.params:
            p.grad = None
        with self.fp.autocast():
            self.run()
        if self.fp.backward(self.net.loss, self.params):
            self.solver.apply_update()

    def wait_seconds(self) -> float:
        return float(getattr(self.data, "wait_seconds", 0.0) or 0.0)

    def close(self):
        if self.data is not None and hasattr(self.data, "close"):
            self.data.close()


def time_runner(r, warmup: int, iters: int, dev, batch: int, deadline: float) -> dict:
    for _ in range(warmup):
        r.step()
    _sync(dev)
    w0 = r.wait_seconds() if hasattr(r, "wait_seconds") else 0.0
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        r.step()
        _sync(dev)
        times.append(time.perf_counter() - t0)
        if time.perf_counter() > deadline and len(times) >= 3:
            break
    med = statistics.median(times)
    out = {"images_per_s": round(batch / med, 1), "median_ms": round(1e3 * med, 2),
           "min_ms": round(1e3 * min(times), 2), "iterations_timed": len(times)}
    if hasattr(r, "wait_seconds"):
        out["data_wait_ms_per_iter"] = round(1e3 * (r.wait_seconds() - w0) / len(times), 2)
    if dev.type == "cuda":
        out["max_memory_gib"] = round(torch.cuda.max_memory_allocated(dev) / 2 ** 30, 2)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--lmdb", help="folder with train_lmdb and mean.binaryproto (else random data)")
    p.add_argument("--device", default="cuda")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--compile", action="store_true", help="also time torch.compile (slow start)")
    p.add_argument("--budget", type=float, default=420.0, help="seconds for all variants")
    p.add_argument("--variants", default=",".join(VARIANTS))
    a = p.parse_args(argv)
    dev = torch.device(a.device)
    start = time.perf_counter()
    res = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
           "torch": torch.__version__, "cuda": torch.version.cuda,
           "cudnn": torch.backends.cudnn.version() if dev.type == "cuda" else None,
           "batch": a.batch, "net": netdefs.source_net()[1], "results": {}}
    names = [v for v in a.variants.split(",") if v]
    variants = {n: VARIANTS[n] for n in names}
    if a.compile:
        variants["cl_bf16_cudnn_compile"] = FastPath(channels_last=True, amp="bf16",
                                                     cudnn_benchmark=True, compile=True)
    per = a.budget / (len(variants) + 2)
    if a.lmdb:
        res["data"] = f"LMDB {a.lmdb} through the train_val Data layer (crop 224, mean file)"
        for name, fp in variants.items():
            try:
                torch.backends.cudnn.benchmark = False
                if dev.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(dev)
                r = LmdbRunner(lmdb_solver(Path(a.lmdb), a.batch, dev), fp)
                res["results"][name] = dict(time_runner(r, a.warmup, a.iters, dev, a.batch,
                                                        time.perf_counter() + per),
                                            fast_paths=fp.describe())
                r.close()
                del r
            except Exception as exc:          # one failing variant must not lose the others
                res["results"][name] = {"error": f"{type(exc).__name__}: {exc}"[:500]}
    else:
        res["data"] = "random Input data (no --lmdb given)"
    # Random Input data: no data pipeline in the way; ours vs hand-written in fp32.
    try:
        torch.backends.cudnn.benchmark = False
        runners = {"input_ours_fp32": bt.OursFast(bt.make_solver(a.batch, device=dev),
                                                  bt.make_inputs(a.batch, device=dev), FastPath())}
        runners["input_handwritten_fp32"] = bt.Handwritten(
            runners["input_ours_fp32"].net, bt.make_inputs(a.batch, device=dev))
        times = bt.round_robin(runners, a.warmup, a.iters, dev,
                               deadline=time.perf_counter() + 2 * per)
        for k, v in times.items():
            res["results"][k] = bt.summarize(v, a.batch)
        res["ours_vs_handwritten_fp32"] = round(statistics.median(times["input_handwritten_fp32"])
                                                / statistics.median(times["input_ours_fp32"]), 3)
        del runners
        best = FastPath(channels_last=True, amp="bf16", cudnn_benchmark=True)
        r = bt.OursFast(bt.make_solver(a.batch, device=dev), bt.make_inputs(a.batch, device=dev),
                        best)
        res["results"]["input_cl_bf16_cudnn"] = time_runner(r, a.warmup, a.iters, dev, a.batch,
                                                            time.perf_counter() + per)
    except Exception as exc:
        res["results"]["input"] = {"error": f"{type(exc).__name__}: {exc}"[:500]}
    amp = [v.get("images_per_s", 0) for k, v in res["results"].items()
           if ("bf16" in k or "fp16" in k) and not k.startswith("input")]
    if amp:
        res["best_amp_lmdb_images_per_s"] = max(amp)
        res["goal_4000_images_per_s_met"] = max(amp) >= 4000
    res["total_s"] = round(time.perf_counter() - start, 1)
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
