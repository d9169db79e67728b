"""Training-iteration throughput of the full PoseNet-Euler GoogLeNet: our prototxt-built Net (through
our SGD solver) against the hand-written nn.Module of the same architecture, and the fast paths.

One iteration = forward + backward + SGD-momentum update (weight decay, lr_mult / decay_mult).
  * ours:        ``solver.step(1)`` of our SGDSolver on the train_val net (Input layer instead of
                 Data: random data, 6-float labels) -- the real training loop;
  * handwritten: the hand-written model + ``torch.optim.SGD(momentum, weight_decay, foreach)`` with
                 Caffe's per-parameter lr / decay multipliers as param groups (the same update rule,
                 V = mu V + lr (g + wd w); w -= V, written as torch does it); once with
                 nn.LocalResponseNorm (as one writes it) and once with the project's LRN kernel,
                 so that "same kernels" isolates what the prototxt-built graph itself costs;
  * fast paths:  our Net run through ``FastPath.apply`` + ``fp.backward`` + the solver's own
                 ``apply_update()``, against the same loop in plain fp32 ("fp32 loop").
Runners are timed round-robin (one iteration each in turn) so that load from other processes hits all
of them alike; each figure is the median of the timed iterations.

``python bench/bench_train.py --batch 8 --iters 5 [--variants ours,handwritten,channels_last]``
prints a JSON object.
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

import netdefs  # noqa: E402
from handwritten_googlenet import PoseNetEulerGoogLeNet  # noqa: E402
from posenet_euler import log  # noqa: E402
from posenet_euler.fastpath import FastPath  # noqa: E402
from posenet_euler.malloc import keep_freed_memory  # noqa: E402
from posenet_euler.net import Net  # noqa: E402

# A small rate keeps 20+ iterations from random init finite (a diverging net would time NaN
# arithmetic); the update costs the same at any rate.
BASE_LR, MOMENTUM, WEIGHT_DECAY = 1e-8, 0.9, 2e-4
EQUAL_TOL = 1e-4


def _sync(dev):
    if torch.device(dev).type == "cuda":
        torch.cuda.synchronize()


def make_inputs(batch: int, size: int = 224, seed: int = 0, device="cpu") -> dict:
    g = torch.Generator().manual_seed(seed)
    # Mean-subtracted pixels are roughly +-60; labels: metres and degrees.
    data = torch.randn(batch, 3, size, size, generator=g) * 60.0
    label = torch.cat([torch.randn(batch, 3, generator=g) * 3.0,
                       torch.rand(batch, 3, generator=g) * 360.0 - 180.0], 1)
    return {"data": data.to(device), "label": label.to(device)}


def make_solver(batch: int, size: int = 224, device="cpu"):
    from posenet_euler.solver import get_solver

    text = netdefs.solver_text(netdefs.input_net(batch, size), BASE_LR, MOMENTUM, WEIGHT_DECAY)
    stream = log._stream
    log.set_stream(open(os.devnull, "w"))      # the solver prints its whole net definition
    try:
        return get_solver(text, device=device)
    finally:
        log.set_stream(stream)


# -- runners: each .step() is one training iteration ---------------------------------------------

class OursSolver:
    """Our SGDSolver.step(1) on the prototxt-built net (inputs fed once, reused by the Input layer)."""

    label = "ours (Net + SGDSolver.step)"

    def __init__(self, solver, inputs):
        self.solver = solver
        with torch.no_grad():
            solver.net.forward(**inputs)

    def step(self):
        self.solver.step(1)
        return self.solver.net.loss


class OursFast:
    """Our Net through a FastPath, backward, then the solver's own update (Caffe's SGD rule)."""

    def __init__(self, solver, inputs, fp: FastPath):
        self.solver, self.fp = solver, fp
        self.net = solver.net
        self.params = self.net.learnable_params()
        self.run = fp.apply(self.net)
        self.inputs = fp.inputs(inputs)
        self.label = f"ours {fp.describe()}"

    def step(self):
        for p in self.params:
            p.grad = None
        with self.fp.autocast():
            self.run(**self.inputs)
        loss = self.net.loss
        if self.fp.backward(loss, self.params):
            self.solver.apply_update()
        return loss


class Handwritten:
    label = "hand-written nn.Module + torch.optim.SGD"

    def __init__(self, net, inputs, fp: FastPath | None = None, lrn: str = "torch"):
        dev = net.device()
        self.model = PoseNetEulerGoogLeNet(lrn).to(dev)
        if lrn != "torch":
            self.label = "hand-written, the project's LRN kernel"
        self.model.copy_from_net(net)
        self.model.train()
        self.fp = fp or FastPath()
        if self.fp.channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.fn = torch.compile(self.model) if self.fp.compile else self.model
        self.inputs = self.fp.inputs(inputs)
        self.opt = torch.optim.SGD(self.model.param_groups(net, BASE_LR, WEIGHT_DECAY),
                                   lr=BASE_LR, momentum=MOMENTUM, foreach=True)
        if fp is not None and fp.enabled:
            self.label = f"hand-written {fp.describe()}"

    def step(self):
        self.opt.zero_grad(set_to_none=True)
        with self.fp.autocast(self.inputs["data"].device):
            _, loss = self.fn(self.inputs["data"], self.inputs["label"])
        loss.backward()
        self.opt.step()
        return loss


def round_robin(runners: dict, warmup: int, iters: int, device="cpu", deadline=None) -> dict:
    """{name: [seconds per timed iteration]}, timing the runners in turn."""
    for _ in range(warmup):
        for r in runners.values():
            r.step()
    _sync(device)
    times = {k: [] for k in runners}
    for i in range(iters):
        for k, r in runners.items():
            t0 = time.perf_counter()
            r.step()
            _sync(device)
            times[k].append(time.perf_counter() - t0)
        if deadline is not None and time.perf_counter() > deadline and i >= 1:
            break
    return times


def summarize(times: list[float], batch: int) -> dict:
    med = statistics.median(times)
    return {"median_s": round(med, 4), "min_s": round(min(times), 4),
            "images_per_s": round(batch / med, 3), "iterations_timed": len(times)}


# -- equality check --------------------------------------------------------------------------------

def _compare(batch: int, size: int, device, dtype) -> tuple[float, float]:
    net = Net(netdefs.input_net(batch, size), phase="TEST", seed=3).to(device, dtype)
    hw = PoseNetEulerGoogLeNet().to(device, dtype)
    hw.copy_from_net(net)
    hw.eval()
    inputs = {k: v.to(dtype) for k, v in make_inputs(batch, size, seed=1, device=device).items()}
    outs = net.forward(**inputs)
    net.loss.backward()
    losses, total = hw(inputs["data"], inputs["label"])
    total.backward()
    out_diff = max(abs(float(outs[k]) - float(losses[k])) / max(abs(float(outs[k])), 1e-12)
                   for k in losses)
    out_diff = max(out_diff, abs(float(net.loss) - float(total)) / abs(float(total)))
    grad_diff = 0.0
    for name, mod in hw.caffe_names().items():
        for p, q in zip((mod.weight, mod.bias), net.layer_dict[name].blobs):
            scale = float(q.grad.abs().max()) or 1.0
            grad_diff = max(grad_diff, float((p.grad - q.grad).abs().max()) / scale)
    return out_diff, grad_diff


def check_equal(batch: int, size: int = 224, device="cpu", tol: float = EQUAL_TOL) -> dict:
    """Our TEST-phase Net and the hand-written model (eval: no dropout) with the same weights give
    the same six losses (float32 and float64) and the same parameter gradients (float64; in float32
    rounding differences grow through 60 layers to ~1e-4 of the largest diff, reported only)."""
    out32, grad32 = _compare(batch, size, device, torch.float32)
    out64, grad64 = _compare(batch, size, device, torch.float64)
    for what, v in (("float32 losses", out32), ("float64 losses", out64),
                    ("float64 gradients", grad64)):
        assert v <= tol, f"our Net and the hand-written model differ: {what} rel {v:.3g} > {tol}"
    return {"float32_losses_max_rel_diff": float(f"{out32:.3g}"),
            "float64_losses_max_rel_diff": float(f"{out64:.3g}"),
            "float64_grads_max_rel_diff": float(f"{grad64:.3g}"),
            "float32_grads_max_rel_diff_info": float(f"{grad32:.3g}"),
            "batch": batch, "tolerance": tol, "passed": True}


def output_difference(fp: FastPath, batch: int, size: int = 224, device="cpu") -> dict:
    """How far ``fp`` is from plain fp32 on a TEST-phase net (no dropout) with the same weights
    and inputs: max relative difference of the six losses; for the parameter gradients the
    relative L2 distance ||g - g32|| / ||g32|| over all of them together and for the worst single
    parameter blob (a blob whose diff is a near-cancelling sum shows float32 noise here too)."""
    ref = Net(netdefs.input_net(batch, size), phase="TEST", seed=3).to(device)
    other = Net(netdefs.input_net(batch, size), phase="TEST", seed=3).to(device)
    inputs = make_inputs(batch, size, seed=2, device=device)
    outs = ref.forward(**inputs)
    ref.loss.backward()
    run = fp.apply(other)
    with fp.autocast():
        outs2 = run(**fp.inputs(inputs))
    other.loss.float().backward()
    loss_rel = max(abs(float(outs[k]) - float(outs2[k])) / max(abs(float(outs[k])), 1e-12)
                   for k in outs)
    worst, num, den = 0.0, 0.0, 0.0
    for p, q in zip(ref.learnable_params(), other.learnable_params()):
        d = float((p.grad.double() - q.grad.double()).norm())
        n = float(p.grad.double().norm())
        num, den = num + d * d, den + n * n
        worst = max(worst, d / n if n else 0.0)
    return {"losses_max_rel_diff": float(f"{loss_rel:.3g}"),
            "grads_rel_l2": float(f"{(num / den) ** 0.5 if den else 0.0:.3g}"),
            "grads_rel_l2_worst_blob": float(f"{worst:.3g}")}


# -- the benchmark ---------------------------------------------------------------------------------

def run_baseline(batch=8, size=224, warmup=2, iters=5, device="cpu", deadline=None) -> dict:
    """Ours (solver.step) vs hand-written, after the equality check."""
    torch.manual_seed(0)
    eq = check_equal(2, size, device)
    solver = make_solver(batch, size, device)
    inputs = make_inputs(batch, size, device=device)
    runners = {"ours": OursSolver(solver, inputs), "handwritten": Handwritten(solver.net, inputs),
               "handwritten_project_lrn": Handwritten(solver.net, inputs, lrn="project")}
    times = round_robin(runners, warmup, iters, device, deadline)
    res = {k: dict(summarize(v, batch), label=runners[k].label) for k, v in times.items()}
    res["ratio_ours_vs_handwritten"] = round(res["handwritten"]["median_s"]
                                             / res["ours"]["median_s"], 3)
    res["ratio_ours_vs_handwritten_of_min"] = round(res["handwritten"]["min_s"]
                                                    / res["ours"]["min_s"], 3)
    # Same kernels on both sides: what the prototxt-built graph itself costs (1.0 = nothing).
    res["ratio_ours_vs_handwritten_same_kernels"] = round(
        res["handwritten_project_lrn"]["median_s"] / res["ours"]["median_s"], 3)
    res["equality_check"] = eq
    return res


def run_fastpaths(variants: dict[str, FastPath], batch=8, size=224, warmup=2, iters=4,
                  device="cpu", deadline=None, with_handwritten=False) -> dict:
    """Each fast path against the plain fp32 loop, timed round-robin in one process."""
    torch.manual_seed(0)
    inputs = make_inputs(batch, size, device=device)
    runners = {"fp32": OursFast(make_solver(batch, size, device), inputs, FastPath())}
    for name, fp in variants.items():
        solver = make_solver(batch, size, device)
        if name.endswith(TORCH_LRN):        # the fast path as before issue 26: LRN not converted
            for layer in solver.net.layers:
                if layer.TYPE == "LRN":
                    layer.convert_for_compiled = False
        runners[name] = OursFast(solver, inputs, fp)
        if name.endswith(TORCH_LRN):
            runners[name].label += " (LRN: torch formulation, as before)"
        if with_handwritten:
            runners[f"handwritten_{name}"] = Handwritten(runners[name].net, inputs, fp)
    times = round_robin(runners, warmup, iters, device, deadline)
    base, base_min = statistics.median(times["fp32"]), min(times["fp32"])
    out = {"fp32": dict(summarize(times["fp32"], batch), label=runners["fp32"].label)}
    for name in runners:
        if name == "fp32":
            continue
        # The median is the headline; the ratio of the fastest iterations is the one a burst of
        # load from other processes disturbs least.
        entry = dict(summarize(times[name], batch), label=runners[name].label,
                     speedup_vs_fp32=round(base / statistics.median(times[name]), 3),
                     speedup_vs_fp32_of_min=round(base_min / min(times[name]), 3))
        if name in variants and not name.endswith(TORCH_LRN):
            entry["vs_fp32"] = output_difference(variants[name], min(batch, 4), size, device)
        out[name] = entry
    return out


VARIANTS = {
    "channels_last": FastPath(channels_last=True),
    "compile": FastPath(compile=True),
    "bf16": FastPath(amp="bf16"),
    "channels_last_bf16": FastPath(channels_last=True, amp="bf16"),
    "fp16": FastPath(amp="fp16"),
    "channels_last_fp16": FastPath(channels_last=True, amp="fp16"),
    "channels_last_bf16_cudnn": FastPath(channels_last=True, amp="bf16", cudnn_benchmark=True),
    "channels_last_fp16_cudnn": FastPath(channels_last=True, amp="fp16", cudnn_benchmark=True),
    "fp32_cudnn": FastPath(cudnn_benchmark=True),
}
TORCH_LRN = "_torch_lrn"
VARIANTS.update({f"{k}{TORCH_LRN}": VARIANTS[k] for k in ("channels_last", "channels_last_bf16")})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--baseline", action="store_true", help="ours vs hand-written")
    p.add_argument("--variants", default="",
                   help=f"comma-separated fast paths to time against fp32: {', '.join(VARIANTS)}")
    p.add_argument("--with-handwritten", action="store_true",
                   help="also time the hand-written model under each fast path")
    p.add_argument("--json", help="also write the result here")
    a = p.parse_args(argv)
    keep_freed_memory()   # as the posenet-euler command does (both models share the process)
    res = {"batch": a.batch, "size": a.size, "device": a.device, "torch": torch.__version__,
           "threads": torch.get_num_threads()}
    if a.baseline:
        res["baseline"] = run_baseline(a.batch, a.size, a.warmup, a.iters, a.device)
    names = [v for v in a.variants.split(",") if v]
    if names:
        unknown = [v for v in names if v not in VARIANTS]
        if unknown:
            p.error(f"unknown variants {unknown}")
        res["fastpaths"] = run_fastpaths({v: VARIANTS[v] for v in names}, a.batch, a.size,
                                         a.warmup, a.iters, a.device,
                                         with_handwritten=a.with_handwritten)
    text = json.dumps(res)
    print(text)
    if a.json:
        tmp = Path(a.json).with_suffix(".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
