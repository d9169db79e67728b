"""Pose losses after the paper, as layer types of our own. NOT part of Caffe: a prototxt using them
does not run in BVLC Caffe (like :mod:`.extensions`' EulerLoss); they exist so that the proxy study
can put today's baselines beside the paper's two losses.

``LearnedWeightingLoss`` (Kendall & Cipolla, CVPR 2017, "Geometric loss functions for camera pose
regression", eq. 8): bottoms are k scalar losses L_i (the tops of EuclideanLoss / EulerLoss /
Rotation6DLoss layers given ``loss_weight: 0``, so they count only through this layer); its k
parameter blobs s_i (shape ``()``, learnable) give

    L = sum_i L_i * exp(-s_i) + s_i.

The s_i are filled from ``dummy_data_param { data_filler {...} }`` (one FillerParameter per
bottom, the field Caffe's DummyData fills its tops with; a prototxt field this layer can carry),
else s_1 = 0 and s_2 = -3 (geomapnet's init of s_x and s_q) and 0 for any further bottom. With
every s_i = 0 it is the plain sum of the bottoms. dL/dL_i = exp(-s_i), dL/ds_i = 1 - L_i exp(-s_i)
(minimised at s_i = log L_i).

``Rotation6D`` (Zhou et al., CVPR 2019, "On the continuity of rotation representations in neural
networks", §4.2 / eq. 15-16): bottom (N, 6) = the first two columns a1 = (v0, v1, v2),
a2 = (v3, v4, v5) of a rotation, Gram-Schmidt'ed: b1 = a1/|a1|, b2 = (a2 - (b1.a2) b1)/|...|,
b3 = b1 x b2; top (N, 9) = the 3x3 matrix [b1 b2 b3] (columns) in row-major order. The identity's
6-D form is (1, 0, 0, 0, 1, 0). ``posenet_euler.pose.geometry.rot6d_to_matrix`` /
``rot6d_to_quat`` are the same map in numpy (what evaluation uses).

``Rotation6DLoss``: bottoms (N, 6) prediction and (N, 4) quaternion label (w, x, y, z as PoseNet's
7-float layout stores it, normalised here); loss = sum ||R(pred) - R(label)||_F^2 / (2 N), the
Frobenius-distance loss of Zhou et al. (||R1 - R2||_F^2 = 4 (1 - cos θ) ≈ 2 θ^2 for small θ).
Gradients only to the prediction (a label gets none, as Caffe's LossLayer).
"""
from __future__ import annotations

import torch

from .base import Layer, register
from .loss import _Loss

EPS = 1e-8               # |a1| and |a2 - (b1.a2) b1| are floored here (a degenerate pair)
DEFAULT_S = (0.0, -3.0)  # geomapnet's s_x, s_q init


@register("LearnedWeightingLoss")
class LearnedWeightingLossLayer(Layer):
    """Our extension, not Caffe: L = sum L_i exp(-s_i) + s_i over the k scalar bottoms."""

    IS_LOSS = True
    NUM_BOTTOM = (1, None)
    NUM_TOP = (1, 1)

    def setup(self, bottom_shapes):
        for name, s in zip(self.param.bottom, bottom_shapes):
            if tuple(s) not in ((), (1,)):
                raise self.error(f"bottom '{name}' has shape {tuple(s)}; expected a scalar loss "
                                 f"(the top of a loss layer)")
        fillers = list(self.param.dummy_data_param.data_filler)
        if fillers and len(fillers) != len(bottom_shapes):
            raise self.error(f"{len(fillers)} data_filler(s) for {len(bottom_shapes)} bottoms; "
                             f"give one per bottom or none")
        for i in range(len(bottom_shapes)):
            if fillers:
                self.add_blob((), fillers[i])
            else:
                p = self.add_blob(())
                with torch.no_grad():
                    p.fill_(DEFAULT_S[i] if i < len(DEFAULT_S) else 0.0)
        return [()]

    def forward(self, *losses):
        total = 0.0
        for loss, s in zip(losses, self.blobs):
            s = s.to(loss.dtype)
            total = total + loss.reshape(()) * torch.exp(-s) + s
        return total


def gram_schmidt(v: torch.Tensor) -> torch.Tensor:
    """(N, 6) -> (N, 3, 3): Zhou et al.'s map (see the module text), columns b1 b2 b3."""
    a1, a2 = v[:, 0:3], v[:, 3:6]
    b1 = a1 / a1.norm(dim=1, keepdim=True).clamp_min(EPS)
    u2 = a2 - (b1 * a2).sum(dim=1, keepdim=True) * b1
    b2 = u2 / u2.norm(dim=1, keepdim=True).clamp_min(EPS)
    b3 = torch.cross(b1, b2, dim=1)
    return torch.stack([b1, b2, b3], dim=2)


def quat_matrix(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions (w, x, y, z), normalised here -> (N, 3, 3) active rotation matrices."""
    q = q / q.norm(dim=1, keepdim=True).clamp_min(EPS)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)


def _check6(layer: Layer, shape) -> None:
    if len(shape) < 2 or int(torch.tensor(shape[1:]).prod()) != 6:
        raise layer.error(f"bottom '{layer.param.bottom[0]}' has shape {tuple(shape)}; expected "
                          f"(N, 6), a 6-D rotation per item")


@register("Rotation6D")
class Rotation6DLayer(Layer):
    """Our extension, not Caffe: (N, 6) -> (N, 9), the row-major 3x3 rotation by Gram-Schmidt."""

    def setup(self, bottom_shapes):
        _check6(self, bottom_shapes[0])
        return [(bottom_shapes[0][0], 9)]

    def forward(self, v):
        return gram_schmidt(v.reshape(v.shape[0], 6)).reshape(v.shape[0], 9)


@register("Rotation6DLoss")
class Rotation6DLossLayer(_Loss):
    """Our extension, not Caffe: sum ||R(6-D) - R(q)||_F^2 / (2 N)."""

    def setup(self, bottom_shapes):
        self._check_first_dim(bottom_shapes)
        _check6(self, bottom_shapes[0])
        q = bottom_shapes[1]
        if int(torch.tensor(q[1:]).prod()) != 4:
            raise self.error(f"label bottom '{self.param.bottom[1]}' has shape {tuple(q)}; "
                             f"expected (N, 4) quaternions (w, x, y, z)")
        return [()]

    def forward(self, v, q):
        n = v.shape[0]
        R = gram_schmidt(v.reshape(n, 6))
        T = quat_matrix(q.detach().reshape(n, 4).to(R.dtype))
        d = R - T
        return (d * d).sum() / (2.0 * n)
