"""The small types behind posenet_euler.Net's pycaffe-shaped surface: phases, the blob view.

``Net.blobs`` holds :class:`CaffeTensor` objects: torch Tensors whose ``.diff`` is refused, since
torch's ``Tensor.diff`` is a finite difference and Caffe's ``blob.diff`` is a gradient; pycaffe's
numpy blobs are :mod:`posenet_euler.pycaffe`'s.
"""
from __future__ import annotations

import numbers
from collections.abc import Mapping

import torch

from .caffe import caffe_pb2
from .errors import NetError
from .layers.python_layer import BlobError

PHASES = {"TRAIN": caffe_pb2.TRAIN, "TEST": caffe_pb2.TEST}
AUTO_TOP = "(automatic)"   # Caffe's name for the top it adds to a loss layer given none


def phase_name(phase) -> str:
    if isinstance(phase, str):
        up = phase.upper()
        if up not in PHASES:
            raise NetError(f"unknown phase '{phase}' (use TRAIN or TEST)")
        return up
    if isinstance(phase, bool) or int(phase) not in (caffe_pb2.TRAIN, caffe_pb2.TEST):
        raise NetError(f"unknown phase {phase!r} (use TRAIN or TEST, or caffe.TRAIN = 0 / "
                       f"caffe.TEST = 1)")
    return "TRAIN" if int(phase) == caffe_pb2.TRAIN else "TEST"


def phase_in_weights(weights, phase):
    """pycaffe's ``Net(model, caffe.TRAIN)`` passes the phase (an int) where our second argument,
    the weights, goes; ``caffe.TRAIN == 0`` would read as "no weights" and build a TEST net."""
    if isinstance(weights, numbers.Integral) and not isinstance(weights, bool):
        if phase is not None:
            raise NetError(f"Net(model, {weights!r}, phase={phase!r}): the second argument is the "
                           f"weights file; give the phase once")
        return None, phase_name(int(weights))
    return weights, ("TEST" if phase is None else phase)


class CaffeTensor(torch.Tensor):
    """What ``Net.blobs`` holds: a torch Tensor whose ``.diff`` is refused, since torch's
    ``Tensor.diff`` is a finite difference, not Caffe's gradient of the blob."""

    __torch_function__ = torch._C._disabled_torch_function_impl   # results are plain Tensors

    # The view is an alias with its own autograd node, so its own .grad would never be filled:
    # it answers autograd questions for the blob it views (``_blob``, set by BlobView).
    def _target(self) -> torch.Tensor:
        return self.__dict__.get("_blob", self)

    @property
    def grad_fn(self):
        t = self._target()
        return torch.Tensor.grad_fn.__get__(t) if t is not self else super().grad_fn

    @property
    def grad(self):
        t = self._target()
        return torch.Tensor.grad.__get__(t) if t is not self else super().grad

    @property
    def is_leaf(self):
        t = self._target()
        return torch.Tensor.is_leaf.__get__(t) if t is not self else super().is_leaf

    def retain_grad(self):
        t = self._target()
        return torch.Tensor.retain_grad(t) if t is not self else super().retain_grad()

    @property
    def diff(self):
        raise BlobError("Net.blobs holds torch Tensors: .diff would be torch's finite difference, "
                        "not Caffe's blob gradient; use posenet_euler.pycaffe.Net for pycaffe's "
                        "blob.data / blob.diff, or call .retain_grad() before backward and read "
                        ".grad")


class BlobView(Mapping):
    """``Net.blobs``: the last forward's blobs by name (read-only), as :class:`CaffeTensor`."""

    def __init__(self, blobs: Mapping):
        self._blobs = blobs

    def __getitem__(self, name):
        t = self._blobs[name]
        if type(t) is not torch.Tensor:
            return t
        view = t.as_subclass(CaffeTensor)
        view._blob = t
        return view

    def __iter__(self):
        return iter(self._blobs)

    def __len__(self):
        return len(self._blobs)

    def __repr__(self):
        return f"BlobView({list(self._blobs)})"
