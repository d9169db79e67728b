"""Closed-form operation counts per layer (posenet_euler/flops.py), checked by hand on small
layers of known shape."""
from __future__ import annotations

import pytest

from posenet_euler.flops import by_type, net_flops
from posenet_euler.net import Net

PROTO = """
name: "f"
layer { name: "in" type: "Input" top: "data" top: "label"
        input_param { shape { dim: 2 dim: 3 dim: 8 dim: 8 } shape { dim: 2 dim: 5 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param { num_output: 4 kernel_size: 3 pad: 1 } }
layer { name: "norm" type: "LRN" bottom: "conv" top: "norm" lrn_param { local_size: 5 } }
layer { name: "grp" type: "Convolution" bottom: "norm" top: "grp"
        convolution_param { num_output: 4 kernel_size: 1 group: 2 bias_term: false } }
layer { name: "pool" type: "Pooling" bottom: "grp" top: "pool"
        pooling_param { pool: MAX kernel_size: 2 stride: 2 } }
layer { name: "ave" type: "Pooling" bottom: "pool" top: "ave"
        pooling_param { pool: AVE kernel_size: 2 stride: 2 } }
layer { name: "cat" type: "Concat" bottom: "ave" bottom: "ave" top: "cat" }
layer { name: "ip" type: "InnerProduct" bottom: "cat" top: "ip" inner_product_param { num_output: 5 } }
layer { name: "relu" type: "ReLU" bottom: "ip" top: "ip" }
layer { name: "sum" type: "Eltwise" bottom: "ip" bottom: "label" top: "sum"
        eltwise_param { operation: SUM coeff: 1 coeff: -1 } }
layer { name: "loss" type: "EuclideanLoss" bottom: "ip" bottom: "label" top: "loss" }
"""


@pytest.fixture(scope="module")
def rows():
    net = Net(PROTO, phase="TRAIN")
    needs = {"conv": [False], "norm": [True], "grp": [True], "pool": [True], "ave": [True],
             "cat": [True, True], "ip": [True], "relu": [True], "sum": [True, False],
             "loss": [True, False]}
    return {r["name"]: r for r in net_flops(net, net.blob_shapes, needs)}


def test_convolution_forward_is_2_cout_hw_cin_k_n_over_group_plus_bias(rows):
    n, cout, ho, wo, cin, kh, kw = 2, 4, 8, 8, 3, 3, 3
    macs = n * cout * ho * wo * cin * kh * kw
    assert rows["conv"]["forward_flops"] == 2 * macs + n * cout * ho * wo
    # The data needs no diff: weights (2 x MACs) and bias only.
    assert rows["conv"]["backward_flops"] == 2 * macs + n * cout * ho * wo


def test_grouped_convolution_without_bias_and_with_a_data_diff(rows):
    macs = 2 * 4 * 8 * 8 * (4 // 2) * 1 * 1
    assert rows["grp"]["forward_flops"] == 2 * macs
    assert rows["grp"]["backward_flops"] == 2 * macs + 2 * macs      # weights + data


def test_pooling_lrn_inner_product_relu(rows):
    assert rows["pool"]["forward_flops"] == 2 * 4 * 4 * 4 * 4        # 128 tops x 2x2 window
    assert rows["pool"]["backward_flops"] == 2 * 4 * 4 * 4
    assert rows["ave"]["forward_flops"] == 2 * 4 * 2 * 2 * 5         # 32 tops x (4 adds + 1 div)
    assert rows["ave"]["backward_flops"] == 2 * 4 * 2 * 2 * 5
    assert rows["norm"]["forward_flops"] == 7 * 2 * 4 * 8 * 8
    assert rows["norm"]["backward_flops"] == 9 * 2 * 4 * 8 * 8
    k = 8 * 2 * 2                                   # concat of two 4x2x2: 32 per sample
    assert rows["ip"]["forward_flops"] == 2 * 2 * k * 5 + 2 * 5
    assert rows["ip"]["backward_flops"] == 2 * (2 * 2 * k * 5) + 2 * 5
    assert (rows["relu"]["forward_flops"], rows["relu"]["backward_flops"]) == (10, 10)
    assert (rows["cat"]["forward_flops"], rows["cat"]["backward_flops"]) == (0, 0)
    assert rows["in"]["forward_flops"] == 0


def test_eltwise_and_loss(rows):
    # SUM of 2 bottoms with one coefficient != 1: one add and one multiply per element;
    # backward scales one diff.
    assert (rows["sum"]["forward_flops"], rows["sum"]["backward_flops"]) == (20, 10)
    assert (rows["loss"]["forward_flops"], rows["loss"]["backward_flops"]) == (30, 10)


def test_unknown_types_are_not_counted_and_by_type_says_so():
    class Odd:
        TYPE = "SomethingNew"

    from posenet_euler.flops import layer_flops
    assert layer_flops(Odd(), [(1, 2)], [(1, 2)]) is None
    table = by_type([{"type": "Convolution", "forward_ms": 2.0, "backward_ms": 4.0,
                      "forward_flops": 4_000_000, "backward_flops": 8_000_000},
                     {"type": "Convolution", "forward_ms": 2.0, "backward_ms": 0.0,
                      "forward_flops": 4_000_000, "backward_flops": 0},
                     {"type": "SomethingNew", "forward_ms": 1.0, "backward_ms": 1.0,
                      "forward_flops": None, "backward_flops": None}])
    conv = table["Convolution"]
    assert conv["layers"] == 2 and conv["forward_gflops"] == 2.0 and conv["backward_gflops"] == 2.0
    assert table["SomethingNew"]["forward_gflops"] is None
