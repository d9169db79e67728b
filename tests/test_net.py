"""The net builder: phase/stage rules, wiring by name, in-place tops, params, weights I/O, errors."""
import numpy as np
import pytest
import torch

from posenet_euler import Net
from posenet_euler.caffe import caffe_pb2
from posenet_euler.errors import ModelFileError, NetError, PosenetEulerError

TINY = """
name: "tiny"
layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 2 dim: 3 } } }
layer { name: "label" type: "Input" top: "label" input_param { shape { dim: 2 dim: 2 } } }
layer { name: "ip1" type: "InnerProduct" bottom: "data" top: "ip1"
        param { lr_mult: 1 decay_mult: 1 } param { lr_mult: 2 decay_mult: 0 }
        inner_product_param { num_output: 4 weight_filler { type: "xavier" } bias_filler { type: "constant" value: 0.1 } } }
layer { name: "relu1" type: "ReLU" bottom: "ip1" top: "ip1" }
layer { name: "ip2" type: "InnerProduct" bottom: "ip1" top: "ip2"
        inner_product_param { num_output: 2 weight_filler { type: "gaussian" std: 0.5 } } }
layer { name: "drop" type: "Dropout" bottom: "ip2" top: "ip2" include { phase: TRAIN } dropout_param { dropout_ratio: 0.5 } }
layer { name: "loss" type: "EuclideanLoss" bottom: "ip2" bottom: "label" top: "loss" }
layer { name: "only_test" type: "ReLU" bottom: "ip2" top: "ip2_test" include { phase: TEST } }
layer { name: "staged" type: "ReLU" bottom: "ip2" top: "ip2_staged" include { stage: "extra" } }
layer { name: "lvl" type: "ReLU" bottom: "ip2" top: "ip2_lvl" include { min_level: 2 } }
"""


def test_phase_stage_level_rules():
    test = Net(TINY, phase="TEST")
    assert "only_test" in test.layer_names and "drop" not in test.layer_names
    assert "staged" not in test.layer_names and "lvl" not in test.layer_names
    train = Net(TINY, phase="TRAIN", stages=["extra"], level=3)
    assert "drop" in train.layer_names and "only_test" not in train.layer_names
    assert "staged" in train.layer_names and "lvl" in train.layer_names


def test_forward_outputs_loss_and_in_place_blob():
    net = Net(TINY)
    x = torch.randn(5, 3)  # a batch size other than the prototxt's, as Caffe reshapes
    y = torch.randn(5, 2)
    out = net.forward(data=x, label=y)
    assert list(out) == sorted(out), "Caffe orders outputs by blob name"
    assert set(out) == {"loss", "ip2_test"}
    w, b = net.params["ip1"]
    ip1 = torch.relu(x @ w.T + b)
    assert torch.allclose(net.blobs["ip1"], ip1), "an in-place top holds the last value"
    w2, b2 = net.params["ip2"]
    expect = ((ip1 @ w2.T + b2 - y) ** 2).sum() / (2 * 5)
    assert torch.allclose(net.loss, expect)
    net.backward()
    assert w.grad is not None and torch.isfinite(w.grad).all()


def test_param_specs_and_fillers():
    net = Net(TINY, seed=3)
    w, b = net.params["ip1"]
    assert (w.lr_mult, w.decay_mult, b.lr_mult, b.decay_mult) == (1.0, 1.0, 2.0, 0.0)
    w2, b2 = net.params["ip2"]
    assert (w2.lr_mult, b2.lr_mult) == (1.0, 1.0)
    assert torch.all(b == 0.1)
    assert float(w.detach().abs().max()) <= np.sqrt(3.0 / 3) + 1e-6, "xavier is uniform on fan-in"
    again = Net(TINY, seed=3)
    assert torch.equal(again.params["ip1"][0], w), "same seed, same fillers"


def test_shared_params_by_name():
    proto = """
    layer { name: "x" type: "Input" top: "x" input_param { shape { dim: 1 dim: 3 } } }
    layer { name: "a" type: "InnerProduct" bottom: "x" top: "a" param { name: "w" } param { name: "b" }
            inner_product_param { num_output: 3 weight_filler { type: "gaussian" } } }
    layer { name: "b" type: "InnerProduct" bottom: "a" top: "b" param { name: "w" } param { name: "b" }
            inner_product_param { num_output: 3 weight_filler { type: "gaussian" } } }
    """
    net = Net(proto)
    assert net.params["a"][0] is net.params["b"][0]
    assert len(net.learnable_params()) == 2


@pytest.mark.parametrize("proto, words", [
    ('layer { name: "r" type: "ReLU" bottom: "nothere" top: "r" }', ["'r'", "nothere"]),
    ('layer { name: "x" type: "Input" top: "x" input_param { shape { dim: 1 } } }\n'
     'layer { name: "e" type: "EuclideanLoss" bottom: "x" top: "e" }', ["'e'", "bottom"]),
    ('layer { name: "x" type: "Input" top: "x" input_param { shape { dim: 1 } } }\n'
     'layer { name: "z" type: "NoSuchLayer" bottom: "x" top: "z" }', ["'z'", "NoSuchLayer", "Convolution"]),
    ('layer { name: "x" type: "Input" top: "x" input_param { shape { dim: 1 } } }\n'
     'layer { name: "r1" type: "ReLU" bottom: "x" top: "y" }\n'
     'layer { name: "r2" type: "ReLU" bottom: "x" top: "y" }', ["'r2'", "multiple sources"]),
])
def test_build_errors_name_the_layer(proto, words):
    with pytest.raises(NetError) as ei:
        Net(proto)
    for w in words:
        assert w in str(ei.value)


def test_unknown_forward_input_is_an_error():
    with pytest.raises(NetError, match="not input blobs"):
        Net(TINY).forward(bogus=torch.zeros(1))


def test_save_and_copy_from_round_trip(tmp_path):
    a = Net(TINY, seed=1)
    b = Net(TINY, seed=2)
    assert not torch.equal(a.params["ip1"][0], b.params["ip1"][0])
    for ext in ("caffemodel", "caffemodel.h5"):
        path = tmp_path / f"w.{ext}"
        a.save(path)
        report = b.copy_from(path)
        assert report["loaded"] == ["ip1", "ip2"]
        for name in a.params:
            for p, q in zip(a.params[name], b.params[name]):
                assert torch.equal(p, q)


def test_copy_from_shape_mismatch_loads_nothing(tmp_path):
    other = TINY.replace("num_output: 2", "num_output: 5").replace('bottom: "ip2" bottom: "label"',
                                                                    'bottom: "ip2" bottom: "ip2"')
    src = Net(other, seed=1)
    path = tmp_path / "other.caffemodel"
    src.save(path)
    dst = Net(TINY, seed=2)
    before = [p.detach().clone() for p in dst.learnable_params()]
    with pytest.raises(ModelFileError) as ei:
        dst.copy_from(path)
    msg = str(ei.value)
    assert "ip2" in msg and "(5, 4)" in msg and "(2, 4)" in msg
    for p, q in zip(before, dst.learnable_params()):
        assert torch.equal(p, q), "no partial load"


@pytest.mark.parametrize("damage", ["truncate", "empty", "garbage"])
def test_copy_from_corrupt_file(tmp_path, damage):
    a = Net(TINY, seed=1)
    path = tmp_path / "w.caffemodel"
    a.save(path)
    raw = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(raw[: len(raw) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        path.write_bytes(bytes(range(256)) * 4)
    b = Net(TINY, seed=2)
    before = [p.detach().clone() for p in b.learnable_params()]
    with pytest.raises(PosenetEulerError) as ei:
        b.copy_from(path)
    assert "w.caffemodel" in str(ei.value)
    for p, q in zip(before, b.learnable_params()):
        assert torch.equal(p, q)


def test_copy_from_skips_absent_layers(tmp_path):
    src = Net(TINY.replace('name: "ip2"', 'name: "ip2_other"'), seed=1)
    path = tmp_path / "w.caffemodel"
    src.save(path)
    rep = Net(TINY).copy_from(path)
    assert rep["loaded"] == ["ip1"] and rep["skipped"] == ["ip2_other"] and rep["missing"] == ["ip2"]


def test_net_parameter_and_legacy_input():
    legacy = 'name: "l"\ninput: "data"\ninput_dim: 1\ninput_dim: 3\ninput_dim: 4\ninput_dim: 4\n' \
             'layer { name: "r" type: "ReLU" bottom: "data" top: "r" }'
    net = Net(legacy)
    out = net.forward(data=-torch.ones(1, 3, 4, 4))
    assert torch.equal(out["r"], torch.zeros(1, 3, 4, 4))
    msg = caffe_pb2.NetParameter()
    from google.protobuf import text_format
    text_format.Merge(TINY, msg)
    assert Net(msg).layer_names == Net(TINY).layer_names


def test_module_behaviour_state_dict_and_double():
    net = Net(TINY).double()
    x = torch.randn(2, 3, dtype=torch.float64)
    net.forward(data=x.float(), label=torch.zeros(2, 2))
    sd = net.state_dict()
    assert any(k.endswith("blobs.0") for k in sd)


# -- what Caffe accepts, and the pycaffe traps (issue 16) -------------------------------------------

def test_an_int_second_argument_is_pycaffes_phase_not_missing_weights():
    # pycaffe's Net(model, caffe.TRAIN): TRAIN == 0 used to read as "no weights" -> a TEST net.
    assert Net(TINY, caffe_pb2.TRAIN).phase == "TRAIN"
    assert "drop" in Net(TINY, caffe_pb2.TRAIN).layer_names
    assert Net(TINY, caffe_pb2.TEST).phase == "TEST"
    with pytest.raises(NetError, match="give the phase once"):
        Net(TINY, 0, phase="TEST")
    with pytest.raises(NetError, match="unknown phase 5"):
        Net(TINY, phase=5)


def test_blob_diff_is_refused_not_torchs_finite_difference():
    net = Net(TINY)
    net.forward(data=torch.randn(2, 3), label=torch.randn(2, 2))
    blob = net.blobs["ip1"]
    with pytest.raises(NetError, match="pycaffe") as ei:
        blob.diff
    assert isinstance(ei.value, AttributeError) and not hasattr(blob, "diff")
    assert type(blob * 2) is torch.Tensor and torch.equal(blob.detach(), net.blobs["ip1"].detach())
    assert sorted(net.blobs) == sorted(set(net.blob_names)) and len(net.blobs) == len(set(net.blob_names))


def test_blob_view_answers_autograd_for_the_blob_itself():
    # The view is an alias; without forwarding, retain_grad() on it would never see a gradient.
    net = Net(TINY, phase="TRAIN")
    net.forward(data=torch.randn(2, 3), label=torch.randn(2, 2))
    blob = net.blobs["ip1"]
    raw = net._blobs["ip1"]
    assert blob.grad_fn is raw.grad_fn and blob.grad_fn is not None and not blob.is_leaf
    blob.retain_grad()
    net.backward()
    assert blob.grad is not None and torch.equal(blob.grad, raw.grad)


def test_one_layer_name_twice_builds_as_in_caffe(tmp_path):
    # BVLC's mnist_autoencoder names two layers "loss"; Caffe builds it, and by name finds the later.
    proto = """
    layer { name: "x" type: "Input" top: "x" input_param { shape { dim: 2 dim: 3 } } }
    layer { name: "ip" type: "InnerProduct" bottom: "x" top: "a" inner_product_param { num_output: 3 } }
    layer { name: "ip" type: "InnerProduct" bottom: "a" top: "b"
            inner_product_param { num_output: 2 weight_filler { type: "gaussian" } } }
    layer { name: "loss" type: "EuclideanLoss" bottom: "a" bottom: "x" top: "l1" }
    layer { name: "loss" type: "EuclideanLoss" bottom: "b" bottom: "b" top: "l2" loss_weight: 0 }
    """
    net = Net(proto)
    x = torch.randn(2, 3)
    net.forward(x=x)
    first, second = net.layers[1], net.layers[2]
    assert net.layer_dict["ip"] is second and net.params["ip"][0].shape == (2, 3)
    a = x @ first.blobs[0].T + first.blobs[1]
    assert torch.allclose(net.blobs["l1"], ((a - x) ** 2).sum() / 4)
    assert float(net.blobs["l2"].detach()) == 0.0 and torch.allclose(net.loss, net.blobs["l1"])
    with torch.no_grad():
        second.blobs[0].fill_(0.5)
    net.save(tmp_path / "w.caffemodel")
    other = Net(proto)
    other.copy_from(tmp_path / "w.caffemodel")
    # the file holds both "ip" layers; like Caffe's name index, the later layer gets the weights
    assert torch.all(other.layers[2].blobs[0] == 0.5)


def test_a_loss_layer_without_top_gets_caffes_automatic_top():
    proto = """
    layer { name: "p" type: "Input" top: "p" input_param { shape { dim: 4 dim: 2 } } }
    layer { name: "t" type: "Input" top: "t" input_param { shape { dim: 4 dim: 2 } } }
    layer { name: "loss" type: "EuclideanLoss" bottom: "p" bottom: "t" loss_weight: 3 }
    """
    net = Net(proto)
    p, t = torch.randn(4, 2), torch.randn(4, 2)
    assert net.forward(p=p, t=t) == {} and net.outputs == []
    assert torch.allclose(net.loss, 3 * ((p - t) ** 2).sum() / 8)
    assert list(net.to_proto().layer[2].top) == []


@pytest.mark.parametrize("kind", ["WindowData", "MemoryData", "Crop"])
def test_caffe_types_we_do_not_implement_say_so_by_name(kind):
    with pytest.raises(NetError, match=f"Caffe's layer type '{kind}' is not supported"):
        Net(f'layer {{ name: "d" type: "{kind}" top: "d" }}')
