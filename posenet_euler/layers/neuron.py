"""Element-wise ("neuron") layers: the top has the bottom's shape.

The forward formulas are written so that autograd yields Caffe's backward, including its choice at
kinks: ReLU/PReLU pass the negative slope at x == 0 (Caffe tests ``x > 0``), AbsVal passes 0 there.
None of these modify their bottom, so in-place use (top named like the bottom) is safe for autograd.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .base import Layer, register


class _Neuron(Layer):
    NUM_BOTTOM = (1, 1)
    NUM_TOP = (1, 1)


@register("ReLU")
class ReLULayer(_Neuron):
    def setup(self, bottom_shapes):
        self.negative_slope = float(self.param.relu_param.negative_slope)
        return [bottom_shapes[0]]

    def forward(self, x):
        # torch.relu / leaky_relu keep NaN like Caffe's std::max, and their gradient at exactly 0
        # (0, resp. negative_slope) is Caffe's (bottom > 0) + slope * (bottom <= 0).
        if self.negative_slope == 0.0:
            return torch.relu(x)
        return F.leaky_relu(x, self.negative_slope)


@register("PReLU")
class PReLULayer(_Neuron):
    def setup(self, bottom_shapes):
        pp = self.param.prelu_param
        shape = bottom_shapes[0]
        if len(shape) < 2:
            raise self.error(f"bottom '{self.param.bottom[0]}' needs at least 2 axes, got shape {shape}")
        self.channel_shared = bool(pp.channel_shared)
        if pp.HasField("filler"):
            filler = pp.filler
        else:
            from ..caffe import caffe_pb2
            filler = caffe_pb2.FillerParameter(type="constant", value=0.25)
        # Caffe stores a shared slope as a 0-axis blob.
        self.add_blob(() if self.channel_shared else (shape[1],), filler)
        return [shape]

    def forward(self, x):
        a = self.blobs[0]
        if not self.channel_shared:
            a = a.reshape((1, -1) + (1,) * (x.dim() - 2))
        return torch.where(x > 0, x, x * a)


@register("Sigmoid")
class SigmoidLayer(_Neuron):
    def forward(self, x):
        return torch.sigmoid(x)


@register("TanH")
class TanHLayer(_Neuron):
    def forward(self, x):
        return torch.tanh(x)


@register("AbsVal")
class AbsValLayer(_Neuron):
    def forward(self, x):
        return torch.abs(x)


@register("Power")
class PowerLayer(_Neuron):
    """y = (shift + scale * x) ^ power."""

    def setup(self, bottom_shapes):
        pp = self.param.power_param
        self.power, self.scale, self.shift = float(pp.power), float(pp.scale), float(pp.shift)
        return [bottom_shapes[0]]

    def forward(self, x):
        base = x * self.scale + self.shift if self.scale != 1.0 or self.shift != 0.0 else x
        if self.power == 1.0:
            return base
        if self.power == 2.0:
            return base * base
        return torch.pow(base, self.power)


@register("Dropout")
class DropoutLayer(_Neuron):
    """TRAIN: keep each entry with probability 1-p and scale kept ones by 1/(1-p); TEST: identity."""

    def setup(self, bottom_shapes):
        p = float(self.param.dropout_param.dropout_ratio)
        if not 0.0 <= p < 1.0:
            raise self.error(f"dropout_ratio must be in [0, 1), got {p}")
        self.ratio = p
        self.scale = 1.0 / (1.0 - p)
        # A private stream, seeded from the net's generator, keeps masks reproducible per seed and
        # independent of how many other layers draw random numbers at forward time.
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=self.ctx.generator).item())
        self._gen_seed = seed
        self._gens: dict = {}
        return [bottom_shapes[0]]

    def _generator(self, device: torch.device) -> torch.Generator:
        key = str(device)
        g = self._gens.get(key)
        if g is None:
            g = torch.Generator(device=device)
            g.manual_seed(self._gen_seed)
            self._gens[key] = g
        return g

    def forward(self, x):
        if self.phase != "TRAIN" or self.ratio == 0.0:
            return x
        keep = torch.empty_like(x).bernoulli_(1.0 - self.ratio, generator=self._generator(x.device))
        return x * (keep * self.scale)


@register("Exp")
class ExpLayer(_Neuron):
    """y = base ^ (shift + scale * x); base -1 means e."""

    def setup(self, bottom_shapes):
        ep = self.param.exp_param
        base = float(ep.base)
        if base != -1.0 and base <= 0:
            raise self.error(f"base must be strictly positive or -1 (for e), got {base}")
        log_base = 1.0 if base == -1.0 else math.log(base)
        self.inner_scale = log_base * float(ep.scale)
        self.outer_scale = 1.0 if float(ep.shift) == 0 else math.exp(log_base * float(ep.shift))
        return [bottom_shapes[0]]

    def forward(self, x):
        return torch.exp(x * self.inner_scale) * self.outer_scale


@register("Log")
class LogLayer(_Neuron):
    """y = log_base(shift + scale * x); base -1 means e."""

    def setup(self, bottom_shapes):
        lp = self.param.log_param
        base = float(lp.base)
        if base != -1.0 and base <= 0:
            raise self.error(f"base must be strictly positive or -1 (for e), got {base}")
        self.base_scale = 1.0 if base == -1.0 else 1.0 / math.log(base)
        self.scale, self.shift = float(lp.scale), float(lp.shift)
        return [bottom_shapes[0]]

    def forward(self, x):
        return torch.log(x * self.scale + self.shift) * self.base_scale


@register("BNLL")
class BNLLLayer(_Neuron):
    """log(1 + exp(x)), computed stably."""

    def forward(self, x):
        return F.softplus(x)


@register("ELU")
class ELULayer(_Neuron):
    def setup(self, bottom_shapes):
        self.alpha = float(self.param.elu_param.alpha)
        return [bottom_shapes[0]]

    def forward(self, x):
        return torch.where(x > 0, x, self.alpha * torch.expm1(torch.clamp(x, max=0)))


@register("Threshold")
class ThresholdLayer(_Neuron):
    """y = 1 if x > threshold else 0. Caffe has no backward for it; the top carries no gradient."""

    def setup(self, bottom_shapes):
        self.threshold = float(self.param.threshold_param.threshold)
        return [bottom_shapes[0]]

    def forward(self, x):
        return (x.detach() > self.threshold).to(x.dtype)
