"""Scene → LMDB + mean: exact round trips, Caffe's golden LMDBs and means, atomic builds."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from posenet_euler import cli
from posenet_euler.pose import conventions
from posenet_euler.pose import geometry
from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.io import read_binaryproto
from posenet_euler.data import lmdb_writer, scenes
from posenet_euler.data.fixtures import make_7scenes, make_cambridge
from posenet_euler.data.lmdb_reader import LmdbReader, compute_mean, read_all
from posenet_euler.errors import DataError
from posenet_euler.folders import NotOursError

REPO = Path(__file__).resolve().parent.parent


def _opts(**kw):
    kw.setdefault("resize", (20, 16))
    kw.setdefault("workers", 1)
    kw.setdefault("progress", False)
    return lmdb_writer.BuildOptions(**kw)


def _source_pixels(frame, resize):
    img = cv2.imread(str(frame.image), cv2.IMREAD_COLOR)
    return lmdb_writer.resize_image(img, resize).transpose(2, 0, 1)


def _frames_by_key(out, split):
    return dict(lmdb_writer.read_frames_txt(out / f"{split}_frames.txt"))


@pytest.fixture
def seven(tmp_path):
    return make_7scenes(tmp_path / "src" / "chess", train=((1, 4), (2, 3)), test=((3, 3),),
                        size=(40, 30))


def test_7scenes_round_trip_pixels_and_euler(tmp_path, seven):
    scene = scenes.load_scene(str(seven))
    out = tmp_path / "lmdb" / "chess"
    m = lmdb_writer.build_scene(scene, out, _opts(workers=2, chunk=2))
    assert m["splits"]["train"]["count"] == 7 and m["splits"]["test"]["count"] == 3
    assert m["label_layout"] == "euler"
    assert m["euler_convention"] == conventions.DEFAULT.to_dict()
    assert m["label_fields"] == ["x", "y", "z", "yaw", "pitch", "roll"]
    assert json.loads((out / "manifest.json").read_text()) == m
    assert conventions.from_manifest(m) == conventions.for_dataset("7scenes")
    by_name = {f.name: f for s in scene.frames.values() for f in s}
    for split in ("train", "test"):
        keys, imgs, _, floats = read_all(out / f"{split}_lmdb")
        names = _frames_by_key(out, split)
        assert [k.decode() for k in keys] == ["%010d" % i for i in range(len(keys))]
        assert list(names) == [k.decode() for k in keys]
        for k, img, fl in zip(keys, imgs, floats):
            f = by_name[names[k.decode()]]
            assert img.shape == (3, 16, 20)
            np.testing.assert_array_equal(img, _source_pixels(f, (20, 16)))
            T = np.loadtxt(f.source)
            assert fl.dtype == np.float32 and fl.shape == (6,)
            np.testing.assert_array_equal(fl[:3], T[:3, 3].astype(np.float32))
            assert np.all(fl[3:] > -180) and np.all(fl[3:] <= 180)
            np.testing.assert_allclose(geometry.euler_to_matrix(fl[3:].astype(np.float64)),
                                       T[:3, :3], atol=2e-5)
    test_names = list(_frames_by_key(out, "test").values())
    assert test_names == [f.name for f in scene.frames["test"]]         # sequence order
    train_names = list(_frames_by_key(out, "train").values())
    assert sorted(train_names) == sorted(f.name for f in scene.frames["train"])
    assert train_names != [f.name for f in scene.frames["train"]]      # shuffled ...
    perm = np.random.default_rng(0).permutation(7)
    assert train_names == [scene.frames["train"][i].name for i in perm]  # ... with the seed


def _old_euler_label(frame) -> np.ndarray:
    """The Euler label as the builds before Euler conventions computed it, for any dataset: the
    ZYX angles of the frame's quaternion as the reader gives it (Cambridge: the file's)."""
    q = geometry.normalize_quat(np.asarray(frame.quat, np.float64))
    ang = geometry.wrap_degrees(geometry.quat_to_euler(q))
    return np.concatenate([frame.position, ang]).astype(np.float32)


def _float_bytes(out, split):
    keys, _, _, floats = read_all(out / f"{split}_lmdb")
    names = _frames_by_key(out, split)
    return {names[k.decode()]: np.asarray(fl, np.float32).tobytes() for k, fl in zip(keys, floats)}


@pytest.mark.parametrize("maker", [make_7scenes, make_cambridge])
def test_default_convention_labels_are_todays_bytes(tmp_path, maker):
    src = maker(tmp_path / "src", train=((1, 6),), test=((2, 4),), size=(16, 12), seed=11)
    scene = scenes.load_scene(str(src))
    by_name = {f.name: f for s in scene.frames.values() for f in s}
    kind = scene.kind
    outs = {"default": _opts(resize=None, pose_plot=False),
            "explicit": _opts(resize=None, pose_plot=False, euler_seq="ZYX",
                              rotation=conventions.for_dataset(kind).rotation)}
    for name, opts in outs.items():
        m = lmdb_writer.build_scene(scene, tmp_path / name, opts)
        assert conventions.from_manifest(m) == conventions.for_dataset(kind)
        for split in ("train", "test"):
            got = _float_bytes(tmp_path / name, split)
            assert got == {n: _old_euler_label(by_name[n]).tobytes() for n in got}, (name, split)
    for split in ("train", "test"):                   # whole Datums: pixels, labels, keys
        with LmdbReader(tmp_path / "default" / f"{split}_lmdb") as a, \
                LmdbReader(tmp_path / "explicit" / f"{split}_lmdb") as b:
            assert [(k, d.SerializeToString()) for k, d in a.iter_datums()] == \
                [(k, d.SerializeToString()) for k, d in b.iter_datums()]


def test_other_euler_sequence_manifest_report_and_plot(tmp_path, seven, capsys):
    out = tmp_path / "o"
    rc = cli.main(["lmdb", str(seven), "--out", str(out), "--resize", "20x16", "--workers", "1",
                   "--quiet", "--euler-seq", "YXZ", "--rotation", "world-to-camera"])
    assert rc == 0
    captured = capsys.readouterr()
    assert "labels euler Y X' Z'' (YXZ of the world-to-camera rotation)" in captured.out
    assert "chess train: 7 frames, Euler YXZ intrinsic (Y, X', Z'') of the world-to-camera" \
        in captured.err                                             # the pose report, logged
    assert "chess test: 3 frames" in captured.err and "gimbal lock (|X'| > 75 deg)" in captured.err
    m = json.loads((out / "manifest.json").read_text())
    conv = conventions.EulerConvention("YXZ", "world-to-camera")
    assert m["euler_convention"] == conv.to_dict() and conventions.from_manifest(m) == conv
    assert m["label_fields"] == ["x", "y", "z", "Y", "X'", "Z''"]
    assert set(m["pose_report"]) == {"train", "test"}
    rep = m["pose_report"]["train"]
    assert rep["convention"] == conv.to_dict() and rep["frames"] == 7
    assert list(rep["angles"]) == ["Y", "X'", "Z''"]
    assert rep["pairs"] == 5                          # 4 + 3 frames in two sequences
    assert m["pose_plot"] == "pose_angles.png"
    assert (out / "pose_angles.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    scene = scenes.load_scene(str(seven))
    by_name = {f.name: f for s in scene.frames.values() for f in s}
    for split in ("train", "test"):
        keys, _, _, floats = read_all(out / f"{split}_lmdb")
        names = _frames_by_key(out, split)
        for k, fl in zip(keys, floats):
            T = np.loadtxt(by_name[names[k.decode()]].source)
            np.testing.assert_allclose(fl[3:], conv.label_from_matrix(T[:3, :3]).astype(np.float32),
                                       atol=1e-4)
            np.testing.assert_allclose(conv.matrix_from_label(fl[3:].astype(np.float64)),
                                       T[:3, :3], atol=2e-5)
    # The report is of the frames in file order, whatever order the LMDB holds them in.
    R = scenes.scene_rotations(scene)[0]["train"]
    from posenet_euler.pose.report import pose_report
    want = pose_report(R, conv, sequences=[f.name.split("/")[0] for f in scene.frames["train"]])
    want.update(duplicate_frames=0, frames_in_both_splits=0)     # scene_checks' counts
    assert rep == json.loads(json.dumps(want))


def test_bad_convention_options(tmp_path, seven):
    from posenet_euler.errors import ConfigError
    with pytest.raises(ConfigError, match="ZZX"):
        lmdb_writer.build_scene(scenes.load_scene(str(seven)), tmp_path / "o",
                                _opts(euler_seq="ZZX"))
    with pytest.raises(ConfigError, match="rotation"):
        _opts(rotation="camera").check()
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit):
        cli.main(["lmdb", str(seven), "--euler-seq", "XYZW"])


def test_mean_is_caffe_mean_of_training_images(tmp_path, seven):
    scene = scenes.load_scene(str(seven))
    out = tmp_path / "o"
    lmdb_writer.build_scene(scene, out, _opts())
    _, imgs, _, _ = read_all(out / "train_lmdb")
    want = (imgs.astype(np.float64).sum(0) / len(imgs)).astype(np.float32)[None]
    got = read_binaryproto(out / "mean.binaryproto")
    assert got.shape == (1, 3, 16, 20)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(compute_mean(out / "train_lmdb"), want)
    blob = caffe_pb2.BlobProto()
    blob.ParseFromString((out / "mean.binaryproto").read_bytes())
    assert (blob.num, blob.channels, blob.height, blob.width) == (1, 3, 16, 20)   # as Caffe writes


def test_cambridge_quaternion_layout_encoded_png_shorter_side(tmp_path):
    src = make_cambridge(tmp_path / "data" / "cambridge" / "ShopFacade", size=(40, 30))
    out = tmp_path / "out"
    rc = cli.main(["lmdb", "ShopFacade", "--data", str(tmp_path / "data"), "--out", str(out),
                   "--layout", "posenet7", "--resize", "16", "--encoded", "png", "--workers", "1",
                   "--quiet"])
    assert rc == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["label_layout"] == "quaternion" and m["encoded"] == "png"
    assert conventions.from_manifest(m).rotation == "world-to-camera"
    assert m["image_shape_chw"] == [3, 16, 21]                  # 40x30 → shorter side 16
    scene = scenes.load_scene(str(src))
    by_name = {f.name: f for s in scene.frames.values() for f in s}
    rows = {}
    for split in ("train", "test"):
        for line in (src / f"dataset_{split}.txt").read_text().splitlines()[3:]:
            toks = line.split()
            rows[toks[0]] = np.array([float(v) for v in toks[1:]], np.float32)
        keys, imgs, _, floats = read_all(out / f"{split}_lmdb")
        names = _frames_by_key(out, split)
        with LmdbReader(out / f"{split}_lmdb") as r:
            assert all(d.encoded for _, d in r.iter_datums())
        for k, img, fl in zip(keys, imgs, floats):
            name = names[k.decode()]
            np.testing.assert_array_equal(img, _source_pixels(by_name[name], 16))
            np.testing.assert_array_equal(fl, rows[name])            # x y z w p q r as given


def test_map_size_grows(tmp_path, seven):
    scene = scenes.load_scene(str(seven))
    out = tmp_path / "o"
    lmdb_writer.build_scene(scene, out, _opts(resize=None, map_size=32 << 10, chunk=3))
    keys, imgs, _, _ = read_all(out / "train_lmdb")
    assert len(keys) == 7 and imgs.shape == (7, 3, 30, 40)


def test_unreadable_image_fails_and_keeps_previous_build(tmp_path, seven):
    scene = scenes.load_scene(str(seven))
    out = tmp_path / "lmdb" / "o"
    lmdb_writer.build_scene(scene, out, _opts(seed=3))
    bad = seven / "seq-02" / "frame-000001.color.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    for workers in (1, 2):
        with pytest.raises(DataError, match=r"seq-02/frame-000001\.color\.png: cannot read image"):
            lmdb_writer.build_scene(scenes.load_scene(str(seven)), out,
                                    _opts(seed=4, workers=workers, chunk=1))
        assert json.loads((out / "manifest.json").read_text())["seed"] == 3   # untouched
        assert len(read_all(out / "train_lmdb")[0]) == 7
        assert sorted(p.name for p in out.parent.iterdir()) == ["o"]          # no tmp left
    with pytest.raises(DataError, match="cannot read image"):
        lmdb_writer.build_scene(scenes.load_scene(str(seven)), tmp_path / "fresh", _opts())
    assert not (tmp_path / "fresh").exists()


def test_refuses_to_replace_a_foreign_folder(tmp_path, seven):
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("mine")
    with pytest.raises(NotOursError, match=r"home: was not made by posenet-euler \(it has no "
                                           r"folder marker\); .* build into another --out"):
        lmdb_writer.build_scene(scenes.load_scene(str(seven)), tmp_path / "home", _opts())
    assert (tmp_path / "home" / "notes.txt").read_text() == "mine"


def test_mixed_image_sizes_cannot_make_one_mean(tmp_path, seven):
    img = cv2.imread(str(seven / "seq-01" / "frame-000000.color.png"))
    cv2.imwrite(str(seven / "seq-01" / "frame-000002.color.png"), cv2.resize(img, (30, 30)))
    with pytest.raises(DataError, match=r"frame-00000\d\.color\.png: image is 3x30x(30|40) "
                                        r"\(CxHxW\) after resizing but earlier frames are 3x30x"):
        lmdb_writer.build_scene(scenes.load_scene(str(seven)), tmp_path / "o", _opts(resize=None))


_SLOW_BUILD = textwrap.dedent("""
    import sys, time
    from posenet_euler.data import lmdb_writer as w, scenes
    orig = w._process_chunk
    def slow(task):
        time.sleep(0.15)
        return orig(task)
    w._process_chunk = slow
    w.build_scene(scenes.load_scene(sys.argv[1]), sys.argv[2],
                  w.BuildOptions(resize=(8, 6), workers=1, chunk=1, seed=int(sys.argv[3]),
                                 progress=False))
""")


def _start_slow_build(src, out, seed):
    return subprocess.Popen([sys.executable, "-c", _SLOW_BUILD, str(src), str(out), str(seed)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _kill_mid_build(proc, out):
    tmp = out.with_name(f"{out.name}.tmp-{proc.pid}")
    deadline = time.time() + 30
    while not (tmp / "train_lmdb" / "data.mdb").exists():
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.time() < deadline
        time.sleep(0.05)
    time.sleep(0.4)                        # a few records committed, far from done
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert tmp.exists()                    # the half-built folder is what is left...
    return tmp


def test_sigkilled_build_leaves_no_lmdb_and_next_build_starts_clean(tmp_path):
    src = make_7scenes(tmp_path / "src" / "s", train=((1, 40),), test=((2, 2),), size=(8, 6))
    out = tmp_path / "lmdb" / "s"
    tmp = _kill_mid_build(_start_slow_build(src, out, 0), out)
    assert not out.exists()                # ... never the target
    scene = scenes.load_scene(str(src))
    lmdb_writer.build_scene(scene, out, _opts(resize=(8, 6), seed=1))
    assert not tmp.exists()                # stale tmp of the dead build removed
    assert sorted(p.name for p in out.parent.iterdir()) == ["s"]
    assert len(read_all(out / "train_lmdb")[0]) == 40

    # An interrupted rebuild leaves the complete earlier build in place.
    tmp = _kill_mid_build(_start_slow_build(src, out, 2), out)
    assert json.loads((out / "manifest.json").read_text())["seed"] == 1
    assert len(read_all(out / "train_lmdb")[0]) == 40
    lmdb_writer.build_scene(scene, out, _opts(resize=(8, 6), seed=5))
    assert not tmp.exists()
    assert json.loads((out / "manifest.json").read_text())["seed"] == 5


def test_converter_scripts(tmp_path, seven):
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, str(REPO / "converters" / "scene_to_lmdb.py"), str(seven),
                        "--out", str(out), "--resize", "20x16", "--workers", "1", "--seed", "7"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "chess train: 7/7 frames" in r.stderr                         # the progress line
    m = json.loads((out / "manifest.json").read_text())
    assert m["seed"] == 7 and m["command"].startswith("scene_to_lmdb.py")
    r = subprocess.run([sys.executable, str(REPO / "converters" / "compute_mean.py"),
                        str(out / "train_lmdb"), str(tmp_path / "m.binaryproto"), "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "m.binaryproto").read_bytes() == (out / "mean.binaryproto").read_bytes()
    r = subprocess.run([sys.executable, str(REPO / "converters" / "scene_to_lmdb.py"), "nosuch",
                        "--data", str(tmp_path / "nodata")], capture_output=True, text=True)
    assert r.returncode == 2 and "7-Scenes is published at https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/" in r.stderr


# -- Caffe's own LMDBs and means ------------------------------------------------------------------

@pytest.fixture
def golden(golden_dir):
    return golden_dir / "data"


def test_reads_convert_imageset_lmdbs(golden):
    listed = [line.split() for line in (golden / "list.txt").read_text().splitlines() if line]
    for name in ("convert_raw_lmdb", "convert_encoded_lmdb"):
        keys, imgs, lab, _ = read_all(golden / name)
        assert [k.decode() for k in keys] == [f"{i:08d}_{f}" for i, (f, _) in enumerate(listed)]
        np.testing.assert_array_equal(lab, [int(v) for _, v in listed])
        for (f, _), img in zip(listed, imgs):
            src = cv2.imread(str(golden / "images" / f), cv2.IMREAD_COLOR)
            if name == "convert_raw_lmdb":          # convert_imageset resized to 20x24 (HxW)
                src = lmdb_writer.resize_image(src, (24, 20))
            np.testing.assert_array_equal(img, src.transpose(2, 0, 1))


def test_reads_posenet_style_lmdb(golden):
    keys, imgs, lab, floats = read_all(golden / "posenet_style_lmdb")
    assert [k.decode() for k in keys] == ["%010d" % i for i in range(5)]
    np.testing.assert_array_equal(imgs, np.load(golden / "posenet_style_images.npy"))
    np.testing.assert_array_equal(np.stack(floats), np.load(golden / "posenet_style_poses.npy"))


@pytest.mark.parametrize("lmdb_name,mean_name", [("convert_raw_lmdb", "convert_raw_mean"),
                                                 ("posenet_style_lmdb", "posenet_style_mean")])
def test_mean_matches_compute_image_mean(tmp_path, golden, lmdb_name, mean_name):
    want = golden / f"{mean_name}.binaryproto"
    ours = compute_mean(golden / lmdb_name)
    np.testing.assert_array_equal(ours, read_binaryproto(want))
    lmdb_writer.write_mean(tmp_path / "m.binaryproto", ours)
    assert (tmp_path / "m.binaryproto").read_bytes() == want.read_bytes()   # byte for byte


def test_posenet_sizes_the_default_stretch_and_the_aspect_keeping_option(tmp_path):
    """caffe-posenet's create_posenet_lmdb_dataset.py runs cv2.resize(X, (455, 256)) on every
    frame (the default here: a 640x480 7-Scenes frame is stretched to 16:9); its comment's rule,
    "the shortest side is 256 pixels", is `--resize 256`: 341x256 for 640x480."""
    scene = make_7scenes(tmp_path / "fire", train=((1, 1),), test=((2, 1),), size=(640, 480))
    for resize, shape, name in (("455x256", (3, 256, 455), "455x256"),
                                ("256", (3, 256, 341), "shorter side 256")):
        out = tmp_path / resize
        assert cli.main(["lmdb", str(scene), "--out", str(out), "--resize", resize,
                         "--workers", "1", "--quiet"]) == 0
        _, images, _, _ = read_all(out / "train_lmdb")
        assert images.shape[1:] == shape
        assert json.loads((out / "manifest.json").read_text())["resize"] == name
    from posenet_euler.data.manifest import lmdb_name
    assert (lmdb_name("fire"), lmdb_name("fire", resize="256")) == ("fire", "fire_short256")
