"""Bayesian PoseNet: caffe-posenet's DropoutParameter.sample_weights_test and MC-dropout eval."""
import numpy as np
import pytest
import torch

from posenet_euler import Net
from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.io import read_net_param


def test_sample_weights_test_has_caffe_posenets_field_number():
    field = caffe_pb2.DropoutParameter.DESCRIPTOR.fields_by_name["sample_weights_test"]
    assert field.number == 2 and field.default_value is False
    # the binary form caffe-posenet writes: field 2, varint 1
    msg = caffe_pb2.DropoutParameter()
    msg.ParseFromString(b"\x10\x01")
    assert msg.sample_weights_test


def test_v1_dropout_with_sample_weights_test_is_upgraded_and_samples_in_test():
    # test_bayesian_posenet.prototxt's form: a V1 DROPOUT layer in a TEST net
    net_param = read_net_param("""
    input: "x" input_shape { dim: 300 dim: 200 }
    layers { name: "drop" type: DROPOUT bottom: "x" top: "x"
             dropout_param { dropout_ratio: 0.5 sample_weights_test: true } }
    layers { name: "plain" type: DROPOUT bottom: "x" top: "y" dropout_param { dropout_ratio: 0.5 } }
    """)
    assert net_param.layer[1].dropout_param.sample_weights_test
    net = Net(net_param, phase="TEST", seed=3)
    x = torch.full((300, 200), 2.0)
    a = net.forward(x=x)["y"].clone()
    b = net.forward(x=x)["y"]
    assert not torch.equal(a, b), "each TEST forward draws a new mask"
    assert float((a == 0).double().mean()) == pytest.approx(0.5, abs=0.01)
    assert set(np.unique(a.numpy())) == {0.0, 4.0}, "kept entries scaled by 1 / (1 - p)"
    # the layer without the flag stays the identity in TEST (only "drop" zeroed entries)
    plain = Net(net_param, phase="TEST", seed=3).layers[2]
    assert torch.equal(plain(x), x)
