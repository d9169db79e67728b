"""posenet_euler.fastpath: every fast path stays within tolerance of the float32 default (forward
outputs, parameter gradients, a few solver steps), and the faster layer kernels behind the default
path (LRN with Caffe's backward, in-place ReLU) compute what the plain formulas compute."""
from __future__ import annotations

import io

import pytest
import torch
import torch.nn.functional as F

from posenet_euler import log
from posenet_euler.errors import ConfigError
from posenet_euler.fastpath import FastPath, compile_available
from posenet_euler.layers import neuron
from posenet_euler.layers.normalization_lrn import lrn_across_channels
from posenet_euler.net import Net

# A GoogLeNet-PoseNet in miniature: conv + in-place ReLU, LRN, ceil-mode MAX pooling, an inception
# (1x1 / 3x3 / pool branches into a Concat), AVE pooling, two fc heads, dropout, EuclideanLoss.
NET = """
name: "tiny"
layer { name: "data" type: "Input" top: "data" top: "label"
        input_param { shape { dim: 2 dim: 3 dim: 20 dim: 20 } shape { dim: 2 dim: 6 } } }
layer { name: "slice" type: "Slice" bottom: "label" top: "lxyz" top: "lrot"
        slice_param { slice_point: 3 axis: 1 } }
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
        param { lr_mult: 1 decay_mult: 1 } param { lr_mult: 2 decay_mult: 0 }
        convolution_param { num_output: 8 kernel_size: 3 pad: 1 stride: 2
          weight_filler { type: "xavier" } bias_filler { type: "constant" value: 0.2 } } }
layer { name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }
layer { name: "pool1" type: "Pooling" bottom: "conv1" top: "pool1"
        pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layer { name: "norm1" type: "LRN" bottom: "pool1" top: "norm1"
        lrn_param { local_size: 5 alpha: 0.0001 beta: 0.75 } }
layer { name: "b1" type: "Convolution" bottom: "norm1" top: "b1"
        convolution_param { num_output: 4 kernel_size: 1 weight_filler { type: "xavier" }
          bias_filler { type: "constant" value: 0.2 } } }
layer { name: "b1_relu" type: "ReLU" bottom: "b1" top: "b1" }
layer { name: "b3" type: "Convolution" bottom: "norm1" top: "b3"
        convolution_param { num_output: 6 kernel_size: 3 pad: 1 weight_filler { type: "xavier" }
          bias_filler { type: "constant" value: 0.2 } } }
layer { name: "b3_relu" type: "ReLU" bottom: "b3" top: "b3" }
layer { name: "bp" type: "Pooling" bottom: "norm1" top: "bp"
        pooling_param { pool: MAX kernel_size: 3 stride: 1 pad: 1 } }
layer { name: "cat" type: "Concat" bottom: "b1" bottom: "b3" bottom: "bp" top: "cat" }
layer { name: "pool2" type: "Pooling" bottom: "cat" top: "pool2"
        pooling_param { pool: AVE kernel_size: 3 stride: 2 } }
layer { name: "fc1" type: "InnerProduct" bottom: "pool2" top: "fc1"
        inner_product_param { num_output: 16 weight_filler { type: "gaussian" std: 0.1 }
          bias_filler { type: "constant" value: 0.1 } } }
layer { name: "fc1_relu" type: "ReLU" bottom: "fc1" top: "fc1" }
layer { name: "drop" type: "Dropout" bottom: "fc1" top: "fc1" dropout_param { dropout_ratio: 0.5 } }
layer { name: "xyz" type: "InnerProduct" bottom: "fc1" top: "xyz"
        inner_product_param { num_output: 3 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "rot" type: "InnerProduct" bottom: "fc1" top: "rot"
        inner_product_param { num_output: 3 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "loss_xyz" type: "EuclideanLoss" bottom: "xyz" bottom: "lxyz" top: "loss_xyz" }
layer { name: "loss_rot" type: "EuclideanLoss" bottom: "rot" bottom: "lrot" top: "loss_rot"
        loss_weight: 0.3 }
"""


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"data": torch.randn(2, 3, 20, 20, generator=g) * 20.0,
            "label": torch.randn(2, 6, generator=g)}


def _rel(a, b) -> float:
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).abs().max() / max(float(b.abs().max()), 1e-12))


def _run(fp: FastPath, phase="TEST", seed=5, proto=NET):
    """Losses and parameter gradients of one forward/backward through ``fp``."""
    net = Net(proto, phase=phase, seed=seed)
    run = fp.apply(net)
    for _ in range(24):          # fp16: the dynamic loss scale halves until the diffs fit
        with fp.autocast():
            outs = run(**fp.inputs(_inputs()))
        if fp.backward(net.loss.float(), net.learnable_params()):
            break
    else:
        raise AssertionError("no step without overflow")
    return ({k: v.detach().float() for k, v in outs.items()},
            [p.grad.detach().float().clone() for p in net.learnable_params()], net)


def _compare(fp: FastPath, loss_tol: float, grad_tol: float, phase="TEST", proto=NET):
    ref_outs, ref_grads, _ = _run(FastPath(), phase, proto=proto)
    outs, grads, _ = _run(fp, phase, proto=proto)
    assert set(outs) == set(ref_outs)
    for k in ref_outs:
        assert _rel(outs[k], ref_outs[k]) <= loss_tol, (fp.describe(), k, outs[k], ref_outs[k])
    for i, (g, r) in enumerate(zip(grads, ref_grads)):
        assert _rel(g, r) <= grad_tol, (fp.describe(), i, _rel(g, r))


@pytest.fixture(autouse=True)
def _subnormals_back_on():
    # Building a Solver calls torch.set_flush_denormal(True) for the whole process; hypothesis
    # tests that later run in the same worker (test_geometry) then refuse to start.
    yield
    torch.set_flush_denormal(False)


@pytest.fixture
def captured_log():
    buf = io.StringIO()
    log.set_stream(buf)
    yield buf
    log.set_stream(None)


# -- the FastPath object ------------------------------------------------------------------------------

def test_default_is_the_net_itself_and_says_so(captured_log):
    net = Net(NET, phase="TEST")
    fp = FastPath()
    assert not fp.enabled
    assert fp.apply(net) is net
    assert "Caffe-faithful" in fp.describe()
    assert "none" in captured_log.getvalue()
    assert fp.inputs({"a": 1}) == {"a": 1}
    with fp.autocast():
        assert not torch.is_autocast_enabled("cpu")


def test_every_enabled_option_is_logged(captured_log):
    fp = FastPath(channels_last=True, amp="bf16", cudnn_benchmark=True)
    fp.apply(Net(NET, phase="TEST"))
    text = captured_log.getvalue()
    for word in ("channels_last", "bf16", "cudnn.benchmark"):
        assert word in text
    assert fp.describe() == "channels_last+amp bf16+cudnn.benchmark"


def test_bad_amp_is_a_config_error():
    with pytest.raises(ConfigError, match="bf16 or fp16"):
        FastPath(amp="int8")
    assert FastPath(amp="fp32").amp is None


def test_from_args_reads_the_flags():
    import argparse
    from posenet_euler.fastpath import add_arguments
    p = argparse.ArgumentParser()
    add_arguments(p)
    fp = FastPath.from_args(p.parse_args(["--channels-last", "--amp", "fp16"]))
    assert fp.channels_last and fp.amp == "fp16" and not fp.compile
    assert not FastPath.from_args(argparse.Namespace()).enabled


# -- results within tolerance of fp32 -------------------------------------------------------------------

def test_channels_last_matches_fp32():
    _, _, net = _run(FastPath(channels_last=True))
    assert net.layer_dict["conv1"].blobs[0].is_contiguous(memory_format=torch.channels_last)
    assert net.blobs["cat"].is_contiguous(memory_format=torch.channels_last)
    _compare(FastPath(channels_last=True), 1e-5, 1e-4)


def test_bf16_autocast_is_close_to_fp32():
    # bf16 keeps 8 bits of mantissa: a few 1e-3 relative per product, more through the layers.
    _compare(FastPath(amp="bf16"), 5e-2, 1.5e-1)
    _compare(FastPath(channels_last=True, amp="bf16"), 5e-2, 1.5e-1)


def test_fp16_autocast_with_loss_scaling_is_close_to_fp32():
    try:
        with torch.autocast("cpu", dtype=torch.float16):
            F.conv2d(torch.randn(1, 1, 3, 3), torch.randn(1, 1, 1, 1))
    except RuntimeError as exc:       # pragma: no cover - old torch builds
        pytest.skip(f"CPU float16 autocast unavailable: {exc}")
    _compare(FastPath(amp="fp16"), 1e-2, 5e-2)


def test_fp16_overflow_skips_the_update_and_halves_the_scale(captured_log):
    net = Net(NET, phase="TEST")
    fp = FastPath(amp="fp16")
    fp.apply(net)
    net.forward(**_inputs())
    scale = fp._scale
    assert not fp.backward(net.loss * 1e38, net.learnable_params())   # scaled loss is inf
    assert fp._scale == scale / 2 and fp.skipped_steps == 1
    assert all(p.grad is None for p in net.learnable_params())
    assert "update skipped" in captured_log.getvalue()


SOLVER = """
type: "SGD"
net: "{net}"
base_lr: 0.0001
lr_policy: "fixed"
momentum: 0.9
weight_decay: 0.0005
max_iter: 100
display: 0
snapshot: 0
random_seed: 7
"""


def _solver(tmp_path):
    from posenet_euler.solver import get_solver
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "net.prototxt").write_text(NET)
    path = tmp_path / "solver.prototxt"
    path.write_text(SOLVER.format(net=tmp_path / "net.prototxt"))
    stream = io.StringIO()
    log.set_stream(stream)
    try:
        s = get_solver(str(path))
    finally:
        log.set_stream(None)
    with torch.no_grad():
        s.net.forward(**_inputs())          # the Input layer keeps these for step()
    return s


@pytest.mark.parametrize("fp,tol", [(FastPath(), 1e-6), (FastPath(channels_last=True), 1e-4),
                                    (FastPath(amp="bf16"), 2e-1)],
                         ids=["fp32-loop", "channels_last", "bf16"])
def test_solver_steps_through_a_fastpath_match_solver_step(tmp_path, fp, tol):
    ref = _solver(tmp_path / "a")
    init = [p.detach().clone() for p in ref.net.learnable_params()]
    ref.step(3)
    s = _solver(tmp_path / "b")
    run, params = fp.apply(s.net), s.net.learnable_params()
    inputs = fp.inputs(_inputs())
    for _ in range(3):
        for p in params:
            p.grad = None
        with fp.autocast():
            run(**inputs)
        if fp.backward(s.net.loss, params):
            s.apply_update()
        s.iter += 1
    for p, q, p0 in zip(ref.net.learnable_params(), params, init):
        assert float((p.detach() - p0).abs().max()) > 0    # the steps did change the weights
        assert _rel(q - p0, p - p0) <= tol                 # ... by the same amounts
    for h, g in zip(ref.history, s.history):
        assert _rel(g, h) <= tol


def _without_inception():
    """The tiny net without its inception: fewer kernels for inductor to build (~30 s, 2 cores)."""
    from posenet_euler.caffe.io import read_net_param
    net = read_net_param(NET)
    keep = [l for l in net.layer if l.name not in ("b1", "b1_relu", "b3", "b3_relu", "bp", "cat")]
    del net.layer[:]
    net.layer.extend(keep)
    for l in net.layer:
        if l.name == "pool2":
            l.bottom[0] = "norm1"
    return net


@pytest.mark.slow
def test_compile_matches_eager():
    ok, why = compile_available()
    if not ok:
        pytest.skip(f"torch.compile unavailable: {why}")
    _compare(FastPath(compile=True), 1e-5, 1e-4, proto=_without_inception())


# -- the layer kernels of the default path ------------------------------------------------------------

def _lrn_formula(x, size, alpha, beta, k):
    """Caffe's ACROSS_CHANNELS definition, differentiated by autograd."""
    sq = F.pad((x * x).unsqueeze(1), (0, 0, 0, 0, size // 2, size // 2)).squeeze(1)
    c = x.shape[1]
    s = sum(sq[:, i:i + c] for i in range(size))
    return x * (k + alpha / size * s).pow(-beta)


@pytest.mark.parametrize("channels,size", [(3, 5), (8, 5), (8, 1), (8, 3), (300, 5), (300, 7)])
def test_lrn_function_matches_the_formula_and_its_gradient(channels, size):
    g = torch.Generator().manual_seed(channels + size)
    x = (torch.randn(2, channels, 5, 4, generator=g, dtype=torch.float64) * 10).requires_grad_()
    dy = torch.randn(2, channels, 5, 4, generator=g, dtype=torch.float64)
    ref = _lrn_formula(x, size, 0.01, 0.75, 2.0)
    got = lrn_across_channels(x, size, 0.01, 0.75, 2.0)
    (gr,) = torch.autograd.grad(ref, x, dy)
    (gg,) = torch.autograd.grad(got, x, dy)
    assert _rel(got, ref) < 1e-12 and _rel(gg, gr) < 1e-12
    small = torch.randn(1, min(channels, 7), 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: lrn_across_channels(t, size, 0.5, 0.75, 2.0),
                                    (small,))


def test_lrn_under_bf16_autocast_computes_in_float32():
    x = torch.randn(2, 8, 4, 4).to(torch.bfloat16).requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = lrn_across_channels(x, 5, 1e-4, 0.75, 1.0)
    assert y.dtype == torch.bfloat16
    ref = _lrn_formula(x.detach().float(), 5, 1e-4, 0.75, 1.0)
    assert _rel(y.float(), ref) < 1e-2
    y.float().sum().backward()
    assert x.grad.dtype == torch.bfloat16


def test_in_place_relu_gives_the_same_results_and_is_used(monkeypatch):
    net = Net(NET, phase="TEST", seed=3)
    outs = net.forward(**_inputs())
    conv = net.blobs["conv1"]
    assert conv.grad_fn is not None and "Relu" in type(conv.grad_fn).__name__   # relu_, in place
    net.loss.backward()
    grads = [p.grad.clone() for p in net.learnable_params()]
    monkeypatch.setattr(neuron.ReLULayer, "allow_inplace", False)
    net.zero_grad()
    outs2 = net.forward(**_inputs())
    net.loss.backward()
    for k in outs:
        assert torch.equal(outs[k], outs2[k])
    for g, p in zip(grads, net.learnable_params()):
        assert torch.equal(g, p.grad)


def test_in_place_relu_under_no_grad_overwrites_only_fresh_layer_outputs():
    """Inference: a convolution's own top is overwritten (no second blob-sized tensor), with the
    same outputs as out of place; the caller's input tensor never is, nor a top that a view
    still shares."""
    proto = """
    layer { name: "in" type: "Input" top: "x" input_param { shape { dim: 1 dim: 2 dim: 5 dim: 5 } } }
    layer { name: "r0" type: "ReLU" bottom: "x" top: "x" }
    layer { name: "c" type: "Convolution" bottom: "x" top: "c"
            convolution_param { num_output: 3 kernel_size: 3 weight_filler { type: "gaussian" std: 1 } } }
    layer { name: "r1" type: "ReLU" bottom: "c" top: "c" }
    layer { name: "d" type: "Convolution" bottom: "c" top: "d"
            convolution_param { num_output: 2 kernel_size: 1 weight_filler { type: "gaussian" std: 1 } } }
    layer { name: "f" type: "Flatten" bottom: "d" top: "f" }
    layer { name: "r2" type: "ReLU" bottom: "d" top: "d" }
    """
    x = torch.randn(1, 2, 5, 5, generator=torch.Generator().manual_seed(4))
    x0 = x.clone()
    net = Net(proto, phase="TEST", seed=1)
    seen = {}
    for name in ("c", "d"):
        net.layer_dict[name].register_forward_hook(
            lambda mod, inp, out, name=name: seen.__setitem__(name, out.data_ptr()))
    with torch.no_grad():
        out = {k: v.clone() for k, v in net.forward(x=x).items()}
        blobs = dict(net.blobs)
    assert torch.equal(x, x0)                                   # the caller's tensor is intact
    assert blobs["c"].data_ptr() == seen["c"]                   # r1 overwrote the conv's top
    assert blobs["d"].data_ptr() != seen["d"]                   # "f" views d: r2 made a new one
    neuron.ReLULayer.allow_inplace = False
    try:
        with torch.no_grad():
            ref = net.forward(x=x)
    finally:
        neuron.ReLULayer.allow_inplace = True
    for k in out:
        assert torch.equal(out[k], ref[k])


def test_in_place_relu_never_overwrites_a_blob_another_layer_kept():
    # pool_a reads the convolution's output before the in-place ReLU and keeps it for its backward:
    # the ReLU must not overwrite it (the gradient through pool_a needs the pre-ReLU values).
    proto = """
    layer { name: "in" type: "Input" top: "x" top: "z"
            input_param { shape { dim: 2 dim: 2 dim: 6 dim: 6 } shape { dim: 2 dim: 3 dim: 3 dim: 3 } } }
    layer { name: "c" type: "Convolution" bottom: "x" top: "c"
            convolution_param { num_output: 3 kernel_size: 3 weight_filler { type: "gaussian" std: 1 } } }
    layer { name: "pool_a" type: "Pooling" bottom: "c" top: "a" pooling_param { pool: MAX kernel_size: 2 } }
    layer { name: "relu" type: "ReLU" bottom: "c" top: "c" }
    layer { name: "pool_b" type: "Pooling" bottom: "c" top: "b" pooling_param { pool: MAX kernel_size: 2 } }
    layer { name: "sum" type: "Eltwise" bottom: "a" bottom: "b" top: "s" }
    layer { name: "loss" type: "EuclideanLoss" bottom: "s" bottom: "z" top: "loss" }
    """
    x = torch.randn(2, 2, 6, 6, generator=torch.Generator().manual_seed(1))
    z = torch.zeros(2, 3, 3, 3)
    net = Net(proto, phase="TRAIN", seed=2)
    net.forward(x=x, z=z)
    a = net.blobs["a"].detach().clone()
    net.loss.backward()
    g = net.layer_dict["c"].blobs[0].grad.clone()
    ref = Net(proto, phase="TRAIN", seed=2)
    with torch.no_grad():
        c = F.conv2d(x, ref.layer_dict["c"].blobs[0], ref.layer_dict["c"].blobs[1])
    assert torch.equal(a, F.max_pool2d(c, 2, 1))         # pool_a saw the pre-ReLU values
    neuron.ReLULayer.allow_inplace = False
    try:
        ref.forward(x=x, z=z)
        ref.loss.backward()
    finally:
        neuron.ReLULayer.allow_inplace = True
    assert torch.allclose(g, ref.layer_dict["c"].blobs[0].grad)
