"""LRN (layers/normalization_lrn.py) against closed forms, and its compiled loops against the torch
formulation."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from test_layers_vision import one_layer


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()     # tiny float64 ops: intra-op threads only add contention
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_lrn_across_channels_closed_form():
    net = one_layer((2, 7, 3, 2), "LRN", "lrn_param { local_size: 5 alpha: 0.5 beta: 0.75 k: 1.5 }")
    x = torch.randn(2, 7, 3, 2, dtype=torch.float64)
    sq = F.pad(x * x, (0, 0, 0, 0, 2, 2))
    scale = 1.5 + 0.5 / 5 * torch.stack([sq[:, c:c + 5].sum(1) for c in range(7)], 1)
    torch.testing.assert_close(net.layer_dict["l"].double()(x), x * scale ** -0.75)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape,size,beta", [((2, 7, 3, 2), 5, 0.75), ((1, 3, 4, 4), 5, 0.75),
                                             ((2, 300, 2, 3), 3, 0.75), ((3, 9, 40, 30), 5, 0.6),
                                             ((1, 6, 5, 5), 7, 0.5), ((1, 4, 3, 3), 1, 1.0)])
def test_lrn_compiled_loops_equal_torch_formulation(dtype, shape, size, beta):
    """Caffe's running sums (compiled) against the band-matrix / shifted-add formulation: fewer
    channels than local_size, more than 256 (shifted adds), several 512-pixel blocks, and each
    exponent branch (0.75, 0.5, 1, general)."""
    param = f"lrn_param {{ local_size: {size} alpha: 0.3 beta: {beta} k: 1.5 }}"
    g = torch.Generator().manual_seed(sum(shape))
    x = torch.randn(shape, generator=g, dtype=dtype) * 2
    dy = torch.randn(shape, generator=g, dtype=dtype)
    res = []
    for compiled in (True, False):
        layer = one_layer(shape, "LRN", param).to(dtype).layer_dict["l"]
        layer.use_compiled_kernels = compiled
        xi = x.clone().requires_grad_(True)
        y = layer(xi)
        y.backward(dy)
        res.append((y.detach(), xi.grad))
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(res[0][0], res[1][0], **tol)
    torch.testing.assert_close(res[0][1], res[1][1], **tol)


def test_lrn_within_channel_ignores_k():
    net = one_layer((1, 2, 5, 5), "LRN",
                    "lrn_param { local_size: 3 alpha: 0.5 beta: 0.75 k: 7 norm_region: WITHIN_CHANNEL }")
    x = torch.randn(1, 2, 5, 5, dtype=torch.float64)
    sq = F.pad(x * x, (1, 1, 1, 1))
    s = sum(sq[:, :, i:i + 5, j:j + 5] for i in range(3) for j in range(3)) / 9
    torch.testing.assert_close(net.layer_dict["l"].double()(x), x * (1 + 0.5 * s) ** -0.75)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_lrn_fast_path_bottoms_run_the_compiled_loops_and_keep_their_format(dtype, monkeypatch):
    """A channels-last (and bf16) bottom, as the fast paths give it: the compiled loops in float32
    NCHW inside, the top and the bottom's diff back in the bottom's dtype and memory format, equal
    to the torch formulation on the same bottom up to the dtype's rounding."""
    from posenet_euler.layers import normalization_lrn as mod

    shape = (2, 12, 5, 7)
    param = "lrn_param { local_size: 5 alpha: 0.3 beta: 0.75 k: 1.5 }"
    g = torch.Generator().manual_seed(7)
    x = (torch.randn(shape, generator=g) * 2).to(dtype).contiguous(
        memory_format=torch.channels_last)
    dy = torch.randn(shape, generator=g).to(dtype).contiguous(memory_format=torch.channels_last)
    calls = []
    monkeypatch.setattr(mod._CaffeLRNConverted, "forward", staticmethod(
        lambda ctx, *a, f=mod._CaffeLRNConverted.forward: calls.append(1) or f(ctx, *a)))
    res = []
    for compiled in (True, False):
        layer = one_layer(shape, "LRN", param).layer_dict["l"]
        layer.use_compiled_kernels = compiled
        xi = x.clone().requires_grad_(True)
        y = layer(xi)
        y.backward(dy)
        assert y.dtype == dtype and xi.grad.dtype == dtype
        if compiled:
            assert y.is_contiguous(memory_format=torch.channels_last) and not y.is_contiguous()
            assert xi.grad.is_contiguous(memory_format=torch.channels_last)
        res.append((y.detach().float(), xi.grad.float()))
    assert calls == [1]
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1.6e-2, atol=1e-2)
    torch.testing.assert_close(res[0][0], res[1][0], **tol)
    torch.testing.assert_close(res[0][1], res[1][1], **tol)
