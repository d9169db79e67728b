"""Convolution, Deconvolution and InnerProduct, with Caffe's parameter rules and blob layouts.

Caffe keeps a convolution's weights as (num_output, C/group, k...) and a deconvolution's as
(C, num_output/group, k...), which are exactly torch's conv / conv_transpose layouts, so the stored
blobs feed ``F.conv*d`` unchanged.  Several bottoms share one set of weights (bottom i -> top i).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .base import Layer, canonical_axis, register

_CONV = {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}
_DECONV = {1: F.conv_transpose1d, 2: F.conv_transpose2d, 3: F.conv_transpose3d}


def _spatial(layer: Layer, cp, name: str, n: int, default: int) -> list[int]:
    """One of kernel_size / stride / pad / dilation, honouring the _h/_w forms as Caffe does."""
    rep = list(getattr(cp, "kernel_size" if name == "kernel" else name))
    if name != "dilation":
        h_field, w_field = f"{name}_h", f"{name}_w"
        if cp.HasField(h_field) or cp.HasField(w_field):
            if n != 2:
                raise layer.error(f"{h_field} & {w_field} can only be used for 2-D convolution, "
                                  f"this one has {n} spatial axes")
            if rep:
                raise layer.error(f"give either {name if name != 'kernel' else 'kernel_size'} or "
                                  f"{h_field}/{w_field}, not both")
            if name == "kernel" and not (cp.HasField(h_field) and cp.HasField(w_field)):
                raise layer.error("for a non-square kernel both kernel_h and kernel_w are required")
            return [int(getattr(cp, h_field)), int(getattr(cp, w_field))]
    if not rep:
        if name == "kernel":
            raise layer.error("convolution_param needs kernel_size or kernel_h and kernel_w")
        return [default] * n
    if len(rep) not in (1, n):
        raise layer.error(f"{name} must be given once or once per spatial axis ({n}), got {len(rep)} "
                          f"values")
    return [int(v) for v in rep] * (n if len(rep) == 1 else 1)


class _Weighted(Layer):
    # Read through self.blobs on every call: Net may swap a blob for a shared one after setup.
    @property
    def weight(self) -> torch.nn.Parameter:
        return self.blobs[0]

    @property
    def bias(self) -> torch.nn.Parameter | None:
        return self.blobs[1] if len(self.blobs) > 1 else None


class _ConvBase(_Weighted):
    NUM_BOTTOM = (1, None)
    NUM_TOP = (1, None)
    TRANSPOSED = False

    def setup(self, bottom_shapes):
        cp = self.param.convolution_param
        if len(self.param.top) != len(self.param.bottom):
            raise self.error(f"needs as many tops as bottoms, got {len(self.param.bottom)} bottoms and "
                             f"{len(self.param.top)} tops")
        first = bottom_shapes[0]
        for i, s in enumerate(bottom_shapes[1:], 1):
            if s != first:
                raise self.error(f"all bottoms must have one shape: bottom 0 ('{self.param.bottom[0]}') "
                                 f"is {first}, bottom {i} ('{self.param.bottom[i]}') is {s}")
        self.axis = canonical_axis(self, cp.axis, len(first))
        n = len(first) - self.axis - 1
        if n not in _CONV:
            raise self.error(f"supports 1 to 3 spatial axes after the channel axis {self.axis}; bottom "
                             f"'{self.param.bottom[0]}' of shape {first} has {n}")
        self.n_spatial = n
        self.kernel = _spatial(self, cp, "kernel", n, 0)
        self.stride = _spatial(self, cp, "stride", n, 1)
        self.pad = _spatial(self, cp, "pad", n, 0)
        self.dilation = _spatial(self, cp, "dilation", n, 1)
        for what, vals in (("kernel size", self.kernel), ("stride", self.stride),
                           ("dilation", self.dilation)):
            if any(v <= 0 for v in vals):
                raise self.error(f"{what} must be positive, got {vals}")
        self.num_output = int(cp.num_output)
        self.group = int(cp.group)
        channels = first[self.axis]
        if self.num_output <= 0:
            raise self.error("num_output must be > 0 (convolution_param.num_output is missing or 0)")
        if self.group <= 0:
            raise self.error(f"group must be > 0, got {self.group}")
        if channels % self.group:
            raise self.error(f"input channels ({channels}) must be divisible by group ({self.group})")
        if self.num_output % self.group:
            raise self.error(f"num_output ({self.num_output}) must be divisible by group ({self.group})")
        self.channels = channels
        if self.TRANSPOSED:
            wshape = (channels, self.num_output // self.group, *self.kernel)
        else:
            wshape = (self.num_output, channels // self.group, *self.kernel)
        # The top's size first: a kernel larger than the padded input must fail before its
        # (possibly huge) weights are allocated and filled.
        out = first[:self.axis] + (self.num_output,) + tuple(self._out_size(first[self.axis + 1:]))
        self._check_size(out, f"top blob '{self.param.top[0]}'")
        self.add_blob(wshape, cp.weight_filler)
        if cp.bias_term:
            self.add_blob((self.num_output,), cp.bias_filler)
        return [out] * len(self.param.top)

    def _out_size(self, spatial) -> list[int]:
        out = []
        for i, (size, k, s, p, d) in enumerate(zip(spatial, self.kernel, self.stride, self.pad,
                                                   self.dilation)):
            extent = d * (k - 1) + 1
            if self.TRANSPOSED:
                o = s * (size - 1) + extent - 2 * p
            else:
                o = (size + 2 * p - extent) // s + 1 if size + 2 * p >= extent else 0
            if o <= 0:
                raise self.error(
                    f"kernel extent {extent} (kernel {k}, dilation {d}) with pad {p} and stride {s} "
                    f"gives output size {o} on spatial axis {i} of size {size} "
                    f"(bottom '{self.param.bottom[0]}'); the kernel is larger than the padded input")
            out.append(o)
        return out

    def _one(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:self.axis]
        if x.dim() != self.axis + 1 + self.n_spatial or x.shape[self.axis] != self.channels:
            raise self.error(f"bottom of shape {tuple(x.shape)} does not fit the layer set up for "
                             f"{self.bottom_shapes[0]}")
        self._out_size(x.shape[self.axis + 1:])  # Caffe's Reshape check on every forward
        if self.axis != 1:
            x = x.reshape((-1,) + tuple(x.shape[self.axis:]))
        if self.TRANSPOSED:
            y = _DECONV[self.n_spatial](x, self.weight, self.bias, self.stride, self.pad, 0,
                                        self.group, self.dilation)
        else:
            y = _CONV[self.n_spatial](x, self.weight, self.bias, self.stride, self.pad,
                                      self.dilation, self.group)
        if self.axis != 1:
            y = y.reshape(tuple(lead) + tuple(y.shape[1:]))
        if not torch.is_grad_enabled():
            y._posenet_fresh = True     # an in-place ReLU may overwrite it (neuron.ReLULayer)
        return y

    def forward(self, *bottoms):
        tops = tuple(self._one(x) for x in bottoms)
        return tops[0] if len(tops) == 1 else tops


@register("Convolution")
class ConvolutionLayer(_ConvBase):
    TRANSPOSED = False


@register("Deconvolution")
class DeconvolutionLayer(_ConvBase):
    TRANSPOSED = True


@register("InnerProduct")
class InnerProductLayer(_Weighted):
    """y = x.reshape(M, K) @ W^T + b; W is (N, K), or (K, N) with ``transpose: true``."""

    def setup(self, bottom_shapes):
        ip = self.param.inner_product_param
        shape = bottom_shapes[0]
        self.num_output = int(ip.num_output)
        if self.num_output <= 0:
            raise self.error("num_output must be > 0 (inner_product_param.num_output is missing or 0)")
        self.axis = canonical_axis(self, ip.axis, len(shape))
        k = 1
        for d in shape[self.axis:]:
            k *= d
        self.K = k
        self.transpose = bool(ip.transpose)
        wshape = (k, self.num_output) if self.transpose else (self.num_output, k)
        self.add_blob(wshape, ip.weight_filler)
        if ip.bias_term:
            self.add_blob((self.num_output,), ip.bias_filler)
        return [shape[:self.axis] + (self.num_output,)]

    def forward(self, x):
        lead = tuple(x.shape[:self.axis])
        k = 1
        for d in x.shape[self.axis:]:
            k *= d
        if x.dim() <= self.axis or k != self.K:
            raise self.error(f"input size incompatible with inner product parameters: bottom of shape "
                             f"{tuple(x.shape)} has {k} values from axis {self.axis}, the weights "
                             f"expect {self.K}")
        x2 = x.reshape(-1, k)
        w = self.weight.t() if self.transpose else self.weight
        y = F.linear(x2, w, self.bias).reshape(lead + (self.num_output,))
        if not torch.is_grad_enabled():
            y._posenet_fresh = True     # an in-place ReLU may overwrite it (neuron.ReLULayer)
        return y
