"""ONNX nodes of Caffe's vision layers: Convolution, Deconvolution, InnerProduct, Pooling, LRN.

Pooling is the one with a trap. Caffe sizes the output ceil((H + 2p - k) / s) + 1, minus one when
padding is set and the last window would start in the right padding (PoolingLayer::Reshape);
ONNX's ceil_mode has no such rule, and ONNX AveragePool's divisor is not Caffe's (Caffe counts the
padding but not the overhang past it). The export knows every spatial size (only the batch is
dynamic), so each pooling gets explicit begin/end pads that make ONNX's floor size Caffe's size,
an explicit Pad node where a pad would reach the kernel size (onnxruntime refuses those), a Slice
where ONNX would still give one window more, and for AVE a constant map of Caffe's divisors
wherever they differ from the kernel area.
"""
from __future__ import annotations

import numpy as np

from ..layers.pooling import AVE, MAX, ave_divisor, caffe_pooled_size
from .graph import blob_array, converts, refuse

_FLT_MAX = float(np.finfo(np.float32).max)


@converts("Convolution", "Deconvolution")
def convolution(g, layer, bottoms, tops):
    """ConvolutionLayer / DeconvolutionLayer::Forward_cpu: Caffe's weight layouts are ONNX's
    (out, in/group, k...) and (in, out/group, k...), and its output sizes are Conv's and
    ConvTranspose's with symmetric pads."""
    if layer.axis != 1:
        raise refuse(layer, f"channel axis {layer.axis} (ONNX convolutions take axis 1)")
    op = "ConvTranspose" if layer.TRANSPOSED else "Conv"
    w = g.const(f"{layer.name}/weight", blob_array(layer, 0))
    ins = [w] + ([g.const(f"{layer.name}/bias", blob_array(layer, 1))] if len(layer.blobs) > 1
                 else [])
    for i, (b, t) in enumerate(zip(bottoms, tops)):   # Caffe: one weight set, several bottoms
        g.node(op, [b] + ins, [t], f"{layer.name}" + (f"/{i}" if i else ""),
               kernel_shape=list(layer.kernel), strides=list(layer.stride),
               pads=list(layer.pad) * 2, dilations=list(layer.dilation), group=layer.group)


@converts("InnerProduct")
def inner_product(g, layer, bottoms, tops):
    """InnerProductLayer::Forward_cpu: the bottom flattened from ``axis`` times W^T plus b."""
    w = blob_array(layer, 0)
    w_t = w if layer.transpose else w.T         # (K, num_output)
    bias = blob_array(layer, 1) if len(layer.blobs) > 1 else None
    if layer.axis == 1:
        flat = g.tmp(layer, "flat")
        g.node("Flatten", [bottoms[0]], [flat], f"{layer.name}/flatten", axis=1)
        ins = [flat, g.const(f"{layer.name}/weight", w_t)]
        if bias is not None:
            ins.append(g.const(f"{layer.name}/bias", bias))
        g.node("Gemm", ins, [tops[0]], layer.name)
        return
    # axis > 1 keeps the leading axes: (N, ..., K) @ (K, num_output).
    flat = g.tmp(layer, "flat")
    g.node("Reshape", [bottoms[0], g.ints(f"{layer.name}/shape", [0] * layer.axis + [-1])],
           [flat], f"{layer.name}/reshape")
    mm = tops[0] if bias is None else g.tmp(layer, "matmul")
    g.node("MatMul", [flat, g.const(f"{layer.name}/weight", w_t)], [mm], f"{layer.name}/matmul")
    if bias is not None:
        g.node("Add", [mm, g.const(f"{layer.name}/bias", bias)], [tops[0]], layer.name)


def _pool_axes(size, kernel, stride, pad, ceil):
    """(Caffe's output size, end pad, ONNX's floor size with that end pad) along one axis."""
    out = caffe_pooled_size(size, kernel, stride, pad, ceil)
    end = max(0, (out - 1) * stride + kernel - size - pad)
    return out, end, (size + pad + end - kernel) // stride + 1


@converts("Pooling")
def pooling(g, layer, bottoms, tops):
    """PoolingLayer::Forward_cpu for MAX and AVE (STOCHASTIC at TEST is refused), global or
    windowed, with Caffe's sizes and divisors (see the module docstring)."""
    if layer.method not in (MAX, AVE):
        raise refuse(layer, "STOCHASTIC pooling has no ONNX operator")
    if len(tops) > 1:
        raise refuse(layer, "the argmax mask top has no ONNX equivalent")
    x, (_, _, h, w) = bottoms[0], layer.bottom_shapes[0]
    if layer.global_pooling:
        g.node("GlobalMaxPool" if layer.method == MAX else "GlobalAveragePool", [x], [tops[0]],
               layer.name)
        return
    k, s, p = layer.kernel, layer.stride, layer.pad
    (oh, eh, fh), (ow, ew, fw) = (_pool_axes(h, k[0], s[0], p[0], layer.ceil),
                                  _pool_axes(w, k[1], s[1], p[1], layer.ceil))
    if oh <= 0 or ow <= 0:
        raise refuse(layer, f"output size {oh}x{ow}")
    pads = [p[0], p[1], eh, ew]
    if max(pads[0], pads[2]) >= k[0] or max(pads[1], pads[3]) >= k[1]:
        # onnxruntime wants every pad below the kernel: pad with Caffe's fill values instead.
        padded = g.tmp(layer, "padded")
        fill = -_FLT_MAX if layer.method == MAX else 0.0
        g.node("Pad", [x, g.ints(f"{layer.name}/pads", [0, 0, p[0], p[1], 0, 0, eh, ew]),
                       g.const(f"{layer.name}/fill", np.float32(fill))], [padded],
               f"{layer.name}/pad", mode="constant")
        x, pads = padded, [0, 0, 0, 0]
    crop = (fh, fw) != (oh, ow)
    divisor = None
    if layer.method == AVE:
        dh = np.asarray(ave_divisor(h, k[0], s[0], p[0], oh), dtype=np.float64)
        dw = np.asarray(ave_divisor(w, k[1], s[1], p[1], ow), dtype=np.float64)
        if (dh != k[0]).any() or (dw != k[1]).any():
            divisor = (k[0] * k[1]) / (dh[:, None] * dw[None, :])
    last = not crop and divisor is None
    y = tops[0] if last else g.tmp(layer, "pooled")
    attrs = dict(kernel_shape=list(k), strides=list(s), pads=pads, ceil_mode=0)
    if layer.method == AVE:
        attrs["count_include_pad"] = 1
    g.node("MaxPool" if layer.method == MAX else "AveragePool", [x], [y], layer.name, **attrs)
    if crop:    # ONNX's floor size is one window more than Caffe's clipped size
        z = tops[0] if divisor is None else g.tmp(layer, "cropped")
        g.node("Slice", [y, g.ints(f"{layer.name}/starts", [0, 0]),
                         g.ints(f"{layer.name}/ends", [oh, ow]),
                         g.ints(f"{layer.name}/axes", [2, 3])], [z], f"{layer.name}/crop")
        y = z
    if divisor is not None:
        g.node("Mul", [y, g.const(f"{layer.name}/divisor", divisor[None, None])], [tops[0]],
               f"{layer.name}/divide")


@converts("LRN")
def lrn(g, layer, bottoms, tops):
    """LRNLayer: ACROSS_CHANNELS is ONNX's LRN (bias k, alpha / size over the same centred window
    of an odd size); WITHIN_CHANNEL is Caffe's own composition x * (1 + alpha * avg(x^2))^-beta
    over a size x size window padded (size - 1) / 2 (its divisor is always size^2)."""
    x = bottoms[0]
    if layer.region == 0:
        g.node("LRN", [x], [tops[0]], layer.name, size=layer.size, alpha=layer.alpha,
               beta=layer.beta, bias=layer.k)
        return
    n, p = layer.size, layer.pre_pad
    sq, avg, base, scale = (g.tmp(layer, t) for t in ("square", "avg", "base", "scale"))
    g.node("Mul", [x, x], [sq], f"{layer.name}/square")
    g.node("AveragePool", [sq], [avg], f"{layer.name}/pool", kernel_shape=[n, n],
           strides=[1, 1], pads=[p, p, p, p], count_include_pad=1)
    scaled = g.tmp(layer, "scaled")
    g.node("Mul", [avg, g.const(f"{layer.name}/alpha", np.float32(layer.alpha))], [scaled],
           f"{layer.name}/alpha")
    g.node("Add", [scaled, g.const(f"{layer.name}/one", np.float32(1.0))], [base],
           f"{layer.name}/shift")
    g.node("Pow", [base, g.const(f"{layer.name}/power", np.float32(-layer.beta))], [scale],
           f"{layer.name}/power")
    g.node("Mul", [x, scale], [tops[0]], layer.name)
