"""posenet_euler.pycaffe.Net: constructors, numpy blobs that share memory, forward/backward with
start/end, Caffe's diff semantics (in-place, Split sums, loss weights), batching, reshape, weights."""
import numpy as np
import pytest
import torch

import posenet_euler.pycaffe as caffe
from posenet_euler.errors import NetError

NET = """name: "small"
layer { name: "x" type: "Input" top: "x" input_param { shape { dim: 3 dim: 4 } } }
layer { name: "t" type: "Input" top: "t" input_param { shape { dim: 3 dim: 2 } } }
layer { name: "ip1" type: "InnerProduct" bottom: "x" top: "h"
        inner_product_param { num_output: 5 weight_filler { type: "gaussian" std: 0.5 }
                              bias_filler { type: "constant" value: 0.1 } } }
layer { name: "relu" type: "ReLU" bottom: "h" top: "h" }
layer { name: "ip2" type: "InnerProduct" bottom: "h" top: "p"
        inner_product_param { num_output: 2 weight_filler { type: "gaussian" std: 0.5 } } }
layer { name: "side" type: "TanH" bottom: "h" top: "s" }
layer { name: "loss" type: "EuclideanLoss" bottom: "p" bottom: "t" top: "loss" loss_weight: 2 }
"""


@pytest.fixture
def model(tmp_path):
    path = tmp_path / "net.prototxt"
    path.write_text(NET)
    return str(path)


def _autograd(net, x, t):
    """The same net's loss gradients by plain autograd on the posenet_euler Net."""
    core = net.core
    xt = torch.tensor(x, requires_grad=True)
    core.forward(x=xt, t=torch.tensor(t))
    core.loss.backward()
    grads = {n: p.grad.clone() for n, ps in core.params.items() for p in ps[:1]}
    for p in core.learnable_params():
        p.grad = None
    return xt.grad, grads


def test_constructors_and_phase(model, tmp_path, logbuf):
    assert caffe.Net(model, caffe.TRAIN).core.phase == "TRAIN"
    net = caffe.Net(model, caffe.TEST)
    net.save(str(tmp_path / "w.caffemodel"))
    for other in (caffe.Net(model, caffe.TEST, weights=str(tmp_path / "w.caffemodel")),
                  caffe.Net(model, str(tmp_path / "w.caffemodel"), caffe.TEST)):
        np.testing.assert_array_equal(other.params["ip1"][0].data, net.params["ip1"][0].data)
    assert "DEPRECATION WARNING" in logbuf.getvalue()
    with pytest.raises(TypeError, match="needs a phase"):
        caffe.Net(model)


def test_blobs_exist_shaped_and_share_memory(model):
    net = caffe.Net(model, caffe.TEST)
    assert list(net.blobs) == ["x", "t", "h", "p", "s", "loss"]
    assert net.blobs["h"].data.shape == (3, 5) and net.blobs["loss"].shape == ()
    assert (net.blobs["x"].num, net.blobs["x"].channels, net.blobs["x"].count) == (3, 4, 12)
    x = np.arange(12, dtype=np.float32).reshape(3, 4) / 10
    held = net.blobs["p"].data                 # an array taken before any forward
    net.blobs["x"].data[...] = x               # feeds the Input layer
    out = net.forward()
    w, b = net.params["ip1"][0].data, net.params["ip1"][1].data
    h = np.maximum(x @ w.T + b, 0)
    np.testing.assert_allclose(net.blobs["h"].data, h, rtol=1e-6)
    np.testing.assert_allclose(held, h @ net.params["ip2"][0].data.T + net.params["ip2"][1].data,
                               rtol=1e-5, atol=1e-6)
    assert out["s"] is not None and np.sum(net.blobs["s"].data, axis=1).shape == (3,)
    assert set(out) == {"loss", "s"} == set(net.outputs)
    # writing a parameter's .data writes the weights the next forward uses
    net.params["ip2"][0].data[...] = 0
    net.params["ip2"][1].data[...] = 1
    net.forward()
    np.testing.assert_array_equal(held, np.ones((3, 2), np.float32))


def test_backward_diffs_are_cafes(model):
    net = caffe.Net(model, caffe.TRAIN)
    rng = np.random.default_rng(0)
    x, t = rng.normal(size=(3, 4)).astype(np.float32), rng.normal(size=(3, 2)).astype(np.float32)
    gx, grads = _autograd(net, x, t)
    net.forward(x=x, t=t)
    net.backward()
    assert net.blob_loss_weights["loss"] == 2 and float(net.blobs["loss"].diff) == 2.0
    np.testing.assert_allclose(net.params["ip1"][0].diff, grads["ip1"].numpy(), rtol=1e-5)
    np.testing.assert_allclose(net.params["ip2"][0].diff, grads["ip2"].numpy(), rtol=1e-5)
    # no force_backward: an input's diff is not computed, as in Caffe
    assert not net.blobs["x"].diff.any()
    # the in-place blob "h" holds the diff at ip1's output (ReLU's bottom diff), as Caffe's one
    # buffer does; "s" (TanH) contributes no loss, so it is not part of the sum
    w2 = net.params["ip2"][0].data
    dp = 2 * (net.blobs["p"].data - t) / 3
    dh = (dp @ w2) * (net.blobs["h"].data > 0)
    np.testing.assert_allclose(net.blobs["h"].diff, dh, rtol=1e-5, atol=1e-7)
    # param diffs accumulate over backward passes until cleared
    before = net.params["ip1"][0].diff.copy()
    net.backward()
    np.testing.assert_allclose(net.params["ip1"][0].diff, 2 * before, rtol=1e-6)
    held = net.params["ip1"][0].diff
    net.clear_param_diffs()
    assert not held.any()


def test_force_backward_split_sums_and_start_end(model):
    path = model.replace("net.prototxt", "fb.prototxt")
    open(path, "w").write("force_backward: true\n" + NET)
    net = caffe.Net(path, caffe.TRAIN)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 4)).astype(np.float32)
    net.forward(x=x, t=np.zeros((3, 2), np.float32))
    net.blobs["s"].diff[...] = 1.0                  # a diff on the side output, as a user sets it
    diffs = net.backward()
    assert set(diffs) == {"x", "t"}
    core = net.core
    xt = torch.tensor(x, requires_grad=True)
    core.forward(x=xt, t=torch.zeros(3, 2))
    (core.loss + core.blobs["s"].sum()).backward()  # the loss plus the side output, summed at "h"
    np.testing.assert_allclose(net.blobs["x"].diff, xt.grad.numpy(), rtol=1e-5, atol=1e-7)
    # forward(start, end) runs those layers on the blobs as they are
    net.blobs["h"].data[...] = 1.0
    out = net.forward(start="ip2", end="ip2")
    assert set(out) == {"p"}
    np.testing.assert_allclose(out["p"], np.ones((3, 5)) @ net.params["ip2"][0].data.T
                               + net.params["ip2"][1].data, rtol=1e-6)
    # backward(start, end): one layer, from the diff set on its top
    net.blobs["p"].diff[...] = np.arange(6, dtype=np.float32).reshape(3, 2)
    got = net.backward(start="ip2", end="ip2")
    np.testing.assert_allclose(got["h"], np.arange(6.0).reshape(3, 2) @ net.params["ip2"][0].data,
                               rtol=1e-6)
    with pytest.raises(NetError, match="no such layer"):
        net.forward(end="nope")
    with pytest.raises(NetError, match="do not match net inputs"):
        net.forward(x=x)
    with pytest.raises(NetError, match="not batch sized"):
        net.forward(x=np.zeros((2, 4)), t=np.zeros((2, 2)))


def test_forward_all_batches_and_pads(model):
    net = caffe.Net(model, caffe.TEST)
    rng = np.random.default_rng(2)
    x, t = rng.normal(size=(7, 4)), rng.normal(size=(7, 2))
    out = net.forward_all(x=x, t=t, blobs=["p"])
    assert out["p"].shape == (7, 2) and out["s"].shape == (7, 5)
    for i in range(7):
        net.forward(x=x[i:i + 1].repeat(3, 0), t=t[i:i + 1].repeat(3, 0))
        np.testing.assert_allclose(out["p"][i], net.blobs["p"].data[0], rtol=1e-6)
    outs, diffs = net.forward_backward_all(x=x, t=t, diffs=["h"])
    assert outs["loss"].shape == (3,), "a 0-axis loss: one value per batch"
    assert diffs["h"].shape == (7, 5) and diffs["x"].shape == (7, 4)


def test_reshape_propagates_shapes(model):
    net = caffe.Net(model, caffe.TEST)
    net.blobs["x"].reshape(6, 4)
    net.blobs["t"].reshape(6, 2)
    net.reshape()
    assert net.blobs["h"].shape == (6, 5) and net.blobs["p"].shape == (6, 2)
    net.blobs["x"].data[...] = 1.0
    net.forward()
    assert net.blobs["s"].data.shape == (6, 5)
    net.blobs["x"].reshape(6, 3)
    with pytest.raises(NetError, match="cannot reshape"):
        net.reshape()


def test_layers_params_names_and_weights_files(model, tmp_path):
    net = caffe.Net(model, caffe.TRAIN)
    assert [l.type for l in net.layers] == ["Input", "Input", "InnerProduct", "ReLU",
                                            "InnerProduct", "TanH", "EuclideanLoss"]
    assert list(net.layer_dict) == net._layer_names and list(net.params) == ["ip1", "ip2"]
    assert net.layer_dict["ip1"].blobs[0].shape == (5, 4) and len(net.params["ip1"]) == 2
    assert net.top_names["relu"] == ["h"] and net.bottom_names["loss"] == ["p", "t"]
    assert net.inputs == ["x", "t"] and net._inputs == [0, 1]
    net.save_hdf5(str(tmp_path / "w.h5x"))   # HDF5 by content, whatever the name
    net.save(str(tmp_path / "w.caffemodel"))
    other = caffe.Net(model, caffe.TRAIN)
    other.load_hdf5(str(tmp_path / "w.h5x"))
    np.testing.assert_array_equal(other.params["ip2"][0].data, net.params["ip2"][0].data)
    third = caffe.Net(model, caffe.TEST)
    third.copy_from(str(tmp_path / "w.caffemodel"))
    np.testing.assert_array_equal(third.params["ip1"][1].data, net.params["ip1"][1].data)
    fourth = caffe.Net(model, caffe.TEST)
    fourth.share_with(net)
    net.params["ip1"][0].data[...] = 7.0
    assert np.all(fourth.params["ip1"][0].data == 7.0), "shared, not copied"


def test_sees_the_core_nets_own_forward(model):
    net = caffe.Net(model, caffe.TEST)
    net.core.forward(x=torch.ones(3, 4), t=torch.zeros(3, 2))
    np.testing.assert_allclose(net.blobs["p"].data, net.core.blobs["p"].detach().numpy())


def test_dummy_data_labels_written_through_blobs_stay(tmp_path):
    path = tmp_path / "d.prototxt"
    path.write_text("""
    layer { name: "data" type: "DummyData" top: "data" top: "label"
            dummy_data_param { shape { dim: 4 dim: 3 } shape { dim: 4 }
                               data_filler { type: "gaussian" } data_filler { type: "constant" } } }
    layer { name: "ip" type: "InnerProduct" bottom: "data" top: "ip" inner_product_param { num_output: 5 } }
    layer { name: "loss" type: "SoftmaxWithLoss" bottom: "ip" bottom: "label" top: "loss" }""")
    net = caffe.Net(str(path), caffe.TRAIN)
    net.blobs["label"].data[...] = [1, 2, 3, 4]
    net.forward()
    np.testing.assert_array_equal(net.blobs["label"].data, [1, 2, 3, 4])
    first = net.blobs["data"].data.copy()
    net.forward()
    assert not np.array_equal(first, net.blobs["data"].data)


def test_python_layer_in_pycaffe(tmp_path, monkeypatch):
    (tmp_path / "pyl_times.py").write_text(
        "import posenet_euler.pycaffe as caffe\n"
        "class Ten(caffe.Layer):\n"
        "    def reshape(self, bottom, top): top[0].reshape(*bottom[0].data.shape)\n"
        "    def forward(self, bottom, top): top[0].data[...] = 10 * bottom[0].data\n"
        "    def backward(self, top, propagate_down, bottom): bottom[0].diff[...] = 10 * top[0].diff\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    path = tmp_path / "p.prototxt"
    path.write_text("force_backward: true input: 'data' input_shape { dim: 2 dim: 3 }\n" + "".join(
        f"layer {{ type: 'Python' name: '{n}' bottom: '{b}' top: '{n}' "
        f"python_param {{ module: 'pyl_times' layer: 'Ten' }} }}\n"
        for n, b in (("one", "data"), ("two", "one"))))
    net = caffe.Net(str(path), caffe.TRAIN)
    assert net.layers[1].type == "Python" and type(net.layers[1]).__name__ == "Ten"
    net.blobs["two"].diff[...] = 3
    net.backward()                               # before any forward, as Caffe allows
    assert np.all(net.blobs["data"].diff == 300)
    net.blobs["data"].data[...] = 2
    assert np.all(net.forward()["two"] == 200)


def test_set_mode_gpu_warns_once_and_stays_on_the_cpu(model, logbuf, monkeypatch):
    caffe._state["warned"] = False
    caffe.set_mode_gpu()
    caffe.set_mode_gpu()
    assert logbuf.getvalue().count("set_mode_gpu") == 1 and caffe.mode() == "GPU"
    assert caffe.Net(model, caffe.TEST).core.device().type == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    caffe._state["warned"] = False
    caffe.set_mode_gpu()
    assert "keeps its nets on the CPU" in logbuf.getvalue()
    caffe.set_mode_cpu()
    assert caffe.mode() == "CPU"


def test_a_core_net_on_another_device_is_refused():
    class FakeCore:
        name = "n"

        def device(self):
            return torch.device("meta")
    with pytest.raises(NetError, match="numpy views of CPU memory"):
        caffe.Net.wrap(FakeCore())
