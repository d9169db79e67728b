"""Per-layer forward and backward times of a Net, the way ``caffe time`` reports them."""
from __future__ import annotations

import time
from collections import OrderedDict

import torch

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
                     for b, det in zip(net.bottom_names[name], net._detach[idx])]
    return out


def layer_backward_times(net: Net, times: "OrderedDict[str, float]",
                         needs: "dict[str, list[bool]] | None" = None) -> None:
    """Each layer's backward alone: its forward is replayed on detached bottoms, then timed grad
    with respect to the bottoms that need diffs (``needs``; all when None) and its parameters."""
    dev = net.device()
    names, layers = net.layer_names, net.layers       # each access copies: hoisted, O(n) not O(n^2)
    for idx in reversed(range(len(layers))):
        name, layer = names[idx], layers[idx]
        if idx in net._input_layers or layer.IS_DATA_SOURCE:
            continue
        want = needs[name] if needs is not None else [True] * len(net.bottom_names[name])
        bottoms = [net.blobs_before[name][i].detach().requires_grad_(w)
                   for i, w in enumerate(want)]
        tops = layer(*bottoms)
        if isinstance(tops, torch.Tensor):
            tops = (tops,)
        outs = [t for t in tops if t.requires_grad]
        wrt = [b for b in bottoms if b.requires_grad] + [p for p in layer.blobs if p.requires_grad]
        if not outs or not wrt:
            continue
        grads = [torch.ones_like(t) for t in outs]
        _sync(dev)
        t0 = time.perf_counter()
        torch.autograd.grad(outs, wrt, grads, allow_unused=True)
        _sync(dev)
        times[name] += time.perf_counter() - t0


def _capture_bottoms(net: Net, inputs: dict) -> None:
    """Forward once, keeping every layer's bottom values (in-place tops overwrite net.blobs)."""
    dev, dtype = net.device(), net.dtype()
    blobs, saved = {}, {}
    with torch.no_grad():
        for idx, (name, layer) in enumerate(zip(net.layer_names, net.layers)):
            saved[name] = [blobs[b] for b in net.bottom_names[name]]
            if idx in net._input_layers:
                tops = [layer.value(t, inputs.get(t), dev, dtype) for t in net.top_names[name]]
            else:
                tops = layer(*saved[name])
                tops = (tops,) if isinstance(tops, torch.Tensor) else tops
                if layer.IS_DATA_SOURCE:
                    tops = [t.to(dev) for t in tops]
            for top, t in zip(net.top_names[name], tops):
                blobs[top] = t
    net.blobs_before = saved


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
    # The replay holds one set of bottoms; the timed pass's blobs go first (two full sets of
    # activations made the command's peak memory 1.7x a training step's at batch 64).
    needs = bottoms_needing_diffs(net)
    net.blobs, net.loss = OrderedDict(), None
    _capture_bottoms(net, inputs)
    for _ in range(iterations):
        layer_backward_times(net, bwd, needs)
    del net.blobs_before
    n = float(iterations)
    by_name = net.layer_dict
    return {
        "iterations": iterations,
        "per_iteration_ms": [1000 * t for t in iters],
        "layers": [{"name": k, "type": by_name[k].TYPE, "forward_ms": 1000 * fwd[k] / n,
                    "backward_ms": 1000 * bwd[k] / n} for k in net.layer_names],
        "forward_ms": 1000 * fwd_total / n,
        "backward_ms": 1000 * bwd_total / n,
        "forward_backward_ms": 1000 * (fwd_total + bwd_total) / n,
    }
