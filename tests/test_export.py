"""posenet_euler.export: onnxruntime on the exported graph gives the Net's outputs (<= 1e-4
relative) for every shipped deploy net at batch 1 and 4, on random and on rendered inputs; each
converter on configurations where Caffe's rules differ from ONNX's; refusals are one line."""
import numpy as np
import pytest
import torch

from posenet_euler.errors import ExportError, NetError
from posenet_euler.export import build_model, export_onnx
from posenet_euler.net import Net

ort = pytest.importorskip("onnxruntime")
TOL = 1e-4


def _session(proto):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(proto.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def _max_rel(net, sess, feeds) -> float:
    """max over outputs of max|onnx - net| / max|net| (net in float64 where it can)."""
    with torch.no_grad():
        ref = net.forward(**{k: torch.from_numpy(v) for k, v in feeds.items()})
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds)))
    assert sorted(got) == sorted(ref)       # every Caffe output, named as in the prototxt
    worst = 0.0
    for k, r in ref.items():
        r = r.numpy()
        assert got[k].shape == r.shape, k
        worst = max(worst, float(np.abs(got[k] - r).max() / max(np.abs(r).max(), 1e-30)))
    return worst


def _randomise_statistics(net, seed=0):
    """BatchNorm statistics and Scale parameters away from their fillers (zeros / ones), so the
    test sees them used."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in net.layer_list:
            if layer.param.type == "BatchNorm":
                c = layer.blobs[0].numel()
                layer.blobs[0].copy_(torch.randn(c, generator=g) * 2.0)
                layer.blobs[1].copy_(torch.rand(c, generator=g) * 3.0 + 0.1)
                layer.blobs[2].fill_(0.9)
            elif layer.param.type == "Scale":
                for b in layer.blobs:
                    b.copy_(torch.randn(b.shape, generator=g) * 0.5 + 1.0)


def _rendered(c, h, w, n):
    """n frames of the synthetic room at the LMDB's 455x256, BGR, centre crop, minus their mean:
    what predict feeds the net."""
    from posenet_euler.data.lmdb_writer import resize_image
    from posenet_euler.paper.synth_room import render_frame
    frames = []
    for i in range(n):
        pose = np.eye(4)
        a = 0.7 * i
        pose[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        pose[:3, 3] = [1.0 + 0.3 * i, 0.5, 1.5]
        img = render_frame(pose, 455, 256, scale=0.25)[:, :, ::-1]
        img = resize_image(np.ascontiguousarray(img), (455, 256)).transpose(2, 0, 1)
        y, x = (img.shape[1] - h) // 2, (img.shape[2] - w) // 2
        frames.append(img[:c, y:y + h, x:x + w].astype(np.float32))
    batch = np.stack(frames)
    return np.ascontiguousarray(batch - batch.mean(axis=0, keepdims=True).mean(axis=(2, 3),
                                                                                keepdims=True))


@pytest.mark.parametrize("name", ["posenet_euler_small", "posenet_quaternion_small",
                                  pytest.param("posenet_euler", marks=pytest.mark.slow),
                                  pytest.param("posenet_quaternion", marks=pytest.mark.slow)])
def test_shipped_deploy_net_matches_onnxruntime(name):
    net = Net(f"caffe_models/{name}/deploy.prototxt", phase="TEST", seed=3).eval()
    _randomise_statistics(net)
    sess = _session(build_model(net))
    (inp,) = net.inputs
    c, h, w = net.blob_shapes[inp][1:]
    rng = np.random.default_rng(0)
    assert sess.get_inputs()[0].shape == ["batch", c, h, w]
    for n in (1, 4):
        x = rng.normal(0.0, 60.0, (n, c, h, w)).astype(np.float32)
        assert _max_rel(net, sess, {inp: x}) <= TOL
    assert _max_rel(net, sess, {inp: _rendered(c, h, w, 4)}) <= TOL
    assert _max_rel(net, sess, {inp: _rendered(c, h, w, 1)[:1]}) <= TOL


ZOO = """
name: "zoo"
layer { name: "in" type: "Input" top: "data" input_param { shape { dim: 2 dim: 4 dim: 11 dim: 9 } } }
layer { name: "conv" type: "Convolution" bottom: "data" top: "conv"
  convolution_param { num_output: 6 kernel_h: 3 kernel_w: 2 pad_h: 1 stride: 2 group: 2 dilation: 1
  weight_filler { type: "gaussian" std: 0.3 } bias_filler { type: "gaussian" std: 0.3 } } }
layer { name: "prelu" type: "PReLU" bottom: "conv" top: "prelu" prelu_param { filler { type: "gaussian" std: 0.5 } } }
layer { name: "deconv" type: "Deconvolution" bottom: "prelu" top: "deconv"
  convolution_param { num_output: 4 kernel_size: 3 stride: 2 pad: 1
  weight_filler { type: "gaussian" std: 0.3 } bias_filler { type: "constant" value: 0.1 } } }
layer { name: "lrn_w" type: "LRN" bottom: "deconv" top: "lrn_w"
  lrn_param { local_size: 3 alpha: 0.5 beta: 0.75 norm_region: WITHIN_CHANNEL } }
layer { name: "lrn_a" type: "LRN" bottom: "data" top: "lrn_a" lrn_param { local_size: 3 alpha: 0.3 beta: 0.75 k: 2 } }
layer { name: "slice" type: "Slice" bottom: "lrn_a" top: "s1" top: "s2" slice_param { axis: 1 slice_point: 1 } }
layer { name: "sig" type: "Sigmoid" bottom: "s1" top: "sig" }
layer { name: "tanh" type: "TanH" bottom: "s2" top: "tanh" }
layer { name: "abs" type: "AbsVal" bottom: "tanh" top: "abs" }
layer { name: "bnll" type: "BNLL" bottom: "abs" top: "bnll" }
layer { name: "elu" type: "ELU" bottom: "bnll" top: "bnll" elu_param { alpha: 0.5 } }
layer { name: "cat" type: "Concat" bottom: "sig" bottom: "bnll" top: "cat" }
layer { name: "relu" type: "ReLU" bottom: "cat" top: "cat" relu_param { negative_slope: 0.1 } }
layer { name: "sum" type: "Eltwise" bottom: "cat" bottom: "data" top: "sum" eltwise_param { operation: SUM coeff: 2 coeff: -0.5 } }
layer { name: "prod" type: "Eltwise" bottom: "sum" bottom: "cat" bottom: "data" top: "prod" eltwise_param { operation: PROD } }
layer { name: "emax" type: "Eltwise" bottom: "prod" bottom: "sum" top: "emax" eltwise_param { operation: MAX } }
layer { name: "bn" type: "BatchNorm" bottom: "emax" top: "emax" }
layer { name: "scale" type: "Scale" bottom: "emax" top: "scaled" scale_param { bias_term: true } }
layer { name: "chan" type: "Pooling" bottom: "cat" top: "chan" pooling_param { pool: AVE global_pooling: true } }
layer { name: "chanflat" type: "Flatten" bottom: "chan" top: "chanflat" }
layer { name: "scale2" type: "Scale" bottom: "scaled" bottom: "chanflat" top: "scaled2" scale_param { axis: 0 } }
layer { name: "bias" type: "Bias" bottom: "scaled2" top: "biased" bias_param { axis: 1 num_axes: 2 filler { type: "gaussian" std: 1 } } }
layer { name: "power" type: "Power" bottom: "biased" top: "power" power_param { power: 2 scale: 0.5 shift: 1 } }
layer { name: "exp" type: "Exp" bottom: "sig" top: "exp" exp_param { base: 2 scale: 0.5 shift: 0.1 } }
layer { name: "log" type: "Log" bottom: "exp" top: "log" log_param { base: 10 scale: 2 shift: 1 } }
layer { name: "thr" type: "Threshold" bottom: "log" top: "thr" threshold_param { threshold: 0.2 } }
layer { name: "flat" type: "Flatten" bottom: "power" top: "flat" flatten_param { axis: 2 } }
layer { name: "ip2" type: "InnerProduct" bottom: "flat" top: "ip2" inner_product_param { num_output: 5 axis: 2
  weight_filler { type: "gaussian" std: 0.1 } bias_filler { type: "gaussian" std: 0.1 } } }
layer { name: "soft" type: "Softmax" bottom: "ip2" top: "soft" softmax_param { axis: 1 } }
layer { name: "reshape" type: "Reshape" bottom: "soft" top: "reshaped" reshape_param { shape { dim: 0 dim: -1 } } }
layer { name: "drop" type: "Dropout" bottom: "reshaped" top: "reshaped" }
layer { name: "ip" type: "InnerProduct" bottom: "reshaped" top: "ip" inner_product_param { num_output: 3 transpose: true
  weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "gap" type: "Pooling" bottom: "lrn_w" top: "gap" pooling_param { pool: AVE global_pooling: true } }
layer { name: "gmp" type: "Pooling" bottom: "lrn_w" top: "gmp" pooling_param { pool: MAX global_pooling: true } }
"""


def test_every_converter_against_the_net():
    net = Net(ZOO, phase="TEST", seed=5).eval()
    _randomise_statistics(net, seed=1)
    sess = _session(build_model(net))
    rng = np.random.default_rng(1)
    for n in (1, 4):
        x = rng.normal(0.0, 1.5, (n, 4, 11, 9)).astype(np.float32)
        assert _max_rel(net, sess, {"data": x}) <= TOL


def _pool_net(size, kernel, stride, pad, pool, round_mode="CEIL"):
    return f"""
layer {{ name: "in" type: "Input" top: "data" input_param {{ shape {{ dim: 1 dim: 2 dim: {size[0]} dim: {size[1]} }} }} }}
layer {{ name: "pool" type: "Pooling" bottom: "data" top: "pool"
  pooling_param {{ pool: {pool} kernel_size: {kernel} stride: {stride} pad: {pad} round_mode: {round_mode} }} }}
"""


# (H x W, kernel, stride, pad): GoogLeNet's 3x3/2 ceil on even sizes (an end pad ONNX's floor
# needs), Caffe's clip rule (5, 2, 2, 1: ceil gives 4 windows, Caffe drops the one starting in the
# padding), AVE windows whose divisor Caffe clips to size + pad (6, 3, 2, 1), an end pad reaching
# the kernel (5, 1, 3, 0: explicit Pad node), and plain cases.
POOLS = [((112, 112), 3, 2, 0), ((5, 7), 2, 2, 1), ((6, 6), 3, 2, 1), ((5, 5), 1, 3, 0),
         ((14, 14), 5, 3, 0), ((7, 9), 3, 1, 1), ((13, 10), 4, 3, 2)]


@pytest.mark.parametrize("pool", ["MAX", "AVE"])
@pytest.mark.parametrize("round_mode", ["CEIL", "FLOOR"])
@pytest.mark.parametrize("size,kernel,stride,pad", POOLS)
def test_pooling_follows_caffes_sizes_and_divisors(size, kernel, stride, pad, pool, round_mode):
    if pool == "AVE" and (size, kernel, stride) == ((5, 5), 1, 3) and round_mode == "CEIL":
        pytest.skip("an AVE window wholly outside the image (Caffe divides 0 by a negative size)")
    net = Net(_pool_net(size, kernel, stride, pad, pool, round_mode), phase="TEST").eval()
    sess = _session(build_model(net))
    x = np.random.default_rng(2).normal(0, 1, (3, 2) + size).astype(np.float32)
    assert _max_rel(net, sess, {"data": x}) <= TOL


def test_dynamic_batch_and_names(tmp_path):
    import onnx
    net = Net("caffe_models/posenet_euler_small/deploy.prototxt", phase="TEST")
    net.save(tmp_path / "w.caffemodel")
    res = export_onnx("caffe_models/posenet_euler_small/deploy.prototxt", tmp_path / "w.caffemodel",
                      tmp_path / "m.onnx")
    proto = onnx.load(str(tmp_path / "m.onnx"))
    assert [i.name for i in proto.graph.input] == ["data"]
    assert [o.name for o in proto.graph.output] == net.outputs
    for v in list(proto.graph.input) + list(proto.graph.output):
        assert v.type.tensor_type.shape.dim[0].dim_param == "batch"
    props = {p.key: p.value for p in proto.metadata_props}
    assert "yaw, pitch, roll" in props["label_convention"] and "camera-to-world" in \
        props["label_convention"] and "degrees" in props["label_convention"]
    assert "BGR" in props["input_layout"] and "64x64" in props["input_layout"]
    assert props["mean"].startswith("none recorded")
    assert res.metadata["resize"] == "85x64" and res.metadata["label_layout"] == "euler"
    assert res.line().startswith(f"wrote {tmp_path / 'm.onnx'} (43 layers -> ")


def test_quaternion_metadata_and_mean(tmp_path):
    import onnx

    from posenet_euler.caffe.io import write_binaryproto
    from posenet_euler.export import metadata
    model = "caffe_models/posenet_quaternion_small/deploy.prototxt"
    Net(model, phase="TEST").save(tmp_path / "w.caffemodel")
    mean = np.random.default_rng(3).uniform(0, 255, (1, 3, 64, 85)).astype(np.float32)
    write_binaryproto(tmp_path / "mean.binaryproto", mean)
    export_onnx(model, tmp_path / "w.caffemodel", tmp_path / "q.onnx",
                mean=tmp_path / "mean.binaryproto")
    proto = onnx.load(str(tmp_path / "q.onnx"))
    doc = metadata.read(proto, "q.onnx")
    assert doc["label_layout"] == "quaternion" and doc["rot_blob"] == "cls3_fc_rot"
    np.testing.assert_array_equal(metadata.mean_image(doc, "q.onnx"), mean[0])
    props = {p.key: p.value for p in proto.metadata_props}
    assert "quaternion w x y z of the camera-to-world rotation" in props["label_convention"]
    assert "3x64x85 (C x H x W)" in props["mean"]


PYLAYER = """
layer { name: "in" type: "Input" top: "data" input_param { shape { dim: 1 dim: 3 } } }
layer { name: "py" type: "Python" bottom: "data" top: "out" python_param { module: "nowhere" layer: "X" } }
"""


@pytest.mark.parametrize("text,match", [
    (PYLAYER, r"layer 'py' \(type Python\).*cannot be exported to ONNX: Python layers are refused"),
    (PYLAYER.replace('type: "Python"', 'type: "Dropout"').replace(
        'python_param { module: "nowhere" layer: "X" }', "dropout_param { sample_weights_test: true }"),
     r"layer 'py' \(type Dropout\).*sample_weights_test"),
    (PYLAYER.replace('type: "Python"', 'type: "ArgMax"').replace(
        'python_param { module: "nowhere" layer: "X" }', ""),
     r"layer 'py' \(type ArgMax\).*no ONNX conversion is written for this type"),
    (PYLAYER.replace('type: "Python"', 'type: "Pooling"').replace(
        'python_param { module: "nowhere" layer: "X" }', "pooling_param { pool: STOCHASTIC kernel_size: 1 }")
     .replace("dim: 3 }", "dim: 3 dim: 4 dim: 4 }"), r"layer 'py' \(type Pooling\).*STOCHASTIC"),
])
def test_a_layer_that_cannot_be_exported_is_named(tmp_path, text, match):
    (tmp_path / "net.prototxt").write_text(text)
    weights = tmp_path / "w.caffemodel"
    if "Python" not in text:        # a Python layer is refused before anything is built or read
        Net(text, phase="TEST").save(weights)
    with pytest.raises(ExportError, match=match) as info:
        export_onnx(tmp_path / "net.prototxt", weights, tmp_path / "o.onnx")
    assert "\n" not in str(info.value)
    assert not (tmp_path / "o.onnx").exists()


def test_cli_export_exit_2_and_one_line(tmp_path, capsys):
    from posenet_euler.cli import main
    (tmp_path / "net.prototxt").write_text(PYLAYER)
    assert main(["export", "--model", str(tmp_path / "net.prototxt"), "--weights", "w",
                 "--onnx", str(tmp_path / "o.onnx")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("posenet-euler export: error: layer 'py' (type "
                                               "Python)")


def test_train_val_net_is_refused_at_its_data_layer(tmp_path):
    with pytest.raises(ExportError, match=r"\(type Data\).*a data source; export the deploy net"):
        export_onnx("caffe_models/posenet_euler_small/train_val.prototxt", "w", tmp_path / "o.onnx")


def test_unknown_type_is_caffes_message(tmp_path):
    (tmp_path / "net.prototxt").write_text(PYLAYER.replace('"Python"', '"NoSuchType"'))
    with pytest.raises(NetError, match="NoSuchType"):
        export_onnx(tmp_path / "net.prototxt", "w", tmp_path / "o.onnx")


def _deploy_of_posenet_v1():
    """PoseNet's released V1 training net (caffe_models/posenet_original) as a deploy net: Data ->
    Input (data only), the label's Slice and the losses dropped; no other change."""
    from posenet_euler.caffe.io import read_net_param
    from posenet_euler.paper.net_edits import replace_data_with_inputs
    net_param = replace_data_with_inputs(
        read_net_param("caffe_models/posenet_original/train_posenet.prototxt"))
    inp = net_param.layer[0]
    del inp.top[1:]
    del inp.input_param.shape[1:]
    label = {"label"}
    keep = []
    for lp in net_param.layer:
        if set(lp.bottom) & label or lp.type.endswith("Loss"):
            label |= set(lp.top)
            continue
        keep.append(lp)
    del net_param.layer[:]
    net_param.layer.extend(keep)
    return net_param


@pytest.mark.slow
def test_posenet_released_v1_net_matches_onnxruntime():
    net = Net(_deploy_of_posenet_v1(), phase="TEST", seed=2).eval()
    assert net.outputs == [f"cls{i}_fc_{k}" for i in (1, 2, 3) for k in ("wpqr", "xyz")]
    sess = _session(build_model(net))
    x = np.random.default_rng(5).normal(0.0, 60.0, (4, 3, 224, 224)).astype(np.float32)
    assert _max_rel(net, sess, {"data": x}) <= TOL
    assert _max_rel(net, sess, {"data": x[:1]}) <= TOL
