"""Caffe's SGDSolver (sgd_solver.cpp) and NesterovSolver (nesterov_solver.cpp).

Every solver type updates the same way (SGDSolver::ApplyUpdate):

1. ``rate`` from the learning-rate policy (:mod:`.lr_policy`), logged as ``Iteration N, lr = X``;
2. ClipGradients: if ``clip_gradients >= 0`` and the global L2 norm ‖g‖ of all learnable diffs
   exceeds it, every diff is scaled by ``clip_gradients / ‖g‖`` (on the diffs as accumulated over
   ``iter_size``, before step 3, in Caffe's order);
3. per parameter: Normalize ``g ← g / iter_size``; Regularize with
   ``local_decay = weight_decay · decay_mult``: L2 ``g ← g + local_decay · w``, L1
   ``g ← g + local_decay · sign(w)``; ComputeUpdateValue with ``local_rate = rate · lr_mult``;
4. ``w ← w − g`` (Net::Update) for every learnable parameter, lr_mult 0 included.
"""
from __future__ import annotations

import numpy as np
import torch

from .. import log
from ..errors import SolverError
from .base import Solver
from .lr_policy import check_policy, learning_rate


def f32(x) -> float:
    """A scalar as Caffe's ``Dtype`` (float) holds it."""
    return float(np.float32(x))


class SGDSolver(Solver):
    """Stochastic gradient descent with momentum μ:

    ``V ← μ·V + local_rate·g``;  ``w ← w − V``  (history V, one blob per parameter).
    """

    TYPE = "SGD"

    def check_param(self) -> None:
        check_policy(self.param)
        if self.param.regularization_type not in ("L1", "L2"):
            raise SolverError(f"unknown regularization type '{self.param.regularization_type}' "
                              f"(use L1 or L2)")

    # -- the steps of ApplyUpdate ---------------------------------------------------------------
    def get_learning_rate(self) -> float:
        rate, self.current_step, msg = learning_rate(self.param, self.iter, self.current_step)
        if msg:
            log.info(msg)
        return rate

    def apply_update(self) -> None:
        rate = self.get_learning_rate()
        self.learning_rate = rate
        if self.param.display and self.iter % self.param.display == 0:
            log.info(f"Iteration {self.iter}, lr = {log.fmt(rate)}")
        with torch.no_grad():
            diffs = [q.grad if q.grad is not None else torch.zeros_like(q) for q in self.params]
            self.clip_gradients(diffs)
            for i, g in enumerate(diffs):
                self.normalize(i, g)
                self.regularize(i, g)
                self.compute_update_value(i, g, rate)
            for q, g in zip(self.params, diffs):
                q.sub_(g)

    def clip_gradients(self, diffs) -> None:
        clip = f32(self.param.clip_gradients)
        if clip < 0:
            return
        sumsq = torch.zeros((), dtype=torch.float32, device=self.device)
        for g in diffs:
            sumsq = sumsq + (g.float() * g.float()).sum()
        l2norm = float(torch.sqrt(sumsq))
        if l2norm > clip:
            scale = f32(clip / l2norm)
            log.info(f"Gradient clipping: scaling down gradients (L2 norm {log.fmt(l2norm)} > "
                     f"{log.fmt(clip)}) by scale factor {log.fmt(scale)}")
            for g in diffs:
                g.mul_(scale)

    def normalize(self, i: int, g: torch.Tensor) -> None:
        if self.param.iter_size != 1:
            g.mul_(f32(1.0 / self.param.iter_size))

    def regularize(self, i: int, g: torch.Tensor) -> None:
        local_decay = f32(f32(self.param.weight_decay) * f32(self.params[i].decay_mult))
        if not local_decay:
            return
        w = self.params[i]
        if self.param.regularization_type == "L2":
            g.add_(w, alpha=local_decay)
        else:
            g.add_(torch.sign(w), alpha=local_decay)

    def local_rate(self, i: int, rate: float) -> float:
        return f32(rate * f32(self.params[i].lr_mult))

    def compute_update_value(self, i: int, g: torch.Tensor, rate: float) -> None:
        momentum = f32(self.param.momentum)
        h = self.history[i]
        h.mul_(momentum).add_(g, alpha=self.local_rate(i, rate))
        g.copy_(h)


class NesterovSolver(SGDSolver):
    """Nesterov's accelerated gradient:

    ``V' ← μ·V + local_rate·g``;  update ``(1 + μ)·V' − μ·V``;  ``w ← w − update``.
    """

    TYPE = "Nesterov"

    def compute_update_value(self, i: int, g: torch.Tensor, rate: float) -> None:
        momentum = f32(self.param.momentum)
        h = self.history[i]
        previous = h.clone()
        h.mul_(momentum).add_(g, alpha=self.local_rate(i, rate))
        g.copy_(h).mul_(f32(1.0 + momentum)).add_(previous, alpha=-momentum)
