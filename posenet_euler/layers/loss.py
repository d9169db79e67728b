"""Loss layers and Accuracy.

A loss top is a 0-axis blob (shape ``()``) like Caffe's.  The forward formulas are Caffe's, so autograd
of ``loss_weight * top`` is Caffe's backward.  Labels never receive a gradient (Caffe's LossLayer
refuses force_backward on bottom 1); EuclideanLoss is the exception and differentiates both sides.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .base import Layer, register
from .base import canonical_axis

_FLT_MIN_LOG = math.log(float(np.finfo(np.float32).tiny))

# LossParameter.NormalizationMode
_FULL, _VALID, _BATCH_SIZE, _NONE = 0, 1, 2, 3


def normalization_mode(loss_param) -> int:
    """The mode Caffe uses: ``normalization`` if set, else the legacy ``normalize`` bool, else VALID."""
    if not loss_param.HasField("normalization") and loss_param.HasField("normalize"):
        return _VALID if loss_param.normalize else _BATCH_SIZE
    return int(loss_param.normalization)


def normalizer(mode: int, outer: int, inner: int, valid) -> torch.Tensor | float:
    """Caffe's LossLayer::GetNormalizer, floored at 1."""
    if mode == _FULL:
        n = float(outer * inner)
    elif mode == _VALID:
        if valid is None:
            n = float(outer * inner)
        else:
            return torch.clamp(valid.to(torch.get_default_dtype()), min=1.0)
    elif mode == _BATCH_SIZE:
        n = float(outer)
    else:
        n = 1.0
    return max(1.0, n)


class _Loss(Layer):
    IS_LOSS = True
    NUM_BOTTOM = (2, 2)
    NUM_TOP = (1, 1)

    def _check_first_dim(self, shapes):
        a, b = shapes[0], shapes[1]
        if len(a) == 0 or len(b) == 0 or a[0] != b[0]:
            raise self.error(f"the data and label bottoms must have the same first dimension: "
                             f"'{self.param.bottom[0]}' is {a}, '{self.param.bottom[1]}' is {b}")


@register("EuclideanLoss")
class EuclideanLossLayer(_Loss):
    """sum ||a - b||^2 / (2 N), N = a.shape[0]; both bottoms get gradients."""

    def setup(self, bottom_shapes):
        self._check(bottom_shapes)
        return [()]

    def _check(self, shapes):
        self._check_first_dim(shapes)
        a, b = shapes
        if math.prod(a[1:]) != math.prod(b[1:]):
            raise self.error(f"bottoms must have the same count per item: '{self.param.bottom[0]}' "
                             f"has shape {a}, '{self.param.bottom[1]}' has shape {b}")

    def forward(self, a, b):
        if (tuple(a.shape), tuple(b.shape)) != tuple(self.bottom_shapes):
            self._check([tuple(a.shape), tuple(b.shape)])
        diff = a - b.reshape(a.shape)
        return (diff * diff).sum() / (2.0 * a.shape[0])


def _labels(layer: Layer, x_shape, label: torch.Tensor, axis: int):
    outer = math.prod(x_shape[:axis])
    inner = math.prod(x_shape[axis + 1:])
    if label.numel() != outer * inner:
        raise layer.error(
            f"number of labels must match number of predictions: label bottom "
            f"'{layer.param.bottom[1]}' has {label.numel()} values (shape {tuple(label.shape)}), "
            f"bottom '{layer.param.bottom[0]}' of shape {tuple(x_shape)} with axis {axis} needs "
            f"{outer} x {inner}")
    # static_cast<int> truncates toward zero, as does the conversion to int64.
    return label.detach().reshape(outer, inner).to(torch.int64), outer, inner


@register("SoftmaxWithLoss")
class SoftmaxWithLossLayer(_Loss):
    NUM_TOP = (1, 2)

    def setup(self, bottom_shapes):
        self._check_first_dim(bottom_shapes)
        x = bottom_shapes[0]
        self.axis = canonical_axis(self, self.param.softmax_param.axis, len(x))
        lp = self.param.loss_param
        self.ignore = int(lp.ignore_label) if lp.HasField("ignore_label") else None
        self.mode = normalization_mode(lp)
        outer, inner = math.prod(x[:self.axis]), math.prod(x[self.axis + 1:])
        if math.prod(bottom_shapes[1]) != outer * inner:
            raise self.error(
                f"number of labels must match number of predictions: label bottom "
                f"'{self.param.bottom[1]}' has shape {bottom_shapes[1]}, bottom "
                f"'{self.param.bottom[0]}' of shape {x} with axis {self.axis} needs {outer} x {inner}")
        return [()] + [x] * (len(self.param.top) - 1)

    def forward(self, x, label):
        lab, outer, inner = _labels(self, tuple(x.shape), label, self.axis)
        c = x.shape[self.axis]
        logp = torch.log_softmax(x, dim=self.axis).reshape(outer, c, inner)
        # Caffe takes log(max(prob, FLT_MIN)); clamp the value but keep log_softmax's gradient,
        # which is Caffe's (prob - 1{label}) even where the probability underflows.
        logp = logp + (torch.clamp(logp, min=_FLT_MIN_LOG) - logp).detach()
        valid = None if self.ignore is None else lab != self.ignore
        safe = lab if valid is None else torch.where(valid, lab, torch.zeros_like(lab))
        bad = (safe < 0) | (safe >= c)
        if bool(bad.any()):
            v = int(lab[bad][0])
            raise self.error(f"label {v} is out of range for {c} classes (bottom "
                             f"'{self.param.bottom[1]}')")
        picked = logp.gather(1, safe[:, None, :]).squeeze(1)
        if valid is not None:
            picked = picked * valid.to(picked.dtype)
        norm = normalizer(self.mode, outer, inner, None if valid is None else valid.sum())
        loss = -picked.sum() / norm
        if len(self.param.top) == 2:
            return loss, torch.softmax(x.detach(), dim=self.axis)
        return loss


@register("SigmoidCrossEntropyLoss")
class SigmoidCrossEntropyLossLayer(_Loss):
    def setup(self, bottom_shapes):
        self._check_first_dim(bottom_shapes)
        if math.prod(bottom_shapes[0]) != math.prod(bottom_shapes[1]):
            raise self.error(f"bottoms must have the same count: '{self.param.bottom[0]}' is "
                             f"{bottom_shapes[0]}, '{self.param.bottom[1]}' is {bottom_shapes[1]}")
        lp = self.param.loss_param
        self.ignore = int(lp.ignore_label) if lp.HasField("ignore_label") else None
        # Unlike SoftmaxWithLoss, Caffe keeps this loss's historical default: divide by the batch.
        self.mode = (normalization_mode(lp) if lp.HasField("normalization") or lp.HasField("normalize")
                     else _BATCH_SIZE)
        return [()]

    def forward(self, x, target):
        t = target.detach().reshape(x.shape).to(x.dtype)
        per = F.binary_cross_entropy_with_logits(x, t, reduction="none")
        valid = None
        if self.ignore is not None:
            valid = t.to(torch.int64) != self.ignore
            per = per * valid.to(per.dtype)
        norm = normalizer(self.mode, x.shape[0], x.numel() // max(1, x.shape[0]),
                          None if valid is None else valid.sum())
        return per.sum() / norm


@register("Accuracy")
class AccuracyLayer(Layer):
    """Top-k accuracy (a strictly better or equal score counts against the true class), no gradient."""
    NUM_BOTTOM = (2, 2)
    NUM_TOP = (1, 2)

    def setup(self, bottom_shapes):
        ap = self.param.accuracy_param
        x = bottom_shapes[0]
        self.top_k = int(ap.top_k)
        self.axis = canonical_axis(self, ap.axis, len(x))
        self.ignore = int(ap.ignore_label) if ap.HasField("ignore_label") else None
        c = x[self.axis]
        if self.top_k > math.prod(x) // max(1, math.prod(bottom_shapes[1])):
            raise self.error(f"top_k {self.top_k} must be at most the number of classes {c}")
        outer, inner = math.prod(x[:self.axis]), math.prod(x[self.axis + 1:])
        if math.prod(bottom_shapes[1]) != outer * inner:
            raise self.error(
                f"number of labels must match number of predictions: label bottom "
                f"'{self.param.bottom[1]}' has shape {bottom_shapes[1]}, bottom "
                f"'{self.param.bottom[0]}' of shape {x} with axis {self.axis} needs {outer} x {inner}")
        return [()] + [(c,)] * (len(self.param.top) - 1)

    @torch.no_grad()
    def forward(self, x, label):
        x = x.detach()
        lab, outer, inner = _labels(self, tuple(x.shape), label, self.axis)
        c = x.shape[self.axis]
        scores = x.reshape(outer, c, inner)
        valid = torch.ones_like(lab, dtype=torch.bool) if self.ignore is None else lab != self.ignore
        safe = torch.where(valid, lab, torch.zeros_like(lab))
        if bool(((safe < 0) | (safe >= c)).any()):
            v = int(lab[(safe < 0) | (safe >= c)][0])
            raise self.error(f"label {v} is out of range for {c} classes (bottom "
                             f"'{self.param.bottom[1]}')")
        true_score = scores.gather(1, safe[:, None, :])
        better = (scores >= true_score).sum(dim=1) - 1   # the true class counts itself once
        hit = (better < self.top_k) & valid
        count = valid.sum()
        acc = torch.where(count > 0, hit.sum().to(x.dtype) / count.clamp(min=1).to(x.dtype),
                          torch.zeros((), dtype=x.dtype, device=x.device))
        if len(self.param.top) == 1:
            return acc
        onehot = F.one_hot(safe, c).to(x.dtype) * valid[..., None].to(x.dtype)   # (outer, inner, c)
        per_n = onehot.sum(dim=(0, 1))
        per_hit = (onehot * hit[..., None].to(x.dtype)).sum(dim=(0, 1))
        per = torch.where(per_n > 0, per_hit / per_n.clamp(min=1), torch.zeros_like(per_n))
        return acc, per
