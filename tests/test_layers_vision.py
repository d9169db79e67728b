"""Convolution, Deconvolution, InnerProduct and Pooling against closed forms and Caffe's loops
(LRN: tests/test_layers_lrn.py; the gradient checks below cover both)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from google.protobuf import text_format
from torch.func import functional_call

from posenet_euler import Net
from posenet_euler.caffe import caffe_pb2
from posenet_euler.errors import NetError
from posenet_euler.layers.pooling import ave_divisor, caffe_pooled_size, torch_pooled_size

FLT_MAX = float(np.finfo(np.float32).max)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Thousands of tiny float64 ops: intra-op threads only add contention (20 ms per 4x4 conv under
    # load against 10 us on one thread).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_net(shape, layers: str, phase="TEST", **kw) -> Net:
    dims = " ".join(f"dim: {d}" for d in shape)
    text = (f'name: "t" layer {{ name: "in" type: "Input" top: "x" '
            f'input_param {{ shape {{ {dims} }} }} }}\n' + layers)
    return Net(text_format.Parse(text, caffe_pb2.NetParameter()), phase=phase, **kw)


def one_layer(shape, type_, param: str, name="l", tops=("y",), phase="TEST") -> Net:
    top = " ".join(f'top: "{t}"' for t in tops)
    return make_net(shape, f'layer {{ name: "{name}" type: "{type_}" bottom: "x" {top} {param} }}',
                    phase=phase)


def gradcheck_layer(layer, x: torch.Tensor) -> None:
    """float64 gradcheck of a layer's forward w.r.t. its input and every parameter blob."""
    layer = layer.double()
    names = [f"blobs.{i}" for i in range(len(layer.blobs))]
    params = [p.detach().clone().requires_grad_(True) for p in layer.blobs]

    def f(x, *ps):
        out = functional_call(layer, dict(zip(names, ps)), (x,))
        return out[0] if isinstance(out, tuple) else out

    assert torch.autograd.gradcheck(f, (x.double().requires_grad_(True), *params), eps=1e-6,
                                    atol=1e-6, rtol=1e-4)


# -- Caffe's pooling loops, ported literally (pooling_layer.cpp), as the reference -------------

def caffe_pool_ref(x, method, k, s, p, ceil=True):
    """Forward output, argmax mask and a backward function, exactly as Caffe's CPU loops."""
    n, c, h, w = x.shape
    oh = caffe_pooled_size(h, k[0], s[0], p[0], ceil)
    ow = caffe_pooled_size(w, k[1], s[1], p[1], ceil)
    y = np.zeros((n, c, oh, ow))
    mask = -np.ones((n, c, oh, ow), dtype=np.int64)
    sizes = np.zeros((oh, ow))
    for i, j in itertools.product(range(oh), range(ow)):
        hs, ws = i * s[0] - p[0], j * s[1] - p[1]
        if method == "MAX":
            he, we = min(hs + k[0], h), min(ws + k[1], w)
            hs, ws = max(hs, 0), max(ws, 0)
            for a, b in itertools.product(range(n), range(c)):
                best, arg = -FLT_MAX, -1
                for hh, ww in itertools.product(range(hs, he), range(ws, we)):
                    if x[a, b, hh, ww] > best:
                        best, arg = x[a, b, hh, ww], hh * w + ww
                y[a, b, i, j], mask[a, b, i, j] = best, arg
        else:
            he, we = min(hs + k[0], h + p[0]), min(ws + k[1], w + p[1])
            sizes[i, j] = (he - hs) * (we - ws)
            hs, ws, he, we = max(hs, 0), max(ws, 0), min(he, h), min(we, w)
            y[:, :, i, j] = x[:, :, hs:he, ws:we].sum(axis=(2, 3)) / sizes[i, j]

    def backward(dy):
        dx = np.zeros(x.shape)
        for i, j in itertools.product(range(oh), range(ow)):
            if method == "MAX":
                for a, b in itertools.product(range(n), range(c)):
                    if mask[a, b, i, j] >= 0:
                        dx[a, b].flat[mask[a, b, i, j]] += dy[a, b, i, j]
            else:
                hs, ws = i * s[0] - p[0], j * s[1] - p[1]
                he, we = min(hs + k[0], h), min(ws + k[1], w)
                share = dy[:, :, i, j] / sizes[i, j]
                dx[:, :, max(hs, 0):he, max(ws, 0):we] += share[:, :, None, None]
        return dx

    return y, mask, backward


# -- output sizes ---------------------------------------------------------------------------

@pytest.mark.parametrize("h,k,s,p,ceil,want", [
    (7, 3, 2, 0, True, 3), (8, 3, 2, 0, True, 4), (8, 3, 2, 0, False, 3),
    (14, 5, 3, 0, True, 4), (6, 3, 1, 1, True, 6),
    (5, 2, 2, 1, True, 3),      # ceil gives 4, whose window would start in the padding: clipped
    (7, 3, 2, 1, True, 4), (6, 3, 2, 1, True, 4),
    (112, 3, 2, 0, True, 56), (56, 3, 2, 0, True, 28), (28, 3, 2, 0, True, 14),
    (14, 3, 2, 0, True, 7), (7, 7, 1, 0, True, 1),   # GoogLeNet's pools
    (4, 1, 2, 0, True, 3),      # no pad, stride > kernel: Caffe keeps a window past the image
    (2, 3, 2, 0, True, 1), (2, 3, 2, 0, False, 0),
])
def test_caffe_pooled_size_table(h, k, s, p, ceil, want):
    assert caffe_pooled_size(h, k, s, p, ceil) == want


def test_torch_size_rule_differs_only_without_pad_when_stride_exceeds_kernel():
    for h, k, s, p in itertools.product(range(1, 12), range(1, 6), range(1, 5), range(0, 3)):
        if p >= k or h + 2 * p < k:
            continue
        caffe, torch_ceil = caffe_pooled_size(h, k, s, p), torch_pooled_size(h, k, s, p, True)
        assert caffe_pooled_size(h, k, s, p, False) == torch_pooled_size(h, k, s, p, False)
        if caffe != torch_ceil:
            assert p == 0 and s > k


def test_ave_divisor_counts_padding_but_not_overhang():
    assert ave_divisor(7, 3, 2, 1, 4) == [3, 3, 3, 3]    # pad columns count
    assert ave_divisor(8, 3, 2, 0, 4) == [3, 3, 3, 2]    # overhang past the image does not
    assert ave_divisor(6, 3, 2, 1, 4) == [3, 3, 3, 2]    # window 5..7 clipped to H + pad = 7
    ones = torch.ones(1, 1, 7, 7)
    y = one_layer((1, 1, 7, 7), "Pooling", "pooling_param { pool: AVE kernel_size: 3 stride: 2 pad: 1 }")
    out = y.forward(x=ones)["y"][0, 0]
    assert out.shape == (4, 4)
    torch.testing.assert_close(out[0, 0], torch.tensor(4 / 9))   # 4 image pixels / 9
    torch.testing.assert_close(out[0, 1], torch.tensor(6 / 9))
    torch.testing.assert_close(out[1, 1], torch.tensor(1.0))
    y = one_layer((1, 1, 6, 6), "Pooling", "pooling_param { pool: AVE kernel_size: 3 stride: 2 pad: 1 }")
    out = y.forward(x=torch.ones(1, 1, 6, 6))["y"][0, 0]
    torch.testing.assert_close(out[3, 3], torch.tensor(1 / 4))   # 1 pixel / (2 x 2)
    torch.testing.assert_close(out[0, 3], torch.tensor(2 / 6))   # 2 pixels / (3 x 2)


# -- pooling against Caffe's loops ----------------------------------------------------------

POOL_CONFIGS = [
    # (h, w, kernel, stride, pad, ceil)
    ((7, 7), (3, 3), (2, 2), (0, 0), True), ((8, 8), (3, 3), (2, 2), (0, 0), True),
    ((8, 8), (3, 3), (2, 2), (0, 0), False), ((5, 5), (2, 2), (2, 2), (1, 1), True),
    ((6, 5), (3, 2), (2, 1), (1, 1), True), ((6, 5), (3, 3), (1, 1), (1, 1), True),
    ((9, 7), (5, 3), (3, 2), (2, 1), True),    # pad > kernel // 2: explicit padding path
    ((7, 5), (2, 2), (3, 3), (0, 0), True),    # stride > kernel without pad
    ((5, 6), (5, 6), (1, 1), (0, 0), True),
]


# numba loops (layers.compiled), ATen kernels, explicit padding
POOL_IMPLS = ["compiled", "torch", "padded"]


def set_pool_impl(layer, impl: str) -> None:
    layer.use_compiled_kernels = impl == "compiled"
    layer.use_torch_kernels = impl != "padded"


@pytest.mark.parametrize("method,impl", [("MAX", i) for i in POOL_IMPLS]
                         + [("AVE", i) for i in POOL_IMPLS if i != "compiled"])
@pytest.mark.parametrize("cfg", POOL_CONFIGS)
def test_pooling_matches_caffe_loops(method, impl, cfg):
    (h, w), k, s, p, ceil = cfg
    param = (f"pooling_param {{ pool: {method} kernel_h: {k[0]} kernel_w: {k[1]} stride_h: {s[0]} "
             f"stride_w: {s[1]} pad_h: {p[0]} pad_w: {p[1]} "
             f"round_mode: {'CEIL' if ceil else 'FLOOR'} }}")
    net = one_layer((2, 3, h, w), "Pooling", param)
    layer = net.layer_dict["l"]
    set_pool_impl(layer, impl)
    x = torch.from_numpy(np.random.default_rng(h * 100 + w).standard_normal((2, 3, h, w)))
    y_ref, _, backward = caffe_pool_ref(x.numpy(), method, k, s, p, ceil)
    xt = x.clone().requires_grad_(True)
    y = layer(xt)
    assert tuple(y.shape) == y_ref.shape == net.blob_shapes["y"][:2] + y_ref.shape[2:]
    np.testing.assert_allclose(y.detach().numpy(), y_ref, rtol=1e-12, atol=1e-12)
    dy = np.random.default_rng(1).standard_normal(y_ref.shape)
    y.backward(torch.from_numpy(dy))
    np.testing.assert_allclose(xt.grad.numpy(), backward(dy), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("impl", POOL_IMPLS)
def test_max_pool_window_outside_image_is_minus_flt_max_like_caffe(impl):
    net = one_layer((1, 1, 4, 4), "Pooling", "pooling_param { pool: MAX kernel_size: 1 stride: 2 }")
    set_pool_impl(net.layer_dict["l"], impl)
    x = torch.randn(1, 1, 4, 4, requires_grad=True)
    y = net.forward(x=x)["y"]
    assert y.shape == (1, 1, 3, 3)
    assert float(y.detach()[0, 0, 2, 0]) == -FLT_MAX
    y.sum().backward()        # the empty window routes its diff nowhere
    assert float(x.grad.sum()) == 4.0


@pytest.mark.parametrize("impl", POOL_IMPLS)
def test_max_pool_mask_top_is_caffe_argmax(impl):
    param = "pooling_param { pool: MAX kernel_size: 3 stride: 2 pad: 1 }"
    net = one_layer((2, 2, 7, 6), "Pooling", param, tops=("y", "mask"))
    set_pool_impl(net.layer_dict["l"], impl)
    x = torch.randn(2, 2, 7, 6, generator=torch.Generator().manual_seed(3))
    net.forward(x=x)
    _, mask, _ = caffe_pool_ref(x.double().numpy(), "MAX", (3, 3), (2, 2), (1, 1))
    np.testing.assert_array_equal(net.blobs["mask"].numpy(), mask)


@pytest.mark.parametrize("impl", POOL_IMPLS)
def test_max_pool_ties_take_the_first_max(impl):
    x = torch.zeros(1, 1, 2, 2, requires_grad=True)
    net = one_layer((1, 1, 2, 2), "Pooling", "pooling_param { pool: MAX kernel_size: 2 }")
    set_pool_impl(net.layer_dict["l"], impl)
    net.layer_dict["l"](x).sum().backward()
    np.testing.assert_array_equal(x.grad.numpy()[0, 0], [[1, 0], [0, 0]])


def _pool_once(x, param, impl, dy=None):
    net = one_layer(tuple(x.shape), "Pooling", param).to(x.dtype)
    set_pool_impl(net.layer_dict["l"], impl)
    xi = x.clone().requires_grad_(True)
    y = net.layer_dict["l"](xi)
    if dy is not None:
        y.backward(dy)
    return y.detach(), xi.grad


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k,s,p,hw", [(1, 1, 0, 20), (3, 2, 0, 11), (3, 1, 1, 9), (5, 3, 2, 12),
                                      (3, 3, 1, 8), (17, 1, 0, 17)])
def test_compiled_max_pool_equals_torch_kernels_with_ties_and_nan(dtype, k, s, p, hw):
    """The compiled loop against ATen on ReLU-like data (many tied zeros, as in GoogLeNet),
    forward and backward, bit for bit; a 17x17 window (289 elements) takes the int32 winner
    path. NaN never wins in Caffe (``>`` is false; ATen propagates it): with one NaN the
    compiled loop equals ATen on the input with that NaN replaced by -FLT_MAX."""
    param = f"pooling_param {{ pool: MAX kernel_size: {k} stride: {s} pad: {p} }}"
    g = torch.Generator().manual_seed(k * 10 + s)
    x = torch.relu(torch.randn(3, 4, hw, hw + 1, generator=g, dtype=dtype))
    shape = one_layer(tuple(x.shape), "Pooling", param).blob_shapes["y"]
    dy = torch.randn(shape, generator=g, dtype=dtype)
    y, gx = _pool_once(x, param, "compiled", dy)
    y_ref, gx_ref = _pool_once(x, param, "torch", dy)
    assert tuple(y.shape) == shape
    torch.testing.assert_close(y, y_ref, rtol=0, atol=0)
    torch.testing.assert_close(gx, gx_ref, rtol=0, atol=0)
    xn = x.clone()
    xn[0, 0, 0, 0] = float("nan")
    torch.testing.assert_close(_pool_once(xn, param, "compiled")[0],
                               _pool_once(torch.nan_to_num(xn, nan=-FLT_MAX), param, "torch")[0],
                               rtol=0, atol=0)


def test_global_pooling_and_any_batch_size():
    net = one_layer((2, 3, 5, 6), "Pooling", "pooling_param { pool: AVE global_pooling: true }")
    x = torch.randn(4, 3, 5, 6)
    torch.testing.assert_close(net.forward(x=x)["y"], x.mean(dim=(2, 3), keepdim=True))
    net = one_layer((2, 3, 5, 6), "Pooling", "pooling_param { pool: MAX global_pooling: true }")
    torch.testing.assert_close(net.forward(x=x[:1])["y"], x[:1].amax(dim=(2, 3), keepdim=True))


def test_stochastic_pooling_test_phase_is_weighted_average_and_train_is_refused():
    net = one_layer((1, 1, 4, 4), "Pooling",
                    "pooling_param { pool: STOCHASTIC kernel_size: 2 stride: 2 }")
    x = torch.rand(1, 1, 4, 4) + 0.1
    win = x[0, 0, :2, :2]
    torch.testing.assert_close(net.forward(x=x)["y"][0, 0, 0, 0], (win * win).sum() / win.sum())
    with pytest.raises(NetError, match=r"layer 'l'.*STOCHASTIC.*TRAIN"):
        one_layer((1, 1, 4, 4), "Pooling", "pooling_param { pool: STOCHASTIC kernel_size: 2 }",
                  phase="TRAIN")


# -- convolution / deconvolution / inner product -----------------------------------------------

def test_conv_shapes_and_blob_order():
    net = one_layer((2, 4, 10, 9), "Convolution",
                    "convolution_param { num_output: 6 group: 2 kernel_h: 3 kernel_w: 2 dilation: 2 "
                    "stride_h: 1 stride_w: 2 pad_h: 2 pad_w: 1 }")
    w, b = net.layer_dict["l"].blobs
    assert w.shape == (6, 2, 3, 2) and b.shape == (6,)
    # (10 + 4 - 5) / 1 + 1 = 10, (9 + 2 - 3) // 2 + 1 = 5
    assert net.blob_shapes["y"] == (2, 6, 10, 5)
    assert net.forward(x=torch.randn(3, 4, 10, 9))["y"].shape == (3, 6, 10, 5)
    net = one_layer((2, 2, 5, 6), "Deconvolution",
                    "convolution_param { num_output: 3 kernel_size: 4 stride: 2 pad: 1 "
                    "bias_term: false }")
    assert [tuple(p.shape) for p in net.layer_dict["l"].blobs] == [(2, 3, 4, 4)]
    assert net.blob_shapes["y"] == (2, 3, 10, 12)    # (5 - 1) * 2 - 2 + 4


def test_conv_matches_direct_sum():
    net = one_layer((1, 2, 5, 5), "Convolution",
                    "convolution_param { num_output: 1 kernel_size: 3 pad: 1 stride: 2 "
                    "weight_filler { type: 'gaussian' std: 1 } "
                    "bias_filler { type: 'constant' value: 0.5 } }")
    w, b = (p.detach().numpy() for p in net.layer_dict["l"].blobs)
    x = np.random.default_rng(0).standard_normal((1, 2, 5, 5)).astype(np.float32)
    xp = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)))
    want = np.array([[(xp[0, :, 2 * i:2 * i + 3, 2 * j:2 * j + 3] * w[0]).sum() + b[0]
                      for j in range(3)] for i in range(3)])
    np.testing.assert_allclose(net.forward(x=x)["y"][0, 0].detach().numpy(), want, rtol=1e-5, atol=1e-5)


def test_conv_1d_3d_and_axis():
    net = one_layer((2, 3, 7), "Convolution", "convolution_param { num_output: 4 kernel_size: 3 }")
    assert net.blob_shapes["y"] == (2, 4, 5)
    net = one_layer((1, 2, 4, 5, 6), "Convolution",
                    "convolution_param { num_output: 2 kernel_size: [3, 1, 2] pad: [1, 0, 0] }")
    assert net.blob_shapes["y"] == (1, 2, 4, 5, 5)
    net = one_layer((2, 3, 4, 9), "Convolution",
                    "convolution_param { num_output: 5 kernel_size: 3 axis: 2 }")
    assert net.blob_shapes["y"] == (2, 3, 5, 7)
    x = torch.randn(2, 3, 4, 9)
    w, b = net.layer_dict["l"].blobs
    want = F.conv1d(x.reshape(6, 4, 9), w, b).reshape(2, 3, 5, 7)
    torch.testing.assert_close(net.forward(x=x)["y"], want)


def test_conv_several_bottoms_share_weights():
    net = make_net((2, 3, 6, 6),
                   'layer { name: "in2" type: "Input" top: "x2" input_param { shape { '
                   'dim: 2 dim: 3 dim: 6 dim: 6 } } }\n'
                   'layer { name: "c" type: "Convolution" bottom: "x" bottom: "x2" top: "y" top: "y2" '
                   'convolution_param { num_output: 2 kernel_size: 3 '
                   'weight_filler { type: "gaussian" std: 1 } } }')
    x = torch.randn(2, 3, 6, 6)
    out = net.forward(x=x, x2=2 * x)
    b = net.layer_dict["c"].blobs[1].detach()[:, None, None]
    torch.testing.assert_close(out["y2"] - b, 2 * (out["y"] - b))


def test_shared_param_is_used_by_forward():
    conv = 'convolution_param { num_output: 3 kernel_size: 1 weight_filler { type: "gaussian" std: 1 } }'
    layers = "\n".join(f'layer {{ name: "{n}" type: "Convolution" bottom: "x" top: "{t}" '
                       f'param {{ name: "w" }} {conv} }}' for n, t in (("a", "y"), ("b", "z")))
    net = make_net((1, 3, 2, 2), layers)
    out = net.forward(x=torch.randn(1, 3, 2, 2))
    torch.testing.assert_close(out["y"], out["z"])


def test_innerproduct_axis_and_transpose():
    net = one_layer((2, 3, 4, 5), "InnerProduct",
                    "inner_product_param { num_output: 4 axis: 2 "
                    "weight_filler { type: 'gaussian' std: 1 } }")
    w, b = net.layer_dict["l"].blobs
    assert w.shape == (4, 20) and net.blob_shapes["y"] == (2, 3, 4)
    x = torch.randn(2, 3, 4, 5)
    torch.testing.assert_close(net.forward(x=x)["y"], x.reshape(2, 3, 20) @ w.T + b)
    net = one_layer((3, 6), "InnerProduct",
                    "inner_product_param { num_output: 4 transpose: true bias_term: false "
                    "weight_filler { type: 'gaussian' std: 1 } }")
    (w,) = net.layer_dict["l"].blobs
    assert w.shape == (6, 4)
    x = torch.randn(5, 6)
    torch.testing.assert_close(net.forward(x=x)["y"], x @ w)


# -- gradients ------------------------------------------------------------------------------------

GRAD_CASES = [
    ((1, 4, 4, 4), "Convolution", "convolution_param { num_output: 2 group: 2 kernel_h: 3 kernel_w: 2 "
     "dilation: 2 stride: 2 pad: 1 weight_filler { type: 'gaussian' std: 0.5 } "
     "bias_filler { type: 'gaussian' std: 0.5 } }"),
    ((1, 2, 3, 4), "Deconvolution", "convolution_param { num_output: 2 kernel_size: 3 stride: 2 pad: 1 "
     "weight_filler { type: 'gaussian' std: 0.5 } bias_filler { type: 'gaussian' std: 0.5 } }"),
    ((2, 3, 2, 2), "InnerProduct", "inner_product_param { num_output: 3 transpose: true "
     "weight_filler { type: 'gaussian' std: 0.5 } bias_filler { type: 'gaussian' std: 0.5 } }"),
    ((1, 2, 7, 6), "Pooling", "pooling_param { pool: MAX kernel_size: 3 stride: 2 pad: 1 }"),
    ((1, 2, 7, 6), "Pooling", "pooling_param { pool: AVE kernel_size: 3 stride: 2 pad: 1 }"),
    ((1, 2, 8, 8), "Pooling", "pooling_param { pool: AVE kernel_size: 3 stride: 2 }"),
    ((1, 1, 9, 7), "Pooling", "pooling_param { pool: AVE kernel_size: 5 stride: 3 pad: 2 }"),
    ((1, 6, 3, 2), "LRN", "lrn_param { local_size: 5 alpha: 0.5 beta: 0.75 k: 1.5 }"),
    ((1, 2, 4, 4), "LRN",
     "lrn_param { local_size: 3 alpha: 0.5 beta: 0.75 norm_region: WITHIN_CHANNEL }"),
]


@pytest.mark.parametrize("shape,type_,param", GRAD_CASES,
                         ids=[f"{i}-{c[1]}" for i, c in enumerate(GRAD_CASES)])
def test_gradcheck_float64(shape, type_, param):
    net = one_layer(shape, type_, param).double()
    x = torch.randn(shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    gradcheck_layer(net.layer_dict["l"], x)


# -- errors name the layer ------------------------------------------------------------------------

@pytest.mark.parametrize("shape,type_,param,match", [
    ((1, 3, 4, 4), "Convolution", "convolution_param { num_output: 2 kernel_size: 7 }", "larger than"),
    ((1, 3, 4, 4), "Convolution", "convolution_param { kernel_size: 3 }", "num_output"),
    ((1, 4, 4, 4), "Convolution", "convolution_param { num_output: 3 group: 2 kernel_size: 1 }",
     r"num_output \(3\).*group \(2\)"),
    ((1, 3, 4, 4), "Convolution", "convolution_param { num_output: 2 group: 2 kernel_size: 1 }",
     r"channels \(3\).*group \(2\)"),
    ((1, 3, 4, 4), "Convolution", "convolution_param { num_output: 2 }", "kernel_size"),
    ((1, 3, 4, 4), "Convolution", "convolution_param { num_output: 2 kernel_size: [1, 2, 3] }",
     "once per spatial axis"),
    ((1, 3, 4, 4), "Convolution",
     "convolution_param { num_output: 2 kernel_size: 3 kernel_h: 3 kernel_w: 3 }", "not both"),
    ((1, 3, 4, 4), "InnerProduct", "inner_product_param { }", "num_output"),
    ((1, 3, 4, 4), "Pooling", "pooling_param { pool: MAX kernel_size: 7 }", "larger than"),
    ((1, 3, 4, 4), "Pooling", "pooling_param { pool: MAX }", "kernel_size"),
    ((1, 3, 4, 4), "Pooling", "pooling_param { pool: MAX kernel_size: 2 pad: 2 }",
     "smaller than the kernel"),
    ((1, 3, 4, 4), "Pooling", "pooling_param { pool: AVE global_pooling: true kernel_size: 2 }",
     "global_pooling"),
    ((3, 4), "Pooling", "pooling_param { pool: MAX kernel_size: 2 }", "4 axes"),
    ((3, 4), "LRN", "lrn_param { }", "4 axes"),
    ((1, 3, 4, 4), "LRN", "lrn_param { local_size: 4 }", "odd"),
])
def test_errors_name_the_layer(shape, type_, param, match):
    with pytest.raises(NetError, match=rf"layer 'bad' \(type {type_}\).*{match}"):
        one_layer(shape, type_, param, name="bad")


def test_forward_on_a_too_small_input_names_the_layer():
    net = one_layer((1, 3, 8, 8), "Convolution", "convolution_param { num_output: 2 kernel_size: 5 }",
                    name="conv1")
    with pytest.raises(NetError, match="layer 'conv1'.*larger than"):
        net.forward(x=torch.randn(1, 3, 3, 3))
    net = one_layer((1, 3, 2, 2), "InnerProduct", "inner_product_param { num_output: 2 }", name="fc")
    with pytest.raises(NetError, match="layer 'fc'.*incompatible"):
        net.forward(x=torch.randn(1, 3, 3, 3))
