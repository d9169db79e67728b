"""Caffe's Net::ForwardFromTo / BackwardFromTo over a posenet_euler Net, one layer at a time.

Each layer reads its bottoms as autograd leaves cut from the blobs and keeps its own small graph,
so a backward can start and stop at any layer and every blob has a diff, as in Caffe: a layer's
backward reads its tops' diffs and writes (overwrites) its bottoms' diffs; a blob read by several
layers gets the sum (Caffe's Split); an in-place top's diff becomes its bottom's, so after a full
backward an in-place blob holds the diff at its first producer, as Caffe's shared buffer does.
Parameter diffs accumulate (Caffe's layers add into them; ClearParamDiffs zeroes them).

Which layers run backward follows Net::Init: a layer needs backward when a bottom does or one of
its parameters has lr_mult != 0, and only if it contributes to a loss; ``force_backward`` makes
every layer and every bottom need it. Without a loss and without force_backward nothing records
a graph, so a deploy net's forward costs what Net.forward costs.
"""
from __future__ import annotations

import torch


def backward_plan(core):
    """(layer needs backward, bottom needs a diff per layer, record graphs at all), by Caffe's
    Net::Init rules."""
    force = bool(core.net_param.force_backward)
    n = len(core.layer_list)
    need_blob: dict[str, bool] = {}
    need, bottom_need = [], []
    for i, layer in enumerate(core.layer_list):
        bottoms = core.layer_bottoms[i]
        bottom_need.append([force or need_blob.get(b, False) for b in bottoms])
        nb = any(need_blob.get(b, False) for b in bottoms)
        nb = nb or any(getattr(p, "lr_mult", 1.0) != 0 for p in layer.blobs)
        if i in core._input_layers:
            nb = False
        need.append(nb)
        for t in core.layer_tops[i]:
            need_blob[t] = need_blob.get(t, False) or nb
    under_loss: set[str] = set()
    contributes = [False] * n
    for i in reversed(range(n)):
        contributes[i] = (any(w != 0 for w in core._loss_weights[i])
                          or any(t in under_loss for t in core.layer_tops[i]))
        if contributes[i]:
            under_loss.update(core.layer_bottoms[i])
    plan = [True] * n if force else [a and b for a, b in zip(need, contributes)]
    for i in core._input_layers:
        plan[i] = force
    return plan, bottom_need, any(plan)


class Engine:
    """Runs a pycaffe Net's layers; ``blobs`` is its name -> pycaffe Blob mapping."""

    def __init__(self, core, blobs):
        self.core = core
        self.blobs = blobs
        self.plan, self.bottom_need, self.record = backward_plan(core)
        self.force = bool(core.net_param.force_backward)
        self.graph: list = [None] * len(core.layer_list)

    def _leaf(self, blob_name: str, want_grad: bool, in_place: bool = False) -> torch.Tensor:
        t = self.blobs[blob_name].data_tensor()
        if not want_grad:
            return t
        # An in-place top is written back into this blob's memory (an array the user holds may
        # be it), which would overwrite what the layer's graph saved: it gets its own copy.
        return (t.detach().clone() if in_place else t.detach()).requires_grad_(True)

    def forward(self, start: int, end: int):
        """Layers start..end (inclusive); returns the weighted loss of the layers run."""
        core = self.core
        dev, dtype = core.device(), core.dtype()
        loss = 0.0
        for i in range(start, end + 1):
            self.graph[i] = None
        with torch.set_grad_enabled(self.record):
            for i in range(start, end + 1):
                layer = core.layer_list[i]
                tops = core.layer_tops[i]
                if i in core._input_layers:
                    for t in tops:
                        self.blobs[t].set_data(layer.value(t, self.blobs[t].data_tensor(), dev,
                                                           dtype))
                    continue
                grad = self.record and self.plan[i]
                ins = [self._leaf(b, grad and need and not det, b in tops)
                       for b, det, need in zip(core.layer_bottoms[i], core._detach[i],
                                               self.bottom_need[i])]
                outs = layer(*ins)
                if isinstance(outs, torch.Tensor):
                    outs = (outs,)
                outs = tuple(outs)
                if layer.IS_DATA_SOURCE:
                    outs = tuple(o.to(dev, dtype) for o in outs)
                for t, o, w in zip(tops, outs, core._loss_weights[i]):
                    self.blobs[t].set_data(o)
                    if w:
                        loss += w * float(o.detach().sum())
                if grad:
                    self.graph[i] = (outs, ins)
        return loss

    def _replay(self, i: int):
        core = self.core
        layer = core.layer_list[i]
        if layer.IS_DATA_SOURCE or not core.layer_bottoms[i]:
            return None
        with torch.enable_grad():
            ins = [self._leaf(b, need and not det, b in core.layer_tops[i])
                   for b, det, need in zip(core.layer_bottoms[i], core._detach[i],
                                           self.bottom_need[i])]
            outs = layer(*ins)
        return (tuple(outs) if not isinstance(outs, torch.Tensor) else (outs,)), ins

    def backward(self, start: int, end: int) -> None:
        """Layers start down to end (inclusive), as Caffe's BackwardFromTo."""
        core = self.core
        # written[b]: b's diff was set by a reader in this pass, so the next reader adds to it
        # (Caffe's Split sums); a layer's own tops restart their blob (their readers are done).
        written: dict[str, bool] = {}
        for i in range(start, end - 1, -1):
            g = self.graph[i]
            tops = core.layer_tops[i]
            for t in tops:
                written[t] = False
            if not self.plan[i] or i in core._input_layers:
                continue
            if g is None:
                # No forward recorded this layer (none yet, or a solver's own forward ran):
                # Caffe's backward reads the blobs as they are, so the graph is made from them.
                g = self._replay(i)
                if g is None:
                    continue
            outs, ins = g
            # copies: an in-place layer's bottom diff overwrites its top diff below
            pairs = [(o, self.blobs[t].diff_tensor().clone().to(o.dtype))
                     for o, t in zip(outs, tops) if o.requires_grad]
            if not pairs:
                continue
            layer = core.layer_list[i]
            params = [p for p in layer.blobs
                      if p.requires_grad and (self.force or getattr(p, "lr_mult", 1.0) != 0)]
            wrt = [x for x in ins if x.requires_grad] + params
            if not wrt:
                continue
            grads = torch.autograd.grad([o for o, _ in pairs], wrt, [d for _, d in pairs],
                                        retain_graph=True, allow_unused=True)
            it = iter(grads)
            for b, x in zip(core.layer_bottoms[i], ins):
                if not x.requires_grad:
                    continue
                gb = next(it)
                if gb is None:
                    continue
                diff = self.blobs[b].diff_tensor()
                if written.get(b):
                    diff.add_(gb.reshape(diff.shape))
                else:
                    diff.copy_(gb.reshape(diff.shape))
                written[b] = True
            for p in params:
                gp = next(it)
                if gp is None:
                    continue
                if p.grad is None:
                    p.grad = gp.detach().clone()
                else:
                    p.grad.add_(gp)
