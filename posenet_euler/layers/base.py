"""The layer base class and the registry of Caffe layer types.

A layer is an ``nn.Module`` built from its ``LayerParameter`` and the shapes of its bottoms, the way
Caffe's ``LayerSetUp`` + ``Reshape`` see them.  ``setup`` returns the top shapes so the net builder can
set up the next layer without running anything; ``forward`` takes and returns tensors and must work for
any batch size (Caffe reshapes on every forward).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from ..errors import NetError
from ..files import resolve_near

Shape = tuple[int, ...]
MAX_BLOB_AXES = 32          # Caffe's blob.hpp kMaxBlobAxes: Blob::Reshape CHECKs it

_REGISTRY: dict[str, type["Layer"]] = {}


def register(type_name: str):
    """Class decorator: register a layer class under Caffe's exact ``type`` string."""

    def deco(cls):
        if type_name in _REGISTRY and _REGISTRY[type_name] is not cls:
            other = _REGISTRY[type_name]
            raise NetError(
                f"layer type '{type_name}' is registered twice: by {other.__module__}.{other.__name__} "
                f"and by {cls.__module__}.{cls.__name__}")
        cls.TYPE = type_name
        _REGISTRY[type_name] = cls
        return cls

    return deco


def known_types() -> list[str]:
    """Every registered type (the families register themselves when ``layers`` is imported)."""
    return sorted(_REGISTRY)


# Caffe 1.0's layer types that this port does not implement: named as such, not as typos.
UNSUPPORTED = {
    "WindowData": "R-CNN's window data layer; feed the crops through Data, ImageData or Input",
    "MemoryData": "feed arrays through an Input layer (pycaffe: net.blobs[...].data[...] = x)",
    **dict.fromkeys(("BatchReindex", "Crop", "Embed", "Filter", "HDF5Output", "HingeLoss",
                     "Im2col", "InfogainLoss", "LSTM", "MultinomialLogisticLoss", "MVN",
                     "Parameter", "Recurrent", "Reduction", "RNN", "SPP", "Swish", "Tile",
                     "Clip"), ""),
}


def layer_class(type_name: str, layer_name: str = "?") -> type["Layer"]:
    try:
        return _REGISTRY[type_name]
    except KeyError:
        if type_name in UNSUPPORTED:
            hint = UNSUPPORTED[type_name]
            raise NetError(f"layer '{layer_name}': Caffe's layer type '{type_name}' is not "
                           f"supported by posenet-euler" + (f" ({hint})" if hint else "")) from None
        raise NetError(
            f"layer '{layer_name}': unknown type '{type_name}'. Known types: "
            + ", ".join(sorted(_REGISTRY))) from None


@dataclass
class BuildContext:
    """What a layer may need to know about the net it is built into."""

    phase: str = "TEST"                      # "TRAIN" or "TEST"
    source: str | None = None                # prototxt path, for error messages
    root: Path = field(default_factory=Path.cwd)  # folder relative data paths resolve against
    generator: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(0))
    seed: int = 0
    rank: int = 0                            # data sharding for multi-process training
    world_size: int = 1
    memory: object = None                    # memory.NetMemory: what the build has charged

    def resolve(self, path: str) -> Path:
        """Caffe resolves data paths against the working directory; then the net's root, then the
        prototxt's folder (:func:`posenet_euler.files.resolve_near`)."""
        return resolve_near(path, self.source, self.root)


def canonical_axis(layer: "Layer", axis: int, num_axes: int, what: str = "axis") -> int:
    """Caffe's Blob::CanonicalAxisIndex: negative axes count from the end."""
    if not -num_axes <= axis < num_axes:
        bottom = f" '{layer.param.bottom[0]}'" if len(layer.param.bottom) else ""
        raise layer.error(f"{what} {axis} is out of range for a {num_axes}-axis bottom{bottom}")
    return axis + num_axes if axis < 0 else axis


class Layer(nn.Module):
    """Base of every layer.

    Subclasses set ``NUM_BOTTOM`` / ``NUM_TOP`` as (min, max) with ``None`` for "any number", override
    ``setup`` (create parameters with ``add_blob``, return the top shapes) and ``forward``.
    """

    TYPE = "?"
    NUM_BOTTOM: tuple[int, int | None] = (1, 1)
    NUM_TOP: tuple[int, int | None] = (1, 1)
    IS_LOSS = False          # loss layers get loss_weight 1 on their first top by default
    IS_DATA_SOURCE = False   # produces batches by itself (Data, HDF5Data, ImageData)

    def __init__(self, param, bottom_shapes: Sequence[Shape], ctx: BuildContext):
        super().__init__()
        self.param = param
        self.name = param.name
        self.ctx = ctx
        self.phase = ctx.phase
        self.blobs = nn.ParameterList()
        self._check_count("bottom", len(param.bottom), self.NUM_BOTTOM)
        self._check_count("top", len(param.top), self.NUM_TOP)
        self.bottom_shapes = [tuple(int(d) for d in s) for s in bottom_shapes]
        tops = self.setup(self.bottom_shapes)
        self.top_shapes = [tuple(int(d) for d in s) for s in tops]
        for t, s in zip(param.top, self.top_shapes):
            self._check_size(s, f"top blob '{t}'")
        if len(self.top_shapes) != len(param.top):
            raise self.error(f"produces {len(self.top_shapes)} tops but the prototxt names "
                             f"{len(param.top)}")

    # -- helpers for subclasses -------------------------------------------------------------
    def error(self, msg: str) -> NetError:
        where = f" ({self.ctx.source})" if self.ctx.source else ""
        return NetError(f"layer '{self.name}' (type {self.TYPE}){where}: {msg}")

    def _check_count(self, what: str, n: int, bounds) -> None:
        lo, hi = bounds
        if n < lo or (hi is not None and n > hi):
            if hi == lo:
                want = f"exactly {lo}"
            elif hi is None:
                want = f"at least {lo}"
            else:
                want = f"{lo} to {hi}"
            raise self.error(f"takes {want} {what} blob(s), got {n}")

    def _check_size(self, shape: Shape, what: str) -> None:
        """Caffe's Blob::Reshape checks: no negative axis, at most INT_MAX elements (a typo'd size
        must not make torch allocate gigabytes)."""
        if len(shape) > MAX_BLOB_AXES:
            raise self.error(f"{what} would have {len(shape)} axes, more than Caffe's "
                             f"kMaxBlobAxes ({MAX_BLOB_AXES})")
        if any(d < 0 for d in shape):
            raise self.error(f"{what} would have a negative dimension: shape {shape}")
        count = 1
        for d in shape:
            count *= d
        if count > 2 ** 31 - 1:
            raise self.error(f"{what} of shape {shape} has {count} elements, more than Caffe's "
                             f"limit of 2**31 - 1")

    def add_blob(self, shape: Shape, filler=None, requires_grad: bool = True) -> nn.Parameter:
        from .fillers import fill
        shape = tuple(int(s) for s in shape)
        self._check_size(shape, f"parameter blob {len(self.blobs)}")
        count = 1
        for d in shape:
            count *= d
        budget = self.ctx.memory
        if budget is not None and not budget.charge(self.name, count):
            # Over the machine's memory: no storage, so the build can add up the rest and the
            # net is refused (memory.py) instead of allocated.
            t = torch.empty(shape, dtype=torch.float32, device="meta")
        else:
            t = torch.zeros(shape, dtype=torch.float32)
            if filler is not None:
                fill(t, filler, self.ctx.generator, self)
        p = nn.Parameter(t, requires_grad=requires_grad)
        p.lr_mult = 1.0
        p.decay_mult = 1.0
        self.blobs.append(p)
        return p

    def setup(self, bottom_shapes: list[Shape]) -> list[Shape]:
        """Create parameters and return top shapes. Default: every top has the first bottom's shape."""
        return [bottom_shapes[0]] * len(self.param.top)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, type={self.TYPE}"


def load_prototxt_blobs(layer: "Layer", lp) -> None:
    """The ``blobs { }`` of a LayerParameter (field 7) become the layer's initial parameters, as
    Caffe's ``Layer`` constructor copies them in (``blobs_[i]->FromProto``) and its LayerSetUp
    then skips the fillers ("Skipping parameter initialization").  Beyond Caffe, which CHECKs
    some shapes and takes others: the count and each shape must be the layer's own (a 4-D
    legacy shape padded with 1s counts as equal), and every value finite; one line naming the
    layer and the blob otherwise."""
    if not len(lp.blobs) or any(p.is_meta for p in layer.blobs):
        return
    from ..caffe.blobs import blob_to_array
    from ..errors import ModelFileError
    if len(lp.blobs) != len(layer.blobs):
        raise layer.error(f"the prototxt gives {len(lp.blobs)} blobs {{ }} but the layer has "
                          f"{len(layer.blobs)} parameter blobs")
    staged = []
    for j, (blob, p) in enumerate(zip(lp.blobs, layer.blobs)):
        try:
            a = blob_to_array(blob, name=f"blobs {{ }} {j}")
        except ModelFileError as exc:
            raise layer.error(str(exc)) from None
        want, got = tuple(p.shape), tuple(a.shape)
        pad = lambda s: (1,) * (4 - len(s)) + s if len(s) <= 4 else s   # noqa: E731
        if got != want and pad(got) != pad(want):
            raise layer.error(f"blobs {{ }} {j} has shape {got}, the layer's parameter {j} is "
                              f"{want}")
        if not bool(np.isfinite(a).all()):
            raise layer.error(f"blobs {{ }} {j} holds NaN or infinite values")
        staged.append((p, a.reshape(want)))
    with torch.no_grad():
        for p, a in staged:
            p.copy_(torch.from_numpy(a))
