"""Caffe's LRN layer (local response normalisation), both norm regions.

ACROSS_CHANNELS: scale = k + alpha / n * sum of x^2 over n channels centred on c (zero beyond the ends),
y = x * scale^-beta.  WITHIN_CHANNEL: Caffe composes it from an AVE Pooling of x^2 (kernel n, pad
(n-1)/2, stride 1) and a Power layer with shift 1, so there scale = 1 + alpha * mean and ``k`` is
ignored.  With that pad and stride every window's clipped size is n*n, so torch's count_include_pad
average is exactly Caffe's.
"""
from __future__ import annotations

import torch.nn.functional as F

from .base import Layer, register

ACROSS_CHANNELS, WITHIN_CHANNEL = 0, 1


@register("LRN")
class LRNLayer(Layer):
    def setup(self, bottom_shapes):
        lp = self.param.lrn_param
        self.size = int(lp.local_size)
        if self.size % 2 != 1:
            raise self.error(f"LRN only supports odd values for local_size, got {self.size}")
        self.pre_pad = (self.size - 1) // 2
        self.alpha = float(lp.alpha)
        self.beta = float(lp.beta)
        self.k = float(lp.k)
        self.region = int(lp.norm_region)
        if self.region not in (ACROSS_CHANNELS, WITHIN_CHANNEL):
            raise self.error(f"unknown norm_region {self.region}")
        shape = bottom_shapes[0]
        if len(shape) != 4:
            raise self.error(f"input must have 4 axes (num, channels, height, width); bottom "
                             f"'{self.param.bottom[0]}' has shape {shape}")
        return [shape]

    def forward(self, x):
        if x.dim() != 4:
            raise self.error(f"input must have 4 axes (num, channels, height, width), got shape "
                             f"{tuple(x.shape)}")
        sq = x * x
        if self.region == ACROSS_CHANNELS:
            # Average over a channel window of n with zero padding, i.e. the windowed sum / n.
            mean = F.avg_pool3d(sq.unsqueeze(1), (self.size, 1, 1), stride=1,
                                padding=(self.pre_pad, 0, 0), count_include_pad=True).squeeze(1)
            scale = mean * self.alpha + self.k
        else:
            mean = F.avg_pool2d(sq, self.size, stride=1, padding=self.pre_pad, count_include_pad=True)
            scale = mean * self.alpha + 1.0
        return x * scale.pow(-self.beta)
