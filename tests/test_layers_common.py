"""Closed-form checks, float64 gradchecks and error messages of the neuron, common, normalization,
loss and data layers (Caffe's golden cases are in test_layers_golden.py)."""
from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
import torch
from torch.func import functional_call

from posenet_euler import Net
from posenet_euler.errors import DataError, NetError


def make_net(inputs: dict, body: str, phase: str = "TEST", **kw) -> Net:
    """A net of Input layers (name -> shape) followed by ``body``."""
    text = 'name: "t" force_backward: true\n'
    for n, s in inputs.items():
        dims = " ".join(f"dim: {d}" for d in s)
        text += f'layer {{ name: "in_{n}" type: "Input" top: "{n}" input_param {{ shape {{ {dims} }} }} }}\n'
    return Net(text + body, phase=phase, **kw)


def layer_of(inputs: dict, body: str, phase: str = "TEST", name: str = "l"):
    return make_net(inputs, body, phase).layer_dict[name]


def rand(*shape, seed=0, lo=None):
    x = torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    if lo is not None:  # keep away from a kink: |x| >= lo
        x = torch.where(x >= 0, x + lo, x - lo)
    return x


def gradcheck(layer, *bottoms, grad_bottoms=None):
    """float64 gradcheck w.r.t. the chosen bottoms and every learnable blob."""
    layer = layer.double()
    learn = [i for i, p in enumerate(layer.blobs) if p.requires_grad]
    names = [f"blobs.{i}" for i in learn]
    params = [layer.blobs[i].detach().clone().requires_grad_(True) for i in learn]
    grad_bottoms = range(len(bottoms)) if grad_bottoms is None else grad_bottoms
    xs = [b.double().clone().requires_grad_(i in grad_bottoms) for i, b in enumerate(bottoms)]
    n = len(xs)

    def f(*args):
        return functional_call(layer, dict(zip(names, args[n:])), tuple(args[:n]))

    assert torch.autograd.gradcheck(f, (*xs, *params), eps=1e-6, atol=1e-6, rtol=1e-4)


# -- gradchecks --------------------------------------------------------------------------------
NEURON_CASES = [
    ("ReLU", "", 0.05),
    ("ReLU", "relu_param { negative_slope: 0.1 }", 0.05),
    ("PReLU", 'prelu_param { filler { type: "gaussian" std: 0.3 } }', 0.05),
    ("PReLU", "prelu_param { channel_shared: true }", 0.05),
    ("Sigmoid", "", None), ("TanH", "", None), ("AbsVal", "", 0.05), ("BNLL", "", None),
    ("ELU", "elu_param { alpha: 0.7 }", 0.05),
    ("Power", "power_param { power: 3 scale: 0.5 shift: 0.2 }", None),
    ("Power", "power_param { power: 2 scale: -1.5 shift: 1 }", None),
    ("Exp", "exp_param { base: 2 scale: 0.5 shift: 0.3 }", None),
]


@pytest.mark.parametrize("type_,param,lo", NEURON_CASES)
def test_neuron_gradcheck(type_, param, lo):
    l = layer_of({"x": (2, 3, 2, 2)}, f'layer {{ name: "l" type: "{type_}" bottom: "x" top: "y" {param} }}')
    gradcheck(l, rand(2, 3, 2, 2, lo=lo))


def test_log_and_power_fractional_gradcheck():
    x = rand(2, 3).abs() + 0.5
    gradcheck(layer_of({"x": (2, 3)}, 'layer { name: "l" type: "Log" bottom: "x" top: "y" '
                                      'log_param { base: 10 scale: 2 shift: 0.1 } }'), x)
    gradcheck(layer_of({"x": (2, 3)}, 'layer { name: "l" type: "Power" bottom: "x" top: "y" '
                                      'power_param { power: 0.5 scale: 2 } }'), x)


def test_blob_plumbing_gradcheck():
    a, b, c = rand(2, 2, 3, seed=1), rand(2, 1, 3, seed=2), rand(2, 3, 3, seed=3)
    gradcheck(layer_of({"a": a.shape, "b": b.shape, "c": c.shape},
                       'layer { name: "l" type: "Concat" bottom: "a" bottom: "b" bottom: "c" top: "y" }'),
              a, b, c)
    x = rand(2, 6, 3)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "Slice" bottom: "x" top: "p" top: "q" '
                                       'top: "r" slice_param { axis: 1 slice_point: 1 slice_point: 4 } }'),
              x)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "Flatten" bottom: "x" top: "y" }'), x)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "Reshape" bottom: "x" top: "y" '
                                       'reshape_param { shape { dim: 0 dim: -1 } } }'), x)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "Softmax" bottom: "x" top: "y" '
                                       'softmax_param { axis: 2 } }'), x)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "Split" bottom: "x" top: "p" top: "q" }'),
              x)


@pytest.mark.parametrize("op", ["SUM coeff: 0.5 coeff: -2 coeff: 1", "PROD", "MAX"])
def test_eltwise_gradcheck(op):
    xs = [rand(2, 3, 2, seed=s) for s in range(3)]
    l = layer_of({n: (2, 3, 2) for n in "abc"},
                 'layer { name: "l" type: "Eltwise" bottom: "a" bottom: "b" bottom: "c" top: "y" '
                 f'eltwise_param {{ operation: {op} }} }}')
    gradcheck(l, *xs)


def test_eltwise_max_ties_follow_caffe():
    """Caffe compares bottoms 0 and 1 with '>' (a tie goes to 1), later bottoms only when greater."""
    l = layer_of({n: (3,) for n in "abc"},
                 'layer { name: "l" type: "Eltwise" bottom: "a" bottom: "b" bottom: "c" top: "y" '
                 'eltwise_param { operation: MAX } }')
    a = torch.tensor([1.0, 2.0, 0.0], requires_grad=True)
    b = torch.tensor([1.0, 1.0, 0.0], requires_grad=True)
    c = torch.tensor([1.0, 0.0, 0.5], requires_grad=True)
    l(a, b, c).sum().backward()
    assert a.grad.tolist() == [0, 1, 0]
    assert b.grad.tolist() == [1, 0, 0]
    assert c.grad.tolist() == [0, 0, 1]


def test_normalization_gradcheck():
    x = rand(3, 2, 2, 2)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "BatchNorm" bottom: "x" top: "y" }',
                       phase="TRAIN"), x)
    bn = layer_of({"x": x.shape}, 'layer { name: "l" type: "BatchNorm" bottom: "x" top: "y" }')
    with torch.no_grad():
        bn.blobs[0].copy_(torch.tensor([0.5, -1.0]))
        bn.blobs[1].copy_(torch.tensor([2.0, 3.0]))
        bn.blobs[2].fill_(2.0)
    gradcheck(bn, x)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "Scale" bottom: "x" top: "y" scale_param '
                                       '{ axis: 1 num_axes: 2 bias_term: true filler { type: "gaussian" } '
                                       'bias_filler { type: "gaussian" } } }'), x)
    s = rand(2, 2, seed=5)
    gradcheck(layer_of({"x": x.shape, "s": s.shape},
                       'layer { name: "l" type: "Scale" bottom: "x" bottom: "s" top: "y" '
                       'scale_param { bias_term: true bias_filler { type: "gaussian" } } }'), x, s)
    gradcheck(layer_of({"x": x.shape, "s": s.shape},
                       'layer { name: "l" type: "Bias" bottom: "x" bottom: "s" top: "y" }'), x, s)
    gradcheck(layer_of({"x": x.shape}, 'layer { name: "l" type: "Bias" bottom: "x" top: "y" bias_param '
                                       '{ axis: -1 filler { type: "gaussian" } } }'), x)


def test_loss_gradcheck():
    p, t = rand(4, 3, seed=1), rand(4, 1, 3, seed=2)
    gradcheck(layer_of({"p": p.shape, "t": t.shape},
                       'layer { name: "l" type: "EuclideanLoss" bottom: "p" bottom: "t" top: "loss" }'), p, t)
    x, lab = rand(3, 4, 2, seed=3), torch.tensor([[0.0, 3.0], [1.0, 2.0], [2.0, 2.0]])
    for lp in ("", "loss_param { ignore_label: 2 normalization: FULL }", "loss_param { normalize: false }"):
        gradcheck(layer_of({"x": x.shape, "lab": lab.shape},
                           f'layer {{ name: "l" type: "SoftmaxWithLoss" bottom: "x" bottom: "lab" top: "loss" '
                           f'{lp} }}'), x, lab, grad_bottoms=[0])
    tgt = (rand(3, 4, 2, seed=4) > 0).double()
    gradcheck(layer_of({"x": x.shape, "t": x.shape},
                       'layer { name: "l" type: "SigmoidCrossEntropyLoss" bottom: "x" bottom: "t" top: "loss" }'),
              x, tgt, grad_bottoms=[0])


# -- closed forms ------------------------------------------------------------------------------
def test_euclidean_loss_by_hand_with_loss_weight():
    net = make_net({"p": (2, 3), "t": (2, 3)},
                   'layer { name: "loss" type: "EuclideanLoss" bottom: "p" bottom: "t" top: "loss" '
                   'loss_weight: 0.3 }')
    p = torch.tensor([[1.0, 2.0, 3.0], [0.0, -1.0, 4.0]], requires_grad=True)
    t = torch.tensor([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]], requires_grad=True)
    net.forward(p=p, t=t)
    loss = net.blobs["loss"]
    assert loss.shape == ()
    assert loss.item() == pytest.approx((0 + 4 + 4 + 1 + 4 + 9) / (2 * 2))
    assert net.loss.item() == pytest.approx(0.3 * 22 / 4)
    net.backward()
    torch.testing.assert_close(p.grad, 0.3 * (p - t).detach() / 2)
    torch.testing.assert_close(t.grad, -0.3 * (p - t).detach() / 2)


def test_softmax_loss_normalizations_and_second_top():
    x = torch.tensor([[2.0, 0.0, -1.0], [0.5, 0.5, 0.0], [1.0, 3.0, 0.0], [0.0, 0.0, 0.0]])
    lab = torch.tensor([0.0, 1.0, 2.0, 1.0])
    nll = -torch.log_softmax(x, 1)[torch.arange(4), lab.long()]
    cases = {"": nll.mean(), "loss_param { ignore_label: 1 }": (nll[0] + nll[2]) / 2,
             "loss_param { ignore_label: 1 normalization: FULL }": (nll[0] + nll[2]) / 4,
             "loss_param { ignore_label: 1 normalization: NONE }": nll[0] + nll[2],
             "loss_param { normalize: false }": nll.sum() / 4,
             "loss_param { ignore_label: 1 normalize: true }": (nll[0] + nll[2]) / 2}
    for lp, want in cases.items():
        net = make_net({"x": (4, 3), "lab": (4,)},
                       f'layer {{ name: "l" type: "SoftmaxWithLoss" bottom: "x" bottom: "lab" top: "loss" '
                       f'top: "prob" {lp} }}')
        net.forward(x=x, lab=lab)
        assert net.blobs["loss"].item() == pytest.approx(want.item(), rel=1e-6), lp
        torch.testing.assert_close(net.blobs["prob"], torch.softmax(x, 1))
        assert net.loss.item() == pytest.approx(want.item(), rel=1e-6)  # prob has loss_weight 0


def test_softmax_loss_underflow_is_clamped_like_caffe():
    l = layer_of({"x": (1, 2), "lab": (1,)},
                 'layer { name: "l" type: "SoftmaxWithLoss" bottom: "x" bottom: "lab" top: "loss" }')
    x = torch.tensor([[0.0, 500.0]], requires_grad=True)
    loss = l(x, torch.tensor([0.0]))
    assert loss.item() == pytest.approx(-math.log(np.finfo(np.float32).tiny), rel=1e-6)
    loss.backward()
    torch.testing.assert_close(x.grad, torch.tensor([[-1.0, 1.0]]))


def test_accuracy_top_k_ignore_and_per_class():
    net = make_net({"x": (5, 3), "lab": (5,)},
                   'layer { name: "acc" type: "Accuracy" bottom: "x" bottom: "lab" top: "acc" top: "pc" '
                   'accuracy_param { top_k: 1 ignore_label: 2 } }')
    x = torch.tensor([[0.9, 0.1, 0.0], [0.2, 0.7, 0.1], [0.5, 0.5, 0.0], [0.1, 0.2, 0.7], [0.6, 0.3, 0.1]],
                     requires_grad=True)
    lab = torch.tensor([0.0, 0.0, 1.0, 2.0, 1.0])
    out = net.forward(x=x, lab=lab)
    # row 2 ties: Caffe counts an equal score as better, so top-1 misses.
    assert out["acc"].item() == pytest.approx(1 / 4)
    assert out["pc"].tolist() == [pytest.approx(0.5), 0.0, 0.0]
    assert not out["acc"].requires_grad and net.loss is None


def test_dropout_train_scaling_and_reproducibility():
    body = 'layer { name: "d" type: "Dropout" bottom: "x" top: "y" dropout_param { dropout_ratio: 0.3 } }'
    x = torch.full((400, 250), 3.0, requires_grad=True)
    net = make_net({"x": x.shape}, body, phase="TRAIN", seed=7)
    y = net.forward(x=x)["y"]
    kept = y != 0
    torch.testing.assert_close(y[kept].detach(), torch.full_like(y[kept].detach(), 3.0 / 0.7))
    assert kept.double().mean().item() == pytest.approx(0.7, abs=0.01)
    assert y.mean().item() == pytest.approx(3.0, rel=0.02)
    y.sum().backward()
    torch.testing.assert_close(x.grad, kept.float() / 0.7)
    again = make_net({"x": x.shape}, body, phase="TRAIN", seed=7).forward(x=x)["y"]
    assert torch.equal(again, y)
    assert not torch.equal(net.forward(x=x)["y"], y)  # a new mask each forward
    test = make_net({"x": x.shape}, body, phase="TEST").forward(x=x)["y"]
    assert torch.equal(test, x)


def test_batchnorm_train_running_averages():
    net = make_net({"x": (4, 3, 2, 2)}, 'layer { name: "bn" type: "BatchNorm" bottom: "x" top: "y" '
                   'batch_norm_param { moving_average_fraction: 0.9 eps: 1e-3 } }', phase="TRAIN")
    bn = net.layer_dict["bn"]
    assert [p.lr_mult for p in bn.blobs] == [0.0, 0.0, 0.0]
    assert [s.lr_mult for s in net.to_proto().layer[1].param] == [0.0, 0.0, 0.0]
    x1, x2 = rand(4, 3, 2, 2, seed=1).float(), rand(4, 3, 2, 2, seed=2).float() * 2 + 1
    m = 4 * 2 * 2
    y1 = net.forward(x=x1)["y"]
    mu1, v1 = x1.mean((0, 2, 3)), x1.var((0, 2, 3), unbiased=False)
    torch.testing.assert_close(y1, (x1 - mu1[:, None, None]) / torch.sqrt(v1[:, None, None] + 1e-3))
    net.forward(x=x2)
    mu2, v2 = x2.mean((0, 2, 3)), x2.var((0, 2, 3), unbiased=False)
    torch.testing.assert_close(bn.blobs[2].detach(), torch.tensor([0.9 * 1 + 1]))
    torch.testing.assert_close(bn.blobs[0].detach(), 0.9 * mu1 + mu2)
    torch.testing.assert_close(bn.blobs[1].detach(), (0.9 * v1 + v2) * m / (m - 1))


def test_batchnorm_global_stats_and_zero_scale_factor():
    net = make_net({"x": (2, 2)}, 'layer { name: "bn" type: "BatchNorm" bottom: "x" top: "y" }')
    x = torch.tensor([[1.0, 2.0], [3.0, -4.0]])
    torch.testing.assert_close(net.forward(x=x)["y"], x / math.sqrt(1e-5))  # all blobs zero
    bn = net.layer_dict["bn"]
    with torch.no_grad():
        bn.blobs[0].copy_(torch.tensor([2.0, 4.0]))
        bn.blobs[1].copy_(torch.tensor([8.0, 2.0]))
        bn.blobs[2].fill_(2.0)
    want = (x - torch.tensor([1.0, 2.0])) / torch.sqrt(torch.tensor([4.0, 1.0]) + 1e-5)
    torch.testing.assert_close(net.forward(x=x)["y"], want)


def test_reshape_copy_infer_and_batch_change():
    net = make_net({"x": (2, 3, 2, 2)},
                   'layer { name: "r" type: "Reshape" bottom: "x" top: "y" reshape_param { shape { dim: 0 '
                   'dim: -1 dim: 2 } } }\n'
                   'layer { name: "r2" type: "Reshape" bottom: "x" top: "z" reshape_param { shape { dim: 6 } '
                   'axis: 1 num_axes: 2 } }\n'
                   'layer { name: "f" type: "Flatten" bottom: "x" top: "f" flatten_param { axis: 2 } }')
    assert net.blob_shapes["y"] == (2, 6, 2) and net.blob_shapes["z"] == (2, 6, 2)
    assert net.blob_shapes["f"] == (2, 3, 4)
    out = net.forward(x=torch.arange(5 * 12.0).reshape(5, 3, 2, 2))
    assert out["y"].shape == (5, 6, 2) and out["z"].shape == (5, 6, 2) and out["f"].shape == (5, 3, 4)
    assert torch.equal(out["y"].flatten(), torch.arange(60.0))


def test_slice_equal_split_and_concat_legacy_dim():
    net = make_net({"x": (2, 6)}, 'layer { name: "s" type: "Slice" bottom: "x" top: "a" top: "b" top: "c" '
                   'slice_param { slice_dim: 1 } }\n'
                   'layer { name: "c" type: "Concat" bottom: "c" bottom: "a" top: "y" concat_param '
                   '{ concat_dim: 1 } }\nlayer { name: "sil" type: "Silence" bottom: "b" }')
    x = torch.arange(12.0).reshape(2, 6)
    out = net.forward(x=x)
    assert list(out) == ["y"]
    assert torch.equal(out["y"], torch.cat([x[:, 4:], x[:, :2]], 1))


def test_argmax():
    net = make_net({"x": (2, 4)}, 'layer { name: "a" type: "ArgMax" bottom: "x" top: "i" argmax_param '
                   '{ top_k: 2 out_max_val: true } }\nlayer { name: "b" type: "ArgMax" bottom: "x" top: "j" '
                   'argmax_param { axis: 1 } }')
    x = torch.tensor([[0.1, 0.9, 0.5, 0.0], [3.0, 1.0, 2.0, 4.0]])
    out = net.forward(x=x)
    assert out["i"].shape == (2, 2, 2)
    assert out["i"][0].tolist() == [[1, 2], [pytest.approx(0.9), 0.5]]
    assert out["j"].flatten().tolist() == [1, 3]


# -- data layers -------------------------------------------------------------------------------
def _write_h5(path, rows):
    with h5py.File(path, "w") as f:
        f["data"] = np.asarray(rows, dtype=np.float64)[:, None, None].repeat(2, 2)
        f["label"] = np.stack([np.asarray(rows), -np.asarray(rows)], 1).astype(np.float32)


def _hdf5_net(tmp_path, extra="", phase="TRAIN", **kw):
    proto = tmp_path / "net.prototxt"
    proto.write_text('layer { name: "h" type: "HDF5Data" top: "data" top: "label" hdf5_data_param '
                     f'{{ source: "lists/list.txt" batch_size: 4 {extra} }} }}')
    return Net(str(proto), phase=phase, **kw)


def test_hdf5_data_order_wrap_and_relative_paths(tmp_path):
    (tmp_path / "lists").mkdir()
    _write_h5(tmp_path / "lists" / "a.h5", [0, 1, 2])
    _write_h5(tmp_path / "b.h5", [3, 4])
    # One entry relative to the list's folder, one relative to the prototxt's.
    (tmp_path / "lists" / "list.txt").write_text("a.h5\nb.h5\n")
    net = _hdf5_net(tmp_path)
    assert net.blob_shapes == {"data": (4, 1, 2), "label": (4, 2)}
    seen = []
    for _ in range(3):
        out = net.forward()
        assert out["data"].dtype == torch.float32
        assert torch.equal(out["label"][:, 1], -out["label"][:, 0])
        assert torch.equal(out["data"][:, 0, 0], out["label"][:, 0])
        seen.append(out["label"][:, 0].int().tolist())
    assert seen == [[0, 1, 2, 3], [4, 0, 1, 2], [3, 4, 0, 1]]
    # Caffe's Skip: rank r of w takes every w-th row in TRAIN.
    ranked = _hdf5_net(tmp_path, rank=1, world_size=2)
    assert ranked.forward()["label"][:, 0].int().tolist() == [1, 3, 0, 2]


def test_hdf5_data_shuffle_is_a_seeded_permutation(tmp_path):
    (tmp_path / "lists").mkdir()
    _write_h5(tmp_path / "lists" / "a.h5", list(range(8)))
    (tmp_path / "lists" / "list.txt").write_text("a.h5\n")
    runs = []
    for _ in range(2):
        net = _hdf5_net(tmp_path, "shuffle: true", seed=3)
        runs.append(net.forward()["label"][:, 0].int().tolist() + net.forward()["label"][:, 0].int().tolist())
    assert runs[0] == runs[1] and sorted(runs[0]) == list(range(8))


def test_hdf5_data_errors(tmp_path):
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "list.txt").write_text("missing.h5\n")
    with pytest.raises(DataError, match="layer 'h'.*missing.h5"):
        _hdf5_net(tmp_path)
    with h5py.File(tmp_path / "lists" / "c.h5", "w") as f:
        f["data"] = np.zeros((2, 3))
    (tmp_path / "lists" / "list.txt").write_text("c.h5\n")
    with pytest.raises(DataError, match="no dataset 'label'"):
        _hdf5_net(tmp_path)


# -- errors name the layer ---------------------------------------------------------------------
@pytest.mark.parametrize("inputs,body,pattern", [
    ({"a": (2, 3, 4), "b": (2, 3, 5)},
     'layer { name: "cat" type: "Concat" bottom: "a" bottom: "b" top: "y" }',
     r"layer 'cat' \(type Concat\).*bottom 0 \('a'\) has shape \(2, 3, 4\).*bottom 1 \('b'\) has shape \(2, 3, 5\)"),
    ({"x": (2, 6)}, 'layer { name: "sl" type: "Slice" bottom: "x" top: "a" top: "b" slice_param { slice_point: 7 } }',
     r"layer 'sl' \(type Slice\).*slice_point 7 is out of range"),
    ({"x": (2, 5)}, 'layer { name: "sl" type: "Slice" bottom: "x" top: "a" top: "b" }',
     r"layer 'sl'.*do not evenly divide"),
    ({"a": (2, 3), "b": (3, 2)}, 'layer { name: "el" type: "Eltwise" bottom: "a" bottom: "b" top: "y" }',
     r"layer 'el' \(type Eltwise\).*'a'.*\(2, 3\).*'b'.*\(3, 2\)"),
    ({"a": (2, 3), "b": (2, 4)}, 'layer { name: "eu" type: "EuclideanLoss" bottom: "a" bottom: "b" top: "l" }',
     r"layer 'eu' \(type EuclideanLoss\).*'a' has shape \(2, 3\), 'b' has shape \(2, 4\)"),
    ({"x": (2, 3)}, 'layer { name: "rs" type: "Reshape" bottom: "x" top: "y" reshape_param { shape { dim: -1 dim: 4 } } }',
     r"layer 'rs' \(type Reshape\).*not divisible"),
    ({"x": (2, 3)}, 'layer { name: "rs" type: "Reshape" bottom: "x" top: "y" reshape_param { shape { dim: -1 dim: -1 } } }',
     r"layer 'rs'.*several -1"),
    ({"x": (2, 3)}, 'layer { name: "bn" type: "BatchNorm" bottom: "x" top: "y" param { lr_mult: 1 } }',
     r"layer 'bn' \(type BatchNorm\).*cannot be learned"),
    ({"x": (2, 3), "l": (3,)}, 'layer { name: "sm" type: "SoftmaxWithLoss" bottom: "x" bottom: "l" top: "y" }',
     r"layer 'sm'.*same first dimension"),
    ({"x": (2, 3)}, 'layer { name: "el" type: "Eltwise" bottom: "x" bottom: "x" top: "y" eltwise_param '
                    '{ operation: MAX coeff: 1 coeff: 2 } }', r"layer 'el'.*only used with operation SUM"),
])
def test_setup_errors_name_the_layer(inputs, body, pattern):
    with pytest.raises(NetError, match=pattern):
        make_net(inputs, body)


def test_forward_errors_name_the_layer():
    net = make_net({"x": (2, 3), "t": (2, 3)},
                   'layer { name: "eu" type: "EuclideanLoss" bottom: "x" bottom: "t" top: "l" }\n'
                   'layer { name: "rs" type: "Reshape" bottom: "x" top: "y" reshape_param { shape { dim: 0 dim: 3 } } }')
    with pytest.raises(NetError, match=r"layer 'eu'.*\(4, 3\).*\(4, 2\)"):
        net.forward(x=torch.zeros(4, 3), t=torch.zeros(4, 2))
    net = make_net({"x": (2, 4), "l": (2,)},
                   'layer { name: "sm" type: "SoftmaxWithLoss" bottom: "x" bottom: "l" top: "y" }')
    with pytest.raises(NetError, match=r"layer 'sm'.*label 4 is out of range for 4 classes"):
        net.forward(x=torch.zeros(2, 4), l=torch.tensor([0.0, 4.0]))


def test_default_fillers_and_blob_shapes():
    net = make_net({"x": (2, 3, 2)}, 'layer { name: "p" type: "PReLU" bottom: "x" top: "a" }\n'
                   'layer { name: "q" type: "PReLU" bottom: "x" top: "b" prelu_param { channel_shared: true } }\n'
                   'layer { name: "s" type: "Scale" bottom: "x" top: "c" scale_param { bias_term: true } }\n'
                   'layer { name: "bn" type: "BatchNorm" bottom: "x" top: "d" }')
    p = net.params
    assert p["p"][0].tolist() == [0.25] * 3 and p["q"][0].shape == ()
    assert p["s"][0].tolist() == [1.0] * 3 and p["s"][1].tolist() == [0.0] * 3
    assert [tuple(b.shape) for b in p["bn"]] == [(3,), (3,), (1,)]
    x = torch.tensor([[[-2.0, 1.0]] * 3] * 2)
    assert net.forward(x=x)["b"][0, 0].tolist() == [-0.5, 1.0]
