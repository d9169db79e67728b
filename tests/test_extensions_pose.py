"""LearnedWeightingLoss, Rotation6D and Rotation6DLoss (our extensions, not Caffe): closed forms,
gradients against finite differences (float64), scipy's rotations as the oracle, the prototxt
round trip (parse -> net -> forward), and the shipped small nets that use them."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from google.protobuf import text_format
from scipy.spatial.transform import Rotation

from posenet_euler.caffe import caffe_pb2
from posenet_euler.errors import NetError
from posenet_euler.layers import known_types
from posenet_euler.layers.extensions_pose import gram_schmidt, quat_matrix
from posenet_euler.net import Net
from posenet_euler.pose import geometry

ROT = np.random.default_rng(7)


def _net(text: str, phase="TRAIN") -> Net:
    p = caffe_pb2.NetParameter()
    text_format.Parse(text, p)
    return Net(p, phase=phase)


INPUTS = """
layer { name: "in" type: "Input" top: "a" top: "b" top: "c" top: "d"
  input_param { shape { dim: 4 dim: 3 } shape { dim: 4 dim: 3 } shape { dim: 4 dim: 4 }
                shape { dim: 4 dim: 4 } } }
layer { name: "lx" type: "EuclideanLoss" bottom: "a" bottom: "b" top: "lx" loss_weight: 0 }
layer { name: "lr" type: "EuclideanLoss" bottom: "c" bottom: "d" top: "lr" loss_weight: 0 }
"""


def _feed(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(4, n, generator=g) for k, n in (("a", 3), ("b", 3), ("c", 4), ("d", 4))}


def _plain(f):
    return float(((f["a"] - f["b"]) ** 2).sum() / 8 + ((f["c"] - f["d"]) ** 2).sum() / 8)


def test_registered_as_extensions():
    for t in ("LearnedWeightingLoss", "Rotation6D", "Rotation6DLoss"):
        assert t in known_types()


def test_learned_weighting_defaults_and_formula_through_a_prototxt():
    net = _net(INPUTS + 'layer { name: "L" type: "LearnedWeightingLoss" bottom: "lx" bottom: "lr" '
                        'top: "L" }')
    s = [float(p.detach()) for p in net.layer_dict["L"].blobs]
    assert s == [0.0, -3.0]                                    # geomapnet's s_x, s_r
    f = _feed()
    out = net.forward(**f)
    lx = float(((f["a"] - f["b"]) ** 2).sum() / 8)
    lr = float(((f["c"] - f["d"]) ** 2).sum() / 8)
    assert float(out["L"].detach()) == pytest.approx(lx + lr * math.exp(3.0) - 3.0, rel=1e-6)
    net.backward()
    gx, gr = (float(p.grad.detach()) for p in net.layer_dict["L"].blobs)
    assert gx == pytest.approx(1 - lx, rel=1e-5)               # dL/ds = 1 - L exp(-s)
    assert gr == pytest.approx(1 - lr * math.exp(3.0), rel=1e-5)


def test_learned_weighting_with_s_zero_is_the_plain_sum():
    fill = 'dummy_data_param { data_filler { value: 0 } data_filler { value: 0 } }'
    net = _net(INPUTS + 'layer { name: "L" type: "LearnedWeightingLoss" bottom: "lx" bottom: "lr" '
                        f'top: "L" {fill} }}')
    f = _feed(3)
    assert float(net.forward(**f)["L"].detach()) == pytest.approx(_plain(f), rel=1e-6)


def test_learned_weighting_gradcheck_float64():
    from posenet_euler.layers.extensions_pose import LearnedWeightingLossLayer
    net = _net(INPUTS + 'layer { name: "L" type: "LearnedWeightingLoss" bottom: "lx" bottom: "lr" '
                        'top: "L" }')
    layer: LearnedWeightingLossLayer = net.layer_dict["L"].double()

    l = [torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in (0.7, 2.3)]
    assert torch.autograd.gradcheck(lambda a, b: layer(a, b), l)
    s = [torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in (0.4, -1.2)]

    def by_s(s1, s2):
        return l[0].detach() * torch.exp(-s1) + s1 + l[1].detach() * torch.exp(-s2) + s2

    # the layer's own parameter gradient against the finite difference of its forward
    for i in range(2):
        with torch.no_grad():
            layer.blobs[0].copy_(s[0])
            layer.blobs[1].copy_(s[1])
        layer.zero_grad()
        layer(l[0].detach(), l[1].detach()).backward()
        h = 1e-6
        with torch.no_grad():
            layer.blobs[i] += h
            up = float(layer(l[0].detach(), l[1].detach()))
            layer.blobs[i] -= 2 * h
            dn = float(layer(l[0].detach(), l[1].detach()))
        assert float(layer.blobs[i].grad) == pytest.approx((up - dn) / (2 * h), rel=1e-6)
    assert torch.autograd.gradcheck(by_s, s)


def test_learned_weighting_rejects_bad_bottoms_and_filler_counts():
    with pytest.raises(NetError, match=r"layer 'L' \(type LearnedWeightingLoss\).*bottom 'a'"):
        _net(INPUTS + 'layer { name: "L" type: "LearnedWeightingLoss" bottom: "a" top: "L" }')
    with pytest.raises(NetError, match="1 data_filler"):
        _net(INPUTS + 'layer { name: "L" type: "LearnedWeightingLoss" bottom: "lx" bottom: "lr" '
                      'top: "L" dummy_data_param { data_filler { value: 1 } } }')


def test_gram_schmidt_closed_forms_and_scipy():
    eye = torch.tensor([[1.0, 0, 0, 0, 1, 0]], dtype=torch.float64)
    assert torch.allclose(gram_schmidt(eye)[0], torch.eye(3, dtype=torch.float64))
    R = Rotation.random(50, random_state=1).as_matrix()
    six = np.concatenate([R[:, :, 0], R[:, :, 1]], axis=1)    # an orthonormal pair: itself
    out = gram_schmidt(torch.from_numpy(six)).numpy()
    np.testing.assert_allclose(out, R, atol=1e-12)
    # a scaled, skewed pair gives the same rotation: only the span and orientation matter
    skew = np.concatenate([3 * R[:, :, 0], 0.5 * R[:, :, 1] + 2 * R[:, :, 0]], axis=1)
    np.testing.assert_allclose(gram_schmidt(torch.from_numpy(skew)).numpy(), R, atol=1e-12)
    np.testing.assert_allclose(geometry.rot6d_to_matrix(skew), R, atol=1e-12)
    q = geometry.rot6d_to_quat(skew)
    ref = Rotation.from_matrix(R).as_quat(scalar_first=True)
    ref *= np.sign(ref[:, :1])
    np.testing.assert_allclose(q, ref, atol=1e-10)
    np.testing.assert_allclose(quat_matrix(torch.from_numpy(ref)).numpy(), R, atol=1e-12)


def test_rotation6d_output_is_a_rotation_and_gradchecks():
    v = torch.from_numpy(ROT.normal(size=(8, 6))).requires_grad_(True)
    R = gram_schmidt(v).detach().numpy()
    assert np.all(geometry.is_rotation_matrix(R, 1e-10))
    assert torch.autograd.gradcheck(gram_schmidt, (v,))


def test_rotation6d_loss_closed_form_and_gradcheck():
    from posenet_euler.layers.extensions_pose import Rotation6DLossLayer
    p = caffe_pb2.LayerParameter(name="l", type="Rotation6DLoss", bottom=["v", "q"], top=["l"])
    from posenet_euler.layers.base import BuildContext
    layer = Rotation6DLossLayer(p, [(5, 6), (5, 4)], BuildContext()).double()
    R = Rotation.random(5, random_state=2)
    theta = np.radians([0.0, 10.0, 45.0, 90.0, 170.0])
    axis = Rotation.random(5, random_state=3).apply([1.0, 0, 0])
    R2 = Rotation.from_rotvec(axis * theta[:, None]) * R
    M = R2.as_matrix()
    six = torch.from_numpy(np.concatenate([M[:, :, 0], M[:, :, 1]], 1))
    q = torch.from_numpy(R.as_quat(scalar_first=True))
    want = np.sum(4 * (1 - np.cos(theta))) / (2 * 5)          # ||R1 - R2||_F^2 = 4 (1 - cos θ)
    assert float(layer(six, q)) == pytest.approx(want, rel=1e-10)
    assert float(layer(torch.from_numpy(np.concatenate([R.as_matrix()[:, :, 0],
                                                         R.as_matrix()[:, :, 1]], 1)), q)) < 1e-20
    v = (six + 0.1 * torch.from_numpy(ROT.normal(size=(5, 6)))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: layer(x, q), (v,))


def test_rotation6d_layer_through_a_prototxt():
    net = _net('layer { name: "in" type: "Input" top: "v" input_param { shape { dim: 2 dim: 6 } } }'
               'layer { name: "R" type: "Rotation6D" bottom: "v" top: "R" }', phase="TEST")
    v = torch.tensor([[1.0, 0, 0, 0, 1, 0], [0, 2, 0, -3, 0, 0]])
    R = net.forward(v=v)["R"].reshape(2, 3, 3)
    assert torch.allclose(R[0], torch.eye(3))
    assert torch.allclose(R[1], torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))
    with pytest.raises(NetError, match=r"type Rotation6D.*expected \(N, 6\)"):
        _net('layer { name: "in" type: "Input" top: "v" input_param { shape { dim: 2 dim: 4 } } }'
             'layer { name: "R" type: "Rotation6D" bottom: "v" top: "R" }')


@pytest.mark.parametrize("model,label", [("posenet_quaternion_learned_small", 7),
                                         ("posenet_euler_learned_small", 6),
                                         ("posenet_6d_small", 7)])
def test_shipped_small_nets_build_train_and_deploy(model, label):
    from posenet_euler.caffe.io import read_net_param
    from posenet_euler.paper.eval_net import detect_head_blobs
    from posenet_euler.paper.experiment import model_spec
    from posenet_euler.paper.net_edits import replace_data_with_inputs

    spec = model_spec(model)
    assert spec.resize == "85x64"
    tv = replace_data_with_inputs(read_net_param(spec.train_val), batch=2, label_dim=label)
    torch.manual_seed(0)
    net = Net(tv, phase="TRAIN")
    lab = torch.randn(2, label)
    if label == 7:
        lab[:, 3:] = torch.nn.functional.normalize(lab[:, 3:], dim=1)
    net.forward(data=torch.randn(2, 3, 64, 64), label=lab)
    assert torch.isfinite(net.loss)
    net.backward()
    deploy = read_net_param(spec.deploy)
    xyz, rot = detect_head_blobs(deploy)
    out = Net(deploy, phase="TEST").forward(data=torch.randn(1, 3, 64, 64))
    assert out[rot].shape[1] == (6 if model == "posenet_6d_small" else label - 3)
    assert out[xyz].shape[1] == 3


def test_evaluation_reads_a_6d_output_as_its_quaternion():
    from posenet_euler.data.labels import quat_of_rotation
    from posenet_euler.errors import DataError

    R = Rotation.random(4, random_state=5)
    M = R.as_matrix()
    six = np.concatenate([2 * M[:, :, 0], M[:, :, 1] - 0.3 * M[:, :, 0]], 1)
    q = quat_of_rotation(six)
    ref = R.as_quat(scalar_first=True)
    assert np.allclose(geometry.orientation_error_deg(q, ref), 0, atol=1e-6)
    with pytest.raises(DataError, match="blob 'r'.*parallel"):
        quat_of_rotation(np.array([[1.0, 0, 0, 2, 0, 0]]), where="blob 'r'")
