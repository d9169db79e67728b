"""Per-layer forward and backward times of a Net, the way ``caffe time`` reports them, with each
layer's floating-point operations (:mod:`posenet_euler.flops`) on the shapes of the timed pass."""
from __future__ import annotations

import time
from collections import OrderedDict

import torch

from .flops import net_flops
from .net import Net


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def timed_forward(net: Net, inputs: dict, times: "OrderedDict[str, float]") -> None:
    """One forward pass (``Net.forward``'s own loop), adding each layer's seconds to ``times``."""
    net.run_layers(inputs, times)


def bottoms_needing_diffs(net: Net) -> "dict[str, list[bool]]":
    """Per layer, which bottoms the last pass backpropagated into (as Caffe's
    bottom_need_backward): those computed from learnable parameters or inputs with gradients,
    unless ``propagate_down`` cut them."""
    out = {}
    for idx, name in enumerate(net.layer_names):
        out[name] = [b in net.blobs and net.blobs[b].requires_grad and not det
                     for b, det in zip(net.layer_bottoms[idx], net._detach[idx])]
    return out


def _time_layer_backward(name: str, layer, dev, bottoms: list, want: list[bool], repeats: int,
                         times: "OrderedDict[str, float]") -> None:
    """The layer's forward replayed on detached copies of ``bottoms`` (gradients into those in
    ``want`` and into its parameters), then its backward alone, timed ``repeats`` times."""
    for _ in range(repeats):
        leaves = [b.detach().requires_grad_(w) for b, w in zip(bottoms, want)]
        tops = layer(*leaves)
        tops = (tops,) if isinstance(tops, torch.Tensor) else tops
        outs = [t for t in tops if t.requires_grad]
        wrt = [b for b in leaves if b.requires_grad] + [p for p in layer.blobs if p.requires_grad]
        if not outs or not wrt:
            return
        grads = [torch.ones_like(t) for t in outs]
        _sync(dev)
        t0 = time.perf_counter()
        torch.autograd.grad(outs, wrt, grads, allow_unused=True)
        _sync(dev)
        times[name] += time.perf_counter() - t0


def layer_backward_times(net: Net, inputs: dict, times: "OrderedDict[str, float]",
                         needs: "dict[str, list[bool]] | None" = None, repeats: int = 1) -> None:
    """Each layer's backward alone (Caffe times each Layer::Backward): one forward without
    autograd, and before each layer runs, its backward replayed ``repeats`` times on its bottoms
    (``needs``: which bottoms get diffs; all when None). A blob is released after its last
    reader, so the replay holds about one layer's activations, not the whole net's."""
    dev, dtype = net.device(), net.dtype()
    names, layers = net.layer_names, net.layers       # each access copies: hoisted, O(n) not O(n^2)
    last = {}
    for idx in range(len(names)):
        for b in net.layer_bottoms[idx]:
            last[b] = idx
    blobs: dict = {}
    with torch.no_grad():
        for idx, (name, layer) in enumerate(zip(names, layers)):
            bottoms = [blobs[b] for b in net.layer_bottoms[idx]]
            if idx in net._input_layers:
                tops = [layer.value(t, inputs.get(t), dev, dtype) for t in net.layer_tops[idx]]
            else:
                if not layer.IS_DATA_SOURCE:
                    want = needs[name] if needs is not None else [True] * len(bottoms)
                    with torch.enable_grad():
                        _time_layer_backward(name, layer, dev, bottoms, want, repeats, times)
                tops = layer(*bottoms)
                tops = (tops,) if isinstance(tops, torch.Tensor) else tops
                if layer.IS_DATA_SOURCE:
                    tops = [t.to(dev) for t in tops]
            del bottoms
            for b in set(net.layer_bottoms[idx]):
                if last.get(b) == idx and b not in net.layer_tops[idx]:
                    blobs.pop(b, None)
            for top, t in zip(net.layer_tops[idx], tops):
                blobs[top] = t


def benchmark(net: Net, iterations: int = 10, inputs: dict | None = None, warmup: int = 1) -> dict:
    """Caffe's ``time`` action: average per-layer forward/backward and whole-pass times in ms."""
    inputs = inputs or {}
    fwd = OrderedDict((n, 0.0) for n in net.layer_names)
    bwd = OrderedDict((n, 0.0) for n in net.layer_names)
    dev = net.device()
    for _ in range(warmup):
        net.forward(**inputs)
        if net.loss is not None and net.loss.requires_grad:
            net.loss.backward()
    net.zero_grad(set_to_none=True)
    iters, fwd_total, bwd_total = [], 0.0, 0.0
    for _ in range(iterations):
        t0 = time.perf_counter()
        timed_forward(net, inputs, fwd)
        t1 = time.perf_counter()
        if net.loss is not None and net.loss.requires_grad:
            net.loss.backward()
        _sync(dev)
        t2 = time.perf_counter()
        fwd_total += t1 - t0
        bwd_total += t2 - t1
        iters.append(t2 - t0)
        net.zero_grad(set_to_none=True)
    # The timed pass's blobs go before the replay, which holds about one layer's (holding both
    # sets of activations made the command's peak RSS 5,682 MiB at batch 64, a training step
    # 3,362 MiB).
    needs = bottoms_needing_diffs(net)
    counts = {r["name"]: r for r in net_flops(net, {k: tuple(v.shape) for k, v in
                                                    net.blobs.items()}, needs)}
    net.blobs, net.loss = OrderedDict(), None
    layer_backward_times(net, inputs, bwd, needs, iterations)
    n = float(iterations)
    by_name = net.layer_dict
    return {
        "iterations": iterations,
        "per_iteration_ms": [1000 * t for t in iters],
        "layers": [{"name": k, "type": by_name[k].TYPE, "forward_ms": 1000 * fwd[k] / n,
                    "backward_ms": 1000 * bwd[k] / n,
                    "forward_flops": counts[k]["forward_flops"],
                    "backward_flops": counts[k]["backward_flops"]} for k in net.layer_names],
        "forward_ms": 1000 * fwd_total / n,
        "backward_ms": 1000 * bwd_total / n,
        "forward_backward_ms": 1000 * (fwd_total + bwd_total) / n,
    }
