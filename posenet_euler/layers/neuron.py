"""Element-wise ("neuron") layers: the top has the bottom's shape.

The forward formulas are written so that autograd yields Caffe's backward, including its choice at
kinks: ReLU/PReLU pass the negative slope at x == 0 (Caffe tests ``x > 0``), AbsVal passes 0 there.
None of these modify their bottom, so in-place use (top named like the bottom) is safe for autograd --
with one exception that cannot be observed: an in-place ReLU whose bottom is, right now, the fresh
output of a convolution (see ``ReLULayer.forward``; under ``no_grad`` also of an inner product)
overwrites it, as Caffe does and as hand-written PyTorch does with ``relu(inplace=True)``; that
saves a blob-sized allocation and write per ReLU.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .base import Layer, register


class _Neuron(Layer):
    NUM_BOTTOM = (1, 1)
    NUM_TOP = (1, 1)


# Autograd nodes whose output they do not keep for backward: overwriting that output is safe.
_FRESH_OUTPUT_NODES = frozenset({"ConvolutionBackward0", "MkldnnConvolutionBackward0",
                                 "CudnnConvolutionBackward0"})


@register("ReLU")
class ReLULayer(_Neuron):
    allow_inplace = True    # False: never overwrite the bottom (tests compare both)

    def setup(self, bottom_shapes):
        self.negative_slope = float(self.param.relu_param.negative_slope)
        self.in_place = len(self.param.top) == 1 and self.param.top[0] == self.param.bottom[0]
        return [bottom_shapes[0]]

    def _may_overwrite(self, x) -> bool:
        # Only for a top named like its bottom (Caffe overwrites the bottom there too), only while
        # autograd records, and only when the bottom is a convolution's own output that nothing
        # else holds at the C++ level: no autograd node saved it for a backward and no view of it
        # exists (``_use_count() == 1``; a pooling that read it first would raise it to 2). Blob
        # names that alias the same tensor (Split tops, a one-bottom Concat) see the overwrite,
        # as they share the data in Caffe. Under torch.compile the out-of-place form is traced
        # (inductor fuses it anyway).
        if not (self.allow_inplace and self.in_place and self.negative_slope == 0.0):
            return False
        if torch.compiler.is_compiling():
            return False
        if not torch.is_grad_enabled():
            # Inference: nothing is recorded, so a convolution's or inner product's own top of
            # this pass (they mark it; never a caller's tensor or a view) may be overwritten,
            # which saved a blob-sized allocation and pass per ReLU at batch 1.
            use_count = getattr(x, "_use_count", None)
            return (getattr(x, "_posenet_fresh", False) and use_count is not None
                    and use_count() == 1)
        if not x.requires_grad:
            return False
        if type(x.grad_fn).__name__ not in _FRESH_OUTPUT_NODES:
            return False
        use_count = getattr(x, "_use_count", None)
        return use_count is not None and use_count() == 1

    def forward(self, x):
        # torch.relu / leaky_relu keep NaN like Caffe's std::max, and their gradient at exactly 0
        # (0, resp. negative_slope) is Caffe's (bottom > 0) + slope * (bottom <= 0); relu_'s
        # backward (from its result) is the same.
        if self.negative_slope == 0.0:
            return torch.relu_(x) if self._may_overwrite(x) else torch.relu(x)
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
    """TRAIN: keep each entry with probability 1-p and scale kept ones by 1/(1-p); TEST: identity,
    unless ``sample_weights_test`` (caffe-posenet) asks for TRAIN's masks in TEST too."""

    def setup(self, bottom_shapes):
        p = float(self.param.dropout_param.dropout_ratio)
        if not 0.0 <= p < 1.0:
            raise self.error(f"dropout_ratio must be in [0, 1), got {p}")
        self.ratio = p
        self.scale = 1.0 / (1.0 - p)
        # caffe-posenet's sample_weights_test: masks in TEST too (Bayesian PoseNet's MC dropout).
        self.sample_test = bool(self.param.dropout_param.sample_weights_test)
        # A private stream, seeded from the net's generator, keeps masks reproducible per seed and
        # independent of how many other layers draw random numbers at forward time.
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=self.ctx.generator).item())
        # Each rank of a multi-process run draws its own masks, as each Caffe solver does.
        self._gen_seed = (seed + 7919 * self.ctx.rank) % 2 ** 63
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

    def _mask(self, x):
        if torch.compiler.is_compiling():
            # A torch.Generator is opaque to dynamo (a graph break inside Net.forward's loop
            # would leave the whole net uncompiled), so compiled graphs draw from torch's global
            # RNG: same distribution, another stream (FastPath logs this).
            keep = torch.empty_like(x).bernoulli_(1.0 - self.ratio)
        else:
            keep = torch.empty_like(x).bernoulli_(1.0 - self.ratio,
                                                  generator=self._generator(x.device))
        return keep.mul_(self.scale)

    def forward(self, x):
        if (self.phase != "TRAIN" and not self.sample_test) or self.ratio == 0.0:
            return x
        return x * self._mask(x)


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
