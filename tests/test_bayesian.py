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


# -- posenet-euler eval --mc-samples ---------------------------------------------------------------

def _mc_net(tmp, rot_out=3):
    from test_evaluate import C, CROP
    n = C * CROP * CROP
    model = tmp / "deploy.prototxt"
    model.write_text(f"""
name: "tiny_mc"
layer {{ name: "data" type: "Input" top: "data" input_param {{ shape {{ dim: 1 dim: {C} dim: {CROP} dim: {CROP} }} }} }}
layer {{ name: "fc" type: "InnerProduct" bottom: "data" top: "fc" inner_product_param {{ num_output: 16 }} }}
layer {{ name: "drop" type: "Dropout" bottom: "fc" top: "fc" dropout_param {{ dropout_ratio: 0.5 }} }}
layer {{ name: "cls3_fc_pose_xyz" type: "InnerProduct" bottom: "fc" top: "cls3_fc_xyz" inner_product_param {{ num_output: 3 }} }}
layer {{ name: "cls3_fc_pose_rot" type: "InnerProduct" bottom: "fc" top: "cls3_fc_rot" inner_product_param {{ num_output: {rot_out} }} }}
""")
    rng = np.random.default_rng(5)
    from posenet_euler.caffe.io import write_caffemodel
    weights = tmp / "run" / "m.caffemodel"
    weights.parent.mkdir()
    write_caffemodel(weights, {
        "fc": [rng.normal(scale=0.01, size=(16, n)), rng.normal(size=16)],
        "cls3_fc_pose_xyz": [rng.normal(scale=0.5, size=(3, 16)), np.array([1.0, 2.0, 3.0])],
        "cls3_fc_pose_rot": [rng.normal(scale=2.0, size=(rot_out, 16)), np.array([170.0, 5.0, 0.0])],
    })
    return model, weights


def test_mc_samples_writes_mean_and_trace_of_covariance(tmp_path, capsys):
    import csv
    import json
    from test_evaluate import EULER_LABELS, make_scene
    from posenet_euler.cli import main
    from posenet_euler.paper import eval_batches, eval_net, eval_results

    lmdb_path = make_scene(tmp_path / "scene", EULER_LABELS, "euler")
    model, weights = _mc_net(tmp_path)
    assert main(["eval", "--model", str(model), "--weights", str(weights), "--lmdb", str(lmdb_path),
                 "--batch", "2", "--mc-samples", "6"]) == 0
    printed = capsys.readouterr().out
    out = weights.parent
    summary = json.loads((out / "summary.json").read_text())
    mc = summary["mc_dropout"]
    assert mc["units"] == {"position_trace_cov": "m²", "position_sigma": "m",
                           "orientation_trace_cov": "deg²", "orientation_sigma": "°"}
    assert (f"MC dropout (6 samples): median standard deviation (√ of the trace of the samples' "
            f"covariance) {mc['median_position_sigma']:.4g} m (position), "
            f"{mc['median_orientation_sigma']:.4g}° (orientation output)") in printed
    assert summary["mc_dropout"]["samples"] == 6 and summary["mc_dropout"]["dropout_sampled_in"] == ["drop"]
    assert (out / "uncertainty.png").stat().st_size > 0
    rows = list(csv.DictReader(open(out / "uncertainty.csv")))
    frames = eval_results.read_per_frame(out / "per_frame.csv")

    # the same thing by hand, as test_bayesian_posenet.py computes it: same seed, same batches
    net = Net(str(model), phase="TEST")
    net.copy_from(weights)
    net.layer_dict["drop"].sample_test = True
    from posenet_euler.caffe.io import read_binaryproto
    mean = read_binaryproto(lmdb_path.parent / "mean.binaryproto")
    i = 0
    for keys, imgs, _ in eval_batches.iter_batches(lmdb_path, 2, eval_net.input_shape(net.net_param),
                                                   mean, None, "euler"):
        xs = []
        for _ in range(6):
            net.forward(data=torch.from_numpy(imgs))
            xs.append(net.blobs["cls3_fc_xyz"].detach().double().numpy())
        xs = np.stack(xs, 1)
        for j in range(len(keys)):
            cov = np.cov(xs[j], rowvar=0)
            assert float(rows[i]["position_trace_cov"]) == pytest.approx(
                cov[0, 0] + cov[1, 1] + cov[2, 2], rel=1e-6)
            np.testing.assert_allclose([frames[f"pred_{a}"][i] for a in "xyz"],
                                       xs[j].mean(0), rtol=1e-6)
            i += 1
    assert i == len(EULER_LABELS) == len(rows)
    assert all(float(r["orientation_trace_cov"]) > 0 for r in rows)
    sig = np.array([float(r["position_sigma"]) for r in rows])
    np.testing.assert_allclose(np.median(sig), mc["median_position_sigma"], rtol=1e-9)
    np.testing.assert_allclose(sig ** 2, [float(r["position_trace_cov"]) for r in rows], rtol=1e-9)


def test_mc_samples_needs_dropout_and_two_samples(tmp_path, capsys):
    from test_evaluate import EULER_LABELS, EULER_PRED, make_net, make_scene
    from posenet_euler.cli import main
    lmdb_path = make_scene(tmp_path / "scene", EULER_LABELS, "euler")
    model, weights = make_net(tmp_path, 3, EULER_PRED[:3], EULER_PRED[3:])
    base = ["eval", "--model", str(model), "--weights", str(weights), "--lmdb", str(lmdb_path)]
    assert main(base + ["--mc-samples", "4"]) == 2
    assert "has no Dropout layer" in capsys.readouterr().err
    assert main(base + ["--mc-samples", "1"]) == 2
    assert "at least 2 samples" in capsys.readouterr().err
