"""Caffe's weight fillers, with Caffe's definitions of fan-in and fan-out.

Caffe computes fan_in = count / shape[0] and fan_out = count / shape[1] on the blob as stored
(num_output first), which for an InnerProduct weight is the input width and for a convolution is
channels_in/group × kernel area -- not torch.nn.init's convention for transposed layouts.
"""
from __future__ import annotations

import math

import torch

from ..errors import NetError


def _fans(t: torch.Tensor) -> tuple[float, float]:
    count = t.numel()
    fan_in = count / t.shape[0] if t.dim() >= 1 and t.shape[0] else count
    fan_out = count / t.shape[1] if t.dim() > 1 and t.shape[1] else count
    return float(fan_in), float(fan_out)


def _norm(filler, t: torch.Tensor) -> float:
    fan_in, fan_out = _fans(t)
    # Enum values of FillerParameter.VarianceNorm: FAN_IN = 0, FAN_OUT = 1, AVERAGE = 2.
    vn = filler.variance_norm
    if vn == 1:
        return fan_out
    if vn == 2:
        return (fan_in + fan_out) / 2.0
    return fan_in


def fill(t: torch.Tensor, filler, gen: torch.Generator, layer=None) -> torch.Tensor:
    """Fill ``t`` in place according to a ``FillerParameter``."""
    kind = filler.type or "constant"
    with torch.no_grad():
        if kind == "constant":
            t.fill_(filler.value)
        elif kind == "uniform":
            t.uniform_(filler.min, filler.max, generator=gen)
        elif kind == "gaussian":
            t.normal_(filler.mean, filler.std, generator=gen)
            if filler.sparse >= 0:
                if t.dim() < 1:
                    raise _err(layer, "sparse gaussian filler needs a blob with at least one axis")
                p = filler.sparse / float(t.shape[0])
                mask = torch.bernoulli(torch.full(t.shape, p), generator=gen)
                t.mul_(mask)
        elif kind == "positive_unitball":
            t.uniform_(0.0, 1.0, generator=gen)
            rows = t.view(t.shape[0], -1)
            rows.div_(rows.sum(dim=1, keepdim=True))
        elif kind in ("xavier", "msra") and _norm(filler, t) <= 0:
            # Caffe CHECKs blob->count(); a zero fan (an axis of size 0) would divide by zero.
            raise _err(layer, f"{kind} filler needs a blob with non-zero fans, got shape "
                              f"{tuple(t.shape)}")
        elif kind == "xavier":
            scale = math.sqrt(3.0 / _norm(filler, t))
            t.uniform_(-scale, scale, generator=gen)
        elif kind == "msra":
            std = math.sqrt(2.0 / _norm(filler, t))
            t.normal_(0.0, std, generator=gen)
        elif kind == "bilinear":
            if t.dim() != 4 or t.shape[2] != t.shape[3]:
                raise _err(layer, f"bilinear filler needs a 4-D blob with square kernels, got "
                                  f"{tuple(t.shape)}")
            k = t.shape[3]
            f = math.ceil(k / 2.0)
            c = (2 * f - 1 - f % 2) / (2.0 * f)
            r = torch.arange(k, dtype=torch.float64)
            w = 1 - torch.abs(r / f - c)
            t.copy_((w[:, None] * w[None, :]).to(t.dtype).expand_as(t))
        else:
            raise _err(layer, f"unknown filler type '{kind}' (known: constant, uniform, gaussian, "
                              f"positive_unitball, xavier, msra, bilinear)")
    return t


def _err(layer, msg: str) -> NetError:
    return layer.error(msg) if layer is not None else NetError(msg)
