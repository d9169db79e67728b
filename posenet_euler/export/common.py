"""ONNX nodes of Caffe's neuron, utility and normalisation layers.

Each converter mirrors the Caffe layer's TEST-phase Forward_cpu; parameter blobs become
initializers. Shapes that involve the batch axis are written with ONNX's 0 ("copy this axis") or
-1 so the exported graph keeps a dynamic batch.
"""
from __future__ import annotations

import numpy as np

from .graph import blob_array, converts, refuse

_PROD, _SUM, _MAX = 0, 1, 2        # EltwiseParameter.EltwiseOp


def _scalar(g, layer, what, value):
    return g.const(f"{layer.name}/{what}", np.float32(value))


@converts("ReLU")
def relu(g, layer, bottoms, tops):
    """ReLULayer: max(0, x) + negative_slope * min(0, x)."""
    if layer.negative_slope == 0.0:
        g.node("Relu", bottoms, tops, layer.name)
    else:
        g.node("LeakyRelu", bottoms, tops, layer.name, alpha=layer.negative_slope)


@converts("PReLU")
def prelu(g, layer, bottoms, tops):
    """PReLULayer: one slope per channel (or one shared), broadcast over the spatial axes."""
    slope = blob_array(layer, 0)
    nd = len(layer.bottom_shapes[0])
    shape = (1,) if layer.channel_shared else (slope.size,) + (1,) * max(0, nd - 2)
    g.node("PRelu", [bottoms[0], g.const(f"{layer.name}/slope", slope.reshape(shape))], tops,
           layer.name)


_UNARY = {"Sigmoid": "Sigmoid", "TanH": "Tanh", "AbsVal": "Abs", "BNLL": "Softplus"}


@converts(*_UNARY)
def unary(g, layer, bottoms, tops):
    """SigmoidLayer, TanHLayer, AbsValLayer, BNLLLayer (log(1 + e^x), ONNX's Softplus)."""
    g.node(_UNARY[layer.param.type], bottoms, tops, layer.name)


@converts("ELU")
def elu(g, layer, bottoms, tops):
    g.node("Elu", bottoms, tops, layer.name, alpha=layer.alpha)


def _affine(g, layer, x, scale, shift, out=None):
    """shift + scale * x, leaving out the operations that are identities."""
    if scale != 1.0:
        y = g.tmp(layer, "scaled") if (shift != 0.0 or out is None) else out
        g.node("Mul", [x, _scalar(g, layer, "scale", scale)], [y], f"{layer.name}/scale")
        x = y
    if shift != 0.0:
        y = out or g.tmp(layer, "shifted")
        g.node("Add", [x, _scalar(g, layer, "shift", shift)], [y], f"{layer.name}/shift")
        x = y
    if out is not None and x != out:
        g.node("Identity", [x], [out], layer.name)
    return x


@converts("Power")
def power(g, layer, bottoms, tops):
    """PowerLayer: (shift + scale * x) ^ power."""
    if layer.power == 1.0:
        _affine(g, layer, bottoms[0], layer.scale, layer.shift, tops[0])
        return
    base = _affine(g, layer, bottoms[0], layer.scale, layer.shift)
    g.node("Pow", [base, _scalar(g, layer, "power", layer.power)], tops, layer.name)


def _scaled(g, layer, op: str, x: str, tops, name: str, scale: float) -> None:
    """``op(x)`` into ``tops``, times ``scale`` when it is not 1 (Exp's outer scale, Log's
    1/ln(base))."""
    if scale == 1.0:
        g.node(op, [x], tops, layer.name)
        return
    y = g.tmp(layer, op.lower())
    g.node(op, [x], [y], f"{layer.name}/{op.lower()}")
    g.node("Mul", [y, _scalar(g, layer, name, scale)], tops, layer.name)


@converts("Exp")
def exp(g, layer, bottoms, tops):
    """ExpLayer: base ^ (shift + scale * x) = outer * e^(inner * x)."""
    _scaled(g, layer, "Exp", _affine(g, layer, bottoms[0], layer.inner_scale, 0.0), tops,
            "outer", layer.outer_scale)


@converts("Log")
def log(g, layer, bottoms, tops):
    """LogLayer: log_base(shift + scale * x)."""
    _scaled(g, layer, "Log", _affine(g, layer, bottoms[0], layer.scale, layer.shift), tops,
            "base", layer.base_scale)


@converts("Threshold")
def threshold(g, layer, bottoms, tops):
    """ThresholdLayer: 1 where x > threshold, else 0."""
    gt = g.tmp(layer, "greater")
    g.node("Greater", [bottoms[0], _scalar(g, layer, "threshold", layer.threshold)], [gt],
           f"{layer.name}/greater")
    g.node("Cast", [gt], tops, layer.name, to=1)        # TensorProto.FLOAT


@converts("Dropout")
def dropout(g, layer, bottoms, tops):
    """DropoutLayer at TEST is the identity (Caffe scales at TRAIN time)."""
    if layer.sample_test:
        raise refuse(layer, "sample_weights_test draws a dropout mask at TEST (Bayesian "
                            "PoseNet), which a deterministic ONNX graph cannot reproduce")
    g.node("Identity", bottoms, tops, layer.name)


@converts("Split")
def split(g, layer, bottoms, tops):
    for i, t in enumerate(tops):
        g.node("Identity", bottoms, [t], f"{layer.name}/{i}")


@converts("Silence")
def silence(g, layer, bottoms, tops):
    """SilenceLayer: consumes its bottoms and writes nothing."""


@converts("Concat")
def concat(g, layer, bottoms, tops):
    g.node("Concat", bottoms, tops, layer.name, axis=layer.axis)


@converts("Slice")
def slice_(g, layer, bottoms, tops):
    """SliceLayer: ONNX's Split with the sizes of Caffe's slice points."""
    sizes = [s[layer.axis] for s in layer.top_shapes]
    g.node("Split", [bottoms[0], g.ints(f"{layer.name}/sizes", sizes)], tops, layer.name,
           axis=layer.axis)


@converts("Flatten")
def flatten(g, layer, bottoms, tops):
    """FlattenLayer: axes start..end into one (the trailing axes kept)."""
    nd = len(layer.bottom_shapes[0])
    if layer.start == 1 and layer.end == nd - 1:
        g.node("Flatten", bottoms, tops, layer.name, axis=1)
        return
    shape = [0] * layer.start + [-1] + list(layer.bottom_shapes[0][layer.end + 1:])
    g.node("Reshape", [bottoms[0], g.ints(f"{layer.name}/shape", shape)], tops, layer.name)


@converts("Reshape")
def reshape(g, layer, bottoms, tops):
    """ReshapeLayer: the top shape with the batch axis copied (0) or inferred (-1)."""
    top, n = list(layer.top_shapes[0]), len(layer.bottom_shapes[0])
    a = layer.axis_param
    start = a if a >= 0 else n + a + 1
    if start >= 1 or 0 in layer.copy_axes:
        shape = [0] + top[1:]
    elif layer.inferred >= 0:
        shape = [-1 if i == start + layer.inferred else d for i, d in enumerate(top)]
    else:
        raise refuse(layer, f"its shape {layer.dims} fixes the batch axis, so the graph could "
                            f"not take a dynamic batch")
    g.node("Reshape", [bottoms[0], g.ints(f"{layer.name}/shape", shape)], tops, layer.name)


@converts("Eltwise")
def eltwise(g, layer, bottoms, tops):
    """EltwiseLayer: PROD, SUM (with coefficients) or MAX of its bottoms."""
    if layer.op == _PROD:
        acc = bottoms[0]
        for i, b in enumerate(bottoms[1:], 1):
            out = tops[0] if i == len(bottoms) - 1 else g.tmp(layer, f"prod{i}")
            g.node("Mul", [acc, b], [out], f"{layer.name}/{i}")
            acc = out
        return
    if layer.op == _MAX:
        g.node("Max", bottoms, tops, layer.name)
        return
    terms = []
    for i, (b, c) in enumerate(zip(bottoms, layer.coeff)):
        if c == 1.0:
            terms.append(b)
            continue
        t = g.tmp(layer, f"term{i}")
        g.node("Mul", [b, _scalar(g, layer, f"coeff{i}", c)], [t], f"{layer.name}/coeff{i}")
        terms.append(t)
    g.node("Sum", terms, tops, layer.name)


@converts("Softmax")
def softmax(g, layer, bottoms, tops):
    g.node("Softmax", bottoms, tops, layer.name, axis=layer.axis)


@converts("BatchNorm")
def batch_norm(g, layer, bottoms, tops):
    """BatchNormLayer with use_global_stats: (x - mean / s) / sqrt(var / s + eps), s the stored
    scale factor (0 -> statistics of zero, as Caffe)."""
    if not layer.use_global_stats:
        raise refuse(layer, "use_global_stats: false normalises by the batch's own statistics "
                            "at TEST; export a net that uses the stored statistics")
    if len(layer.bottom_shapes[0]) < 2:
        raise refuse(layer, "a 1-axis bottom has no channel axis for ONNX's BatchNormalization")
    sf = float(blob_array(layer, 2)[0])
    inv = 0.0 if sf == 0 else 1.0 / sf
    mean, var = blob_array(layer, 0) * inv, blob_array(layer, 1) * inv
    c = mean.size
    g.node("BatchNormalization",
           [bottoms[0], g.const(f"{layer.name}/gamma", np.ones(c)),
            g.const(f"{layer.name}/beta", np.zeros(c)), g.const(f"{layer.name}/mean", mean),
            g.const(f"{layer.name}/var", var)], tops, layer.name, epsilon=layer.eps)


def _operand(g, layer, value, shape):
    """A parameter (numpy) or a second bottom (value name) shaped to broadcast against the
    first bottom from ``layer.axis`` on, as Caffe's Scale / Bias layers apply it."""
    nd = len(layer.bottom_shapes[0])
    trailing = nd - layer.axis - len(shape)
    if isinstance(value, np.ndarray):
        if layer.axis == 0 and len(shape):
            raise refuse(layer, "a parameter over the batch axis (axis 0) fixes the batch size")
        return g.const(f"{layer.name}/operand", value.reshape(tuple(shape) + (1,) * trailing))
    if len(shape) == 0 or trailing == 0:
        return value
    out = g.tmp(layer, "operand")
    g.node("Reshape", [value, g.ints(f"{layer.name}/operand_shape",
                                     [0] * len(shape) + [1] * trailing)], [out],
           f"{layer.name}/operand")
    return out


@converts("Scale")
def scale(g, layer, bottoms, tops):
    """ScaleLayer: x * scale (+ bias), the operand a blob or the second bottom."""
    if layer.scale_blob:
        s = _operand(g, layer, blob_array(layer, 0), layer.blobs[0].shape)
    else:
        s = _operand(g, layer, bottoms[1], layer.bottom_shapes[1])
    y = g.tmp(layer, "scaled") if layer.bias_term else tops[0]
    g.node("Mul", [bottoms[0], s], [y], f"{layer.name}/scale")
    if layer.bias_term:
        b = blob_array(layer, len(layer.blobs) - 1)
        g.node("Add", [y, _operand(g, layer, b, b.shape)], tops, layer.name)


@converts("Bias")
def bias(g, layer, bottoms, tops):
    """BiasLayer: x + bias, the operand a blob or the second bottom."""
    if layer.bias_blob:
        b = _operand(g, layer, blob_array(layer, 0), layer.blobs[0].shape)
    else:
        b = _operand(g, layer, bottoms[1], layer.bottom_shapes[1])
    g.node("Add", [bottoms[0], b], tops, layer.name)
