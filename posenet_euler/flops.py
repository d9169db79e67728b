"""Floating-point operations of each layer's forward and backward, in closed form per layer type.

``posenet-euler time`` divides these by the measured times (achieved GFLOP/s per layer type, as
``caffe time`` lists layers) and ``make bench`` by a GEMM peak measured in the same run. A
multiply-add is two operations; a comparison, a max, an exponential, a power or a division is
one. The counts are those of Caffe's CPU algorithms (``*_cpu`` of each layer), not of whatever
kernel torch picks (our LRN's band convolution does more work than Caffe's running sum; the
count is Caffe's, so the GFLOP/s say how fast the layer's job is done).

With ``E`` the top's elements, ``B`` the bottom's, ``N·Ho·Wo`` the output positions:

================  ==========================================  ===============================
layer             forward                                     backward
================  ==========================================  ===============================
Convolution       2·E·K (K = Cin/group·kh·kw) + E (bias)      2·E·K (weights) + 2·E·K (data, when
InnerProduct      2·E·K (K the input width) + E (bias)        the bottom needs a diff) + E (bias)
Deconvolution     2·B·K (K = Cout/group·kh·kw) + E (bias)     as Convolution, with B for E
Pooling MAX       E·kh·kw (comparisons)                       E (one add per top element)
Pooling AVE       E·(kh·kw + 1)                               E·(kh·kw + 1)
LRN across        7·B (x²·α/n, running add/sub, +k, pow, ×)   9·B (Caffe's CrossChannelBackward)
LRN within        B·(size² + 4)                               B·(2·size² + 6)
ReLU, Dropout     E                                           E
Eltwise           (n−1)·E (+E per coefficient ≠ 1)            E per bottom (SUM: 0 with coeff 1)
Softmax           5·E (max, −, exp, Σ, ÷)                     4·E
EuclideanLoss     3·B (−, ·, Σ)                               B per bottom needing a diff
EulerLoss         as EuclideanLoss, per bottom element        as EuclideanLoss
SoftmaxWithLoss   6·B                                         B
BatchNorm         5·B (TRAIN: mean, var, normalise), 2·B TEST  7·B
Scale / Bias      E (+E for the bias)                         E (data) + 2·E (scale) + E (bias)
Concat, Slice,    0 (memory only)                             0 (Split: (tops−1)·B adds)
Split, Reshape,
Flatten, data
================  ==========================================  ===============================

A layer type not in the table is reported as not counted (``None``), never guessed.
"""
from __future__ import annotations

from math import prod

MEMORY_ONLY = {"Concat", "Slice", "Reshape", "Flatten", "Input", "Data", "DummyData", "HDF5Data",
               "ImageData", "Silence", "Python"}
ELEMENTWISE = {"ReLU", "Dropout", "PReLU", "Sigmoid", "TanH", "AbsVal", "Power", "Exp", "Log",
               "BNLL", "ELU", "Threshold"}


def _numel(shape) -> int:
    return int(prod(shape)) if shape is not None else 0


def layer_flops(layer, bottom_shapes: list, top_shapes: list,
                bottom_needs_diff: list[bool] | None = None) -> tuple[int, int] | None:
    """(forward, backward) floating-point operations of one layer on these shapes; ``None``
    for a type without a closed form here. ``bottom_needs_diff`` (default: all) says which
    bottoms backward propagates into (Caffe's ``bottom_need_backward``)."""
    kind = layer.TYPE
    needs = list(bottom_needs_diff) if bottom_needs_diff is not None else [True] * len(bottom_shapes)
    e = _numel(top_shapes[0]) if top_shapes else 0
    b = _numel(bottom_shapes[0]) if bottom_shapes else 0
    if kind in MEMORY_ONLY:
        return 0, 0
    if kind == "Split":
        return 0, max(0, len(top_shapes) - 1) * b
    if kind in ("Convolution", "InnerProduct", "Deconvolution"):
        weight = layer.blobs[0]
        bias = len(layer.blobs) > 1
        if kind == "Deconvolution":
            macs = b * _numel(weight.shape[1:])
        else:
            macs = e * (_numel(weight.shape) // int(layer.num_output))
        learn_w = weight.requires_grad
        learn_b = bias and layer.blobs[1].requires_grad
        fwd = 2 * macs + (e if bias else 0)
        bwd = ((2 * macs if learn_w else 0) + (2 * macs if needs and needs[0] else 0)
               + (e if learn_b else 0))
        return fwd, bwd
    if kind == "Pooling":
        k = layer.kernel or tuple(bottom_shapes[0][2:4])
        window = int(k[0]) * int(k[1])
        if int(layer.method) == 0:                      # MAX
            return e * window, (e if needs[0] else 0)
        return e * (window + 1), (e * (window + 1) if needs[0] else 0)
    if kind == "LRN":
        if int(layer.region) == 0:                      # ACROSS_CHANNELS
            return 7 * b, (9 * b if needs[0] else 0)
        s2 = layer.size * layer.size
        return b * (s2 + 4), (b * (2 * s2 + 6) if needs[0] else 0)
    if kind in ELEMENTWISE:
        return e, (e if needs[0] else 0)
    if kind == "Eltwise":
        n = len(bottom_shapes)
        scaled = sum(1 for c in layer.coeff if c != 1.0)
        op = int(layer.op)                              # PROD 0, SUM 1, MAX 2
        fwd = (n - 1) * e + (scaled * e if op == 1 else 0)
        if op == 1:
            bwd = scaled * e
        else:
            bwd = sum(e for nd in needs if nd) * (n - 1 if op == 0 else 1)
        return fwd, bwd
    if kind == "Softmax":
        return 5 * e, (4 * e if needs[0] else 0)
    if kind in ("EuclideanLoss", "EulerLoss"):
        return 3 * b, sum(b for nd in needs[:2] if nd)
    if kind == "SoftmaxWithLoss":
        return 6 * b, (b if needs[0] else 0)
    if kind == "BatchNorm":
        train = not layer.use_global_stats
        return (5 if train else 2) * b, (7 * b if needs[0] else 0)
    if kind in ("Scale", "Bias"):
        bias = kind == "Bias" or layer.bias_term
        fwd = e + (e if bias and kind == "Scale" else 0)
        bwd = (e if needs[0] else 0) + (2 * e if kind == "Scale" else 0) + (e if bias else 0)
        return fwd, bwd
    return None


def net_flops(net, blob_shapes: dict, needs: "dict[str, list[bool]] | None" = None) -> list[dict]:
    """Per layer of ``net``, in order: name, type, forward and backward operations (``None``:
    not counted) on ``blob_shapes`` (blob name -> shape, e.g. from a forward pass)."""
    out = []
    for idx, (name, layer) in enumerate(zip(net.layer_names, net.layers)):
        bottoms = [blob_shapes.get(bn) for bn in net.layer_bottoms[idx]]
        tops = [blob_shapes.get(tn) for tn in net.layer_tops[idx]]
        counted = None
        if all(s is not None for s in bottoms + tops):
            counted = layer_flops(layer, bottoms, tops, needs.get(name) if needs else None)
        out.append({"name": name, "type": layer.TYPE,
                    "forward_flops": counted[0] if counted else None,
                    "backward_flops": counted[1] if counted else None})
    return out


def by_type(layers: list[dict]) -> "dict[str, dict]":
    """Per layer type: count, forward/backward ms and operations, achieved GFLOP/s (from the
    rows ``profile.benchmark`` returns, each with ``forward_ms``/``backward_ms`` and the counts)."""
    out: dict = {}
    for row in layers:
        t = out.setdefault(row["type"], {"layers": 0, "forward_ms": 0.0, "backward_ms": 0.0,
                                         "forward_flops": 0, "backward_flops": 0,
                                         "counted": True})
        t["layers"] += 1
        t["forward_ms"] += row["forward_ms"]
        t["backward_ms"] += row["backward_ms"]
        if row.get("forward_flops") is None:
            t["counted"] = False
        else:
            t["forward_flops"] += row["forward_flops"]
            t["backward_flops"] += row["backward_flops"]
    for t in out.values():
        for what in ("forward", "backward"):
            ms = t[f"{what}_ms"]
            t[f"{what}_gflops"] = (round(t[f"{what}_flops"] / ms / 1e6, 2)
                                   if t["counted"] and ms > 0 else None)
    return out
