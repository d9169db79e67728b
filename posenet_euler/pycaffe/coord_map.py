"""pycaffe's ``caffe.coord_map``: how coordinates of one net_spec top relate to another's.

A layer's map is (axis, a, b): output coordinate ``a * x + b`` for input coordinate ``x`` along
the spatial axes from ``axis`` on (``None``: any axis, for pointwise layers). Convolution and
Pooling scale by 1 / stride and shift by (pad - (k_eff - 1) / 2) / stride, Deconvolution the
inverse, Crop shifts by -offset. :func:`coord_map_from_to` composes the maps from both tops back
to a common bottom; :func:`crop` builds the Crop layer that aligns one top with another (as FCN
nets use it). Mirrors python/caffe/coord_map.py of Caffe 1.0, errors included (RuntimeError for
unconnected tops, AssertionError for a crop that cannot be made).
"""
from __future__ import annotations

import numpy as np

from .net_spec import layers as L

# Layers that do not move coordinates: elementwise, per-channel or across channels only.
PASS_THROUGH_LAYERS = ["AbsVal", "BatchNorm", "Bias", "BNLL", "Dropout", "Eltwise", "ELU", "Log",
                       "LRN", "Exp", "MVN", "Power", "ReLU", "PReLU", "Scale", "Sigmoid",
                       "Split", "TanH", "Threshold"]


class UndefinedMapException(Exception):
    """A layer without a coordinate map (InnerProduct, Reshape, ...)."""


class AxisMismatchException(Exception):
    """Two maps over different spatial axes."""


def _vector(value) -> np.ndarray:
    return np.array(value, ndmin=1)


def conv_params(fn):
    """(axis, stride, effective kernel (k - 1) * dilation + 1, pad) of a Convolution,
    Deconvolution, Im2col (convolution_param) or Pooling (its own fields) net_spec function."""
    p = fn.params.get("convolution_param", fn.params)
    legacy = {"pad_h", "pad_w", "kernel_h", "kernel_w", "stride_h", "stride_w"} & set(fn.params)
    if legacy:
        raise AssertionError(f"cropping does not support legacy _h/_w params ({sorted(legacy)})")
    kernel = _vector(p["kernel_size"])
    dilation = _vector(p.get("dilation", 1))
    return (p.get("axis", 1), _vector(p.get("stride", 1)), (kernel - 1) * dilation + 1,
            _vector(p.get("pad", 0)))


def crop_params(fn):
    """(axis, offset) of a Crop function, with Caffe's defaults (axis 2, offset 0)."""
    p = fn.params.get("crop_param", fn.params)
    return p.get("axis", 2), _vector(p.get("offset", 0))


def coord_map(fn):
    """The (axis, scale, shift) of one net_spec function; UndefinedMapException if it has none."""
    kind = fn.type_name
    if kind in ("Convolution", "Pooling", "Im2col"):
        axis, stride, k, pad = conv_params(fn)
        return axis, 1 / stride, (pad - (k - 1) / 2) / stride
    if kind == "Deconvolution":
        axis, stride, k, pad = conv_params(fn)
        return axis, stride, (k - 1) / 2 - pad
    if kind in PASS_THROUGH_LAYERS:
        return None, 1, 0
    if kind == "Crop":
        axis, offset = crop_params(fn)
        return axis - 1, 1, -offset       # the map's axis is the last axis not cropped
    raise UndefinedMapException(kind)


def compose(base_map, next_map):
    """``base_map`` after ``next_map``: scales multiply, the next shift is scaled by the base."""
    ax1, a1, b1 = base_map
    ax2, a2, b2 = next_map
    if ax1 is not None and ax2 is not None and ax1 != ax2:
        raise AxisMismatchException(f"axis {ax1} vs {ax2}")
    return (ax2 if ax1 is None else ax1), a1 * a2, a1 * b2 + b1


def inverse(coord_map):
    """The map back: scale 1 / a, shift -b / a."""
    ax, a, b = coord_map
    return ax, 1 / a, -b / a


def _mapped_bottoms(top):
    """The bottoms a top's coordinates come from (a Crop's second bottom only gives the size)."""
    bottoms = top.fn.inputs
    return bottoms[:1] if top.fn.type_name == "Crop" else bottoms


def _walk(start):
    """Breadth-first from ``start`` towards the inputs: yields (top, map from top to start)."""
    maps = {start: (None, 1, 0)}
    queue = [start]
    while queue:
        top = queue.pop(0)
        yield top, maps[top]
        try:
            step = coord_map(top.fn)
        except UndefinedMapException:
            continue
        for bottom in _mapped_bottoms(top):
            if bottom not in maps:
                maps[bottom] = compose(maps[top], step)
                queue.append(bottom)


def coord_map_from_to(top_from, top_to):
    """The map from ``top_from``'s coordinates to ``top_to``'s, through their nearest common
    ancestor; RuntimeError when no chain of spatial layers connects them."""
    from_maps = dict(_walk(top_from))
    for top, to_map in _walk(top_to):
        if top in from_maps:
            return compose(to_map, inverse(from_maps[top]))
    raise RuntimeError("Could not compute map between tops; are they connected by spatial "
                       "layers?")


def crop(top_from, top_to):
    """A Crop layer cropping ``top_from`` to ``top_to``'s extent, its axis and offsets from their
    coordinate map (which must be a whole, non-negative translation)."""
    ax, a, b = coord_map_from_to(top_from, top_to)
    a, b = np.asarray(a), np.asarray(b)
    if not (a == 1).all():
        raise AssertionError(f"scale mismatch on crop (a = {a})")
    if not (b <= 0).all():
        raise AssertionError(f"cannot crop negative offset (b = {b})")
    if not (np.round(b) == b).all():
        raise AssertionError(f"cannot crop noninteger offset (b = {b})")
    return L.Crop(top_from, top_to,
                  crop_param=dict(axis=ax + 1, offset=[int(v) for v in -np.round(b)]))
