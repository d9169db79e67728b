"""bench/bench_layers.py's fast-path audit: which layers leave channels-last or bf16."""
import sys
from pathlib import Path

import pytest
import torch

from posenet_euler.fastpath import FastPath
from posenet_euler.net import Net

BENCH = Path(__file__).resolve().parent.parent / "bench"

NET = """
name: "a"
layer { name: "in" type: "Input" top: "data" top: "label"
        input_param { shape { dim: 2 dim: 3 dim: 16 dim: 16 } shape { dim: 2 dim: 4 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 8 kernel_size: 3 pad: 1 weight_filler { type: "xavier" } } }
layer { name: "relu" type: "ReLU" bottom: "conv" top: "conv" }
layer { name: "pool" type: "Pooling" bottom: "conv" top: "pool"
        pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layer { name: "norm" type: "LRN" bottom: "pool" top: "norm" lrn_param { local_size: 5 } }
layer { name: "fc" type: "InnerProduct" bottom: "norm" top: "fc" inner_product_param { num_output: 4 } }
layer { name: "loss" type: "EuclideanLoss" bottom: "fc" bottom: "label" top: "loss" }
"""


@pytest.fixture
def bench_layers(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    import bench_layers
    yield bench_layers
    sys.modules.pop("bench_layers", None)


def test_every_4d_layer_stays_channels_last_bf16_on_the_fast_path(bench_layers, logbuf):
    net = Net(NET, phase="TRAIN")
    x = {"data": torch.randn(2, 3, 16, 16), "label": torch.randn(2, 4)}
    res = bench_layers.audit(net, x, FastPath(channels_last=True, amp="bf16"))
    assert res["out_of_path"] == []
    kinds = {(t["type"], t["dtype"], t["format"]) for t in res["tops"]}
    for t in ("Convolution", "ReLU", "Pooling", "LRN"):
        assert (t, "bfloat16", "channels_last") in kinds


def test_the_audit_names_a_layer_that_leaves_the_path(bench_layers, logbuf):
    net = Net(NET, phase="TRAIN")
    net.layer_dict["norm"].convert_for_compiled = False
    orig = net.layer_dict["pool"].forward
    net.layer_dict["pool"].forward = lambda x: orig(x).float().contiguous()   # falls out
    x = {"data": torch.randn(2, 3, 16, 16), "label": torch.randn(2, 4)}
    res = bench_layers.audit(net, x, FastPath(channels_last=True, amp="bf16"))
    assert {"layer": "pool", "type": "Pooling", "dtype": "float32", "format": "NCHW"} \
        in res["out_of_path"]
