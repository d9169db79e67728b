"""The ONNX graph one Caffe net becomes: value names, initializers, nodes, the converter registry.

Caffe names blobs, and an in-place layer (``ReLU`` with top == bottom) writes a blob again; ONNX
names each value once. :class:`Graph` gives every write of a blob its own value name and keeps the
plain Caffe name for the last write, so the graph's outputs are named as in the prototxt.

A converter is ``fn(g, layer, bottoms, tops)``: ``layer`` is the built
:class:`~posenet_euler.layers.base.Layer` (its parsed parameters, its blobs, its bottom and top
shapes at the export batch size), ``bottoms`` the ONNX value names it reads, ``tops`` those it must
write. It is registered under Caffe's type strings with :func:`converts`; it raises
:func:`refuse` for a configuration ONNX cannot hold.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import ExportError

CONVERTERS: dict[str, Callable] = {}
OPSET = 17


def converts(*type_names: str):
    """Register a converter under Caffe's exact ``type`` strings."""
    def deco(fn):
        for t in type_names:
            if t in CONVERTERS:
                raise RuntimeError(f"ONNX converter for '{t}' registered twice")
            CONVERTERS[t] = fn
        return fn
    return deco


def refuse(layer, why: str) -> ExportError:
    """The one-line error of a layer that cannot be exported."""
    where = f" ({layer.ctx.source})" if getattr(layer.ctx, "source", None) else ""
    return ExportError(f"layer '{layer.name}' (type {layer.param.type}){where} cannot be exported "
                       f"to ONNX: {why}")


class Graph:
    """Nodes and initializers under construction (onnx.helper builds the protos)."""

    def __init__(self):
        from onnx import helper, numpy_helper
        self._helper, self._numpy_helper = helper, numpy_helper
        self.nodes: list = []
        self.initializers: list = []
        self._names: set[str] = set()           # values (and initializers)
        self._node_names: set[str] = set()      # nodes have their own namespace
        self.current: dict[str, str] = {}       # Caffe blob -> ONNX value holding it now

    def unique(self, base: str, taken: set | None = None) -> str:
        taken = self._names if taken is None else taken
        name, i = base, 1
        while name in taken:
            name, i = f"{base}_{i}", i + 1
        taken.add(name)
        return name

    def claim(self, name: str) -> str:
        """Reserve an exact name (graph inputs, final tops); ExportError if it is taken."""
        if name in self._names:
            raise ExportError(f"ONNX value name '{name}' is used twice")
        self._names.add(name)
        return name

    def const(self, base: str, array, dtype=np.float32) -> str:
        arr = np.ascontiguousarray(np.asarray(array, dtype=dtype))
        name = self.unique(base)
        self.initializers.append(self._numpy_helper.from_array(arr, name))
        return name

    def ints(self, base: str, values) -> str:
        return self.const(base, np.asarray(list(values), dtype=np.int64), np.int64)

    def node(self, op: str, inputs, outputs, name: str, **attrs) -> None:
        self.nodes.append(self._helper.make_node(op, list(inputs), list(outputs),
                                                 name=self.unique(name, self._node_names),
                                                 **attrs))

    def tmp(self, layer, what: str) -> str:
        """A fresh intermediate value name inside ``layer``."""
        return self.unique(f"{layer.name}/{what}")


def blob_array(layer, i: int) -> np.ndarray:
    """Parameter blob ``i`` of ``layer`` as float32 numpy (on the CPU, detached)."""
    return layer.blobs[i].detach().cpu().numpy().astype(np.float32)
