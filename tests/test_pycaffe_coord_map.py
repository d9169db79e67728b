"""posenet_euler.pycaffe.coord_map (``caffe.coord_map``): coordinate maps through net_spec tops,
checked on closed forms (conv / pool / deconv scale and shift), and the Crop it builds checked
against the net our engine builds from it."""
import numpy as np
import pytest

from posenet_euler.pycaffe import NetSpec, layers as L, params as P
from posenet_euler.pycaffe.coord_map import (AxisMismatchException, UndefinedMapException,
                                             compose, coord_map, coord_map_from_to, crop,
                                             inverse)


def _map(**kw):
    """deconv -> data map of one net."""
    n = _net(**kw)
    return coord_map_from_to(n.deconv, n.data)


def _net(ks=3, stride=1, pad=0, pool=2, dstride=2, dpad=0):
    """conv (ks, stride, pad) -> MAX pool (pool, pool) -> deconv (2 * dstride, dstride, dpad)."""
    n = NetSpec()
    n.data = L.Input(shape=dict(dim=[2, 1, 100, 100]))
    n.aux = L.Input(shape=dict(dim=[2, 1, 20, 20]))
    n.conv = L.Convolution(n.data, num_output=4, kernel_size=ks, stride=stride, pad=pad)
    n.pool = L.Pooling(n.conv, pool=P.Pooling.MAX, kernel_size=pool, stride=pool, pad=0)
    dks = [2 * s for s in dstride] if isinstance(dstride, list) else 2 * dstride
    # as FCN writes it: Deconvolution's fields live in convolution_param
    n.deconv = L.Deconvolution(n.pool, convolution_param=dict(
        num_output=4, kernel_size=dks, stride=dstride, pad=dpad))
    return n


def test_conv_pool_deconv_closed_form():
    # conv 3: shift -1; pool 2 then deconv 4/2 undo each other's scale: a = 1, b = 0 overall
    assert _map() == (1, 1, 0)
    assert _map(pool=4, dstride=4) == (1, 1, -1)
    # one layer: conv k=5 s=2 p=1 -> a = 1/2, b = (1 - 2) / 2
    ax, a, b = coord_map(_net(ks=5, stride=2, pad=1).conv.fn)
    assert ax == 1 and a == pytest.approx(0.5) and b == pytest.approx(-0.5)
    # dilation enlarges the effective kernel: (3 - 1) * 2 + 1 = 5
    n = NetSpec()
    n.data = L.Input(shape=dict(dim=[1, 1, 10, 10]))
    n.conv = L.Convolution(n.data, num_output=1, kernel_size=3, dilation=2)
    assert coord_map(n.conv.fn)[2] == pytest.approx(-2.0)


@pytest.mark.parametrize("pad", [0, 3, 7])
def test_padding_shifts_both_ways(pad):
    _, a, b = _map()
    assert _map(pad=pad)[1:] == (a, b - pad)
    assert _map(dpad=pad)[1:] == (a, b + pad)
    assert _map(pad=pad, dpad=pad)[1:] == (a, b)


def test_pointwise_layers_and_1x1_conv_pass_through():
    n = _net()
    want = coord_map_from_to(n.deconv, n.data)
    n.relu = L.ReLU(n.deconv)
    n.one = L.Convolution(n.relu, num_output=4, kernel_size=1, stride=1, pad=0)
    assert coord_map_from_to(n.relu, n.data) == want == coord_map_from_to(n.one, n.data)


def test_two_bottom_conv_maps_both_alike():
    n = _net()
    n.c_data, n.c_aux = L.Convolution(n.data, n.aux, ntop=2, num_output=4, kernel_size=5,
                                      stride=2)
    assert coord_map_from_to(n.c_data, n.data) == coord_map_from_to(n.c_aux, n.aux)


def test_anisotropic_is_its_axes():
    ax3, a3, b3 = _map(ks=3, stride=1, pad=0)
    ax5, a5, b5 = _map(ks=5, stride=2, pad=10)
    axr, ar, br = _map(ks=[3, 5], stride=[1, 2], pad=[0, 10])
    assert ax3 == ax5 == axr == 1
    assert (ar[0], br[0], ar[1], br[1]) == (a3, b3, a5, b5)


def test_three_spatial_axes():
    n = NetSpec()
    n.data = L.Input(shape=dict(dim=[1, 1, 20, 20, 20]))
    n.conv = L.Convolution(n.data, num_output=2, kernel_size=[3, 3, 3], stride=[1, 1, 1],
                           pad=[0, 1, 2])
    n.pool = L.Pooling(n.conv, pool=P.Pooling.MAX, kernel_size=2, stride=2)
    n.deconv = L.Deconvolution(n.pool, num_output=2, kernel_size=4, stride=2)
    ax, a, b = coord_map_from_to(n.deconv, n.data)
    assert ax == 1 and np.all(a == 1) and list(b) == [b[0], b[0] - 1, b[0] - 2]


def test_crop_layer_offsets_and_the_built_net():
    from posenet_euler.net import Net
    n = _net(pad=0, pool=2, dstride=2, dpad=0)
    base = coord_map_from_to(n.deconv, n.data)
    n.crop2 = L.Crop(n.deconv, n.data, axis=2, offset=4)
    assert coord_map_from_to(n.crop2, n.data) == (base[0], base[1], base[2] + 4)
    n = _net(pad=3)        # conv pad 3: 104, pool 52, deconv 106, 3 too many on each side
    n.aligned = crop(n.deconv, n.data)
    lp = [lp for lp in n.to_proto().layer if lp.type == "Crop"][0]
    assert lp.crop_param.axis == 2 and list(lp.crop_param.offset) == [3]
    # The engine has no Crop layer; the net up to the deconv shows the offset is the overhang.
    proto = n.to_proto()
    del proto.layer[-1]
    net = Net(proto, phase="TEST")
    assert net.blob_shapes["deconv"] == (2, 4, 106, 106)
    assert 106 - 2 * 3 == net.blob_shapes["data"][2]


def test_errors():
    n = _net()
    n.ip = L.InnerProduct(n.deconv, num_output=3)
    with pytest.raises(RuntimeError, match="connected by spatial layers"):
        coord_map_from_to(n.ip, n.data)
    with pytest.raises(UndefinedMapException):
        coord_map(n.ip.fn)
    n = _net(pool=3, dstride=2)
    with pytest.raises(AssertionError, match="scale mismatch"):
        crop(n.deconv, n.data)
    n = _net(dpad=10)
    with pytest.raises(AssertionError, match="cannot crop negative offset"):
        crop(n.deconv, n.data)
    with pytest.raises(AxisMismatchException):
        compose((1, 1, 0), (2, 1, 0))
    assert inverse((1, 2.0, 3.0)) == (1, 0.5, -1.5)
    m = NetSpec()
    m.data = L.Input(shape=dict(dim=[1, 1, 9, 9]))
    m.conv = L.Convolution(m.data, num_output=1, kernel_h=3, kernel_w=3)
    with pytest.raises(AssertionError, match="legacy _h/_w"):
        coord_map(m.conv.fn)
