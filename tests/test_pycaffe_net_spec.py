"""caffe.net_spec: LeNet written as BVLC's examples write it builds, names and runs."""
import numpy as np
from google.protobuf import text_format

import posenet_euler.pycaffe as caffe
from posenet_euler.pycaffe import layers as L, params as P


def lenet(batch):
    n = caffe.NetSpec()
    n.data, n.label = L.DummyData(shape=[dict(dim=[batch, 1, 28, 28]), dict(dim=[batch, 1, 1, 1])],
                                  transform_param=dict(scale=1. / 255), ntop=2)
    n.conv1 = L.Convolution(n.data, kernel_size=5, num_output=20, weight_filler=dict(type="xavier"))
    n.pool1 = L.Pooling(n.conv1, kernel_size=2, stride=2, pool=P.Pooling.MAX)
    n.ip1 = L.InnerProduct(n.pool1, num_output=10, weight_filler=dict(type="xavier"),
                           param=[dict(lr_mult=1), dict(lr_mult=2)])
    n.relu1 = L.ReLU(n.ip1, in_place=True)
    n.loss = L.SoftmaxWithLoss(n.relu1, n.label)
    return n.to_proto()


def test_netspec_names_params_and_builds(tmp_path):
    proto = lenet(4)
    names = [(l.name, l.type, list(l.bottom), list(l.top)) for l in proto.layer]
    assert names == [("data", "DummyData", [], ["data", "label"]),
                     ("conv1", "Convolution", ["data"], ["conv1"]),
                     ("pool1", "Pooling", ["conv1"], ["pool1"]),
                     ("ip1", "InnerProduct", ["pool1"], ["ip1"]),
                     ("relu1", "ReLU", ["ip1"], ["ip1"]),
                     ("loss", "SoftmaxWithLoss", ["ip1", "label"], ["loss"])]
    assert proto.layer[1].convolution_param.kernel_size == [5]
    assert proto.layer[2].pooling_param.pool == caffe.proto.caffe_pb2.PoolingParameter.MAX
    assert [p.lr_mult for p in proto.layer[3].param] == [1, 2]
    assert proto.layer[0].transform_param.scale == np.float32(1 / 255)
    path = tmp_path / "lenet.prototxt"
    path.write_text(str(proto))
    net = caffe.Net(str(path), caffe.TRAIN)
    assert len(net.layers) == 6 and net.outputs == ["loss"]
    assert float(net.forward()["loss"]) > 0


def test_anonymous_tops_and_zero_top_layers():
    data, label = L.DummyData(shape=dict(dim=[2, 3]), ntop=2)
    ip = L.InnerProduct(data, num_output=4)
    proto = caffe.to_proto(L.EuclideanLoss(L.InnerProduct(ip, num_output=3), label))
    assert [l.name for l in proto.layer] == ["DummyData1", "InnerProduct1", "InnerProduct2",
                                             "EuclideanLoss1"]
    silent = caffe.NetSpec()
    silent.a, silent.b = L.DummyData(shape=dict(dim=3), ntop=2)
    silent.s = L.Silence(silent.a, silent.b, ntop=0)
    net_param = silent.to_proto()
    assert net_param.layer[1].name == "s" and not net_param.layer[1].top
    text = text_format.MessageToString(net_param)
    assert 'type: "Silence"' in text
    try:
        L.Silence(L.DummyData(ntop=2), ntop=0)
    except TypeError as exc:
        assert "Silence input 0 is not a Top" in str(exc)
    else:
        raise AssertionError("a tuple of Tops is not a Top")
