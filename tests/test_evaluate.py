"""posenet_euler.paper.evaluate and ``posenet-euler eval`` on tiny LMDBs and nets of our own."""
from __future__ import annotations

import json
from pathlib import Path

import lmdb
import numpy as np
import pytest

from posenet_euler.paper import eval_batches, eval_net, eval_results, evaluate
from posenet_euler.pose import geometry
from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.io import read_net_param, write_binaryproto, write_caffemodel
from posenet_euler.cli import main
from posenet_euler.errors import ConfigError, DataError, ModelFileError, NetError
from posenet_euler.plots import EVAL_PLOTS

REPO = Path(__file__).resolve().parent.parent
C, H, W = 3, 6, 8          # stored image size
CROP = 4                   # the net's input is 4x4: centre offsets (1, 2)


def deploy(rot_out: int, xyz_top="cls3_fc_xyz", rot_top="cls3_fc_rot") -> str:
    return f"""
name: "tiny"
layer {{ name: "data" type: "Input" top: "data"
  input_param {{ shape {{ dim: 1 dim: {C} dim: {CROP} dim: {CROP} }} }} }}
layer {{ name: "cls1_fc_pose_xyz" type: "InnerProduct" bottom: "data" top: "cls1_fc_xyz"
  inner_product_param {{ num_output: 3 }} }}
layer {{ name: "cls3_fc_pose_xyz" type: "InnerProduct" bottom: "data" top: "{xyz_top}"
  inner_product_param {{ num_output: 3 }} }}
layer {{ name: "cls3_fc_pose_rot" type: "InnerProduct" bottom: "data" top: "{rot_top}"
  inner_product_param {{ num_output: {rot_out} }} }}
"""


def make_scene(root: Path, labels, layout: str | None, images=None, mean=None, frames=True):
    """<root>/test_lmdb (keys %010d), mean.binaryproto, manifest.json, test_frames.txt."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    labels = np.asarray(labels, np.float32)
    if images is None:
        images = rng.integers(0, 256, (len(labels), C, H, W), dtype=np.uint8)
    env = lmdb.open(str(root / "test_lmdb"), map_size=1 << 24)
    with env.begin(write=True) as txn:
        for i, (img, lab) in enumerate(zip(images, labels)):
            d = caffe_pb2.Datum(channels=C, height=H, width=W, data=img.tobytes())
            d.float_data.extend(lab.tolist())
            txn.put(b"%010d" % i, d.SerializeToString())
    env.close()
    if mean is None:
        mean = np.full((1, C, H, W), 10.0, np.float32)
    write_binaryproto(root / "mean.binaryproto", mean)
    if layout:
        (root / "manifest.json").write_text(json.dumps({
            "scene": "tiny", "label_layout": layout, "mean_file": "mean.binaryproto",
            "euler_convention": "ZYX intrinsic, degrees, camera-to-world, wrapped (-180,180]",
            "splits": {"test": {"lmdb": "test_lmdb", "frames": "test_frames.txt"}}}))
    if frames:
        (root / "test_frames.txt").write_text(
            "".join(f"{i:010d} seq-01/frame-{i:06d}.color.png\n" for i in range(len(labels))))
    return root / "test_lmdb"


def make_net(tmp: Path, rot_out: int, xyz_bias, rot_bias, xyz_weight=None, **tops):
    model = tmp / "deploy.prototxt"
    model.write_text(deploy(rot_out, **tops))
    n = C * CROP * CROP
    weights = tmp / "run" / "model.caffemodel"
    weights.parent.mkdir(exist_ok=True)
    xw = np.zeros((3, n), np.float32) if xyz_weight is None else xyz_weight
    write_caffemodel(weights, {
        "cls1_fc_pose_xyz": [np.zeros((3, n)), np.zeros(3)],
        "cls3_fc_pose_xyz": [xw, np.asarray(xyz_bias, np.float32)],
        "cls3_fc_pose_rot": [np.zeros((rot_out, n)), np.asarray(rot_bias, np.float32)],
    })
    return model, weights


# Yaw near +-180: the prediction (179, 0, 0) is 2 deg from (-179, 0, 0), though the Euler vectors
# differ by 358; (0, 0, 180) vs (0, 0, -175) likewise 5 deg.
EULER_LABELS = [
    [1.0, 2.0, 3.0, -179.0, 0.0, 0.0],
    [1.0, 2.0, 4.0, 179.0, 0.0, 0.0],
    [2.0, 2.0, 3.0, 170.0, 0.0, 0.0],
    [1.0, 5.0, 3.0, -175.0, 0.0, 0.0],
    [1.0, 2.0, 3.0, 179.0, 10.0, 0.0],
]
EULER_PRED = [1.0, 2.0, 3.0, 179.0, 0.0, 0.0]


def test_euler_eval_writes_results_and_uses_quaternion_angle(tmp_path):
    lmdb_path = make_scene(tmp_path / "scene", EULER_LABELS, "euler")
    model, weights = make_net(tmp_path, 3, EULER_PRED[:3], EULER_PRED[3:])
    res = evaluate.evaluate(model, weights, lmdb_path, batch=2)   # 2 + 2 + 1: a partial batch
    summary = evaluate.write_results(res, weights.parent)
    out = weights.parent
    for name in ("per_frame.csv", "summary.json") + EVAL_PLOTS:
        assert (out / name).is_file(), name
    for name in EVAL_PLOTS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*tmp*"))
    cols = eval_results.read_per_frame(out / "per_frame.csv")
    assert list(cols["key"]) == [f"{i:010d}" for i in range(5)]
    assert cols["image"][3] == "seq-01/frame-000003.color.png"
    np.testing.assert_allclose(cols["orientation_error_deg"], [2.0, 0.0, 9.0, 6.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(cols["position_error_m"], [0.0, 1.0, 1.0, 3.0, 0.0], atol=1e-6)
    naive = np.linalg.norm(np.asarray(EULER_LABELS)[:, 3:] - EULER_PRED[3:], axis=1)
    assert naive[0] == pytest.approx(358.0)       # what a Euclidean Euler error would say
    saved = json.loads((out / "summary.json").read_text())
    assert saved == json.loads(json.dumps(summary))
    assert saved["frames"] == 5
    assert saved["label_layout"] == "euler" and saved["prediction"] == "euler"
    assert (saved["xyz_blob"], saved["rot_blob"]) == ("cls3_fc_xyz", "cls3_fc_rot")
    pe, oe = cols["position_error_m"], cols["orientation_error_deg"]
    assert saved["median_position_m"] == pytest.approx(np.median(pe), abs=1e-12)
    assert saved["mean_position_m"] == pytest.approx(np.mean(pe), abs=1e-12)
    assert saved["median_orientation_deg"] == pytest.approx(np.median(oe), abs=1e-12)
    assert saved["mean_orientation_deg"] == pytest.approx(np.mean(oe), abs=1e-12)
    # The CSV's quaternions are the Euler angles converted (Z-Y'-X'', degrees).
    q = np.stack([cols[f"true_q{c}"] for c in "wxyz"], 1)
    np.testing.assert_allclose(q, geometry.euler_to_quat(np.asarray(EULER_LABELS)[:, 3:]),
                               atol=1e-7)


def test_transform_is_centre_crop_minus_mean(tmp_path):
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (3, C, H, W), dtype=np.uint8)
    mean = rng.uniform(0, 50, (1, C, H, W)).astype(np.float32)
    lmdb_path = make_scene(tmp_path / "s", [[0, 0, 0, 0, 0, 0]] * 3, "euler", images, mean)
    # x reads crop pixel (c0, 0, 0), y crop pixel (c2, 3, 3), z crop pixel (c1, 1, 2).
    w = np.zeros((3, C, CROP, CROP), np.float32)
    w[0, 0, 0, 0] = w[1, 2, 3, 3] = w[2, 1, 1, 2] = 1.0
    model, weights = make_net(tmp_path, 3, [0, 0, 0], [0, 0, 0], w.reshape(3, -1))
    res = evaluate.evaluate(model, weights, lmdb_path)
    ho, wo = (H - CROP) // 2, (W - CROP) // 2
    d = images.astype(np.float64) - mean[0]
    want = np.stack([d[:, 0, ho, wo], d[:, 2, ho + 3, wo + 3], d[:, 1, ho + 1, wo + 2]], 1)
    np.testing.assert_allclose(res.pred_pos, want, rtol=1e-5, atol=1e-4)


def test_quaternion_layout_normalises_predictions(tmp_path):
    q1 = geometry.euler_to_quat([30.0, 0.0, 0.0])
    q2 = geometry.euler_to_quat([0.0, 20.0, 0.0])
    labels = [[0, 0, 0, *q1], [0, 0, 1, *(2 * q2)], [1, 0, 0, *(-q1)]]   # unnormalised, sign-flipped
    lmdb_path = make_scene(tmp_path / "s", labels, "quaternion")
    model, weights = make_net(tmp_path, 4, [0, 0, 0], [3.0, 0, 0, 0],
                              rot_top="cls3_fc_wpqr")
    res = evaluate.evaluate(model, weights, lmdb_path)
    assert res.summary["label_layout"] == "quaternion"
    assert res.summary["prediction"] == "quaternion"
    assert res.summary["rot_blob"] == "cls3_fc_wpqr"
    np.testing.assert_allclose(res.orientation_errors, [30.0, 20.0, 30.0], atol=1e-5)
    np.testing.assert_allclose(res.pred_quat, [[1, 0, 0, 0]] * 3)
    np.testing.assert_allclose(res.position_errors, [0, 1, 1], atol=1e-7)


def test_label_layout_from_manifest_or_size_and_mismatch(tmp_path):
    lmdb_path = make_scene(tmp_path / "s", EULER_LABELS, "euler")
    model, weights = make_net(tmp_path, 3, EULER_PRED[:3], EULER_PRED[3:])
    with pytest.raises(ConfigError, match="manifest"):
        evaluate.evaluate(model, weights, lmdb_path, label="quaternion")
    assert evaluate.evaluate(model, weights, lmdb_path, label="euler").summary["frames"] == 5
    bare = make_scene(tmp_path / "bare", EULER_LABELS, None, frames=False)
    res = evaluate.evaluate(model, weights, bare)          # no manifest: 6 floats → euler
    assert res.summary["label_layout"] == "euler" and res.images == [""] * 5
    with pytest.raises(DataError, match="7"):
        evaluate.evaluate(model, weights, bare, label="quaternion")


def test_errors_name_the_problem(tmp_path):
    lmdb_path = make_scene(tmp_path / "s", EULER_LABELS, "euler")
    model, weights = make_net(tmp_path, 3, EULER_PRED[:3], EULER_PRED[3:])
    (lmdb_path.parent / "mean.binaryproto").unlink()
    with pytest.raises(ConfigError, match="--no-mean"):
        evaluate.evaluate(model, weights, lmdb_path)
    assert evaluate.evaluate(model, weights, lmdb_path, no_mean=True).summary["mean_file"] is None
    with pytest.raises(NetError, match="nope"):
        evaluate.evaluate(model, weights, lmdb_path, no_mean=True, xyz_blob="nope")
    other = tmp_path / "other.caffemodel"
    write_caffemodel(other, {"cls3_fc_pose_xyz": [np.zeros((3, C * CROP * CROP)), np.zeros(3)]})
    with pytest.raises(ModelFileError, match="cls3_fc_pose_rot"):
        evaluate.evaluate(model, other, lmdb_path, no_mean=True)


def test_head_blob_detection_on_the_project_models():
    for name in ("posenet_euler", "posenet_quaternion", "posenet_euler_small"):
        path = REPO / "caffe_models" / name / "deploy.prototxt"
        if not path.is_file():
            pytest.fail(f"{path} missing")
        net_param = read_net_param(path)
        xyz, rot = eval_net.detect_head_blobs(net_param)
        assert xyz.startswith("cls3") and "xyz" in xyz
        assert rot.startswith("cls3") and any(t in rot for t in eval_net.ROT_TOKENS)
        assert eval_net.input_shape(net_param)[0] == 3
    net_param = read_net_param(deploy(3, xyz_top="pos", rot_top="ang"))
    with pytest.raises(NetError, match="--rot-blob"):
        eval_net.detect_head_blobs(net_param)
    # Without a cls3/loss3 top the last match is taken, here the only one.
    assert eval_net.detect_head_blobs(net_param, rot_blob="ang") == ("cls1_fc_xyz", "ang")
    assert eval_net.detect_head_blobs(net_param, "pos", "ang") == ("pos", "ang")


def test_eval_command(tmp_path, capsys):
    lmdb_path = make_scene(tmp_path / "scene", EULER_LABELS, "euler")
    model, weights = make_net(tmp_path, 3, EULER_PRED[:3], EULER_PRED[3:])
    rc = main(["eval", "--model", str(model), "--weights", str(weights), "--lmdb", str(lmdb_path),
               "--batch", "3"])
    assert rc == 0
    out = capsys.readouterr().out.splitlines()
    assert "Median error: 1.00 m, 6.00°" in out
    assert "Mean error: 1.00 m, 5.40°" in out
    assert (weights.parent / "summary.json").is_file()
    # --scene finds <data>/lmdb/<scene>/test_lmdb; --out redirects; a --label mismatch exits 2.
    data = tmp_path / "data"
    make_scene(data / "lmdb" / "tiny", EULER_LABELS, "euler")
    rc = main(["eval", "--model", str(model), "--weights", str(weights), "--scene", "tiny",
               "--data", str(data), "--out", str(tmp_path / "o"), "--no-plots"])
    assert rc == 0 and (tmp_path / "o" / "per_frame.csv").is_file()
    assert not (tmp_path / "o" / EVAL_PLOTS[0]).exists()
    capsys.readouterr()
    rc = main(["eval", "--model", str(model), "--weights", str(weights), "--scene", "tiny",
               "--data", str(data), "--label", "quaternion"])
    assert rc == 2
    assert "label" in capsys.readouterr().err


def test_transform_matches_caffe_test_data_layer(golden_dir):
    """Our reading of a PoseNet-style LMDB equals Caffe's TEST Data layer (crop 16 + mean file)."""
    import h5py
    from posenet_euler.caffe.io import read_binaryproto
    data = golden_dir / "data"
    mean_path = data / "posenet_style_mean.binaryproto"
    batches = list(eval_batches.iter_batches(data / "posenet_style_lmdb", 2, (3, 16, 16),
                                         read_binaryproto(mean_path), mean_path, "quaternion"))
    assert [len(k) for k, _, _ in batches] == [2, 2, 1]
    with h5py.File(data / "data_layer.h5", "r") as f:
        case = f["posenet_style_crop_meanfile"]
        for b in range(2):
            np.testing.assert_array_equal(batches[b][1], case[f"forward_{b}/data"][()])
        np.testing.assert_array_equal(batches[2][1][0], case["forward_2/data"][0])
    # Stock Caffe's label top is datum.label; the pose is float_data, as written.
    poses = np.load(data / "posenet_style_poses.npy")
    np.testing.assert_array_equal(np.concatenate([b[2] for b in batches]),
                                  poses.astype(np.float32).astype(np.float64))


# -- Euler conventions: the LMDB's manifest decides how angles become rotations -----------------

def _built_lmdb(src: Path, out: Path, seq="ZYX", rotation=None, layout="euler") -> Path:
    from posenet_euler.data import lmdb_writer, scenes
    opts = lmdb_writer.BuildOptions(layout=layout, resize=(W, H), workers=1, progress=False,
                                    euler_seq=seq, rotation=rotation, pose_plot=False)
    lmdb_writer.build_scene(scenes.load_scene(str(src)), out, opts)
    return out / "test_lmdb"


def _true_rotations(src: Path) -> np.ndarray:
    """R_world_cam of the test frames, in test_lmdb key order (sequence order), from the files."""
    from posenet_euler.data import scenes
    return scenes.scene_rotations(scenes.load_scene(str(src)))[0]["test"]


R0 = geometry.euler_seq_to_matrix([123.0, -31.0, 57.0], "ZYX")     # the fixed prediction


@pytest.mark.parametrize("kind", ["7scenes", "cambridge"])
def test_errors_do_not_depend_on_the_euler_convention(tmp_path, kind):
    """The same predicted rotation, expressed in each LMDB's convention, gives the same errors."""
    from posenet_euler.pose.conventions import for_dataset
    from posenet_euler.data.fixtures import make_7scenes, make_cambridge
    make = make_7scenes if kind == "7scenes" else make_cambridge
    src = make(tmp_path / "src", train=((1, 2),), test=((2, 4), (3, 3)), size=(16, 12), seed=3)
    R_true = _true_rotations(src)
    want = geometry.orientation_error_deg(geometry.matrix_to_quat(R0),
                                          geometry.matrix_to_quat(R_true, tol=None))
    assert want.min() > 20.0                     # far from every frame: acos well conditioned
    errors = {}
    for seq, rotation in (("ZYX", None), ("YXZ", None), ("xyz", "world-to-camera"),
                          ("ZXZ", "camera-to-world")):
        name = f"{seq}-{rotation}"
        conv = for_dataset(kind, seq, rotation)
        lmdb_path = _built_lmdb(src, tmp_path / name, seq, rotation)
        model, weights = make_net(tmp_path / name, 3, [0, 0, 0], conv.label_from_matrix(R0))
        res = evaluate.evaluate(model, weights, lmdb_path)
        assert res.convention == conv and res.summary["euler_convention"] == conv.to_dict()
        # The labels and predictions are float32 angles (as Caffe stores them): near 180 deg a
        # float32 is 1e-5 deg coarse, so errors agree with the float64 truth to about that.
        np.testing.assert_allclose(res.orientation_errors, want, atol=1e-4)
        errors[name] = res.orientation_errors
        # CSV angles are those of the convention, named by it.
        summary = evaluate.write_results(res, tmp_path / name / "eval", plots=False)
        cols = eval_results.read_per_frame(tmp_path / name / "eval" / "per_frame.csv")
        names = conv.angle_names()
        true_ang = np.stack([cols[f"true_{n}"] for n in names], 1)
        pred_ang = np.stack([cols[f"pred_{n}"] for n in names], 1)
        d = geometry.wrap_degrees(true_ang - conv.label_from_matrix(R_true))
        assert np.abs(d).max() < 1e-3
        assert np.abs(geometry.wrap_degrees(pred_ang - conv.label_from_matrix(R0))).max() < 1e-3
        assert summary["euler_angles"] == list(names) and summary["dataset"] == kind
    base = errors.pop("ZYX-None")
    for name, e in errors.items():
        np.testing.assert_allclose(e, base, atol=1e-4, err_msg=name)


def test_euler_prediction_on_a_quaternion_lmdb_of_cambridge(tmp_path):
    """Cambridge quaternions are world-to-camera: an Euler prediction (any convention) is
    compared with the file's quaternion as the same rotation, both stated camera-to-world."""
    from posenet_euler.pose.conventions import EulerConvention
    from posenet_euler.data.fixtures import make_cambridge
    src = make_cambridge(tmp_path / "src", train=((1, 2),), test=((2, 5),), size=(16, 12), seed=4)
    R_true = _true_rotations(src)
    want = geometry.orientation_error_deg(geometry.matrix_to_quat(R0),
                                          geometry.matrix_to_quat(R_true, tol=None))
    conv = EulerConvention("YXZ", "camera-to-world")
    lmdb_path = _built_lmdb(src, tmp_path / "q", "YXZ", "camera-to-world", layout="quaternion")
    model, weights = make_net(tmp_path, 3, [0, 0, 0], conv.label_from_matrix(R0))
    res = evaluate.evaluate(model, weights, lmdb_path)
    assert res.summary["label_layout"] == "quaternion" and res.summary["prediction"] == "euler"
    np.testing.assert_allclose(res.orientation_errors, want, atol=1e-4)
    # The quaternion columns are camera-to-world (as predict prints): the file's world-to-camera
    # quaternions conjugated.
    rows = [l.split() for l in (src / "dataset_test.txt").read_text().splitlines()[3:] if l]
    q_file = np.array([[float(v) for v in r[4:]] for r in rows])
    np.testing.assert_allclose(res.true_quat, geometry.normalize_quat(q_file * [1, -1, -1, -1]),
                               atol=1e-6)
    assert res.summary["quaternion_rotation"] == "camera-to-world"


def test_convention_mismatch_is_an_error(tmp_path, capsys):
    from posenet_euler.data.fixtures import make_7scenes
    src = make_7scenes(tmp_path / "src", train=((1, 2),), test=((2, 3),), size=(16, 12))
    lmdb_path = _built_lmdb(src, tmp_path / "yxz", "YXZ")
    model, weights = make_net(tmp_path, 3, [0, 0, 0], [10.0, 20.0, 30.0])
    manifest = json.loads((tmp_path / "yxz" / "manifest.json").read_text())
    assert manifest["euler_convention"] == {"euler_seq": "YXZ", "rotation": "camera-to-world",
                                            "units": "degrees", "wrap": "(-180, 180]"}
    for kw in ({"euler_seq": "ZYX"}, {"euler_seq": "YXZ", "rotation": "world-to-camera"},
               {"rotation": "camera-to-world"}):           # --rotation alone means ZYX
        with pytest.raises(ConfigError, match="mismatch") as exc:
            evaluate.evaluate(model, weights, lmdb_path, **kw)
        assert "manifest.json" in str(exc.value) and "YXZ" in str(exc.value)
    res = evaluate.evaluate(model, weights, lmdb_path, euler_seq="YXZ")
    assert res.convention.seq == "YXZ"
    res = evaluate.evaluate(model, weights, lmdb_path, euler_seq="YXZ", rotation="camera-to-world")
    assert res.convention.seq == "YXZ"
    rc = main(["eval", "--model", str(model), "--weights", str(weights), "--lmdb", str(lmdb_path),
               "--euler-seq", "XYZ", "--no-plots"])
    assert rc == 2 and "Euler convention mismatch" in capsys.readouterr().err
    rc = main(["eval", "--model", str(model), "--weights", str(weights), "--lmdb", str(lmdb_path),
               "--euler-seq", "YXZ", "--no-plots"])
    assert rc == 0
    header = (weights.parent / "per_frame.csv").read_text().splitlines()[0].split(",")
    assert header[17:23] == ["true_Y", "true_X'", "true_Z''", "pred_Y", "pred_X'", "pred_Z''"]


def test_legacy_text_manifest_is_read_as_the_default(tmp_path):
    lmdb_path = make_scene(tmp_path / "scene", EULER_LABELS, "euler")   # the old free-text form
    model, weights = make_net(tmp_path, 3, EULER_PRED[:3], EULER_PRED[3:])
    res = evaluate.evaluate(model, weights, lmdb_path, euler_seq="ZYX")
    np.testing.assert_allclose(res.orientation_errors, [2.0, 0.0, 9.0, 6.0, 10.0], atol=1e-9)
    with pytest.raises(ConfigError, match="mismatch"):
        evaluate.evaluate(model, weights, lmdb_path, euler_seq="ZXY")
    # No manifest at all: the request is taken as given.
    bare = make_scene(tmp_path / "bare", EULER_LABELS, None, frames=False)
    res = evaluate.evaluate(model, weights, bare, euler_seq="XYZ")
    assert res.convention.seq == "XYZ" and res.summary["euler_angles"] == ["X", "Y'", "Z''"]
