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
        return t.as_subclass(CaffeTensor) if type(t) is torch.Tensor else t

    def __iter__(self):
        return iter(self._blobs)

    def __len__(self):
        return len(self._blobs)

    def __repr__(self):
        return f"BlobView({list(self._blobs)})"
