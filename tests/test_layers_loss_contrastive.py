"""ContrastiveLoss against Caffe's formulas (contrastive_loss_layer.cpp), forward and backward."""
import numpy as np
import pytest
import torch

from posenet_euler import Net
from posenet_euler.errors import NetError


def caffe_contrastive(a, b, y, margin, legacy, top_diff=1.0):
    """Caffe's Forward_cpu / Backward_cpu, transcribed from its definition, in float64."""
    n = a.shape[0]
    diff = (a - b).reshape(n, -1)
    dist_sq = (diff ** 2).sum(1)
    loss, grad = 0.0, np.zeros_like(diff)
    for i in range(n):
        if int(y[i]) != 0:
            loss += dist_sq[i]
            grad[i] = diff[i] / n
        elif legacy:
            m = margin - dist_sq[i]
            loss += max(m, 0.0)
            grad[i] = -diff[i] / n if m > 0 else 0.0
        else:
            dist = np.sqrt(dist_sq[i])
            m = margin - dist
            loss += max(m, 0.0) ** 2
            grad[i] = -(m / (dist + 1e-4)) * diff[i] / n if m > 0 else 0.0
    return loss / (2 * n), top_diff * grad


@pytest.mark.parametrize("legacy", [False, True])
def test_forward_and_backward_are_caffes(legacy):
    rng = np.random.default_rng(0)
    n, c, margin = 12, 3, 1.5
    a = rng.normal(scale=0.6, size=(n, c, 1, 1))
    b = rng.normal(scale=0.6, size=(n, c, 1, 1))
    y = rng.integers(0, 2, size=(n, 1, 1, 1)).astype(np.float64)
    y[0] = 0.7          # Caffe's static_cast<int>: 0.7 is a dissimilar pair
    net = Net(f"""
    layer {{ name: "in" type: "Input" top: "a" top: "b" top: "y"
            input_param {{ shape {{ dim: {n} dim: {c} dim: 1 dim: 1 }} shape {{ dim: {n} dim: {c} dim: 1 dim: 1 }}
                          shape {{ dim: {n} dim: 1 dim: 1 dim: 1 }} }} }}
    layer {{ name: "loss" type: "ContrastiveLoss" bottom: "a" bottom: "b" bottom: "y" top: "loss"
            loss_weight: 2 contrastive_loss_param {{ margin: {margin} legacy_version: {str(legacy).lower()} }} }}
    """)
    ta, tb = (torch.tensor(v, dtype=torch.float32, requires_grad=True) for v in (a, b))
    net.forward(a=ta, b=tb, y=torch.tensor(y, dtype=torch.float32))
    net.backward()
    want, grad = caffe_contrastive(a, b, y.ravel(), margin, legacy, top_diff=2.0)
    assert float(net.blobs["loss"].detach()) == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(ta.grad.numpy().reshape(n, -1), grad, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(tb.grad.numpy().reshape(n, -1), -grad, rtol=1e-4, atol=1e-6)


def test_shape_errors_name_the_bottoms():
    with pytest.raises(NetError, match="'y' must be N x 1 x 1 x 1"):
        Net("""
        layer { name: "in" type: "Input" top: "a" top: "b" top: "y"
                input_param { shape { dim: 4 dim: 2 } shape { dim: 4 dim: 2 } shape { dim: 4 dim: 2 } } }
        layer { name: "loss" type: "ContrastiveLoss" bottom: "a" bottom: "b" bottom: "y" top: "l" }""")
