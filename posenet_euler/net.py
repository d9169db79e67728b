"""Build a PyTorch graph from a Caffe net definition, in Caffe's own order.

``Net(model, weights=None, phase="TEST", stages=(), level=0)`` mirrors pycaffe: the layers that the
NetState rules keep are set up one after another, blobs are wired by name (a top named like the
bottom at the same index is in place; a blob feeding several layers needs no Split since autograd
sums the gradients), and each parameter receives its ParamSpec's lr_mult / decay_mult.
"""
from __future__ import annotations

import copy
import time
from collections import OrderedDict
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from google.protobuf import text_format
from torch import nn

from . import log
from .caffe import caffe_pb2
from .caffe.io import array_to_blob, read_caffemodel, read_net_param, write_caffemodel
from .errors import ModelFileError, NetError
from .memory import NetMemory
from .layers.base import BuildContext, Layer, layer_class, load_prototxt_blobs
from .net_views import (AUTO_TOP, PHASES, BlobView, CaffeTensor,  # noqa: F401  (re-exported)
                        phase_in_weights, phase_name)


def state_meets_rule(state, rule) -> bool:
    """Caffe's Net::StateMeetsRule."""
    if rule.HasField("phase") and rule.phase != state.phase:
        return False
    if rule.HasField("min_level") and state.level < rule.min_level:
        return False
    if rule.HasField("max_level") and state.level > rule.max_level:
        return False
    stages = set(state.stage)
    if any(s not in stages for s in rule.stage):
        return False
    if any(s in stages for s in rule.not_stage):
        return False
    return True


def filter_layers(net_param, state) -> list:
    """Caffe's Net::FilterNet: the layers whose include/exclude rules keep them in ``state``."""
    kept = []
    for lp in net_param.layer:
        if len(lp.include) and len(lp.exclude):
            raise NetError(f"layer '{lp.name}': specify either include rules or exclude rules, not both")
        included = len(lp.include) == 0
        if any(state_meets_rule(state, r) for r in lp.exclude):
            included = False
        if any(state_meets_rule(state, r) for r in lp.include):
            included = True
        if included:
            kept.append(lp)
    return kept


def _source_path(model) -> str | None:
    """The prototxt file behind ``model``, when it is a path rather than text or a message."""
    if isinstance(model, Path) or (isinstance(model, str) and "\n" not in model and "{" not in model):
        try:
            return str(model) if Path(model).is_file() else None
        except OSError:
            return None
    return None


def _empty_net_message(net_param, state, source) -> str:
    """Why a net has no layer to run.  Caffe builds such a net and trains or times nothing; a
    net without layers is never what was meant, so it is an error naming the net and the rule."""
    where = f" ({source})" if source else ""
    name = f"net '{net_param.name}'{where}" if net_param.name else f"the net{where}"
    if not len(net_param.layer):
        return f"{name} has no layers; there is nothing to run"
    lp = net_param.layer[0]
    rules = [("include", r) for r in lp.include] + [("exclude", r) for r in lp.exclude]
    why = "; ".join(f"{kind} {{ {text_format.MessageToString(r, as_one_line=True)} }}"
                    for kind, r in rules[:2])
    stages = ", ".join(state.stage) or "none"
    return (f"{name}: its include/exclude rules remove all {len(net_param.layer)} layers in phase "
            f"{phase_name(state.phase)} (stages: {stages}, level {state.level}); the first, "
            f"'{lp.name}', has {why}")


def _names(names: list[str], shown: int = 4) -> str:
    """'a', 'b', 'c' and 9 more: layer names for a one-line message."""
    if not names:
        return "no layers with parameters"
    head = ", ".join(f"'{n}'" for n in names[:shown])
    return head + (f" and {len(names) - shown} more" if len(names) > shown else "")


def _legacy_equal(a: tuple, b: tuple) -> bool:
    """Caffe accepts a blob whose shape equals the target's after padding both to 4-D with leading 1s."""
    if a == b:
        return True
    if len(a) > 4 or len(b) > 4:
        return False
    return (1,) * (4 - len(a)) + tuple(a) == (1,) * (4 - len(b)) + tuple(b)


class Net(nn.Module):
    """A Caffe net as an ``nn.Module``.

    ``model`` is a prototxt path, prototxt text or a parsed ``NetParameter`` (then ``source``
    names the file it was read from, for errors; the solver passes the message it already parsed
    and merged the NetState into, so no file is read twice); ``weights`` an optional
    ``.caffemodel`` / ``.caffemodel.h5`` loaded with :meth:`copy_from`.
    """

    def __init__(self, model, weights=None, phase=None, stages: Iterable[str] = (), level: int = 0,
                 *, seed: int = 0, root: str | Path | None = None, rank: int = 0, world_size: int = 1,
                 source: str | None = None):
        super().__init__()
        weights, phase = phase_in_weights(weights, phase)
        source = str(source) if source else _source_path(model)
        net_param = read_net_param(model, source_name=source)
        self.phase = phase_name(phase)
        state = caffe_pb2.NetState()
        state.CopyFrom(net_param.state)
        state.phase = PHASES[self.phase]
        state.level = level or state.level
        state.stage.extend(s for s in stages if s not in state.stage)
        self.state = state
        self.name = net_param.name
        self.source = source
        gen = torch.Generator().manual_seed(int(seed))
        self.ctx = BuildContext(phase=self.phase, source=source, root=Path(root or Path.cwd()),
                                generator=gen, seed=int(seed), rank=rank, world_size=world_size,
                                memory=NetMemory())
        self.net_param = net_param
        kept = filter_layers(net_param, state)
        if not kept:
            raise NetError(_empty_net_message(net_param, state, source))
        try:
            self._build(kept)
        except (NetError, RuntimeError, NotImplementedError):
            if self.ctx.memory.over:      # a layer that cannot set up on meta tensors
                raise NetError(self.ctx.memory.message(source)) from None
            raise
        if self.ctx.memory.over:
            raise NetError(self.ctx.memory.message(source))
        self.blobs = OrderedDict()
        self.loss: torch.Tensor | None = None
        if weights:
            for w in str(weights).split(","):
                self.copy_from(w)

    # -- building -------------------------------------------------------------------------------
    def _build(self, layer_params) -> None:
        shapes: dict[str, tuple] = {}
        available: "OrderedDict[str, None]" = OrderedDict()
        shared: dict[str, tuple[str, int, nn.Parameter]] = {}
        self.layer_list = nn.ModuleList()
        self._layer_names: list[str] = []
        self.bottom_names: "OrderedDict[str, list[str]]" = OrderedDict()
        self.top_names: "OrderedDict[str, list[str]]" = OrderedDict()
        self.layer_bottoms: list[list[str]] = []
        self.layer_tops: list[list[str]] = []
        self._loss_weights: list[list[float]] = []
        self._detach: list[list[bool]] = []
        self.blob_names: list[str] = []
        self.inputs: list[str] = []
        self._input_layers: set[int] = set()
        seen_names: set[str] = set()
        for lp in layer_params:
            lp = copy.deepcopy(lp)
            if not lp.HasField("phase"):
                lp.phase = PHASES[self.phase]
            where = f" in {self.source}" if self.source else ""
            if lp.name in seen_names:
                # Caffe accepts it (BVLC's mnist_autoencoder has two 'loss' layers); by name
                # (layer_dict, params, copy_from) the later layer is found, as Caffe's index.
                log.warning(f"layer name '{lp.name}'{where} is used twice; by name the later "
                            f"layer is found, as in Caffe")
            seen_names.add(lp.name)
            cls = layer_class(lp.type, lp.name)
            if cls.IS_LOSS and not len(lp.top):
                lp.top.append(AUTO_TOP)    # Caffe's AutoTopBlobs: a loss top no layer can read
            bottom_shapes = []
            for i, b in enumerate(lp.bottom):
                if b not in shapes:
                    raise NetError(f"layer '{lp.name}' (type {lp.type}){where}: unknown bottom blob "
                                   f"'{b}' (bottom index {i}); no earlier layer produces it")
                bottom_shapes.append(shapes[b])
                available.pop(b, None)
            for i, t in enumerate(lp.top):
                in_place = i < len(lp.bottom) and lp.bottom[i] == t
                if t in shapes and not in_place:
                    raise NetError(f"layer '{lp.name}' (type {lp.type}){where}: top blob '{t}' is "
                                   f"produced by multiple sources")
            layer = cls(lp, bottom_shapes, self.ctx)
            load_prototxt_blobs(layer, lp)
            for t, s in zip(lp.top, layer.top_shapes):
                if t == AUTO_TOP:
                    self.blob_names.append(t)
                    continue
                if t not in shapes:
                    self.blob_names.append(t)
                    self.ctx.memory.charge(lp.name, int(np.prod(s, dtype=np.int64)))
                shapes[t] = s
                available[t] = None
            self._set_param_specs(layer, lp, shared)
            self._loss_weights.append(self._loss_weights_for(layer, lp))
            pd = list(lp.propagate_down)
            if pd and len(pd) != len(lp.bottom):
                raise layer.error("propagate_down must be unspecified or given once per bottom")
            self._detach.append([not p for p in pd] if pd else [False] * len(lp.bottom))
            if lp.type == "Input":
                self._input_layers.add(len(self.layer_list))
                self.inputs.extend(lp.top)
            self.layer_list.append(layer)
            self._layer_names.append(lp.name)
            self.bottom_names[lp.name] = list(lp.bottom)
            self.top_names[lp.name] = list(lp.top)
            self.layer_bottoms.append(list(lp.bottom))   # by index: names may repeat (Caffe)
            self.layer_tops.append(list(lp.top))
        # Caffe keeps the still-unconsumed blobs in a std::set, so outputs come in name order; log
        # lines number them ("Train net output #0") in that order.
        self.outputs: list[str] = sorted(available)
        self.blob_shapes = shapes

    def _set_param_specs(self, layer: Layer, lp, shared) -> None:
        if len(lp.param) > len(layer.blobs):
            raise layer.error(f"{len(lp.param)} param specs given but the layer has "
                              f"{len(layer.blobs)} parameter blobs")
        for i in range(len(layer.blobs)):
            p = layer.blobs[i]
            spec = lp.param[i] if i < len(lp.param) else None
            if spec is not None:
                p.lr_mult = float(spec.lr_mult)
                p.decay_mult = float(spec.decay_mult)
                if spec.name:
                    if spec.name in shared:
                        owner, idx, q = shared[spec.name]
                        if tuple(q.shape) != tuple(p.shape):
                            raise layer.error(
                                f"shared parameter '{spec.name}' has shape {tuple(p.shape)} here but "
                                f"{tuple(q.shape)} in layer '{owner}' (blob {idx})")
                        layer.blobs[i] = q  # one tensor, as Caffe's ShareData/ShareDiff
                    else:
                        shared[spec.name] = (layer.name, i, p)

    @staticmethod
    def _loss_weights_for(layer: Layer, lp) -> list[float]:
        n = len(lp.top)
        if len(lp.loss_weight):
            if len(lp.loss_weight) != n:
                raise layer.error("loss_weight must be unspecified or specified once per top blob")
            return [float(w) for w in lp.loss_weight]
        return ([1.0] + [0.0] * (n - 1)) if (layer.IS_LOSS and n) else [0.0] * n

    # -- pycaffe-shaped views ------------------------------------------------------------------
    @property
    def blobs(self) -> BlobView:
        """The last forward's blobs by name (an in-place top holds its last value)."""
        return BlobView(self._blobs)

    @blobs.setter
    def blobs(self, value) -> None:
        self._blobs = value

    @property
    def layers(self) -> list[Layer]:
        return list(self.layer_list)

    @property
    def layer_names(self) -> list[str]:
        return list(self._layer_names)

    @property
    def layer_dict(self) -> "OrderedDict[str, Layer]":
        return OrderedDict(zip(self._layer_names, self.layer_list))

    @property
    def params(self) -> "OrderedDict[str, list[nn.Parameter]]":
        return OrderedDict((n, list(l.blobs)) for n, l in zip(self._layer_names, self.layer_list)
                           if len(l.blobs))

    def learnable_params(self) -> list[nn.Parameter]:
        """Unique parameters in Caffe's order (a shared blob counts once, where first seen)."""
        seen, out = set(), []
        for l in self.layer_list:
            for p in l.blobs:
                if id(p) not in seen:
                    seen.add(id(p))
                    out.append(p)
        return out

    def device(self) -> torch.device:
        for p in self.parameters():
            return p.device
        for b in self.buffers():
            return b.device
        return torch.device("cpu")

    def dtype(self) -> torch.dtype:
        for p in self.parameters():
            return p.dtype
        return torch.float32

    # -- running ---------------------------------------------------------------------------------
    def forward(self, **inputs) -> "OrderedDict[str, torch.Tensor]":
        """Run every layer once; returns the output blobs (those no layer consumes)."""
        return self.run_layers(inputs)

    def run_layers(self, inputs: Mapping, times: "dict[str, float] | None" = None
                   ) -> "OrderedDict[str, torch.Tensor]":
        """The body of :meth:`forward` (Caffe's Net::ForwardFromTo over every layer). With
        ``times``, each layer's seconds are added to ``times[name]`` (``posenet-euler time``
        measures this same loop), the device synchronised around each layer."""
        dev, dtype = self.device(), self.dtype()
        unknown = set(inputs) - set(self.inputs)
        if unknown:
            raise NetError(f"forward() got values for {sorted(unknown)}, which are not input blobs of "
                           f"net '{self.name}' (inputs: {self.inputs})")
        # Drop the previous pass's blobs first, so two iterations' activations never coexist.
        self.blobs, self.loss = OrderedDict(), None
        blobs: "OrderedDict[str, torch.Tensor]" = OrderedDict()
        loss = None
        sync = dev.type == "cuda" and times is not None
        for idx, layer in enumerate(self.layer_list):
            lp_name = self._layer_names[idx]
            if times is not None:
                if sync:
                    torch.cuda.synchronize(dev)
                t0 = time.perf_counter()
            if idx in self._input_layers:
                tops = [layer.value(t, inputs.get(t), dev, dtype) for t in self.layer_tops[idx]]
            else:
                bottoms = []
                for b, det in zip(self.layer_bottoms[idx], self._detach[idx]):
                    t = blobs[b]
                    bottoms.append(t.detach() if det else t)
                tops = layer(*bottoms)
                if isinstance(tops, torch.Tensor):
                    tops = (tops,)
                if layer.IS_DATA_SOURCE:
                    tops = [t.to(dev, non_blocking=True) for t in tops]
                    if dtype != torch.float32:
                        tops = [t.to(dtype) for t in tops]
            if times is not None:
                if sync:
                    torch.cuda.synchronize(dev)
                times[lp_name] += time.perf_counter() - t0
            for name, t, w in zip(self.layer_tops[idx], tops, self._loss_weights[idx]):
                blobs[name] = t
                if w:
                    term = w * t.sum()
                    loss = term if loss is None else loss + term
        self.blobs = blobs
        self.loss = loss
        return OrderedDict((o, blobs[o]) for o in self.outputs)

    def backward(self) -> None:
        """Backpropagate the weighted loss of the last forward (Caffe's Net::Backward)."""
        if self.loss is None:
            raise NetError(f"net '{self.name}' has no loss to backpropagate (no loss_weight != 0)")
        self.loss.backward()

    def loss_outputs(self) -> "OrderedDict[str, tuple[torch.Tensor, float]]":
        """Each output blob of the last forward with its loss weight, for Caffe-style log lines."""
        out = OrderedDict()
        for idx, name in enumerate(self._layer_names):
            for t, w in zip(self.layer_tops[idx], self._loss_weights[idx]):
                if t in self.outputs:
                    out[t] = (self.blobs[t], w)
        return out

    # -- weights ---------------------------------------------------------------------------------
    def copy_from(self, path) -> dict:
        """Caffe's CopyTrainedLayersFrom: fill layers by name; all checks pass before anything is set.

        Source layers this net lacks are logged as Caffe logs them ("Ignoring source layer X").
        Beyond Caffe, which would leave the net at its fillers without a word: a file sharing no
        layer with parameters with this net is an error (the weights of another net), and so is
        a blob holding NaN or infinity (named by layer and blob).  Every caller (``train
        --weights``, ``test``, ``eval``, resuming a snapshot) gets the same rule.

        Returns ``{"loaded": [...], "skipped": [...], "missing": [...]}``: source layers copied, source
        layers absent from this net, and net layers with parameters that the file does not have.
        """
        source = read_caffemodel(path)
        by_name = self.layer_dict
        staged, loaded, skipped = [], [], []
        for lname, arrays in source.items():
            layer = by_name.get(lname)
            if layer is None or not len(arrays):
                if layer is None:
                    skipped.append(lname)
                continue
            if len(arrays) != len(layer.blobs):
                raise ModelFileError(
                    f"{path}: incompatible number of blobs for layer '{lname}': file has {len(arrays)}, "
                    f"net has {len(layer.blobs)}")
            for j, (a, p) in enumerate(zip(arrays, layer.blobs)):
                if not _legacy_equal(tuple(a.shape), tuple(p.shape)):
                    raise ModelFileError(
                        f"{path}: cannot copy param {j} of layer '{lname}': shape mismatch, file has "
                        f"{tuple(a.shape)}, net has {tuple(p.shape)}. Rename the layer to learn it from "
                        f"scratch instead")
                a = np.asarray(a, dtype=np.float32)
                bad = int(a.size - np.count_nonzero(np.isfinite(a)))
                if bad:
                    raise ModelFileError(
                        f"{path}: layer '{lname}' blob {j} holds {bad} non-finite value(s) (NaN or "
                        f"infinity) of {a.size}; refusing to load them, nothing was loaded")
                staged.append((p, a.reshape(tuple(p.shape))))
            loaded.append(lname)
        for lname in skipped:
            log.info(f"Ignoring source layer {lname}")
        with_params = [n for n, l in by_name.items() if len(l.blobs)]
        if with_params and not loaded:
            have = [n for n, a in source.items() if len(a)]
            raise ModelFileError(
                f"{path}: shares no layer with parameters with net '{self.name}': the file has "
                f"{_names(have)}, the net {_names(with_params)}; are these the weights of another "
                f"net? (nothing was loaded)")
        with torch.no_grad():
            for p, a in staged:
                p.copy_(torch.from_numpy(a))
        missing = [n for n in with_params if n not in source]
        return {"loaded": loaded, "skipped": skipped, "missing": missing}

    def to_proto(self):
        """A NetParameter of the filtered net with every layer's blobs (Caffe's Net::ToProto)."""
        out = caffe_pb2.NetParameter()
        out.name = self.name
        for layer in self.layer_list:
            lp = out.layer.add()
            lp.CopyFrom(layer.param)
            if AUTO_TOP in lp.top:
                del lp.top[:]
            del lp.blobs[:]
            for p in layer.blobs:
                lp.blobs.append(array_to_blob(p.detach().cpu().numpy()))
        return out

    def save(self, path, fmt: str | None = None) -> None:
        """Write the weights as a binary ``.caffemodel`` (Caffe reads it) or HDF5 for ``.h5`` paths."""
        fmt = fmt or ("h5" if str(path).endswith(".h5") else "binary")
        write_caffemodel(path, self.to_proto(), format=fmt)
