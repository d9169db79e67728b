"""Caffe's LRN layer (local response normalisation), both norm regions.

ACROSS_CHANNELS: scale = k + alpha / n * sum of x^2 over n channels centred on c (zero beyond the ends),
y = x * scale^-beta.  WITHIN_CHANNEL: Caffe composes it from an AVE Pooling of x^2 (kernel n, pad
(n-1)/2, stride 1) and a Power layer with shift 1, so there scale = 1 + alpha * mean and ``k`` is
ignored.  With that pad and stride every window's clipped size is n*n, so torch's count_include_pad
average is exactly Caffe's.

ACROSS_CHANNELS runs as one autograd Function with Caffe's own backward
(CrossChannelBackward: dx = dy * scale^-beta - 2 alpha beta / n * x * window_sum(dy * y / scale)):
autograd through the elementwise formula (avg_pool3d of x^2, pow, mul) took twice as long and a
second ``pow``.  The channel-window sum is a 1x1 convolution with a 0/1 band matrix (times
alpha / n, as Caffe pre-scales the squares) for up to 256 channels -- one GEMM -- and shifted
in-place adds for wider blobs; both add the same n terms.  Unlike the old avg_pool3d form it also
accepts fewer channels than local_size, as Caffe does.  The arithmetic is float32 (float64 for
float64 blobs) even under autocast: sums of squares in bf16/fp16 lose the scale.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from . import compiled
from .base import Layer, register

ACROSS_CHANNELS, WITHIN_CHANNEL = 0, 1
_BAND_MAX_CHANNELS = 256     # above, C^2 multiply-adds per pixel cost more than n shifted adds


def band_matrix(channels: int, size: int, weight: float, dtype=torch.float32, device=None):
    """(C, C, 1, 1) weights of the 1x1 convolution that sums a channel window of ``size``."""
    i = torch.arange(channels, device=device)
    band = (i[:, None] - i[None, :]).abs() <= (size - 1) // 2
    return (band.to(dtype) * weight)[:, :, None, None].contiguous()


def channel_window_sum(t: torch.Tensor, size: int, weight: float = 1.0,
                       band: torch.Tensor | None = None) -> torch.Tensor:
    """weight * sum_{|d| <= (size-1)/2} t[:, c + d], zeros beyond the channel range (4-D ``t``).
    ``weight`` multiplies each term as Caffe pre-multiplies alpha / size into the squares;
    ``band`` is ``band_matrix(C, size, weight)`` when the caller keeps one."""
    c = t.shape[1]
    half = (size - 1) // 2
    if half > 0 and c <= _BAND_MAX_CHANNELS:
        if band is None or band.shape[0] != c or band.dtype != t.dtype or t.dtype == torch.float64:
            band = band_matrix(c, size, weight, t.dtype, t.device)   # float64: alpha/n in double
        with torch.autocast(device_type=t.device.type, enabled=False):
            return F.conv2d(t, band)
    out = t.clone()
    for d in range(1, min(half, c - 1) + 1):
        out[:, d:] += t[:, :-d]
        out[:, :-d] += t[:, d:]
    if weight != 1.0:
        out.mul_(weight)
    return out


class _CrossChannelLRN(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, size: int, alpha: float, beta: float, k: float, band=None, band_ones=None):
        xf = x if x.dtype in (torch.float32, torch.float64) else x.float()
        scale = channel_window_sum(xf * xf, size, alpha / size, band)
        scale.add_(k)
        p = scale.pow(-beta)
        y = xf * p
        # y itself is not saved (recomputed in backward): a saved tensor that is also the output
        # would alias it, which torch.compile refuses.
        ctx.save_for_backward(xf, scale, p, band_ones)
        ctx.size, ctx.coeff = size, 2.0 * alpha * beta / size
        ctx.in_dtype = x.dtype
        return y.to(x.dtype)

    @staticmethod
    def backward(ctx, dy):
        xf, scale, p, band_ones = ctx.saved_tensors
        dy = dy.to(xf.dtype)
        t = xf * p
        t.mul_(dy).div_(scale)
        w = channel_window_sum(t, ctx.size, 1.0, band_ones)
        dx = dy * p
        dx.addcmul_(xf, w, value=-ctx.coeff)
        return dx.to(ctx.in_dtype), None, None, None, None, None, None


_BLOCK = 512        # pixels per work item: the loops' rings (2 x local_size rows) stay in L1


def _lrn_fwd(x, size: int, alpha: float, beta: float, k: float):
    """(scale, top) of Caffe's CrossChannelForward_cpu on the compiled loops; ``x`` NCHW."""
    n, c = x.shape[:2]
    npix = x.numel() // max(1, n * c)
    blk = min(_BLOCK, max(1, npix))
    items = n * (-(-npix // blk))
    scale, y = torch.empty_like(x), torch.empty_like(x)
    t = compiled.typed
    compiled.split(compiled.kernels()["lrn_fwd"], items, x.numel() * size,
                   x.detach().view(n, c, npix).numpy(), scale.view(n, c, npix).numpy(),
                   y.view(n, c, npix).numpy(), size, t(x, alpha / size), t(x, k),
                   t(x, beta), t(x, 1.0), blk)
    return scale, y, (size, 2.0 * alpha * beta / size, beta, blk, items)


def _lrn_bwd(x, scale, dy, args):
    """Caffe's CrossChannelBackward_cpu on the compiled loops; all NCHW, one dtype."""
    size, coeff, beta, blk, items = args
    n, c = x.shape[:2]
    npix = x.numel() // max(1, n * c)
    dy = dy.contiguous()
    dx = torch.empty_like(x)
    t = compiled.typed
    compiled.split(compiled.kernels()["lrn_bwd"], items, x.numel() * size,
                   x.view(n, c, npix).numpy(), scale.view(n, c, npix).numpy(),
                   dy.view(n, c, npix).numpy(), dx.view(n, c, npix).numpy(), size,
                   t(x, coeff), t(x, beta), t(x, 1.0), blk)
    return dx


class _CaffeLRN(torch.autograd.Function):
    """ACROSS_CHANNELS on the compiled loops (:mod:`.compiled`): Caffe's running sums; the
    node keeps the bottom (which its producer keeps anyway) and ``scale``, as Caffe keeps
    ``scale_``; the top is recomputed in backward."""

    @staticmethod
    def forward(ctx, x, size: int, alpha: float, beta: float, k: float):
        scale, y, ctx.args = _lrn_fwd(x, size, alpha, beta, k)
        ctx.save_for_backward(x, scale)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, dy):
        x, scale = ctx.saved_tensors
        return _lrn_bwd(x, scale, dy, ctx.args), None, None, None, None


class _CaffeLRNConverted(torch.autograd.Function):
    """The compiled loops for a channels-last or bf16/fp16 bottom (the fast paths): float32 NCHW
    inside (as the torch formulation computes in float32 too), the top and the bottom's diff
    back in the bottom's dtype and memory format. The torch formulation on a channels-last
    bottom (a CxC band convolution, then five elementwise passes) took 268 + 304 ms forward +
    backward for 8x64x112x112 -> pooled 56x56 against 32 + 32 ms here, same run (issue 26)."""

    @staticmethod
    def forward(ctx, x, size: int, alpha: float, beta: float, k: float):
        fmt = (torch.channels_last if not x.is_contiguous()
               and x.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format)
        xf = x.detach().to(torch.float32).contiguous()
        scale, y, ctx.args = _lrn_fwd(xf, size, alpha, beta, k)
        ctx.save_for_backward(xf, scale)
        ctx.fmt, ctx.in_dtype = fmt, x.dtype
        return y.to(x.dtype).contiguous(memory_format=fmt)

    @staticmethod
    @once_differentiable
    def backward(ctx, dy):
        xf, scale = ctx.saved_tensors
        dx = _lrn_bwd(xf, scale, dy.to(torch.float32), ctx.args)
        return (dx.to(ctx.in_dtype).contiguous(memory_format=ctx.fmt), None, None, None, None)


def _converted_usable(x: torch.Tensor) -> bool:
    """A CPU 4-D bottom the compiled loops take once converted: channels-last, or bf16/fp16."""
    return (x.device.type == "cpu" and x.dim() == 4
            and x.dtype in (torch.float32, torch.bfloat16, torch.float16)
            and (x.is_contiguous() or x.is_contiguous(memory_format=torch.channels_last))
            and not torch.compiler.is_compiling() and compiled.kernels() is not None)


def lrn_across_channels(x: torch.Tensor, size: int, alpha: float, beta: float, k: float,
                        band: torch.Tensor | None = None):
    """Caffe's ACROSS_CHANNELS LRN of a 4-D tensor, with Caffe's backward."""
    return _CrossChannelLRN.apply(x, size, alpha, beta, k, band, None)


@register("LRN")
class LRNLayer(Layer):
    # ACROSS_CHANNELS on the compiled loops where they apply (NCHW float32/64 on the CPU);
    # False keeps the torch formulation (tests compare them).
    use_compiled_kernels = True
    # ... and a channels-last or bf16/fp16 bottom converted for them (False: the torch formulation
    # on such bottoms, as before issue 26; make bench times both).
    convert_for_compiled = True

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
        if self.region == ACROSS_CHANNELS and shape[1] <= _BAND_MAX_CHANNELS and self.size > 1:
            # Follows the net's .to(device/dtype); not a Caffe blob, so neither saved nor learned.
            self.register_buffer("band", band_matrix(shape[1], self.size, self.alpha / self.size),
                                 persistent=False)
            self.register_buffer("band_ones", band_matrix(shape[1], self.size, 1.0),
                                 persistent=False)
        else:
            self.band = self.band_ones = None
        return [shape]

    def forward(self, x):
        if x.dim() != 4:
            raise self.error(f"input must have 4 axes (num, channels, height, width), got shape "
                             f"{tuple(x.shape)}")
        if self.region == ACROSS_CHANNELS:
            if self.use_compiled_kernels and compiled.usable(x):
                return _CaffeLRN.apply(x, self.size, self.alpha, self.beta, self.k)
            if self.use_compiled_kernels and self.convert_for_compiled and _converted_usable(x):
                return _CaffeLRNConverted.apply(x, self.size, self.alpha, self.beta, self.k)
            return _CrossChannelLRN.apply(x, self.size, self.alpha, self.beta, self.k, self.band,
                                          self.band_ones)
        sq = x * x
        mean = F.avg_pool2d(sq, self.size, stride=1, padding=self.pre_pad, count_include_pad=True)
        scale = mean * self.alpha + 1.0
        return x * scale.pow(-self.beta)
