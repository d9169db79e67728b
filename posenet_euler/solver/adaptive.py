"""Caffe's adaptive solvers: AdaGrad, RMSProp, AdaDelta, Adam (``src/caffe/solvers/*.cpp``).

They share SGDSolver's ApplyUpdate (policy, clipping, normalization, regularization, ``w ← w − g``)
and differ in ComputeUpdateValue; ``g`` is the regularized diff, ``δ`` is ``delta``.
AdaDelta and Adam keep two histories per parameter; in the solver state all first halves come
first, then all second halves (Caffe's ``history_[param_id + net_params.size()]``).
"""
from __future__ import annotations

import math

import torch

from ..errors import SolverError
from .sgd import SGDSolver, f32


class AdaGradSolver(SGDSolver):
    """``H ← H + g²``;  ``g ← local_rate · g / (√H + δ)``."""

    TYPE = "AdaGrad"

    def check_param(self) -> None:
        super().check_param()
        if self.param.momentum != 0:
            raise SolverError("momentum cannot be used with AdaGrad "
                              f"(momentum: {self.param.momentum})")

    def compute_update_value(self, i: int, g: torch.Tensor, rate: float) -> None:
        h = self.history[i]
        h.add_(g * g)
        denom = h.sqrt().add_(f32(self.param.delta))
        g.div_(denom).mul_(self.local_rate(i, rate))


class RMSPropSolver(SGDSolver):
    """``H ← ρ·H + (1 − ρ)·g²`` (ρ = rms_decay);  ``g ← local_rate · g / (√H + δ)``."""

    TYPE = "RMSProp"

    def check_param(self) -> None:
        super().check_param()
        if self.param.momentum != 0:
            raise SolverError("momentum cannot be used with RMSProp "
                              f"(momentum: {self.param.momentum})")
        if not 0.0 <= self.param.rms_decay <= 1.0:
            raise SolverError(f"rms_decay should lie between 0 and 1, got {self.param.rms_decay}")

    def compute_update_value(self, i: int, g: torch.Tensor, rate: float) -> None:
        rho = f32(self.param.rms_decay)
        h = self.history[i]
        h.mul_(rho).add_(g * g, alpha=f32(1.0 - rho))
        denom = h.sqrt().add_(f32(self.param.delta))
        g.div_(denom).mul_(self.local_rate(i, rate))


class AdaDeltaSolver(SGDSolver):
    """With μ = momentum, gradient history G and update history U (base_lr is usually 1):

    ``G ← μ·G + (1 − μ)·g²``;  ``g ← g · √((U + δ) / (G + δ))``;  ``U ← μ·U + (1 − μ)·g²``;
    ``g ← local_rate · g``.
    """

    TYPE = "AdaDelta"
    HISTORY_COPIES = 2

    def compute_update_value(self, i: int, g: torch.Tensor, rate: float) -> None:
        mu = f32(self.param.momentum)
        delta = f32(self.param.delta)
        grads, updates = self.history[i], self.history[len(self.params) + i]
        grads.mul_(mu).add_(g * g, alpha=f32(1.0 - mu))
        ratio = (updates + delta).div_(grads + delta).sqrt_()
        g.mul_(ratio)
        updates.mul_(mu).add_(g * g, alpha=f32(1.0 - mu))
        g.mul_(self.local_rate(i, rate))


class AdamSolver(SGDSolver):
    """With β₁ = momentum, β₂ = momentum2, t = iter + 1, first moment m and second moment v:

    ``m ← β₁·m + (1 − β₁)·g``;  ``v ← β₂·v + (1 − β₂)·g²``;
    ``g ← local_rate · √(1 − β₂ᵗ) / (1 − β₁ᵗ) · m / (√v + δ)``.
    """

    TYPE = "Adam"
    HISTORY_COPIES = 2

    def compute_update_value(self, i: int, g: torch.Tensor, rate: float) -> None:
        b1, b2 = f32(self.param.momentum), f32(self.param.momentum2)
        m, v = self.history[i], self.history[len(self.params) + i]
        t = self.iter + 1
        correction = f32(math.sqrt(f32(1.0 - b2 ** t)) / f32(1.0 - b1 ** t))
        m.mul_(b1).add_(g, alpha=f32(1.0 - b1))
        v.mul_(b2).add_(g * g, alpha=f32(1.0 - b2))
        denom = v.sqrt().add_(f32(self.param.delta))
        torch.div(m, denom, out=g)
        g.mul_(f32(self.local_rate(i, rate) * correction))
