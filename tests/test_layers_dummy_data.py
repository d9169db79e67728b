"""DummyData: shapes (shape / legacy dims, one or one per top), fillers, refill semantics."""
import pytest
import torch

from posenet_euler import Net
from posenet_euler.errors import NetError


def test_shapes_fillers_and_constant_tops_filled_once():
    net = Net("""
    layer { name: "d" type: "DummyData" top: "x" top: "label" top: "c"
      dummy_data_param { num: 500 channels: 2 height: 3 width: 4
                         num: 500 channels: 1 height: 1 width: 1
                         num: 1 channels: 1 height: 1 width: 2
                         data_filler { type: "gaussian" std: 2 }
                         data_filler { type: "constant" value: 7 }
                         data_filler { type: "constant" } } }
    """)
    out = net.forward()
    x, label, c = out["x"], out["label"], out["c"]
    assert x.shape == (500, 2, 3, 4) and label.shape == (500, 1, 1, 1) and c.shape == (1, 1, 1, 2)
    assert torch.all(label == 7) and torch.all(c == 0)
    assert abs(float(x.mean())) < 0.05 and abs(float(x.std()) - 2.0) < 0.05
    # Caffe refills only non-constant tops: a constant top keeps what was written into it.
    label.fill_(3.0)
    again = net.forward()
    assert torch.all(again["label"] == 3.0)
    assert not torch.equal(again["x"], x), "a gaussian top is drawn anew every forward"


def test_one_shape_and_one_filler_serve_every_top():
    net = Net('layer { name: "d" type: "DummyData" top: "a" top: "b" '
              'dummy_data_param { shape { dim: 3 dim: 5 } data_filler { type: "uniform" min: 1 max: 2 } } }')
    out = net.forward()
    for t in out.values():
        assert t.shape == (3, 5) and float(t.min()) >= 1 and float(t.max()) <= 2
    assert not torch.equal(out["a"], out["b"])


def test_same_seed_same_draws():
    proto = ('layer { name: "d" type: "DummyData" top: "a" '
             'dummy_data_param { shape { dim: 4 } data_filler { type: "gaussian" } } }')
    a, b = Net(proto, seed=3).forward()["a"], Net(proto, seed=3).forward()["a"]
    assert torch.equal(a, b)


@pytest.mark.parametrize("param, words", [
    ('shape { dim: 2 } shape { dim: 3 } shape { dim: 4 }', "give 1 or 2 shape"),
    ('num: 1 num: 2 num: 3 channels: 1 height: 1 width: 1', "once or 2 times"),
    ('shape { dim: 2 } num: 1', "not both"),
    ('shape { dim: 2 } data_filler { type: "gaussian" } data_filler { type: "gaussian" } '
     'data_filler { type: "gaussian" }', "give 0, 1 or 2 data_filler"),
])
def test_bad_parameters_name_the_layer(param, words):
    with pytest.raises(NetError, match=words) as ei:
        Net(f'layer {{ name: "d" type: "DummyData" top: "a" top: "b" dummy_data_param {{ {param} }} }}')
    assert "'d' (type DummyData)" in str(ei.value)
