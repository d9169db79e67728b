"""posenet_euler.pycaffe.draw (``caffe.draw``): the pydot graph of a NetParameter as Caffe 1.0's
python/caffe/draw.py builds it (nodes, labels, styles, edge labels, phase filter), images through
graphviz's dot when it is installed, and one-line messages when pydot or dot is missing."""
import shutil
import subprocess
import sys
import textwrap

import pytest

from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.io import read_net_param
from posenet_euler.pycaffe import draw

pydot = pytest.importorskip("pydot")
needs_dot = pytest.mark.skipif(shutil.which("dot") is None,
                               reason="graphviz's dot is not installed (apt-get install graphviz)")

NET = """
name: "tiny"
layer { name: "data" type: "Data" top: "data" top: "label" include { phase: TRAIN }
  data_param { source: "x" batch_size: 16 } }
layer { name: "input" type: "Input" top: "data" include { phase: TEST }
  input_param { shape { dim: 1 dim: 3 dim: 8 dim: 8 } } }
layer { name: "conv1" type: "Convolution" bottom: "data" top: "conv1"
  param { lr_mult: 2 } param { lr_mult: 0 }
  convolution_param { num_output: 4 kernel_size: 3 stride: 2 pad: 1 } }
layer { name: "relu1" type: "ReLU" bottom: "conv1" top: "conv1" }
layer { name: "pool1" type: "Pooling" bottom: "conv1" top: "pool1"
  pooling_param { pool: AVE kernel_size: 2 stride: 2 } }
layer { name: "fc" type: "InnerProduct" bottom: "pool1" top: "fc" inner_product_param { num_output: 5 } }
layer { name: "loss" type: "SoftmaxWithLoss" bottom: "fc" bottom: "label" top: "loss" exclude { phase: TEST } }
"""


def _net():
    return read_net_param(NET)


def _nodes(graph):
    return {n.get_name(): n for n in graph.get_nodes()}


def test_layers_blobs_and_edges():
    g = draw.get_pydot_graph(_net(), "LR")
    assert g.get_name() == "tiny" and g.get("rankdir") == "LR"
    nodes = _nodes(g)
    conv = nodes[r'"conv1\n(Convolution)\nkernel size: 3\nstride: 2\npad: 1"']
    assert conv.get("fillcolor") == "#FF5050" and conv.get("shape") == "record"
    assert nodes[r'"pool1\n(Pooling AVE)\nkernel size: 2\nstride: 2\npad: 0"'].get(
        "fillcolor") == "#FF9900"
    assert nodes[r'"relu1\n(ReLU)"'].get("fillcolor") == "#90EE90"      # in place
    assert nodes[r'"fc\n(InnerProduct)"'].get("fillcolor") == "#CC33FF"
    assert nodes[r'"loss\n(SoftmaxWithLoss)"'].get("fillcolor") == "#6495ED"
    # 7 layers, 6 blobs (data, label, conv1, pool1, fc, loss)
    assert len(nodes) == 13
    labels = sorted(e.get("label") for e in g.get_edges())
    assert labels.count("4") == 1 and labels.count("5") == 1        # num_output on top edges
    assert labels.count("Batch 16") == 2                            # Data: both tops
    assert len(g.get_edges()) == 14


def test_vertical_layout_uses_spaces_and_lr_mult_is_shown():
    conv = _net().layer[2]
    assert draw.get_layer_label(conv, "TB") == \
        '"conv1 (Convolution) kernel size: 3 stride: 2 pad: 1"'
    assert draw.get_layer_label(conv, "TB", display_lrm=True).endswith('lr mult: 2.0, 0.0"')
    assert draw.get_layer_lr_mult(_net().layer[5]) == (1.0, 1.0)
    with pytest.raises(ValueError, match="ReLU layers do not have a learning rate multiplier"):
        draw.get_layer_lr_mult(_net().layer[3])


def test_phase_filter_and_unlabelled_edges():
    test = draw.get_pydot_graph(_net(), "LR", phase=caffe_pb2.TEST, label_edges=False)
    names = set(_nodes(test))
    assert r'"input\n(Input)"' in names and r'"data\n(Data)"' not in names
    assert not any("SoftmaxWithLoss" in n for n in names)
    assert {e.get("label") for e in test.get_edges()} == {'""'}
    train = draw.get_pydot_graph(_net(), "LR", phase=caffe_pb2.TRAIN)
    assert r'"data\n(Data)"' in set(_nodes(train)) and r'"input\n(Input)"' not in set(_nodes(train))
    both = _net()
    both.layer[2].include.add(phase=caffe_pb2.TEST)
    both.layer[2].exclude.add(phase=caffe_pb2.TRAIN)
    with pytest.raises(ValueError, match="conv1 has both include and exclude"):
        draw.get_pydot_graph(both, "LR", phase=caffe_pb2.TEST)


def test_dot_source_and_raw_file_need_no_graphviz(tmp_path, monkeypatch):
    monkeypatch.setattr(draw.shutil, "which", lambda name: None)
    text = draw.get_pydot_graph(_net(), "LR").to_string()
    assert text.startswith("digraph tiny {") and "rankdir=LR" in text
    draw.draw_net_to_file(_net(), str(tmp_path / "net.raw"))
    assert (tmp_path / "net.raw").read_text() == text
    with pytest.raises(RuntimeError, match=r"graphviz's `dot` is not on PATH, so no png can be "):
        draw.draw_net(_net(), "LR")


def test_missing_pydot_says_how_to_get_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pydot", None)
    with pytest.raises(ImportError, match=r"pip install 'posenet-euler\[draw\]'"):
        draw.get_pydot_graph(_net(), "LR")


@needs_dot
def test_png_and_svg_through_graphviz(tmp_path):
    assert draw.draw_net(_net(), "LR").startswith(b"\x89PNG\r\n")
    draw.draw_net_to_file(_net(), str(tmp_path / "net.svg"), "TB", caffe_pb2.TEST, True)
    svg = (tmp_path / "net.svg").read_text()
    assert "<svg" in svg and "conv1 (Convolution)" in svg and "SoftmaxWithLoss" not in svg


def test_shipped_nets_draw_as_graphs():
    for name in ("posenet_euler", "posenet_euler_small"):
        g = draw.get_pydot_graph(read_net_param(f"caffe_models/{name}/deploy.prototxt"), "LR")
        assert any("cls3_fc_rot" == n.get_name() for n in g.get_nodes())


@needs_dot
def test_draw_net_script_through_the_runner(tmp_path):
    """A script written as Caffe's python/draw_net.py is (import caffe.draw, text_format.Merge)."""
    script = tmp_path / "draw_it.py"
    script.write_text(textwrap.dedent('''
        import sys
        from google.protobuf import text_format
        import caffe
        import caffe.draw
        from caffe.proto import caffe_pb2
        net = caffe_pb2.NetParameter()
        text_format.Merge(open(sys.argv[1]).read(), net)
        print('Drawing net to %s' % sys.argv[2])
        caffe.draw.draw_net_to_file(net, sys.argv[2], 'LR', caffe.TEST, False)
    '''))
    out = subprocess.run([sys.executable, "-m", "posenet_euler.pycaffe", str(script),
                          "caffe_models/posenet_euler_small/deploy.prototxt",
                          str(tmp_path / "small.png")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"Drawing net to {tmp_path / 'small.png'}"
    assert (tmp_path / "small.png").read_bytes().startswith(b"\x89PNG")
