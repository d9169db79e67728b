"""``ContrastiveLoss`` (Hadsell, Chopra & LeCun 2006), Caffe's contrastive_loss_layer.cpp.

Bottoms a, b (N, C, 1, 1) and y (N, 1, 1, 1), y != 0 (after truncation to int) marking similar
pairs. With d² = ||a_i - b_i||², the loss is Σ_i l_i / (2N):
similar l_i = d²; dissimilar l_i = max(margin - d, 0)² (``legacy_version``: max(margin - d², 0)).
Caffe's backward divides by d + 1e-4 for dissimilar pairs (not by d), so that branch's gradient is
given through a surrogate term whose derivative is exactly Caffe's; y gets no gradient.
"""
from __future__ import annotations

import math

import torch

from .base import register
from .loss import _Loss


@register("ContrastiveLoss")
class ContrastiveLossLayer(_Loss):
    NUM_BOTTOM = (3, 3)

    def setup(self, bottom_shapes):
        a, b, y = bottom_shapes
        for s, name in ((a, self.param.bottom[0]), (b, self.param.bottom[1])):
            if len(s) < 2 or math.prod(s[2:]) != 1:
                raise self.error(f"bottom '{name}' must be N x C x 1 x 1, got {s}")
        if a[:2] != b[:2]:
            raise self.error(f"bottoms '{self.param.bottom[0]}' {a} and "
                             f"'{self.param.bottom[1]}' {b} differ")
        if not y or y[0] != a[0] or math.prod(y[1:]) != 1:
            raise self.error(f"label bottom '{self.param.bottom[2]}' must be N x 1 x 1 x 1 with "
                             f"N = {a[0]}, got {y}")
        cp = self.param.contrastive_loss_param
        self.margin, self.legacy = float(cp.margin), bool(cp.legacy_version)
        return [()]

    def forward(self, a, b, y):
        n = a.shape[0]
        diff = (a - b).reshape(n, -1)
        dist_sq = (diff * diff).sum(1)
        similar = torch.trunc(y.detach().reshape(n)) != 0
        if self.legacy:
            m = self.margin - dist_sq
            dissimilar = torch.where(m > 0, m, torch.zeros_like(m))   # Caffe: gradient iff m > 0
            return torch.where(similar, dist_sq, dissimilar).sum() / (2.0 * n)
        dist = torch.sqrt(dist_sq.detach())
        mdist = torch.clamp(self.margin - dist, min=0.0)
        value = torch.where(similar, dist_sq.detach(), mdist * mdist).sum() / (2.0 * n)
        # d loss / d diff_i: diff_i / N (similar), -(margin - d) / (d + 1e-4) * diff_i / N
        # (dissimilar with margin > d), as Caffe's Backward_cpu computes it.
        coeff = -mdist / (dist + 1e-4)
        surrogate = torch.where(similar[:, None], 0.5 * diff * diff,
                                coeff[:, None] * diff * diff.detach()).sum() / n
        return value + (surrogate - surrogate.detach())
