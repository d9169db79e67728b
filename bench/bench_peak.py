"""What this machine can do: the best of large GEMMs (2048-6144 square) on this process's threads,
float32 and bfloat16, and the operations one forward + backward of the full net needs.

The rest of ``make bench`` divides by these: a fraction of the GEMM rate says how far a figure is
from the limit of the same cores in the same run. Each size is timed ``reps`` times after one
warm-up; the best rate of all sizes is the peak (a size that would overrun the part's budget at
the rate of the smaller ones is not timed: null). The net's operations are
:mod:`posenet_euler.flops`'s closed forms (linear in the batch: given per image).

``python bench/bench_peak.py [--sizes 2048,4096,6144] [--reps 2]`` prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

import netdefs  # noqa: E402
from posenet_euler.flops import net_flops  # noqa: E402
from posenet_euler.net import Net  # noqa: E402
from posenet_euler.profile import bottoms_needing_diffs  # noqa: E402
from posenet_euler.results import load_now  # noqa: E402


def gemm_rates(sizes=(2048, 4096, 6144), reps: int = 2, dtype=torch.float32,
               budget_s: float = 30.0) -> dict:
    """GFLOP/s of ``a @ b`` per size (best of ``reps``), within ``budget_s``; a size that would
    overrun it at the rate seen so far (a 512 probe's for the first) is None, not timed."""
    out, t_start = {}, time.perf_counter()
    # A 512 probe first, so that the first listed size is skipped too where it would overrun:
    # on an AMD EPYC without native bf16 (2026-12-21) the part timed out at its 90 s in the
    # 2048 bf16 GEMMs, which no rate had been seen for, and took the fp32 peak with it.
    p = torch.randn(512, 512).to(dtype)
    t0 = time.perf_counter()
    p @ p
    rate = 2.0 * 512 ** 3 / max(time.perf_counter() - t0, 1e-9) / 1e9
    for n in sizes:
        # Skip a size whose warm-up + reps would overrun the budget at the rate seen so far (an
        # emulated bf16 GEMM of 6144 runs ~45 s a call).
        if rate and 2.0 * n ** 3 * (reps + 1) / (rate * 1e9) > budget_s - (time.perf_counter()
                                                                         - t_start):
            out[str(n)] = None
            continue
        a = torch.randn(n, n).to(dtype)
        b = torch.randn(n, n).to(dtype)
        a @ b                                   # warm-up (oneDNN / MKL picks its kernel)
        best = 0.0
        for _ in range(reps):
            t0 = time.perf_counter()
            a @ b
            dt = time.perf_counter() - t0
            best = max(best, 2.0 * n ** 3 / dt / 1e9)
        out[str(n)] = round(best, 1)
        rate = best
    return out


def net_operations(size: int = 224) -> dict:
    """Forward and backward operations of one training pass of the full net, per image."""
    batch = 2
    net = Net(netdefs.input_net(batch, size), phase="TRAIN")
    g = torch.Generator().manual_seed(0)
    net.forward(data=torch.randn(batch, 3, size, size, generator=g),
                label=torch.randn(batch, 6, generator=g))
    rows = net_flops(net, {k: tuple(v.shape) for k, v in net.blobs.items()},
                     bottoms_needing_diffs(net))
    fwd = sum(r["forward_flops"] or 0 for r in rows) / batch
    bwd = sum(r["backward_flops"] or 0 for r in rows) / batch
    conv_ip = sum((r["forward_flops"] or 0) + (r["backward_flops"] or 0) for r in rows
                  if r["type"] in ("Convolution", "InnerProduct")) / batch
    return {"forward_gflop_per_image": round(fwd / 1e9, 4),
            "backward_gflop_per_image": round(bwd / 1e9, 4),
            "forward_backward_gflop_per_image": round((fwd + bwd) / 1e9, 4),
            "conv_ip_share": round(conv_ip / (fwd + bwd), 4),
            "not_counted": sorted({r["type"] for r in rows if r["forward_flops"] is None})}


def run(sizes=(2048, 4096, 6144), reps: int = 2) -> dict:
    """Both dtypes; a size that would overrun its budget is recorded as None (not timed)."""
    load0 = load_now()
    fp32 = gemm_rates(sizes, reps, torch.float32)
    bf16 = gemm_rates(sizes, reps, torch.bfloat16, budget_s=20.0)
    best = lambda d: max((v for v in d.values() if v is not None), default=None)  # noqa: E731
    return {"threads": torch.get_num_threads(), "sizes": list(sizes), "reps": reps,
            "gemm_fp32_gflops": fp32, "gemm_bf16_gflops": bf16,
            "peak_fp32_gflops": best(fp32), "peak_bf16_gflops": best(bf16),
            "net": net_operations(), "load_start": load0, "load_end": load_now()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="2048,4096,6144")
    p.add_argument("--reps", type=int, default=2)
    a = p.parse_args(argv)
    print(json.dumps(run(tuple(int(s) for s in a.sizes.split(",") if s), a.reps)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
