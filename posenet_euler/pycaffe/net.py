"""pycaffe's ``caffe.Net`` over posenet_euler's Net (python/caffe/pycaffe.py and _caffe.cpp).

Blobs exist, shaped, once the net is built; ``blob.data`` / ``blob.diff`` are numpy views of the
tensors, so ``net.blobs['data'].data[...] = x`` feeds an Input layer and an array taken from a blob
keeps showing that blob after later forwards (its values are copied into the same memory).
``forward`` / ``backward`` run layers ``start`` .. ``end`` by name (:mod:`.engine`). The CPU is
the only place these blobs live (:func:`posenet_euler.pycaffe.set_mode_gpu`).

Not reproduced: Caffe's automatic Split layers and their blobs (``conv1_relu1_0_split_0``) are not
listed in ``layers`` / ``blobs``; a blob read twice sums its readers' diffs all the same.
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict
from itertools import zip_longest

import numpy as np
import torch

from .. import log
from ..errors import NetError
from ..layers.python_layer import Blob, BlobVec, PythonLayer, _numpy
from ..net import AUTO_TOP, Net as CoreNet, phase_name
from .engine import Engine


class NetBlob(Blob):
    """A net's blob: reads the net's latest values first (a solver may have run its forward)."""

    def __init__(self, net: "Net", name: str, data: torch.Tensor, loss_weight: float = 0.0):
        super().__init__(data)
        self._net, self.name, self.loss_weight = net, name, float(loss_weight)
        self._exported = False

    def data_tensor(self) -> torch.Tensor:
        self._net._sync()
        return self._data

    @property
    def data(self) -> np.ndarray:
        t = self.data_tensor()
        self._exported = True    # an array is out there: later values are copied into it
        return _numpy(t)

    def diff_tensor(self) -> torch.Tensor:
        data = self.data_tensor()
        if self._diff is None or self._diff.shape != data.shape:
            # Caffe's Layer::SetLossWeights: a loss top's diff holds its loss weight.
            self._diff = torch.full(data.shape, self.loss_weight, dtype=data.dtype)
        return self._diff

    def set_data(self, t: torch.Tensor) -> None:
        t = t.detach()
        if t is self._data:
            return
        if self._exported and t.shape == self._data.shape and t.dtype == self._data.dtype:
            self._data.copy_(t)
        else:
            self._data, self._exported = t, False


def _collect(into: dict, batch: dict) -> None:
    for name, value in batch.items():
        if value.ndim:
            into[name].extend(value.copy())
        else:
            into[name].append(value.copy())


class LayerView:
    """What ``net.layers[i]`` is for a built-in layer: ``type`` and ``blobs``."""

    def __init__(self, layer):
        self._layer = layer
        self.blobs = BlobVec(layer)

    @property
    def type(self) -> str:
        return self._layer.TYPE

    def __repr__(self) -> str:
        return f"<Layer {self._layer.name!r} type={self.type}>"


def _index(names: list[str], layer: str, what: str) -> int:
    try:
        return names.index(layer)
    except ValueError:
        raise NetError(f"{what}='{layer}': no such layer (layers: {', '.join(names)})") from None


class Net:
    """``Net(model, phase, level=0, stages=None, weights=None)`` or the deprecated
    ``Net(model, weights, phase)``; ``phase`` is ``caffe.TRAIN`` (0) or ``caffe.TEST`` (1)."""

    def __init__(self, network_file, *args, level: int = 0, stages=None, weights=None,
                 phase=None):
        if len(args) == 2:
            if weights is not None or phase is not None:
                raise TypeError("Net(model, weights, phase) takes no weights= or phase= besides")
            weights, phase = args
            log.warning("DEPRECATION WARNING - deprecated use of Python interface")
            log.warning('Use this instead (with the named "weights" parameter):')
            log.warning(f"Net('{network_file}', {phase}, weights='{weights}')")
        elif len(args) == 1:
            if phase is not None:
                raise TypeError("Net() got the phase twice")
            phase = args[0]
        elif len(args) > 2:
            raise TypeError(f"Net() takes at most 3 positional arguments, got {1 + len(args)}")
        if phase is None:
            raise TypeError("Net() needs a phase: caffe.TRAIN or caffe.TEST")
        from . import _seed
        core = CoreNet(network_file, phase=phase_name(phase), stages=list(stages or ()),
                       level=int(level), seed=_seed())
        if weights is not None:
            core.copy_from(str(weights))
        self._attach(core)

    @classmethod
    def wrap(cls, core: CoreNet) -> "Net":
        """The pycaffe view of an existing posenet_euler Net (a solver's train or test net)."""
        net = cls.__new__(cls)
        net._attach(core)
        return net

    def _attach(self, core: CoreNet) -> None:
        if core.device().type != "cpu":
            raise NetError(f"pycaffe blobs are numpy views of CPU memory; net '{core.name}' is on "
                           f"{core.device()}")
        self._core = core
        weights: dict[str, float] = {}
        for i, tops in enumerate(core.layer_tops):
            for t, w in zip(tops, core._loss_weights[i]):
                weights[t] = w
        self._blobs: "OrderedDict[str, NetBlob]" = OrderedDict()
        for name in core.blob_names:
            shape = core.blob_shapes.get(name, ())
            self._blobs[name] = NetBlob(self, name, torch.zeros(shape), weights.get(name, 0.0))
        dev, dtype = core.device(), core.dtype()
        for i, layer in enumerate(core.layer_list):
            fixed = getattr(layer, "fixed", None) or [None] * len(core.layer_tops[i])
            for j, t in enumerate(core.layer_tops[i]):
                if i in core._input_layers:          # the Input layer's own tensor: one buffer
                    self._blobs[t]._data = layer.value(t, None, dev, dtype)
                elif fixed[j] is not None:           # a constant DummyData top, filled once
                    self._blobs[t]._data = fixed[j]
        self._views = [layer.py if isinstance(layer, PythonLayer) else LayerView(layer)
                       for layer in core.layer_list]
        self._engine = Engine(core, self._blobs)
        self._seen = core._blobs

    def _sync(self) -> None:
        """Take over the blobs of a forward run by the posenet_euler Net itself (a solver step)."""
        raw = self._core._blobs
        if raw is self._seen:
            return
        self._seen = raw
        for name, t in raw.items():
            if name in self._blobs:
                self._blobs[name].set_data(t)
        self._engine.graph = [None] * len(self._engine.graph)

    # -- what pycaffe lists ---------------------------------------------------------------------
    @property
    def blobs(self) -> "OrderedDict[str, NetBlob]":
        return self._blobs

    @property
    def blob_loss_weights(self) -> "OrderedDict[str, float]":
        return OrderedDict((n, b.loss_weight) for n, b in self._blobs.items())

    @property
    def layers(self) -> list:
        return list(self._views)

    @property
    def layer_dict(self) -> OrderedDict:
        return OrderedDict(zip(self._core._layer_names, self._views))

    @property
    def params(self) -> "OrderedDict[str, BlobVec]":
        return OrderedDict((n, v.blobs) for n, v in zip(self._core._layer_names, self._views)
                           if len(v.blobs))

    @property
    def inputs(self) -> list[str]:
        return list(self._core.inputs)

    @property
    def outputs(self) -> list[str]:
        return list(self._core.outputs)

    @property
    def top_names(self) -> OrderedDict:
        return OrderedDict((n, list(t)) for n, t in self._core.top_names.items())

    @property
    def bottom_names(self) -> OrderedDict:
        return OrderedDict((n, list(b)) for n, b in self._core.bottom_names.items())

    # pycaffe's underscored members, which scripts and Caffe's own tests use
    _layer_names = property(lambda self: list(self._core._layer_names))
    _blob_names = property(lambda self: list(self._blobs))
    _blob_loss_weights = property(lambda self: [b.loss_weight for b in self._blobs.values()])
    _inputs = property(lambda self: [list(self._blobs).index(n) for n in self.inputs])
    _outputs = property(lambda self: [list(self._blobs).index(n) for n in self.outputs])
    _blobs_list = property(lambda self: list(self._blobs.values()))

    def _top_ids(self, i: int) -> list[int]:
        names = list(self._blobs)
        return [names.index(t) for t in self._core.layer_tops[i]]

    def _bottom_ids(self, i: int) -> list[int]:
        names = list(self._blobs)
        return [names.index(b) for b in self._core.layer_bottoms[i]]

    @property
    def core(self) -> CoreNet:
        """The posenet_euler Net (an nn.Module) behind this view."""
        return self._core

    # -- running ---------------------------------------------------------------------------------
    def _forward(self, start: int, end: int) -> float:
        self._sync()
        return self._engine.forward(start, end)

    def _backward(self, start: int, end: int) -> None:
        self._sync()
        self._engine.backward(start, end)

    def forward(self, blobs=None, start=None, end=None, **kwargs) -> dict:
        """Set the inputs given as keywords, run layers start..end, return {blob: data}."""
        names = self._layer_names
        start_ind = _index(names, start, "start") if start is not None else 0
        if end is not None:
            end_ind = _index(names, end, "end")
            outputs = set(self.top_names[end] + list(blobs or []))
        else:
            end_ind = len(names) - 1
            outputs = set(self.outputs + list(blobs or []))
        if kwargs:
            if set(kwargs) != set(self.inputs):
                raise NetError(f"Input blob arguments do not match net inputs: got "
                               f"{sorted(kwargs)}, inputs are {self.inputs}")
            for name, value in kwargs.items():
                value = np.asarray(value)
                if value.shape[0] != self._blobs[name].shape[0]:
                    raise NetError(f"Input is not batch sized: '{name}' has {value.shape[0]} "
                                   f"items, the blob takes {self._blobs[name].shape[0]}")
                self._blobs[name].data[...] = value
        self._forward(start_ind, end_ind)
        return {out: self._blobs[out].data for out in outputs}

    def backward(self, diffs=None, start=None, end=None, **kwargs) -> dict:
        """Set the output diffs given as keywords, run layers start down to end, return
        {blob: diff} for the inputs (or ``end``'s bottoms) and ``diffs``."""
        names = self._layer_names
        start_ind = _index(names, start, "start") if start is not None else len(names) - 1
        if end is not None:
            end_ind = _index(names, end, "end")
            outputs = set(self.bottom_names[end] + list(diffs or []))
        else:
            end_ind = 0
            outputs = set(self.inputs + list(diffs or []))
        if kwargs:
            if set(kwargs) != set(self.outputs):
                raise NetError(f"Top diff arguments do not match net outputs: got {sorted(kwargs)}, "
                               f"outputs are {self.outputs}")
            for name, value in kwargs.items():
                value = np.asarray(value)
                if value.shape[0] != self._blobs[name].shape[0]:
                    raise NetError(f"Diff is not batch sized: '{name}' has {value.shape[0]} items, "
                                   f"the blob takes {self._blobs[name].shape[0]}")
                self._blobs[name].diff[...] = value
        self._backward(start_ind, end_ind)
        return {out: self._blobs[out].diff for out in outputs}

    def _batch(self, arrays: dict):
        """pycaffe's Net._batch: batches of the first blob's batch size, the last zero-padded."""
        num = len(next(iter(arrays.values())))
        batch_size = next(iter(self._blobs.values())).shape[0]
        for i in range(0, num - num % batch_size, batch_size):
            yield {name: a[i:i + batch_size] for name, a in arrays.items()}
        rest = num % batch_size
        if rest:
            yield {name: np.concatenate([a[-rest:], np.zeros((batch_size - rest,) + a.shape[1:])])
                   for name, a in arrays.items()}

    def forward_all(self, blobs=None, **kwargs) -> dict:
        """Forward over arrays of any length, batch by batch; {blob: stacked data} (a 0-axis
        blob such as a loss gets one value per batch)."""
        arrays = {k: np.asarray(v) for k, v in kwargs.items()}
        if not arrays:
            return {k: v.copy() for k, v in self.forward(blobs=blobs).items()}
        outs = {o: [] for o in set(self.outputs + list(blobs or []))}
        for batch in self._batch(arrays):
            _collect(outs, self.forward(blobs=blobs, **batch))
        return self._unpad(outs, arrays)

    def forward_backward_all(self, blobs=None, diffs=None, **kwargs):
        """forward then backward per batch; inputs and output diffs given as keywords."""
        arrays = {k: np.asarray(v) for k, v in kwargs.items()}
        outs = {o: [] for o in set(self.outputs + list(blobs or []))}
        grads = {d: [] for d in set(self.inputs + list(diffs or []))}
        fwd = [k for k in self.inputs if k in arrays]
        bwd = [k for k in self.outputs if k in arrays]
        fb = self._batch({k: arrays[k] for k in fwd}) if fwd else iter(())
        bb = self._batch({k: arrays[k] for k in bwd}) if bwd else iter(())
        for f, b in zip_longest(fb, bb, fillvalue={}):
            _collect(outs, self.forward(blobs=blobs, **f))
            _collect(grads, self.backward(diffs=diffs, **b))
        if not arrays:
            return ({o: np.asarray(v) for o, v in outs.items()},
                    {d: np.asarray(v) for d, v in grads.items()})
        return self._unpad(outs, arrays), self._unpad(grads, arrays)

    def _unpad(self, outs: dict, arrays: dict) -> dict:
        """Stack, and drop the padding of the last batch from per-item blobs."""
        n = len(next(iter(arrays.values())))
        bs = next(iter(self._blobs.values())).shape[0]
        total = -(-n // bs) * bs
        out = {}
        for o, v in outs.items():
            a = np.asarray(v)
            out[o] = a[:n] if a.ndim and len(a) == total else a
        return out

    def reshape(self) -> None:
        """Caffe's Net::Reshape: every blob takes the shape its layer gives for the current
        input shapes (the values are not computed; forward does that)."""
        from ..layers.python_layer import Blob as _Blob
        core = self._core
        for i, layer in enumerate(core.layer_list):
            tops = core.layer_tops[i]
            bshapes = [self._blobs[b].shape for b in core.layer_bottoms[i]]
            if i in core._input_layers or layer.IS_DATA_SOURCE:
                continue
            if isinstance(layer, PythonLayer):
                layer._user_call(layer.py.reshape, [_Blob(torch.zeros(s)) for s in bshapes],
                                 layer.tops)
                shapes = [t.shape for t in layer.tops]
            elif bshapes == layer.bottom_shapes:
                shapes = layer.top_shapes
            else:
                ctx = dataclasses.replace(layer.ctx, generator=torch.Generator().manual_seed(0),
                                          memory=None)
                twin = type(layer)(layer.param, bshapes, ctx)
                for j, (p, q) in enumerate(zip(layer.blobs, twin.blobs)):
                    if tuple(p.shape) != tuple(q.shape):
                        raise layer.error(f"cannot reshape to bottoms {bshapes}: parameter {j} "
                                          f"would be {tuple(q.shape)}, the layer's is "
                                          f"{tuple(p.shape)}")
                shapes = twin.top_shapes
            for t, s in zip(tops, shapes):
                blob = self._blobs[t]
                if blob.shape != tuple(s):
                    blob._data, blob._diff, blob._exported = torch.zeros(s), None, False

    # -- weights ---------------------------------------------------------------------------------
    def copy_from(self, path) -> None:
        self._core.copy_from(str(path))

    def share_with(self, other: "Net") -> None:
        """Caffe's ShareTrainedLayersWith: same-named layers here use ``other``'s parameters."""
        from ..solver.nets import share_trained_layers
        share_trained_layers(self._core, other.core if isinstance(other, Net) else other)

    def save(self, path) -> None:
        self._core.save(str(path), fmt="binary")

    def save_hdf5(self, path) -> None:
        self._core.save(str(path), fmt="h5")

    def load_hdf5(self, path) -> None:
        self._core.copy_from(str(path))

    def clear_param_diffs(self) -> None:
        for p in self._core.learnable_params():
            if p.grad is not None:
                p.grad.zero_()

    def set_input_arrays(self, data, labels):
        raise NetError("set_input_arrays needs a MemoryData layer, which posenet-euler does not "
                       "support; use an Input layer and net.blobs[...].data[...] = x")

    def __repr__(self) -> str:
        return f"<pycaffe Net '{self._core.name}' ({self._core.phase}), {len(self._views)} layers>"


__all__ = ["Net", "NetBlob", "LayerView", "AUTO_TOP"]
