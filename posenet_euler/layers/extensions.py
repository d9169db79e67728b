"""Layer types of our own. NOT part of Caffe: a prototxt using them does not run in BVLC Caffe, and
nothing in the paper's reproduction path uses them; they exist to measure alternatives.
"""
from __future__ import annotations

import torch

from .base import register
from .loss import EuclideanLossLayer

PERIOD_DEG = 360.0


def wrap_difference(d: torch.Tensor, period: float = PERIOD_DEG) -> torch.Tensor:
    """d wrapped into (-period/2, period/2]; derivative 1 everywhere but at the wrap itself
    (autograd of ``remainder`` w.r.t. its input is 1), so the gradient is that of d."""
    half = period / 2.0
    return half - torch.remainder(half - d, period)


@register("EulerLoss")
class EulerLossLayer(EuclideanLossLayer):
    """Our extension, not Caffe: EuclideanLoss on angle differences wrapped into (-180, 180].

    loss = sum wrap(a - b)^2 / (2 N), N = a.shape[0]; gradient wrap(a - b) / N for ``a`` and its
    negative for ``b`` (both bottoms, like EuclideanLoss), so labels 179 and -179 are 2 degrees
    apart. Angles in degrees; the period is fixed at 360 because Caffe's LayerParameter has no
    field to carry another one. Every value of the bottoms is wrapped: feed it the Euler angles
    only (e.g. after a Slice), never the positions.
    """

    def forward(self, a, b):
        if (tuple(a.shape), tuple(b.shape)) != tuple(self.bottom_shapes):
            self._check([tuple(a.shape), tuple(b.shape)])
        d = wrap_difference(a - b.reshape(a.shape))
        return (d * d).sum() / (2.0 * a.shape[0])
