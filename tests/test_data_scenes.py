"""7-Scenes and Cambridge readers: layouts, scene resolution and every bad-input error."""
from __future__ import annotations

import numpy as np
import pytest

from posenet_euler.pose import geometry
from posenet_euler.data import labels, scenes
from posenet_euler.data.fixtures import make_7scenes, make_cambridge, write_pose
from posenet_euler.errors import ConfigError, DataError


@pytest.fixture
def seven(tmp_path):
    return make_7scenes(tmp_path / "data" / "7scenes" / "chess", size=(16, 12))


@pytest.fixture
def cam(tmp_path):
    return make_cambridge(tmp_path / "data" / "cambridge" / "ShopFacade", size=(16, 12))


def test_7scenes_frames_in_split_and_sequence_order(seven):
    sc = scenes.read_7scenes(seven)
    assert sc.kind == "7scenes"
    assert [f.name for f in sc.frames["train"]] == [
        "seq-01/frame-000000.color.png", "seq-01/frame-000001.color.png",
        "seq-01/frame-000002.color.png", "seq-02/frame-000000.color.png",
        "seq-02/frame-000001.color.png"]
    assert [f.name for f in sc.frames["test"]] == ["seq-03/frame-000000.color.png",
                                                  "seq-03/frame-000001.color.png"]
    f = sc.frames["train"][4]
    T = np.loadtxt(seven / "seq-02" / "frame-000001.pose.txt")
    np.testing.assert_allclose(f.position, T[:3, 3])
    np.testing.assert_allclose(geometry.quat_to_matrix(f.quat), T[:3, :3], atol=1e-6)
    assert f.quat[0] >= 0


def test_cambridge_frames_and_quaternion_as_given(cam):
    sc = scenes.read_cambridge(cam)
    assert sc.kind == "cambridge"
    assert [f.name for f in sc.frames["train"]][:2] == ["seq1/frame00001.png", "seq1/frame00002.png"]
    line = (cam / "dataset_train.txt").read_text().splitlines()[3].split()
    f = sc.frames["train"][0]
    np.testing.assert_array_equal(f.position, [float(v) for v in line[1:4]])
    np.testing.assert_array_equal(f.quat, [float(v) for v in line[4:8]])   # not re-signed
    assert f.source.endswith("dataset_train.txt:4")


def test_resolve_by_name_env_and_path(tmp_path, seven, cam, monkeypatch):
    monkeypatch.setenv("POSENET_EULER_DATA", str(tmp_path / "data"))
    assert scenes.load_scene("chess").kind == "7scenes"
    assert scenes.load_scene("ShopFacade").kind == "cambridge"
    monkeypatch.delenv("POSENET_EULER_DATA")
    sc = scenes.load_scene("chess", data=tmp_path / "data")
    assert sc.name == "chess" and len(sc.frames["train"]) == 5
    assert scenes.load_scene(str(cam)).name == "ShopFacade"


@pytest.mark.parametrize("name,words", [
    ("fire", "7-Scenes is published at https://www.microsoft.com/en-us/research/project/"),
    ("KingsCollege", "Cambridge Landmarks is published at http://mi.eng.cam.ac.uk/projects/"),
])
def test_missing_scene_says_where_and_what(tmp_path, name, words):
    with pytest.raises(DataError) as ei:
        scenes.load_scene(name, data=tmp_path / "nodata")
    msg = str(ei.value)
    assert words in msg
    assert str(tmp_path / "nodata" / ("7scenes" if name == "fire" else "cambridge") / name) in msg
    assert ("TrainSplit.txt" in msg) == (name == "fire")
    assert ("dataset_train.txt" in msg) == (name == "KingsCollege")


def test_folder_that_is_no_scene(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(DataError, match="neither a 7-Scenes folder"):
        scenes.load_scene(str(tmp_path / "x"))


def _pose_error(seven, text):
    (seven / "seq-01" / "frame-000001.pose.txt").write_text(text)
    with pytest.raises(DataError) as ei:
        scenes.read_7scenes(seven)
    return str(ei.value)


def test_missing_pose_file(seven):
    (seven / "seq-02" / "frame-000001.pose.txt").unlink()
    with pytest.raises(DataError, match=r"seq-02/frame-000001\.pose\.txt: pose file missing"):
        scenes.read_7scenes(seven)


def test_malformed_pose_rows(seven):
    msg = _pose_error(seven, "1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
    assert "frame-000001.pose.txt:2:" in msg and "4 numbers" in msg
    msg = _pose_error(seven, "1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    assert "frame-000001.pose.txt: expected a 4x4" in msg
    msg = _pose_error(seven, "1 0 0 0\n0 1 0 x\n0 0 1 0\n0 0 0 1\n")
    assert "frame-000001.pose.txt:2: not a number" in msg


def test_nan_pose(seven):
    msg = _pose_error(seven, "1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n")
    assert "frame-000001.pose.txt:3:" in msg and "NaN" in msg


def test_non_rotation_pose(seven):
    T = np.eye(4)
    T[:3, :3] *= 2.0
    p = seven / "seq-01" / "frame-000001.pose.txt"
    write_pose(p, T)
    with pytest.raises(DataError, match=r"frame-000001\.pose\.txt:1-3: the 3x3 block is not a rotation"):
        scenes.read_7scenes(seven)
    T = np.eye(4)
    T[3, 2] = 0.5
    write_pose(p, T)
    with pytest.raises(DataError, match=r"frame-000001\.pose\.txt:4: last row"):
        scenes.read_7scenes(seven)
    T = np.diag([1.0, 1.0, -1.0, 1.0])       # a reflection, det -1
    write_pose(p, T)
    with pytest.raises(DataError, match="not a rotation"):
        scenes.read_7scenes(seven)


def test_split_names_absent_sequence(seven):
    (seven / "TestSplit.txt").write_text("sequence3\nsequence9\n")
    with pytest.raises(DataError, match=r"TestSplit\.txt:2: names sequence9 but the folder .*seq-09"):
        scenes.read_7scenes(seven)
    (seven / "TestSplit.txt").write_text("seq3\n")
    with pytest.raises(DataError, match=r"TestSplit\.txt:1: expected a line like 'sequence1'"):
        scenes.read_7scenes(seven)


def test_cambridge_bad_lines(cam):
    path = cam / "dataset_test.txt"
    lines = path.read_text().splitlines()
    good = lines[3]
    for bad, pattern in [
        (good.rsplit(" ", 1)[0], r"dataset_test\.txt:4: expected 'image X Y Z W P Q R'"),
        (good.split()[0] + " 1 2 nan 1 0 0 0", r"dataset_test\.txt:4: non-finite"),
        (good.split()[0] + " 1 2 3 0 0 0 0", r"dataset_test\.txt:4: zero quaternion"),
        ("seq3/nothere.png 1 2 3 1 0 0 0", r"dataset_test\.txt:4: image .*nothere\.png not found"),
        (good.split()[0] + " 1 2 3 1 0 zero 0", r"dataset_test\.txt:4: not a number"),
    ]:
        path.write_text("\n".join(lines[:3] + [bad] + lines[4:]) + "\n")
        with pytest.raises(DataError, match=pattern):
            scenes.read_cambridge(cam)


def test_label_layouts():
    q = geometry.euler_to_quat([30.0, -20.0, 170.0])
    v = labels.label_vector([1, 2, 3], q, "euler")
    assert v.dtype == np.float32 and v.shape == (6,)
    np.testing.assert_allclose(v, [1, 2, 3, 30, -20, 170], atol=1e-4)
    for name in ("quaternion", "posenet7"):
        v = labels.label_vector([1, 2, 3], -q, name)          # as given, sign kept
        np.testing.assert_allclose(v, np.concatenate([[1, 2, 3], -q]).astype(np.float32))
    assert labels.canonical_layout("PoseNet7") == "quaternion"
    with pytest.raises(ConfigError):
        labels.canonical_layout("matrix")


def test_label_vector_under_other_conventions():
    from scipy.spatial.transform import Rotation
    from posenet_euler.pose.conventions import EulerConvention, for_dataset
    rot = Rotation.from_euler("ZYX", [30.0, -20.0, 170.0], degrees=True)
    q = np.roll(rot.as_quat(), 1)                                   # w x y z
    for seq in ("YXZ", "xyz", "ZXZ"):
        v = labels.label_vector([1, 2, 3], q, "euler", EulerConvention(seq))
        np.testing.assert_allclose(v[3:], rot.as_euler(seq, degrees=True), atol=1e-4)
        w2c = labels.label_vector([1, 2, 3], q, "euler", EulerConvention(seq, "world-to-camera"))
        np.testing.assert_allclose(w2c[3:], rot.inv().as_euler(seq, degrees=True), atol=1e-4)
    # A Cambridge quaternion is world-to-camera: its default labels are its own angles, and the
    # camera-to-world convention decomposes its inverse.
    v = labels.label_vector([1, 2, 3], q, "euler", kind="cambridge")
    assert v.tobytes() == labels.label_vector([1, 2, 3], q, "euler").tobytes()
    c2w = labels.label_vector([1, 2, 3], q, "euler", for_dataset("cambridge", "ZYX",
                                                                 "camera-to-world"), "cambridge")
    np.testing.assert_allclose(c2w[3:], rot.inv().as_euler("ZYX", degrees=True), atol=1e-4)
    assert labels.label_fields("euler", EulerConvention("YXZ")) == ["x", "y", "z", "Y", "X'", "Z''"]
    assert labels.label_fields("posenet7") == ["x", "y", "z", "w", "p", "q", "r"]


def test_scene_rotations_are_camera_to_world(seven, cam):
    s = scenes.load_scene(str(seven))
    rots, seqs = scenes.scene_rotations(s)
    f = s.frames["train"][4]
    np.testing.assert_allclose(rots["train"][4], np.loadtxt(f.source)[:3, :3], atol=1e-6)
    assert list(seqs["train"]) == ["seq-01"] * 3 + ["seq-02"] * 2
    c = scenes.load_scene(str(cam))
    rots, seqs = scenes.scene_rotations(c)
    f = c.frames["test"][1]
    np.testing.assert_allclose(rots["test"][1], geometry.quat_to_matrix(f.quat).T, atol=1e-12)
    assert list(seqs["test"]) == ["seq3", "seq3"]


def test_a_missing_scene_names_a_close_one_and_where_the_data_is_published(tmp_path):
    from posenet_euler.data.fixtures import make_7scenes
    make_7scenes(tmp_path / "7scenes" / "kitchen2", train=((1, 1),), test=((2, 1),))
    with pytest.raises(DataError) as exc:
        scenes.locate_scene("fyre", tmp_path)
    first = str(exc.value).splitlines()[0]
    assert "did you mean 'fire'?" in first
    assert "https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/" in first
    assert "http://mi.eng.cam.ac.uk/projects/relocalisation/" in first
    with pytest.raises(DataError, match="did you mean 'kitchen2'"):
        scenes.locate_scene("kitchen", tmp_path)                   # folders present count too
    with pytest.raises(DataError) as exc:
        scenes.locate_scene("fire", tmp_path)
    assert "did you mean" not in str(exc.value) and "Cambridge" not in str(exc.value).split("\n")[0]
