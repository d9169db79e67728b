"""``DummyData``: tops filled by fillers, Caffe's DummyDataLayer (dummy_data_layer.cpp).

One shape for all tops or one per top (``shape`` or the legacy ``num``/``channels``/``height``/
``width``, each given once or once per top); no ``data_filler`` means constant 0, one filler serves
every top, else one per top. A constant top is filled once at set-up and never again (Caffe's
``refill_`` is false for it), so values written into it (pycaffe: ``net.blobs['label'].data[...] =
y``) stay; every other top is refilled on each forward from the layer's own generator.
"""
from __future__ import annotations

import math

import torch

from ..caffe import caffe_pb2
from .base import Layer, register
from .fillers import fill


@register("DummyData")
class DummyDataLayer(Layer):
    NUM_BOTTOM = (0, 0)
    NUM_TOP = (1, None)
    IS_DATA_SOURCE = True

    def setup(self, bottom_shapes):
        p = self.param.dummy_data_param
        n = len(self.param.top)
        if len(p.data_filler) not in (0, 1, n):
            raise self.error(f"give 0, 1 or {n} data_filler, got {len(p.data_filler)}")
        legacy = [len(p.num), len(p.channels), len(p.height), len(p.width)]
        if any(legacy):
            if len(p.shape):
                raise self.error("give either shape or num/channels/height/width, not both")
            if any(k not in (1, n) for k in legacy):
                raise self.error(f"num, channels, height and width must each be given once or {n} "
                                 f"times, got {legacy}")

            def dim(field, i):
                return int(field[i if len(field) > 1 else 0])
            shapes = [(dim(p.num, i), dim(p.channels, i), dim(p.height, i), dim(p.width, i))
                      for i in range(n)]
        else:
            if len(p.shape) not in (1, n):
                raise self.error(f"give 1 or {n} shape, got {len(p.shape)}")
            shapes = [tuple(int(d) for d in p.shape[i if len(p.shape) > 1 else 0].dim)
                      for i in range(n)]
        fillers = list(p.data_filler) or [caffe_pb2.FillerParameter(type="constant", value=0)]
        self.fillers = [fillers[i if len(fillers) > 1 else 0] for i in range(n)]
        self.refill = [(f.type or "constant") != "constant" for f in self.fillers]
        # A private stream seeded from the net's generator, as Dropout's.
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=self.ctx.generator).item())
        self._gen = torch.Generator().manual_seed(seed)
        self.fixed = []
        budget, need = self.ctx.memory, 0
        for s, f, again in zip(shapes, self.fillers, self.refill):
            self._check_size(s, "a DummyData top")
            need += 4 * math.prod(s)
            # The net charges these tops after setup; a constant top made now must not be the
            # allocation that runs the machine out of memory first (memory.py).
            if again or (budget is not None and budget.total + need > budget.limit):
                self.fixed.append(None)
            else:
                self.fixed.append(fill(torch.empty(s), f, self._gen, self))
        self.shapes = shapes
        return shapes

    def forward(self):
        out = [t if t is not None else fill(torch.empty(s), f, self._gen, self)
               for t, s, f in zip(self.fixed, self.shapes, self.fillers)]
        return tuple(out) if len(out) > 1 else out[0]
