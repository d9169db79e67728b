"""BatchNorm, Scale and Bias with Caffe's parameter blobs and statistics rules.

Caffe splits batch normalisation into BatchNorm (normalise only; blobs mean, variance and a scale
factor that make the running averages) and Scale (learned gamma, optional beta).
"""
from __future__ import annotations

import torch

from .base import Layer, register
from .base import canonical_axis


@register("BatchNorm")
class BatchNormLayer(Layer):
    def setup(self, bottom_shapes):
        bp = self.param.batch_norm_param
        shape = bottom_shapes[0]
        self.use_global_stats = (bool(bp.use_global_stats) if bp.HasField("use_global_stats")
                                 else self.phase == "TEST")
        self.maf = float(bp.moving_average_fraction)
        self.eps = float(bp.eps)
        channels = 1 if len(shape) == 1 else shape[1]
        # mean, variance, scale factor: statistics, not learned; Caffe zero-fills them.
        for s in ((channels,), (channels,), (1,)):
            self.add_blob(s, None, requires_grad=False)
        # Caffe masks the statistics from the solver by appending ParamSpecs with lr_mult 0 to the
        # layer's own parameter (so the net and a saved prototxt see them), and rejects a spec with
        # another lr_mult.  decay_mult keeps its value (default 1), as in Caffe.
        for i, p in enumerate(self.blobs):
            if i == len(self.param.param):
                self.param.param.add().lr_mult = 0.0
            elif float(self.param.param[i].lr_mult) != 0.0:
                raise self.error(f"param {i} has lr_mult {self.param.param[i].lr_mult}: the batch "
                                 f"normalisation statistics cannot be learned (use lr_mult: 0 or "
                                 f"no param)")
            p.lr_mult = 0.0
            p.decay_mult = float(self.param.param[i].decay_mult)
        return [shape]

    def forward(self, x):
        n = x.shape[0]
        c = 1 if x.dim() == 1 else x.shape[1]
        v = x.reshape(n, c, -1)
        mean_b, var_b, sf_b = self.blobs[0], self.blobs[1], self.blobs[2]
        if self.use_global_stats:
            sf = sf_b.detach()[0]
            inv = torch.where(sf == 0, torch.zeros_like(sf), 1.0 / sf)
            mean = (mean_b.detach() * inv).to(x.dtype)
            var = (var_b.detach() * inv).to(x.dtype)
            y = (v - mean[None, :, None]) / torch.sqrt(var[None, :, None] + self.eps)
            return y.reshape(x.shape)
        mean = v.mean(dim=(0, 2))
        centred = v - mean[None, :, None]
        var = (centred * centred).mean(dim=(0, 2))
        # Caffe updates the running averages on every forward that uses batch statistics.
        m = v.numel() // c
        corr = m / (m - 1) if m > 1 else 1.0
        with torch.no_grad():
            sf_b.mul_(self.maf).add_(1.0)
            mean_b.mul_(self.maf).add_(mean.detach().to(mean_b.dtype))
            var_b.mul_(self.maf).add_(var.detach().to(var_b.dtype) * corr)
        y = centred / torch.sqrt(var[None, :, None] + self.eps)
        return y.reshape(x.shape)


def _scale_shape(layer: Layer, bottom_shape, axis: int, num_axes: int, what: str):
    n = len(bottom_shape)
    axis = canonical_axis(layer, axis, n)
    if num_axes < -1:
        raise layer.error(f"{what} num_axes must be non-negative, or -1 to extend to the end of "
                          f"bottom '{layer.param.bottom[0]}', got {num_axes}")
    end = n if num_axes == -1 else axis + num_axes
    if end > n:
        raise layer.error(f"{what} blob's axis + num_axes = {end} exceeds the {n} axes of bottom "
                          f"'{layer.param.bottom[0]}' (shape {tuple(bottom_shape)})")
    return axis, tuple(bottom_shape[axis:end])


def _broadcast(t: torch.Tensor, axis: int, x_dim: int) -> torch.Tensor:
    return t.reshape((1,) * axis + tuple(t.shape) + (1,) * (x_dim - axis - t.dim()))


class _ScaleBias(Layer):
    """Shared rules: the operand is a learned blob (one bottom) or the second bottom."""
    NUM_BOTTOM = (1, 2)
    WHAT = "?"

    def _operand_axis(self, bottom_shapes, axis, num_axes):
        x = bottom_shapes[0]
        if len(bottom_shapes) == 2:
            s = bottom_shapes[1]
            # A 0-axis operand is a scalar and ignores axis, as in Caffe.
            ax = 0 if len(s) == 0 else canonical_axis(self, axis, len(x))
            if tuple(x[ax:ax + len(s)]) != tuple(s):
                raise self.error(
                    f"{self.WHAT} bottom '{self.param.bottom[1]}' of shape {s} must match the axes "
                    f"{ax}..{ax + len(s) - 1} of bottom '{self.param.bottom[0]}' (shape {x})")
            return ax, s
        return _scale_shape(self, x, axis, num_axes, self.WHAT)

    def _combine(self, x, operand, op):
        if operand.dim() == 0:
            return op(x, operand)
        return op(x, _broadcast(operand, self.axis, x.dim()))


@register("Scale")
class ScaleLayer(_ScaleBias):
    WHAT = "scale"

    def setup(self, bottom_shapes):
        from ..caffe import caffe_pb2
        sp = self.param.scale_param
        self.axis, shape = self._operand_axis(bottom_shapes, sp.axis, sp.num_axes)
        self.scale_blob = len(bottom_shapes) == 1
        if self.scale_blob:
            filler = sp.filler if sp.HasField("filler") else caffe_pb2.FillerParameter(
                type="constant", value=1.0)
            self.add_blob(shape, filler)
        self.bias_term = bool(sp.bias_term)
        if self.bias_term:
            bf = sp.bias_filler if sp.HasField("bias_filler") else caffe_pb2.FillerParameter(
                type="constant", value=0.0)
            self.add_blob(shape, bf)
        return [bottom_shapes[0]]

    def forward(self, x, *scale):
        s = self.blobs[0] if self.scale_blob else scale[0]
        y = self._combine(x, s, torch.mul)
        if self.bias_term:
            y = self._combine(y, self.blobs[len(self.blobs) - 1], torch.add)
        return y


@register("Bias")
class BiasLayer(_ScaleBias):
    WHAT = "bias"

    def setup(self, bottom_shapes):
        from ..caffe import caffe_pb2
        bp = self.param.bias_param
        self.axis, shape = self._operand_axis(bottom_shapes, bp.axis, bp.num_axes)
        self.bias_blob = len(bottom_shapes) == 1
        if self.bias_blob:
            filler = bp.filler if bp.HasField("filler") else caffe_pb2.FillerParameter(
                type="constant", value=0.0)
            self.add_blob(shape, filler)
        return [bottom_shapes[0]]

    def forward(self, x, *bias):
        return self._combine(x, self.blobs[0] if self.bias_blob else bias[0], torch.add)
