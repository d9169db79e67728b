"""Caffe's learning-rate policies (SGDSolver::GetLearningRate), shared by every solver type.

With ``iter`` the number of updates done so far:

- ``fixed``:     base_lr
- ``step``:      base_lr · gamma^floor(iter / stepsize)           (sets current_step)
- ``exp``:       base_lr · gamma^iter
- ``inv``:       base_lr · (1 + gamma · iter)^(−power)
- ``multistep``: base_lr · gamma^current_step, current_step += 1 when iter reaches the next stepvalue
- ``poly``:      base_lr · (1 − iter / max_iter)^power
- ``sigmoid``:   base_lr / (1 + exp(−gamma · (iter − stepsize)))

The rate is rounded to float32 as Caffe's ``Dtype rate`` is.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import SolverError

POLICIES = ("fixed", "step", "exp", "inv", "multistep", "poly", "sigmoid")


def check_policy(param) -> None:
    """The CHECKs Caffe makes when it first computes the rate, done up front."""
    policy = param.lr_policy
    if not policy:
        raise SolverError("solver parameter 'lr_policy' is not set (use one of "
                          + ", ".join(POLICIES) + ")")
    if policy not in POLICIES:
        raise SolverError(f"unknown learning rate policy '{policy}' (known: {', '.join(POLICIES)})")
    if policy in ("step", "sigmoid") and param.stepsize <= 0:
        raise SolverError(f"lr_policy '{policy}' needs stepsize > 0, got {param.stepsize}")
    if policy in ("step", "exp", "inv", "multistep", "sigmoid") and param.gamma < 0:
        raise SolverError(f"lr_policy '{policy}' needs gamma >= 0, got {param.gamma}")
    if policy == "poly" and param.max_iter <= 0:
        raise SolverError(f"lr_policy 'poly' needs max_iter > 0, got {param.max_iter}")


def learning_rate(param, it: int, current_step: int) -> tuple[float, int, str | None]:
    """``(rate, current_step, message)``: the rate for iteration ``it``, the updated step counter
    and, for multistep when it advances, Caffe's ``MultiStep Status`` log message."""
    policy = param.lr_policy
    base = float(param.base_lr)
    gamma = float(param.gamma)
    msg = None
    if policy == "fixed":
        rate = base
    elif policy == "step":
        current_step = it // int(param.stepsize)
        rate = base * gamma ** current_step
    elif policy == "exp":
        rate = base * gamma ** it
    elif policy == "inv":
        rate = base * (1.0 + gamma * it) ** (-float(param.power))
    elif policy == "multistep":
        if current_step < len(param.stepvalue) and it >= param.stepvalue[current_step]:
            current_step += 1
            msg = f"MultiStep Status: Iteration {it}, step = {current_step}"
        rate = base * gamma ** current_step
    elif policy == "poly":
        # np.power: past max_iter Caffe's pow() gives NaN, Python's ** a complex number.
        rate = base * float(np.power(np.float64(1.0 - it / float(param.max_iter)),
                                     float(param.power)))
    elif policy == "sigmoid":
        rate = base * (1.0 / (1.0 + math.exp(-gamma * (it - float(param.stepsize)))))
    else:
        raise SolverError(f"unknown learning rate policy '{policy}' (known: {', '.join(POLICIES)})")
    return float(np.float32(rate)), current_step, msg
