"""Caffe's Pooling layer: MAX, AVE (and STOCHASTIC at TEST), with Caffe's output-size rule.

Caffe sizes the output as ceil((H + 2p - k) / s) + 1 (or floor with ``round_mode: FLOOR``), then drops
the last window when padding is set and that window would start in the right padding.  MAX windows are
clipped to the image (padding never wins); AVE windows sum the image part and divide by the window size
clipped to the image + padding, so padding counts in the divisor but the overhang beyond it does not.

torch's pooling kernels follow the same rules whenever their own output size agrees with Caffe's
(their ceil mode always drops a window starting in the padding; Caffe only does so when pad > 0) and
the padding is at most half the kernel.  Otherwise the input is padded explicitly (-inf for MAX, 0 for
AVE) and AVE divides by a precomputed divisor map.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from . import compiled
from .base import Layer, register

MAX, AVE, STOCHASTIC = 0, 1, 2
_FLT_MIN = float(np.finfo(np.float32).tiny)
_FLT_MAX = float(np.finfo(np.float32).max)


def caffe_pooled_size(size: int, kernel: int, stride: int, pad: int, ceil: bool = True) -> int:
    """Caffe's PoolingLayer::Reshape output size along one axis (may be <= 0 for a bad config)."""
    num = size + 2 * pad - kernel
    out = (-(-num // stride) if ceil else num // stride) + 1
    if pad and (out - 1) * stride >= size + pad:
        out -= 1
    return out


def torch_pooled_size(size: int, kernel: int, stride: int, pad: int, ceil: bool) -> int:
    """ATen's pooling_output_shape (dilation 1)."""
    out = (size + 2 * pad - kernel + (stride - 1 if ceil else 0)) // stride + 1
    if ceil and (out - 1) * stride >= size + pad:
        out -= 1
    return out


def ave_divisor(size: int, kernel: int, stride: int, pad: int, out: int) -> list[int]:
    """Per output position along one axis: Caffe's AVE window length, clipped to size + pad."""
    res = []
    for i in range(out):
        start = i * stride - pad
        res.append(min(start + kernel, size + pad) - start)
    return res


class _CaffeMaxPool(torch.autograd.Function):
    """MAX pooling on the compiled loops (:mod:`.compiled`), Caffe's windows and tie rule; the
    autograd node keeps one byte per output (the winner inside its window), not ATen's int64
    index nor the bottom."""

    @staticmethod
    def forward(ctx, x, k, s, p, out):
        n, c, h, w = x.shape
        kern = compiled.kernels()
        _, _, nq = kern["pool_geometry"](out[0], out[1], k[0], k[1], s[0], s[1])
        wide = k[0] * k[1] > 255
        none = np.int32(-1) if wide else np.uint8(255)
        y = x.new_empty((n, c) + tuple(out))
        m = torch.empty((n * c, nq), dtype=torch.int32 if wide else torch.uint8)
        compiled.split(kern["max_pool_fwd"], n * c, y.numel() * k[0] * k[1],
                          x.detach().view(n * c, h, w).numpy(), y.view(n * c, *out).numpy(),
                          m.numpy(), k[0], k[1], s[0], s[1], p[0], p[1],
                          compiled.typed(x, -_FLT_MAX), none)
        ctx.save_for_backward(m)
        ctx.geometry = (k, s, p, none, (n, c, h, w))
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, gy):
        (m,) = ctx.saved_tensors
        k, s, p, none, (n, c, h, w) = ctx.geometry
        gy = gy.contiguous()
        gx = gy.new_empty((n, c, h, w))
        compiled.split(compiled.kernels()["max_pool_bwd"], n * c, gy.numel() * k[0] * k[1],
                          gy.view(n * c, *gy.shape[2:]).numpy(), m.numpy(),
                          gx.view(n * c, h, w).numpy(), k[0], k[1], s[0], s[1], p[0], p[1], none)
        return gx, None, None, None, None


@register("Pooling")
class PoolingLayer(Layer):
    NUM_TOP = (1, 2)
    # False forces the explicit-padding path (tests compare the two).
    use_torch_kernels = True
    # MAX on the compiled loops where they apply (NCHW float32/64 on the CPU, no mask top);
    # False keeps the torch kernels (tests compare them).
    use_compiled_kernels = True

    def setup(self, bottom_shapes):
        pp = self.param.pooling_param
        self.method = int(pp.pool)
        if self.method not in (MAX, AVE, STOCHASTIC):
            raise self.error(f"unknown pooling method {self.method}")
        if len(self.param.top) > 1 and self.method != MAX:
            raise self.error("a second top (the argmax mask) exists only for MAX pooling")
        shape = bottom_shapes[0]
        if len(shape) != 4:
            raise self.error(f"input must have 4 axes (num, channels, height, width); bottom "
                             f"'{self.param.bottom[0]}' has shape {shape}")
        self.global_pooling = bool(pp.global_pooling)
        if self.global_pooling:
            if pp.HasField("kernel_size") or pp.HasField("kernel_h") or pp.HasField("kernel_w"):
                raise self.error("with global_pooling: true the kernel size cannot be specified")
        else:
            has_size = pp.HasField("kernel_size")
            if has_size and (pp.HasField("kernel_h") or pp.HasField("kernel_w")):
                raise self.error("kernel size is kernel_size OR kernel_h and kernel_w, not both")
            if not has_size and not (pp.HasField("kernel_h") and pp.HasField("kernel_w")):
                raise self.error("pooling_param needs kernel_size, or both kernel_h and kernel_w")
        for name in ("pad", "stride"):
            if (pp.HasField(f"{name}_h") or pp.HasField(f"{name}_w")) and (
                    pp.HasField(name) or not (pp.HasField(f"{name}_h") and pp.HasField(f"{name}_w"))):
                raise self.error(f"{name} is {name} OR {name}_h and {name}_w (both)")
        if pp.HasField("pad_h"):
            self.pad = (int(pp.pad_h), int(pp.pad_w))
        else:
            self.pad = (int(pp.pad),) * 2
        if pp.HasField("stride_h"):
            self.stride = (int(pp.stride_h), int(pp.stride_w))
        else:
            self.stride = (int(pp.stride),) * 2
        if self.global_pooling:
            if self.pad != (0, 0) or self.stride != (1, 1):
                raise self.error("with global_pooling: true only pad = 0 and stride = 1 are allowed")
            self.kernel = None
        else:
            self.kernel = ((int(pp.kernel_size),) * 2 if pp.HasField("kernel_size")
                           else (int(pp.kernel_h), int(pp.kernel_w)))
            if min(self.kernel) <= 0:
                raise self.error(f"kernel size cannot be zero, got {self.kernel}")
        if min(self.stride) <= 0:
            raise self.error(f"stride must be positive, got {self.stride}")
        if self.pad != (0, 0):
            if self.method not in (MAX, AVE):
                raise self.error("padding is implemented only for AVE and MAX pooling")
            k = self.kernel or (shape[2], shape[3])
            if self.pad[0] >= k[0] or self.pad[1] >= k[1]:
                raise self.error(f"pad {self.pad} must be smaller than the kernel {k}")
        self.ceil = int(pp.round_mode) == 0  # CEIL (the default) / FLOOR
        if self.method == STOCHASTIC and self.phase == "TRAIN":
            raise self.error("STOCHASTIC pooling is not supported in the TRAIN phase (its random "
                             "sampling is not reproduced); use MAX or AVE, or the TEST phase")
        self._plans: dict = {}
        self.want_mask = len(self.param.top) > 1   # read in forward: no protobuf access there
        out = shape[:2] + self._out_hw(shape[2], shape[3])
        return [out] * len(self.param.top)

    def _geometry(self, h: int, w: int):
        k = self.kernel or (h, w)
        return k, self.stride, self.pad

    def _out_hw(self, h: int, w: int) -> tuple[int, int]:
        k, s, p = self._geometry(h, w)
        out = tuple(caffe_pooled_size(n, kk, ss, pp, self.ceil)
                    for n, kk, ss, pp in zip((h, w), k, s, p))
        if min(out) <= 0:
            raise self.error(f"kernel {k} with pad {p} and stride {s} gives output size {out} on a "
                             f"{h}x{w} input (bottom '{self.param.bottom[0]}'); the kernel is larger "
                             f"than the padded input")
        return out

    def _plan(self, h: int, w: int, dtype, device):
        key = (h, w, dtype, device)
        plan = self._plans.get(key)
        if plan is not None:
            return plan
        k, s, p = self._geometry(h, w)
        out = self._out_hw(h, w)
        plan = {"k": k, "s": s, "p": p, "out": out, "torch": None}
        fits = all(pp <= kk // 2 for pp, kk in zip(p, k))
        if self.use_torch_kernels and self.method != STOCHASTIC and fits:
            for ceil in (self.ceil, not self.ceil):
                sizes = tuple(torch_pooled_size(n, kk, ss, pp, ceil)
                              for n, kk, ss, pp in zip((h, w), k, s, p))
                if sizes == out:
                    plan["torch"] = ceil
                    break
        if plan["torch"] is None:
            # Left pad p (none for STOCHASTIC, whose windows start at 0); the right side is padded or
            # cropped so that floor-mode pooling yields exactly Caffe's windows.
            pl = p if self.method != STOCHASTIC else (0, 0)
            pr = tuple((o - 1) * ss + kk - n - pp for o, ss, kk, n, pp in zip(out, s, k, (h, w), pl))
            plan["pads"] = (pl[1], pr[1], pl[0], pr[0])
            if self.method == AVE:
                dh = ave_divisor(h, k[0], s[0], p[0], out[0])
                dw = ave_divisor(w, k[1], s[1], p[1], out[1])
                plan["div"] = torch.tensor(np.outer(dh, dw), dtype=dtype, device=device)
        if not torch.compiler.is_compiling():
            # While dynamo traces, planning is free (it happens once, at trace time) and storing
            # the plan would make the compiled graph's guard on this dict fail on the next call.
            self._plans[key] = plan
        return plan

    def forward(self, x):
        if x.dim() != 4:
            raise self.error(f"input must have 4 axes (num, channels, height, width), got shape "
                             f"{tuple(x.shape)}")
        h, w = x.shape[2], x.shape[3]
        plan = self._plan(h, w, x.dtype, x.device)
        k, s, p = plan["k"], plan["s"], plan["p"]
        want_mask = self.want_mask
        if self.method == MAX:
            if not want_mask and self.use_compiled_kernels and compiled.usable(x):
                return _CaffeMaxPool.apply(x, k, s, p, plan["out"])
            if plan["torch"] is not None:
                res = F.max_pool2d(x, k, s, p, ceil_mode=plan["torch"], return_indices=want_mask)
                if not want_mask:
                    return res
                y, idx = res
            else:
                # Caffe starts each window at -FLT_MAX and only a larger value replaces it, so padding
                # never wins and a window wholly outside the image (possible without padding when
                # stride > kernel) yields -FLT_MAX, as in Caffe.
                xp = F.pad(x, plan["pads"], value=max(-_FLT_MAX, float(torch.finfo(x.dtype).min)))
                res = F.max_pool2d(xp, k, s, return_indices=want_mask)
                if not want_mask:
                    return res
                y, idx = res
                wp = xp.shape[3]
                pl, pt = plan["pads"][0], plan["pads"][2]
                idx = (idx // wp - pt) * w + (idx % wp - pl)
            return y, idx.to(x.dtype)
        if self.method == AVE:
            if plan["torch"] is not None:
                return F.avg_pool2d(x, k, s, p, ceil_mode=plan["torch"], count_include_pad=True)
            xp = F.pad(x, plan["pads"])
            return F.avg_pool2d(xp, k, s, divisor_override=1) / plan["div"]
        # STOCHASTIC at TEST: Caffe's StoPoolForwardTest, a probability-weighted average
        # sum(x^2) / (FLT_MIN + sum(x)) over each window clipped to the image.
        xp = F.pad(x, plan["pads"])
        num = F.avg_pool2d(xp * xp, k, s, divisor_override=1)
        den = F.avg_pool2d(xp, k, s, divisor_override=1) + _FLT_MIN
        return num / den
