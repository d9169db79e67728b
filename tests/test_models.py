"""caffe_models/: every definition parses and builds; the GoogLeNets match bvlc_googlenet's trunk and
Caffe's golden topology; posenet_euler.paper.net_edits edits loss weights, data sources and inputs."""
import copy
from pathlib import Path

import h5py
import pytest
import torch
from google.protobuf import text_format

from posenet_euler import Net
from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.io import read_net_param, read_solver_param
from posenet_euler.errors import NetError
from posenet_euler.paper.net_edits import loss_weights, replace_data_with_inputs, retarget_data, set_loss_weights

from case_utils import layer_geometry

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "caffe_models"
EULER_TV = MODELS / "posenet_euler" / "train_val.prototxt"
QUAT_TV = MODELS / "posenet_quaternion" / "train_val.prototxt"
ORIGINAL = MODELS / "posenet_original" / "train_posenet.prototxt"
NETS = sorted(p for p in MODELS.rglob("*.prototxt") if "solver" not in p.name)
SOLVERS = sorted(p for p in MODELS.rglob("*.prototxt") if "solver" in p.name)
GOLDEN_CASES = {"posenet_euler": "posenet_euler_googlenet_div8",
                "posenet_quaternion": "posenet_quaternion_googlenet_div8_beta500"}



def _rel(p) -> str:
    return str(p.relative_to(REPO)) if isinstance(p, Path) else str(p)


# -- parsing --------------------------------------------------------------------------------------

def test_model_folder_is_complete():
    for d in ("posenet_euler", "posenet_quaternion", "posenet_euler_small", "posenet_quaternion_small"):
        for f in ("train_val.prototxt", "deploy.prototxt", "solver.prototxt"):
            assert (MODELS / d / f).is_file(), f"missing caffe_models/{d}/{f}"
    assert ORIGINAL.is_file()
    assert len(NETS) >= 9 and len(SOLVERS) >= 5


@pytest.mark.parametrize("path", NETS, ids=_rel)
def test_net_prototxt_parses(path):
    net = read_net_param(path)
    assert len(net.layer) > 5 and not len(net.layers)  # V1 upgraded on reading


@pytest.mark.parametrize("path", SOLVERS, ids=_rel)
def test_solver_prototxt_parses_and_names_an_existing_net(path):
    s = read_solver_param(path)
    assert s.base_lr > 0 and s.max_iter > 0
    assert (REPO / s.net).is_file(), f"{_rel(path)}: net '{s.net}' does not exist (relative to the repo)"


TRAJECTORY_FIELDS = ("type", "base_lr", "lr_policy", "gamma", "stepsize", "momentum", "weight_decay",
                     "delta", "clip_gradients", "iter_size", "max_iter", "display", "snapshot")


def _fields(s) -> dict:
    return {f: getattr(s, f) for f in TRAJECTORY_FIELDS}


def test_paper_solvers_are_posenets_released_adagrad_with_the_sgd_reading_beside():
    """solver.prototxt of both paper nets: PoseNet's released solver (posenet_original/
    solver_posenet.prototxt, legacy solver_type ADAGRAD) field for field, but paths and testing;
    solver_sgd.prototxt keeps the SGD reading; solver_sgd_clip.prototxt is it plus clip_gradients."""
    posenet = read_solver_param(MODELS / "posenet_original" / "solver_posenet.prototxt")
    assert (posenet.type, posenet.base_lr, posenet.lr_policy, posenet.gamma, posenet.weight_decay,
            posenet.max_iter, posenet.display, posenet.snapshot) == \
        ("AdaGrad", pytest.approx(1e-3), "step", 1.0, 0.5, 30000, 20, 2500)
    for d in ("posenet_euler", "posenet_quaternion"):
        s = read_solver_param(MODELS / d / "solver.prototxt")
        assert _fields(s) == _fields(posenet), d
        assert not s.test_initialization and s.test_interval == 1000
        sgd = read_solver_param(MODELS / d / "solver_sgd.prototxt")
        assert (sgd.type, sgd.base_lr, sgd.momentum, sgd.lr_policy, sgd.clip_gradients) == \
            ("SGD", pytest.approx(1e-3), pytest.approx(0.9), "fixed", -1)
        clip = read_solver_param(MODELS / d / "solver_sgd_clip.prototxt")
        assert clip.clip_gradients == 100
        clip.clip_gradients = -1
        assert _fields(clip) == _fields(sgd)
        for solver in (s, sgd, clip):
            assert solver.net == f"caffe_models/{d}/train_val.prototxt"
        assert len({s.snapshot_prefix, sgd.snapshot_prefix, clip.snapshot_prefix}) == 3
        tv = read_net_param(MODELS / d / "train_val.prototxt")
        train = [l for l in tv.layer if l.type == "Data" and l.include[0].phase == caffe_pb2.TRAIN]
        assert train[0].data_param.batch_size == 64 and train[0].transform_param.crop_size == 224


# -- the GoogLeNet trunk ----------------------------------------------------------------------------

# bvlc_googlenet (BVLC/caffe models/bvlc_googlenet/train_val.prototxt): inception widths in the order
# 1x1, 3x3_reduce, 3x3, 5x5_reduce, 5x5, pool_proj.
BVLC_INCEPTION = {"3a": (64, 96, 128, 16, 32, 32), "3b": (128, 128, 192, 32, 96, 64),
                  "4a": (192, 96, 208, 16, 48, 64), "4b": (160, 112, 224, 24, 64, 64),
                  "4c": (128, 128, 256, 24, 64, 64), "4d": (112, 144, 288, 32, 64, 64),
                  "4e": (256, 160, 320, 32, 128, 128), "5a": (256, 160, 320, 32, 128, 128),
                  "5b": (384, 192, 384, 48, 128, 128)}
BRANCHES = (("1x1", 1, 0), ("3x3_reduce", 1, 0), ("3x3", 3, 1), ("5x5_reduce", 1, 0), ("5x5", 5, 2),
            ("pool_proj", 1, 0))


def _bvlc_trunk():
    """name -> (type, params) of bvlc_googlenet's layers from conv1 to inception_5b/output."""
    t = {"conv1/7x7_s2": ("Convolution", (64, 7, 2, 3)), "pool1/3x3_s2": ("Pooling", (0, 3, 2, 0)),
         "pool1/norm1": ("LRN", ()), "conv2/3x3_reduce": ("Convolution", (64, 1, 1, 0)),
         "conv2/3x3": ("Convolution", (192, 3, 1, 1)), "conv2/norm2": ("LRN", ()),
         "pool2/3x3_s2": ("Pooling", (0, 3, 2, 0)), "pool3/3x3_s2": ("Pooling", (0, 3, 2, 0)),
         "pool4/3x3_s2": ("Pooling", (0, 3, 2, 0))}
    relus = {"conv1/relu_7x7": "conv1/7x7_s2", "conv2/relu_3x3_reduce": "conv2/3x3_reduce",
             "conv2/relu_3x3": "conv2/3x3"}
    for m, widths in BVLC_INCEPTION.items():
        p = f"inception_{m}/"
        for (b, k, pad), n in zip(BRANCHES, widths):
            t[p + b] = ("Convolution", (n, k, 1, pad))
            relus[p + "relu_" + b] = p + b
        t[p + "pool"] = ("Pooling", (0, 3, 1, 1))
        t[p + "output"] = ("Concat", ())
    return t, relus


@pytest.mark.parametrize("path", [EULER_TV, QUAT_TV, MODELS / "posenet_euler" / "deploy.prototxt"], ids=_rel)
def test_trunk_is_bvlc_googlenet(path):
    ours = {lp.name: lp for lp in read_net_param(path).layer}
    trunk, relus = _bvlc_trunk()
    for name, (typ, geo) in trunk.items():
        assert name in ours, f"bvlc_googlenet layer '{name}' missing"
        assert ours[name].type == typ, name
        assert layer_geometry(ours[name]) == geo, name
        if typ in ("Convolution", "Pooling", "LRN"):
            assert list(ours[name].top) == [name]
    # Every bvlc ReLU has a counterpart on the same blob (ours are named "<blob>_relu").
    our_relus = {lp.bottom[0]: n for n, lp in ours.items() if lp.type == "ReLU"}
    for bvlc_name, blob in relus.items():
        assert our_relus.get(blob) == blob + "_relu", bvlc_name
    # Weighted trunk layers are exactly bvlc's: --weights bvlc_googlenet.caffemodel fills all.
    our_trunk_convs = {n for n, lp in ours.items() if lp.type == "Convolution" and not n.startswith("cls")}
    assert our_trunk_convs == {n for n, (t, _) in trunk.items() if t == "Convolution"}


def _googlenet_named(ours) -> caffe_pb2.NetParameter:
    """A bvlc_googlenet-like net: our trunk under bvlc's layer names (its ReLUs included), and
    GoogLeNet's own classifier layers instead of the pose heads."""
    trunk, relus = _bvlc_trunk()
    relu_name = {blob + "_relu": bvlc for bvlc, blob in relus.items()}
    g = caffe_pb2.NetParameter(name="GoogleNet")
    for lp in ours.layer:
        if lp.type == "Input" or lp.name in trunk or lp.name in relu_name:
            g.layer.add().CopyFrom(lp)
            g.layer[-1].name = relu_name.get(lp.name, lp.name)
    text_format.Merge("""
      layer { name: "loss1/ave_pool" type: "Pooling" bottom: "inception_4a/output" top: "loss1/ave_pool"
              pooling_param { pool: AVE kernel_size: 5 stride: 3 } }
      layer { name: "loss1/conv" type: "Convolution" bottom: "loss1/ave_pool" top: "loss1/conv"
              convolution_param { num_output: 128 kernel_size: 1 weight_filler { type: "xavier" } } }
      layer { name: "pool5/7x7_s1" type: "Pooling" bottom: "inception_5b/output" top: "pool5/7x7_s1"
              pooling_param { pool: AVE kernel_size: 7 stride: 1 } }
      layer { name: "loss3/classifier" type: "InnerProduct" bottom: "pool5/7x7_s1"
              top: "loss3/classifier" inner_product_param { num_output: 1000
                                                            weight_filler { type: "xavier" } } }
    """, g)
    return g


def test_a_googlenet_caffemodel_fills_exactly_the_trunk(tmp_path):
    ours_param = replace_data_with_inputs(read_net_param(EULER_TV))
    gnet_param = _googlenet_named(ours_param)
    gnet = Net(gnet_param, phase="TRAIN", seed=5)
    path = tmp_path / "bvlc_googlenet.caffemodel"
    gnet.save(path)
    ours = Net(ours_param, phase="TRAIN", seed=0)
    before = {n: [b.detach().clone() for b in l.blobs] for n, l in ours.layer_dict.items()}
    report = ours.copy_from(path)
    trunk, _ = _bvlc_trunk()
    convs = [lp.name for lp in ours_param.layer if lp.name in trunk and lp.type == "Convolution"]
    assert len(convs) == 57 and report["loaded"] == convs
    assert report["skipped"] == [lp.name for lp in gnet_param.layer
                                 if lp.name not in ours.layer_dict]
    assert {"loss1/conv", "loss3/classifier", "conv1/relu_7x7"} <= set(report["skipped"])
    heads = [n for n, l in ours.layer_dict.items() if len(l.blobs) and n not in trunk]
    assert report["missing"] == heads and all(n.startswith("cls") for n in heads)
    for n, layer in ours.layer_dict.items():
        want = gnet.layer_dict[n].blobs if n in convs else before[n]
        assert all(torch.equal(a, b) for a, b in zip(layer.blobs, want)), n


def _golden_net(golden_dir, case):
    with h5py.File(golden_dir / "nets.h5", "r") as f:
        text = f[case].attrs["prototxt"]
    return read_net_param(text.decode() if isinstance(text, bytes) else text)


def _times8(net):
    """The golden net with GoogLeNet's widths (pose outputs unchanged) and no Input layers."""
    out = [copy.deepcopy(lp) for lp in net.layer if lp.type != "Input"]
    for lp in out:
        if "_fc_pose_" in lp.name:
            continue
        if lp.type == "Convolution":
            lp.convolution_param.num_output *= 8
        elif lp.type == "InnerProduct":
            lp.inner_product_param.num_output *= 8
    return out


@pytest.mark.parametrize("model", sorted(GOLDEN_CASES))
def test_golden_topology_times_8(golden_dir, model):
    golden = _times8(_golden_net(golden_dir, GOLDEN_CASES[model]))
    ours = [lp for lp in read_net_param(MODELS / model / "train_val.prototxt").layer if lp.type != "Data"]
    assert [lp.name for lp in ours] == [lp.name for lp in golden]
    for a, b in zip(ours, golden):
        assert a == b, f"layer '{a.name}' differs from the golden case:\n{a}\nvs\n{b}"
    deploy = [lp for lp in read_net_param(MODELS / model / "deploy.prototxt").layer if lp.type != "Input"]
    assert deploy == [lp for lp in golden if lp.type not in ("Slice", "EuclideanLoss")]


def test_golden_div8_widths_are_bvlc_over_8(golden_dir):
    g = {lp.name: lp for lp in _golden_net(golden_dir, GOLDEN_CASES["posenet_euler"]).layer}
    trunk, _ = _bvlc_trunk()
    for name, (typ, geo) in trunk.items():
        if typ == "Convolution":
            assert g[name].convolution_param.num_output * 8 == geo[0], name


# -- building and running ---------------------------------------------------------------------------

def _train_net(path, batch=1, seed=0):
    return Net(replace_data_with_inputs(read_net_param(path), batch=batch), phase="TRAIN", seed=seed)


def _check_forward_backward(net, label_dim, batch=1, size=224):
    torch.manual_seed(0)
    net.forward(data=torch.randn(batch, 3, size, size) * 50, label=torch.randn(batch, label_dim))
    assert net.loss is not None and torch.isfinite(net.loss)
    net.backward()
    first = next(iter(net.params.values()))[0]
    assert first.grad is not None and torch.isfinite(first.grad).all() and first.grad.abs().sum() > 0


@pytest.mark.slow
@pytest.mark.parametrize("path,label_dim", [(EULER_TV, 6), (QUAT_TV, 7), (ORIGINAL, 7)], ids=_rel)
def test_full_size_train_net_runs(path, label_dim):
    net = _train_net(path)
    assert net.blob_shapes["label"] == (1, label_dim)
    _check_forward_backward(net, label_dim)
    rot = "cls3_fc_wpqr" if path == ORIGINAL else "cls3_fc_rot"
    assert net.blobs[rot].shape == (1, label_dim - 3)
    assert len(net.loss_outputs()) == 6


@pytest.mark.slow
@pytest.mark.parametrize("model,rot", [("posenet_euler", 3), ("posenet_quaternion", 4)])
def test_full_size_deploy_net_runs(model, rot):
    net = Net(MODELS / model / "deploy.prototxt", phase="TEST")
    out = net.forward(data=torch.randn(1, 3, 224, 224))
    assert sorted(out) == sorted(f"cls{h}_fc_{k}" for h in (1, 2, 3) for k in ("xyz", "rot"))
    assert out["cls3_fc_xyz"].shape == (1, 3) and out["cls3_fc_rot"].shape == (1, rot)
    assert net.loss is None


@pytest.mark.parametrize("model,label_dim", [("posenet_euler_small", 6), ("posenet_quaternion_small", 7)])
def test_small_nets_run_and_share_the_heads(model, label_dim):
    tv = read_net_param(MODELS / model / "train_val.prototxt")
    crop = next(l for l in tv.layer if l.type == "Data").transform_param.crop_size
    net = _train_net(MODELS / model / "train_val.prototxt", batch=4)
    _check_forward_backward(net, label_dim, batch=4, size=crop)
    full = read_net_param(MODELS / model.replace("_small", "") / "train_val.prototxt")
    # the same heads and weights; the small quaternion net's β is the synthetic hall's 2000
    beta_ratio = 2000 / 500 if "quaternion" in model else 1
    assert loss_weights(tv) == {k: v * (beta_ratio if k.endswith("_rot") else 1)
                                for k, v in loss_weights(full).items()}
    heads = lambda n: [(l.name, list(l.bottom), list(l.top)) for l in n.layer if l.name.startswith(("cls", "loss"))
                       and l.type in ("InnerProduct", "EuclideanLoss")]
    assert heads(tv) == heads(full)
    deploy = Net(MODELS / model / "deploy.prototxt", phase="TEST")
    out = deploy.forward(data=torch.randn(1, 3, crop, crop))
    assert out["cls3_fc_rot"].shape == (1, label_dim - 3)


# -- posenet_euler.paper.net_edits ---------------------------------------------------------------------------

def test_loss_weights_of_the_nets():
    assert loss_weights(read_net_param(EULER_TV)) == {
        "loss1_xyz": pytest.approx(0.3), "loss1_rot": pytest.approx(0.3), "loss2_xyz": pytest.approx(0.3),
        "loss2_rot": pytest.approx(0.3), "loss3_xyz": 1.0, "loss3_rot": 1.0}
    q = read_net_param(QUAT_TV)
    assert loss_weights(q) == loss_weights(set_loss_weights(copy.deepcopy(q), orientation=500))
    assert loss_weights(q)["loss2_rot"] == pytest.approx(150)


def test_set_loss_weights_v2_and_v1():
    net = set_loss_weights(read_net_param(EULER_TV), position=2.0, orientation=250.0, aux=0.5)
    w = loss_weights(net)
    assert w["loss1_xyz"] == pytest.approx(1.0) and w["loss2_rot"] == pytest.approx(125.0)
    assert w["loss3_xyz"] == pytest.approx(2.0) and w["loss3_rot"] == pytest.approx(250.0)
    v1 = caffe_pb2.NetParameter()
    from google.protobuf import text_format
    text_format.Merge(ORIGINAL.read_text(), v1)  # raw V1, not upgraded
    assert len(v1.layers)
    w = loss_weights(set_loss_weights(v1, orientation=120.0))
    assert w == {"loss1/loss1_xyz": pytest.approx(0.3), "loss1/loss1_wpqr": pytest.approx(36.0),
                 "loss2/loss2_xyz": pytest.approx(0.3), "loss2/loss2_wpqr": pytest.approx(36.0),
                 "loss3/loss3_xyz": 1.0, "loss3/loss3_wpqr": pytest.approx(120.0)}
    assert loss_weights(read_net_param(ORIGINAL))["loss3/loss3_wpqr"] == 500  # as released


def test_set_loss_weights_sees_the_euler_loss_extension():
    net = read_net_param(EULER_TV)
    for lp in net.layer:
        if lp.type == "EuclideanLoss" and lp.name.endswith("_rot"):
            lp.type = "EulerLoss"
    w = loss_weights(set_loss_weights(net, orientation=2.0))
    assert w["loss1_rot"] == pytest.approx(0.6) and w["loss3_rot"] == pytest.approx(2.0)


def test_set_loss_weights_refuses_unknown_losses():
    net = read_net_param(EULER_TV)
    net.layer.add(name="my_loss", type="EuclideanLoss", bottom=["cls3_fc_xyz", "label_xyz"], top=["my_loss"])
    with pytest.raises(NetError, match="my_loss"):
        set_loss_weights(net)
    with pytest.raises(NetError, match="no pose loss"):
        set_loss_weights(read_net_param(MODELS / "posenet_euler" / "deploy.prototxt"))


def _data_layers(net):
    layers = list(net.layer) or list(net.layers)
    return {("TRAIN" if l.include[0].phase == caffe_pb2.TRAIN else "TEST"): l for l in layers
            if l.type in ("Data", caffe_pb2.V1LayerParameter.DATA)}


@pytest.mark.parametrize("path", [EULER_TV, ORIGINAL], ids=_rel)
def test_retarget_data(path):
    net = read_net_param(path)
    retarget_data(net, "data/lmdb/chess/train_lmdb", "data/lmdb/chess/test_lmdb",
                  "data/lmdb/chess/mean.binaryproto", batch_size=(32, 16), crop_size=200)
    d = _data_layers(net)
    assert d["TRAIN"].data_param.source == "data/lmdb/chess/train_lmdb"
    assert d["TEST"].data_param.source == "data/lmdb/chess/test_lmdb"
    assert (d["TRAIN"].data_param.batch_size, d["TEST"].data_param.batch_size) == (32, 16)
    for l in d.values():
        assert l.transform_param.mean_file == "data/lmdb/chess/mean.binaryproto"
        assert l.transform_param.crop_size == 200 and not l.transform_param.mirror
    retarget_data(net, None, "elsewhere", None, batch_size=8)
    d = _data_layers(net)
    assert d["TRAIN"].data_param.source == "data/lmdb/chess/train_lmdb"
    assert d["TEST"].data_param.source == "elsewhere"
    assert (d["TRAIN"].data_param.batch_size, d["TEST"].data_param.batch_size) == (8, 8)


def test_retarget_data_refuses_ambiguous_nets():
    net = read_net_param(EULER_TV)
    del net.layer[0].include[:]
    with pytest.raises(NetError, match="include"):
        retarget_data(net, "a", "b", "m")
    with pytest.raises(NetError, match="no Data layer"):
        retarget_data(read_net_param(MODELS / "posenet_euler" / "deploy.prototxt"), "a", "b", "m")


def test_replace_data_with_inputs():
    net = replace_data_with_inputs(read_net_param(ORIGINAL), batch=2)
    assert not len(net.layers) and net.layer[0].type == "Input"
    assert [list(s.dim) for s in net.layer[0].input_param.shape] == [[2, 3, 224, 224], [2, 7]]
    assert sum(l.type == "Input" for l in net.layer) == 1 and not any(l.type == "Data" for l in net.layer)
    small = replace_data_with_inputs(read_net_param(MODELS / "posenet_euler_small" / "train_val.prototxt"))
    assert [list(s.dim) for s in small.layer[0].input_param.shape][1] == [1, 6]
