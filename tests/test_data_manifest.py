"""data/manifest.py and data/builds.py: one name per LMDB build, one manifest reader and writer,
builds checked against what is asked for, several label layouts from one decode."""
from __future__ import annotations

import json

import numpy as np
import pytest

from posenet_euler.cli import main
from posenet_euler.data import lmdb_writer
from posenet_euler.data.fixtures import make_7scenes
from posenet_euler.data.lmdb_reader import read_all
from posenet_euler.data.manifest import Manifest, lmdb_dir, lmdb_name
from posenet_euler.errors import ConfigError, DataError
from posenet_euler.pose.conventions import for_dataset


@pytest.fixture()
def data(tmp_path):
    make_7scenes(tmp_path / "data" / "7scenes" / "fire", train=((1, 4),), test=((2, 3),),
                 size=(40, 30))
    return tmp_path / "data"


def test_lmdb_names_keep_builds_apart():
    assert lmdb_name("fire") == "fire"
    assert lmdb_name("fire", "quaternion") == lmdb_name("fire", "posenet7") == "fire_quaternion"
    assert lmdb_name("synthetic", "euler", "85x64") == "synthetic_85x64"
    assert lmdb_name("fire", "euler", (455, 256), "YXZ") == "fire_YXZ"
    assert lmdb_name("fire", "euler", "256") == "fire_short256"
    assert lmdb_name("fire", "euler", None, "ZYX", "world-to-camera") == "fire_none_world-to-camera"
    assert lmdb_dir("d", "fire", "quaternion") == lmdb_dir("d", "fire", "quaternion", "455x256")


def test_lmdb_layout_quaternion_no_longer_overwrites_the_euler_build(data, capsys):
    args = ["--data", str(data), "--resize", "20x16", "--workers", "1", "--quiet"]
    assert main(["lmdb", "fire", *args]) == 0
    assert main(["lmdb", "fire", "--layout", "quaternion", *args]) == 0
    out = capsys.readouterr().out
    euler = Manifest.read(data / "lmdb" / "fire_20x16")
    quat = Manifest.read(data / "lmdb" / "fire_20x16_quaternion")
    assert (euler.label_layout, quat.label_layout) == ("euler", "quaternion")
    assert f"wrote {data / 'lmdb' / 'fire_20x16'} (" in out
    assert f"wrote {data / 'lmdb' / 'fire_20x16_quaternion'} (" in out


def test_both_layouts_from_one_decode(data, monkeypatch, capsys):
    reads = []
    real = lmdb_writer.cv2.imread
    monkeypatch.setattr(lmdb_writer.cv2, "imread", lambda p, *a: reads.append(p) or real(p, *a))
    assert main(["lmdb", "fire", "--data", str(data), "--resize", "20x16", "--workers", "1",
                 "--quiet", "--layout", "euler,quaternion"]) == 0
    assert len(reads) == 7 and len(set(reads)) == 7          # each image once, not twice
    e, q = data / "lmdb" / "fire_20x16", data / "lmdb" / "fire_20x16_quaternion"
    for split in ("train", "test"):
        ke, ie, _, le = read_all(e / f"{split}_lmdb")
        kq, iq, _, lq = read_all(q / f"{split}_lmdb")
        assert ke == kq and np.array_equal(ie, iq)           # the same pixels, other labels
        le, lq = np.stack(le), np.stack(lq)
        assert le.shape[1] == 6 and lq.shape[1] == 7
        np.testing.assert_array_equal(le[:, :3], lq[:, :3])
    assert (e / "mean.binaryproto").read_bytes() == (q / "mean.binaryproto").read_bytes()
    doc = json.loads((q / "manifest.json").read_text())
    assert doc["build"]["label_layouts_from_one_decode"] == ["euler", "quaternion"]
    # --missing keeps both (no decode at all) and says so.
    reads.clear()
    capsys.readouterr()
    assert main(["lmdb", "fire", "--data", str(data), "--resize", "20x16", "--workers", "1",
                 "--quiet", "--layout", "euler,quaternion", "--missing"]) == 0
    assert not reads and capsys.readouterr().out.count("kept ") == 2
    assert main(["lmdb", "fire", "--data", str(data), "--layout", "euler,quaternion",
                 "--out", "x"]) == 2
    assert "--out names one folder" in capsys.readouterr().err


def test_manifest_round_trip_and_lookups(data):
    assert main(["lmdb", "fire", "--data", str(data), "--resize", "20x16", "--workers", "1",
                 "--quiet"]) == 0
    folder = data / "lmdb" / "fire_20x16"
    m = Manifest.read(folder)
    assert m.to_dict() == json.loads((folder / "manifest.json").read_text())
    assert Manifest.find(folder / "test_lmdb").to_dict() == m.to_dict()
    assert m.mean_path() == folder / "mean.binaryproto"
    frames, path = m.frames(folder / "test_lmdb")
    assert path == folder / "test_frames.txt" and frames["0000000000"] == "seq-02/frame-000000.color.png"
    assert m.euler_convention() == for_dataset("7scenes") and m.resize == "20x16"
    assert m.mismatches("euler", "20x16", for_dataset("7scenes")) == []
    assert m.mismatches("quaternion", (455, 256)) == [
        "label layout euler (wanted quaternion)", "resize 20x16 (wanted 455x256)"]
    m.extra["note"] = "kept"
    m.write()
    assert Manifest.read(folder).extra["note"] == "kept"
    (folder / "manifest.json").write_text("{ nope")
    with pytest.raises(DataError, match=r"manifest\.json: cannot read the manifest"):
        Manifest.read(folder)


def test_ensure_lmdb_refuses_a_build_that_does_not_fit_the_model(data):
    from posenet_euler.paper import experiment
    spec = experiment.model_spec("posenet_euler_small")           # 85x64 Euler labels
    wrong = experiment.lmdb_dir(data, "fire", spec)
    assert main(["lmdb", "fire", "--data", str(data), "--resize", "85x64", "--layout",
                 "quaternion", "--out", str(wrong), "--workers", "1", "--quiet"]) == 0
    with pytest.raises(ConfigError) as exc:
        experiment.ensure_lmdb("fire", spec, data, workers=1)
    msg = str(exc.value)
    assert str(wrong) in msg and "label layout quaternion (wanted euler)" in msg
    assert "model 'posenet_euler_small'" in msg
    # A fitting build is reused as it is, without the scene folder.
    right = experiment.ensure_lmdb("fire", experiment.model_spec("posenet_quaternion_small"),
                                   data, workers=1)
    assert right.name == "fire_85x64_quaternion"
