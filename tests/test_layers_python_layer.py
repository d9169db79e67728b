"""Python layers (type "Python") in posenet_euler.Net: setup/reshape/forward/backward over Blobs,
param_str, phase, parameters that train, and errors that name the layer."""
import sys
import textwrap

import numpy as np
import pytest
import torch

from posenet_euler import Net, get_solver
from posenet_euler.errors import NetError

MODULE = textwrap.dedent('''
    import numpy as np
    import posenet_euler.pycaffe as caffe

    class Times(caffe.Layer):
        """top = k * bottom, k from param_str; counts its calls."""
        def setup(self, bottom, top):
            self.k = float(self.param_str or 10)
            self.calls = []
        def reshape(self, bottom, top):
            top[0].reshape(*bottom[0].data.shape)
        def forward(self, bottom, top):
            self.calls.append("forward")
            top[0].data[...] = self.k * bottom[0].data
        def backward(self, top, propagate_down, bottom):
            self.calls.append(("backward", list(propagate_down)))
            if propagate_down[0]:
                bottom[0].diff[...] = self.k * top[0].diff

    class Scale(caffe.Layer):
        """top = w * bottom with one learnable scalar w (a parameter blob)."""
        def setup(self, bottom, top):
            self.blobs.add_blob(1)
            self.blobs[0].data[...] = 1.0
        def reshape(self, bottom, top):
            top[0].reshape(*bottom[0].shape)
        def forward(self, bottom, top):
            top[0].data[...] = self.blobs[0].data[0] * bottom[0].data
        def backward(self, top, propagate_down, bottom):
            self.blobs[0].diff[0] += np.sum(top[0].diff * bottom[0].data)
            bottom[0].diff[...] = self.blobs[0].data[0] * top[0].diff

    class Phase(caffe.Layer):
        def reshape(self, bottom, top):
            top[0].reshape()
        def forward(self, bottom, top):
            top[0].data[()] = self.phase

    class Broken(caffe.Layer):
        def setup(self, bottom, top):
            raise ValueError("bad param_str")
''')


@pytest.fixture
def pymod(tmp_path, monkeypatch):
    (tmp_path / "pylayers_t.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "pylayers_t"


def _net(layer, extra="", n=4):
    return f"""
    layer {{ name: "x" type: "Input" top: "x" input_param {{ shape {{ dim: {n} dim: 3 }} }} }}
    layer {{ name: "py" type: "Python" bottom: "x" top: "y"
            python_param {{ module: "pylayers_t" layer: "{layer}" {extra} }} }}
    """


def test_forward_backward_through_autograd(pymod):
    net = Net(_net("Times", 'param_str: "3"'))
    assert net.blob_shapes["y"] == (4, 3)
    x = torch.randn(4, 3, requires_grad=True)
    y = net.forward(x=x)["y"]
    assert torch.allclose(y, 3 * x)
    (y * torch.arange(12.0).reshape(4, 3)).sum().backward()
    assert torch.allclose(x.grad, 3 * torch.arange(12.0).reshape(4, 3))
    py = net.layers[1].py
    assert py.calls == ["forward", ("backward", [True])]
    # Caffe reshapes on every forward: another batch size goes through
    assert net.forward(x=torch.ones(7, 3))["y"].shape == (7, 3)


def test_parameters_train_save_and_load(pymod, tmp_path):
    (tmp_path / "net.prototxt").write_text("""
    layer { name: "x" type: "DummyData" top: "x"
            dummy_data_param { shape { dim: 4 dim: 3 } data_filler { type: "gaussian" } } }
    layer { name: "t" type: "DummyData" top: "t" dummy_data_param { shape { dim: 4 dim: 3 } } }
    layer { name: "py" type: "Python" bottom: "x" top: "y"
            python_param { module: "pylayers_t" layer: "Scale" } }
    layer { name: "loss" type: "EuclideanLoss" bottom: "y" bottom: "t" top: "loss" }""")
    (tmp_path / "solver.prototxt").write_text(
        'net: "net.prototxt" base_lr: 0.1 lr_policy: "fixed" max_iter: 30 display: 0 '
        f'snapshot_prefix: "{tmp_path}/s" random_seed: 1\n')
    solver = get_solver(str(tmp_path / "solver.prototxt"))
    w = solver.net.params["py"][0]
    assert float(w.detach()) == 1.0
    losses = []
    for _ in range(30):
        solver.step(1)
        losses.append(float(solver.net.loss.detach()))
    assert losses[-1] < 0.05 * losses[0], "the target is 0, so w must shrink towards 0"
    assert abs(float(w.detach())) < 0.3
    solver.net.save(tmp_path / "w.caffemodel")
    other = Net(str(tmp_path / "net.prototxt"))
    other.copy_from(tmp_path / "w.caffemodel")
    assert float(other.params["py"][0].detach()) == pytest.approx(float(w.detach()))


def test_phase_is_caffes_int(pymod):
    proto = 'layer { name: "p" type: "Python" top: "phase" python_param { module: "pylayers_t" layer: "Phase" } }'
    assert float(Net(proto, phase="TRAIN").forward()["phase"]) == 0.0
    assert float(Net(proto, phase="TEST").forward()["phase"]) == 1.0


@pytest.mark.parametrize("layer, words", [
    ("Broken", "setup raised ValueError: bad param_str"),
    ("Nope", "module 'pylayers_t' has no class 'Nope'"),
])
def test_errors_name_the_layer_and_the_class(pymod, layer, words):
    with pytest.raises(NetError, match=words) as ei:
        Net(_net(layer))
    assert "layer 'py' (type Python" in str(ei.value)
    assert isinstance(ei.value, RuntimeError), "pycaffe raises RuntimeError for Python layer errors"


def test_a_module_that_is_nowhere_is_named(tmp_path):
    with pytest.raises(NetError, match="no module 'not_a_module_xyz'"):
        path = tmp_path / "n.prototxt"
        path.write_text(_net("X").replace("pylayers_t", "not_a_module_xyz"))
        Net(str(path))


def test_the_prototxts_folder_is_never_searched_unless_asked(tmp_path, monkeypatch):
    """Caffe imports Python layers from sys.path only: a module beside a (downloaded) prototxt
    is not imported; --python-path (allow_python_path) or PYTHONPATH is the opt-in."""
    from posenet_euler.layers import python_layer
    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.setattr(python_layer, "_ASKED", [])
    monkeypatch.delenv("PYTHONPATH", raising=False)
    sub = tmp_path / "model"
    sub.mkdir()
    (sub / "pylayers_near.py").write_text(MODULE)
    (sub / "net.prototxt").write_text(_net("Times").replace("pylayers_t", "pylayers_near"))
    with pytest.raises(NetError, match=r"^layer 'py' \(type Python\): no module 'pylayers_near' on "
                                       r"sys.path \(looked in PYTHONPATH \(unset\); \d+ other "
                                       r"sys.path entries .*\); one sits beside .*net.prototxt, "
                                       r"which is not searched: pass --python-path .*model"):
        Net(str(sub / "net.prototxt"))
    assert "pylayers_near" not in sys.modules
    python_layer.allow_python_path([str(sub)])
    try:
        out = Net(str(sub / "net.prototxt")).forward(x=torch.ones(4, 3))
    finally:
        sys.modules.pop("pylayers_near", None)
    np.testing.assert_array_equal(out["y"].numpy(), np.full((4, 3), 10, np.float32))
    with pytest.raises(NetError, match=r"^--python-path nowhere: not a folder$"):
        python_layer.allow_python_path(["nowhere"])

