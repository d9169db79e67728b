"""A drop-in for pycaffe's ``caffe`` module over posenet_euler's Net and solvers.

    import posenet_euler.pycaffe as caffe
    net = caffe.Net("deploy.prototxt", caffe.TEST, weights="w.caffemodel")
    net.blobs["data"].data[...] = images      # numpy views, as in pycaffe
    out = net.forward()

``python -m posenet_euler.pycaffe SCRIPT [ARGS]`` runs an unchanged pycaffe script with ``caffe``,
``caffe.io``, ``caffe.proto(.caffe_pb2)`` and ``caffe.net_spec`` bound to this package
(:mod:`.__main__`). Module level as caffe/__init__.py: TRAIN, TEST, set_mode_cpu/gpu, set_device,
set_random_seed, Net, the solvers, get_solver, Layer (Python layers), io, proto, layers (L),
params (P), NetSpec, to_proto, layer_type_list, init_log, log, Timer, Classifier, Detector,
coord_map; ``caffe.draw`` is imported on its own, as in Caffe (it needs pydot).
"""
from __future__ import annotations

import time as _time

from .. import log as _log
from ..caffe import caffe_pb2 as _pb2
from ..layers.base import known_types as _known_types
from ..layers.python_layer import Blob, Layer
from . import coord_map, io, net_spec, proto
from .classifier import Classifier
from .detector import Detector
from .net import Net
from .net_spec import NetSpec, layers, params, to_proto
from .solver import (AdaDeltaSolver, AdaGradSolver, AdamSolver, NesterovSolver, RMSPropSolver,
                     SGDSolver, get_solver)

TRAIN = _pb2.TRAIN
TEST = _pb2.TEST
__version__ = "1.0.0"     # the Caffe release whose behaviour this mirrors

_state = {"mode": "CPU", "device": 0, "seed": 0, "warned": False}


def _seed() -> int:
    return _state["seed"]


def set_mode_cpu() -> None:
    _state["mode"] = "CPU"


def set_mode_gpu() -> None:
    """Caffe's GPU mode. pycaffe's blobs are numpy views of host memory, so these nets stay on
    the CPU: without CUDA that is the only choice; with it, run posenet_euler.Net(...).to("cuda")
    or the command line's --gpu for GPU work. Says so once."""
    import torch
    _state["mode"] = "GPU"
    if not _state["warned"]:
        _state["warned"] = True
        if torch.cuda.is_available():
            _log.warning("set_mode_gpu: posenet_euler.pycaffe keeps its nets on the CPU (its "
                         "blobs are numpy views of host memory); use posenet_euler.Net(...)"
                         ".to('cuda') or --gpu for GPU runs")
        else:
            _log.warning("set_mode_gpu: CUDA is not available; running on the CPU")


def set_device(device_id: int) -> None:
    _state["device"] = int(device_id)


def mode() -> str:
    """"CPU" or "GPU", as last set (the nets run on the CPU either way)."""
    return _state["mode"]


def set_random_seed(seed: int) -> None:
    """Seeds the fillers and the Dropout / DummyData streams of nets built from now on."""
    import torch
    _state["seed"] = int(seed)
    torch.manual_seed(int(seed))


def layer_type_list() -> list[str]:
    return _known_types()


def init_log(*args) -> None:
    """Caffe's glog set-up; our log needs none."""


def log(message: str) -> None:
    _log.info(str(message))


class Timer:
    """caffe.Timer: start(), stop(), ms."""

    def __init__(self):
        self._t0, self.ms = None, 0.0

    def start(self) -> None:
        self._t0 = _time.perf_counter()

    def stop(self) -> None:
        if self._t0 is not None:
            self.ms = (_time.perf_counter() - self._t0) * 1000.0


__all__ = ["TRAIN", "TEST", "Net", "Blob", "Layer", "SGDSolver", "NesterovSolver", "AdaGradSolver",
           "RMSPropSolver", "AdaDeltaSolver", "AdamSolver", "get_solver", "set_mode_cpu",
           "set_mode_gpu", "set_device", "set_random_seed", "layer_type_list", "init_log", "log",
           "Timer", "io", "proto", "net_spec", "layers", "params", "NetSpec", "to_proto",
           "Classifier", "Detector", "coord_map",
           "__version__"]
