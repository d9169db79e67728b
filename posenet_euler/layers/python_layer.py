"""Caffe's ``Python`` layer, and the Blob that pycaffe code sees.

A layer ``type: "Python"`` with ``python_param { module: "m" layer: "C" param_str: "..." }`` imports
module ``m`` from ``sys.path`` only, as Caffe's PythonLayer does (PYTHONPATH, or ``--python-path DIR``
on the commands, is the opt-in; the prototxt's folder is never searched, so a downloaded
prototxt cannot bring code that runs),
builds ``C(layer_param)`` (a subclass of :class:`Layer`, pycaffe's ``caffe.Layer``), sets its
``param_str``, ``phase`` (0 TRAIN, 1 TEST) and ``blobs``, then calls ``setup(bottom, top)`` and
``reshape(bottom, top)`` once at build time (caffe::PythonLayer::LayerSetUp, Layer::SetUp), and
``reshape`` + ``forward(bottom, top)`` on every forward (Layer::Forward) and ``backward(top,
propagate_down, bottom)`` on every backward, over lists of :class:`Blob`. The same layer works in
``posenet_euler.Net`` (through an autograd Function) and in ``posenet_euler.pycaffe.Net``.

Its parameters (``self.blobs.add_blob(*shape)``) are the torch layer's parameters: saved, loaded,
shared and updated like any other. As in Caffe, ``backward`` writes their gradient straight into
``self.blobs[i].diff`` (the parameter's ``.grad``).
"""
from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

import numpy as np
import torch

from ..errors import NetError
from ..inputs import human_size
from ..memory import machine_memory
from .base import MAX_BLOB_AXES
from .base import Layer as TorchLayer
from .base import register


class BlobError(NetError, AttributeError):
    """A Blob used in a way Caffe's Blob does not allow (AttributeError so hasattr() works)."""


class PythonLayerError(NetError, RuntimeError):
    """A Python layer that cannot be imported or whose code raised (RuntimeError, as pycaffe)."""


def _numpy(t: torch.Tensor) -> np.ndarray:
    if t.device.type != "cpu":
        raise BlobError(f"a blob on {t.device} has no numpy view; pycaffe blobs live on the CPU")
    return t.detach().numpy()


def legacy_dim(shape, index: int) -> int:
    """Caffe's Blob::LegacyShape: num/channels/height/width of a blob of at most 4 axes."""
    if len(shape) > 4:
        raise BlobError(f"num/channels/height/width need a blob of at most 4 axes, not {shape}")
    return int(shape[index]) if index < len(shape) else 1


class Blob:
    """Caffe's Blob as pycaffe shows it: ``data`` and ``diff`` are float32 numpy arrays sharing
    memory with the tensors behind them, so ``blob.data[...] = x`` writes the blob."""

    def __init__(self, data: torch.Tensor | None = None, diff: torch.Tensor | None = None):
        self._data = torch.zeros((), dtype=torch.float32) if data is None else data
        self._diff = diff

    # -- the tensors (subclasses override these two) ------------------------------------------
    def data_tensor(self) -> torch.Tensor:
        return self._data

    def diff_tensor(self) -> torch.Tensor:
        data = self.data_tensor()
        if self._diff is None or self._diff.shape != data.shape:
            self._diff = torch.zeros_like(data.detach())
        return self._diff

    # -- pycaffe's Blob ---------------------------------------------------------------------
    @property
    def data(self) -> np.ndarray:
        return _numpy(self.data_tensor())

    @property
    def diff(self) -> np.ndarray:
        return _numpy(self.diff_tensor())

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.data_tensor().shape)

    @property
    def count(self) -> int:
        return int(self.data_tensor().numel())

    num = property(lambda self: legacy_dim(self.shape, 0))
    channels = property(lambda self: legacy_dim(self.shape, 1))
    height = property(lambda self: legacy_dim(self.shape, 2))
    width = property(lambda self: legacy_dim(self.shape, 3))

    def reshape(self, *shape) -> None:
        """Caffe's Blob::Reshape: the same count keeps the values, another count starts at 0."""
        if len(shape) == 1 and isinstance(shape[0], (tuple, list)):
            shape = tuple(shape[0])
        try:
            shape = tuple(int(d) for d in shape)
        except (TypeError, ValueError):
            raise BlobError(f"Blob.reshape takes integers, got {shape!r}") from None
        if any(d < 0 for d in shape):
            raise BlobError(f"Blob.reshape: negative dimension in {shape}")
        # Caffe's Blob::Reshape CHECKs: at most kMaxBlobAxes axes and INT_MAX values; beyond
        # Caffe, the values (data and diff, float32) must fit in this machine's memory.
        if len(shape) > MAX_BLOB_AXES:
            raise BlobError(f"Blob.reshape: {len(shape)} axes, more than Caffe's kMaxBlobAxes "
                            f"({MAX_BLOB_AXES})")
        count = int(np.prod(shape, dtype=object)) if shape else 1
        if count > 2 ** 31 - 1:
            raise BlobError(f"Blob.reshape{shape}: {count} values, more than Caffe's limit of "
                            f"2**31 - 1")
        avail, what = machine_memory()
        if count * 8 > avail and count != self._data.numel():
            raise BlobError(f"Blob.reshape{shape}: {count} float32 values need "
                            f"{human_size(count * 8)} with their diff, more than the "
                            f"{human_size(avail)} this machine has ({what})")
        self._reshape(shape)

    def _reshape(self, shape) -> None:
        old = self._data
        if old.numel() == int(np.prod(shape, dtype=np.int64)):
            self._data = old.reshape(shape)
        else:
            self._data = torch.zeros(shape, dtype=torch.float32, device=old.device)
        self._diff = None

    def __repr__(self) -> str:
        return f"<Blob shape={self.shape}>"


class ParamBlob(Blob):
    """A layer parameter: ``data`` is the nn.Parameter, ``diff`` its ``.grad`` (made on demand)."""

    def __init__(self, param: torch.nn.Parameter):
        super().__init__()
        self.param = param

    def data_tensor(self) -> torch.Tensor:
        return self.param.detach()

    def diff_tensor(self) -> torch.Tensor:
        p = self.param
        if p.grad is None:
            p.grad = torch.zeros_like(p.detach())
        return p.grad

    def _reshape(self, shape) -> None:
        raise BlobError(f"cannot reshape a parameter blob of shape {self.shape}")


class BlobVec:
    """pycaffe's BlobVec over a torch layer's parameters: indexable, and ``add_blob(*shape)`` for
    Python layers. It reads the layer each time, so weights shared later are seen."""

    def __init__(self, layer: TorchLayer):
        self._layer = layer

    def __len__(self) -> int:
        return len(self._layer.blobs)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [ParamBlob(p) for p in list(self._layer.blobs)[i]]
        return ParamBlob(self._layer.blobs[i])

    def __iter__(self):
        return (ParamBlob(p) for p in self._layer.blobs)

    def add_blob(self, *shape) -> None:
        if len(shape) == 1 and isinstance(shape[0], (tuple, list)):
            shape = tuple(shape[0])
        self._layer.add_blob(tuple(int(d) for d in shape))

    def __repr__(self) -> str:
        return f"<BlobVec of {len(self)} blobs>"


class Layer:
    """pycaffe's ``caffe.Layer``: subclass it and override setup, reshape, forward, backward.

    Each receives lists of :class:`Blob`; ``self.param_str``, ``self.phase`` and ``self.blobs``
    are set before ``setup`` is called.
    """

    type = "Python"

    def __init__(self, layer_param=None):
        self.layer_param = layer_param

    def setup(self, bottom, top):
        pass

    def reshape(self, bottom, top):
        pass

    def forward(self, bottom, top):
        pass

    def backward(self, top, propagate_down, bottom):
        pass


_ASKED: list[str] = []          # folders given with --python-path (for the error message)


def allow_python_path(folders) -> None:
    """Put ``folders`` (``--python-path``) first on ``sys.path``, as PYTHONPATH would."""
    for folder in reversed(list(folders or ())):
        path = Path(folder)
        if not path.is_dir():
            raise PythonLayerError(f"--python-path {folder}: not a folder")
        text = str(path.resolve())
        if text not in sys.path:
            sys.path.insert(0, text)
        _ASKED.insert(0, text)


def _searched() -> str:
    env = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    own = [p for p in sys.path if p not in env and p not in _ASKED]
    parts = [f"--python-path {', '.join(_ASKED)}"] if _ASKED else []
    parts.append(f"PYTHONPATH {', '.join(env)}" if env else "PYTHONPATH (unset)")
    parts.append(f"{len(own)} other sys.path entries (the standard library, site-packages)")
    return "; ".join(parts)


def _import(layer: TorchLayer, module: str):
    """``importlib.import_module(module)`` over ``sys.path`` as it is (Caffe's
    ``bp::import(module)``), never the prototxt's folder."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        top = module.split(".")[0]
        if exc.name not in (module, top):
            raise PythonLayerError(f"layer '{layer.name}' (type Python): python_param.module "
                                   f"'{module}' cannot be imported: {exc}") from exc
        beside = ""
        if layer.ctx.source:
            folder = Path(layer.ctx.source).resolve().parent
            if (folder / f"{top}.py").is_file() or (folder / top / "__init__.py").is_file():
                beside = (f"; one sits beside {layer.ctx.source}, which is not searched: pass "
                          f"--python-path {folder} (or put it on PYTHONPATH) if you trust it")
        raise PythonLayerError(
            f"layer '{layer.name}' (type Python): no module '{module}' on sys.path (looked in "
            f"{_searched()}){beside or '; pass --python-path DIR or set PYTHONPATH, as Caffe needs'}"
        ) from None


class _Call(torch.autograd.Function):
    """forward/backward of one Python layer call over CPU numpy views."""

    @staticmethod
    def forward(ctx, layer: "PythonLayer", n_bottom: int, *args):
        # args: the bottoms, then the layer's parameters. The parameters are inputs only so that
        # autograd runs this backward when they need a gradient (even if no bottom does); their
        # gradient is written by the Python code itself, into .diff (= .grad), as in Caffe.
        bottoms = args[:n_bottom]
        ctx.layer, ctx.n_params = layer, len(args) - n_bottom
        ctx.bottoms = [b.detach() for b in bottoms]
        tops = layer.run_forward(ctx.bottoms)
        ctx.tops = [t.detach() for t in tops]
        return tuple(tops)

    @staticmethod
    def backward(ctx, *grads):
        needs = ctx.needs_input_grad[2:2 + len(ctx.bottoms)]
        diffs = ctx.layer.run_backward(ctx.bottoms, ctx.tops, grads, needs)
        return (None, None, *diffs, *([None] * ctx.n_params))


@register("Python")
class PythonLayer(TorchLayer):
    NUM_BOTTOM = (0, None)
    NUM_TOP = (0, None)

    def setup(self, bottom_shapes):
        pp = self.param.python_param
        if not pp.module or not pp.layer:
            raise PythonLayerError(f"layer '{self.name}' (type Python): python_param needs both "
                                   f"module and layer")
        cls = getattr(_import(self, pp.module), pp.layer, None)
        if not isinstance(cls, type):
            raise PythonLayerError(f"layer '{self.name}' (type Python): module '{pp.module}' has "
                                   f"no class '{pp.layer}'")
        self.where = f"{pp.module}.{pp.layer}"
        py = self._user_call(cls, self.param)
        py.param_str = pp.param_str
        py.phase = 0 if self.phase == "TRAIN" else 1
        py.blobs = BlobVec(self)
        self.py = py
        bottoms = [Blob(torch.zeros(s, dtype=torch.float32)) for s in bottom_shapes]
        self.tops = [Blob() for _ in self.param.top]
        self._user_call(py.setup, bottoms, self.tops)
        self._user_call(py.reshape, bottoms, self.tops)
        return [t.shape for t in self.tops]

    def _user_call(self, fn, *args):
        try:
            return fn(*args)
        except PythonLayerError:
            raise
        except Exception as exc:
            name = getattr(fn, "__name__", "?")
            where = getattr(self, "where", "?")
            raise PythonLayerError(f"layer '{self.name}' (type Python, {where}): {name} raised "
                                   f"{type(exc).__name__}: {exc}") from exc

    def run_forward(self, bottoms: list[torch.Tensor]) -> list[torch.Tensor]:
        """Caffe's Layer::Forward: Reshape, then Forward; the tops are copied out of the blobs
        (which keep their shape and values for the next call, as Caffe's top blobs do)."""
        devices = [b.device for b in bottoms]
        blobs = [Blob(b.to("cpu", torch.float32).contiguous()) for b in bottoms]
        self._user_call(self.py.reshape, blobs, self.tops)
        self._user_call(self.py.forward, blobs, self.tops)
        dev = devices[0] if devices else self.device_hint()
        return [t.data_tensor().clone().to(dev) for t in self.tops]

    def run_backward(self, bottoms, tops, grads, needs) -> list[torch.Tensor | None]:
        top_blobs = [Blob(t.to("cpu", torch.float32).contiguous(),
                          torch.zeros_like(t, device="cpu") if g is None
                          else g.to("cpu", torch.float32).contiguous().clone())
                     for t, g in zip(tops, grads)]
        bottom_blobs = [Blob(b.to("cpu", torch.float32).contiguous()) for b in bottoms]
        self._user_call(self.py.backward, top_blobs, list(needs), bottom_blobs)
        return [bb.diff_tensor().to(b.device) if need else None
                for bb, b, need in zip(bottom_blobs, bottoms, needs)]

    def device_hint(self) -> torch.device:
        for p in self.blobs:
            return p.device
        return torch.device("cpu")

    def forward(self, *bottoms):
        return _Call.apply(self, len(bottoms), *bottoms, *self.blobs)
