"""The Input layer: blobs the caller feeds (``net.forward(data=...)``)."""
from __future__ import annotations

import torch

from .base import Layer, register


@register("Input")
class InputLayer(Layer):
    NUM_BOTTOM = (0, 0)
    NUM_TOP = (1, None)

    def setup(self, bottom_shapes):
        shapes = [tuple(s.dim) for s in self.param.input_param.shape]
        n = len(self.param.top)
        if len(shapes) == 1 and n > 1:
            shapes = shapes * n
        if len(shapes) != n:
            raise self.error(f"input_param gives {len(shapes)} shapes for {n} tops; give one shape, "
                             f"or one per top")
        for t, s in zip(self.param.top, shapes):
            if any(d < 0 for d in s):
                raise self.error(f"input '{t}' has a negative dimension in shape {s}")
            self._check_size(s, f"input '{t}'")
        # The last fed value is kept so forward() without arguments reuses it, like pycaffe's blobs;
        # zeros until then, made when first asked for (the net's memory check comes first).
        self._shapes = dict(zip(self.param.top, shapes))
        self._last = {}
        return shapes

    def value(self, top: str, fed, device, dtype=torch.float32) -> torch.Tensor:
        if fed is None:
            t = self._last.get(top)
            if t is None:
                t = self._last[top] = torch.zeros(self._shapes[top], dtype=dtype, device=device)
            if t.device != device or t.dtype != dtype:
                t = self._last[top] = t.to(device=device, dtype=dtype)
            return t
        t = torch.as_tensor(fed, dtype=dtype, device=device)
        self._last[top] = t
        return t

    def forward(self):
        raise self.error("Input layers are fed by Net.forward(**inputs), not called directly")
