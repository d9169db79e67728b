"""``posenet-euler poses``: per-split report and histogram of a tiny 7-Scenes / Cambridge folder."""
import json

import numpy as np
import pytest

from posenet_euler.pose import geometry
from posenet_euler.cli import main
from posenet_euler.paper.poses import load_scene_poses
from posenet_euler.pose.conventions import DEFAULT, EulerConvention
from posenet_euler.data import labels
from posenet_euler.data.scenes import scene_rotations

R_LOOK = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def turn(n, start=0.5):
    th = start + np.arange(n) * 360.0 / n
    return geometry.euler_seq_to_matrix(np.stack([th, 0 * th, 0 * th], -1), "ZYX") @ R_LOOK


def write_7scenes(root, train_R, test_R):
    root.mkdir()
    for number, Rs in ((1, train_R), (2, test_R)):
        seq = root / f"seq-{number:02d}"
        seq.mkdir()
        for f, R in enumerate(Rs):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, [0.1 * f, 0.0, 1.2]
            (seq / f"frame-{f:06d}.pose.txt").write_text(
                "\n".join(" ".join(f"{v:.9e}" for v in row) for row in T) + "\n")
            (seq / f"frame-{f:06d}.color.png").write_bytes(b"")   # the pose report never decodes
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n")
    return root


def test_7scenes_report_and_png(tmp_path, capsys):
    scene = write_7scenes(tmp_path / "spin", turn(36), turn(12, start=30.0))
    png, js = tmp_path / "out" / "h.png", tmp_path / "out" / "r.json"
    png.parent.mkdir()
    assert main(["poses", str(scene), "--png", str(png), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "spin train: 36 frames, Euler ZYX intrinsic (yaw, pitch, roll) of the camera-to-world" in out
    assert "spin test: 12 frames" in out
    assert "wrap jumps 1/35" in out and "gimbal lock (|pitch| > 75 deg): 0/36 frames" in out
    assert png.read_bytes()[:4] == b"\x89PNG"
    doc = json.loads(js.read_text())
    assert doc["dataset"] == "7scenes" and set(doc["splits"]) == {"train", "test"}
    yaw = doc["splits"]["train"]["angles"]["yaw"]
    assert yaw["wrap_share"] == pytest.approx(1 / 35) and yaw["range"] > 340
    assert doc["splits"]["train"]["convention"] == DEFAULT.to_dict()


def test_labels_match_the_lmdb_labels(tmp_path):
    """The report's default labels are the ones labels.label_vector stores in the LMDB."""
    from scipy.spatial.transform import Rotation
    Rs = Rotation.random(10, random_state=4).as_matrix()
    scene = load_scene_poses(write_7scenes(tmp_path / "s", Rs, Rs[:3]))
    rots, seqs = scene_rotations(scene)
    np.testing.assert_allclose(rots["train"], Rs, atol=1e-8)
    assert list(seqs["train"]) == ["seq-01"] * 10
    ours = DEFAULT.label_from_matrix(rots["train"])
    lmdb = np.stack([labels.label_vector(f.position, f.quat, "euler")[3:]
                     for f in scene.frames["train"]])
    assert np.abs(geometry.wrap_degrees(ours - lmdb)).max() < 1e-4


def test_y_down_world_locks_and_other_conventions(tmp_path, capsys):
    W = geometry.euler_seq_to_matrix([0.0, 0.0, 90.0], "ZYX")     # z-up -> y-down world
    scene = write_7scenes(tmp_path / "ydown", W @ turn(360), W @ turn(24))
    png = tmp_path / "y.png"
    assert main(["poses", str(scene), "--png", str(png)]) == 0
    out = capsys.readouterr().out
    line = [l for l in out.splitlines() if "gimbal lock" in l][0]
    n = int(line.split(": ")[1].split("/")[0])
    assert abs(n - 60) <= 1, line                                  # 1/6 of the turn
    assert main(["poses", str(scene), "--png", str(png), "--euler-seq", "ZXZ",
                 "--rotation", "world-to-camera", "--gimbal-deg", "10"]) == 0
    out = capsys.readouterr().out
    assert "ZXZ intrinsic (Z, X', Z'') of the world-to-camera rotation" in out
    assert "X' within 10 of 0 or 180" in out


def test_only_one_split_file(tmp_path, capsys):
    scene = write_7scenes(tmp_path / "one", turn(8), turn(4))
    (scene / "TestSplit.txt").unlink()
    assert main(["poses", str(scene), "--png", str(tmp_path / "o.png")]) == 0
    out = capsys.readouterr().out
    assert "one train: 8 frames" in out and "one test" not in out


def test_cambridge_uses_the_file_quaternion(tmp_path, capsys):
    root = tmp_path / "Shop"
    (root / "seq1").mkdir(parents=True)
    q = geometry.normalize_quat(np.random.default_rng(5).normal(size=(6, 4)))
    rows = []
    for f, qq in enumerate(q):
        (root / "seq1" / f"frame{f:05d}.png").write_bytes(b"")
        rows.append(f"seq1/frame{f:05d}.png 1.0 2.0 {f} " + " ".join(f"{v:.12f}" for v in qq))
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    (root / "dataset_train.txt").write_text(header + "\n".join(rows) + "\n")
    (root / "dataset_test.txt").write_text(header + "\n".join(rows[:2]) + "\n")
    js = tmp_path / "c.json"
    assert main(["poses", str(root), "--png", str(tmp_path / "c.png"), "--json", str(js)]) == 0
    assert "of the world-to-camera rotation" in capsys.readouterr().out
    scene = load_scene_poses(root)
    rots, _ = scene_rotations(scene)
    conv = EulerConvention(rotation="world-to-camera")
    # world-to-camera labels of R_world_cam = Euler angles of the file's quaternion, as PoseNet uses it
    np.testing.assert_allclose(conv.label_from_matrix(rots["train"]), geometry.quat_to_euler(q),
                               atol=1e-9)
    rep = json.loads(js.read_text())["splits"]["train"]
    assert rep["convention"]["rotation"] == "world-to-camera" and rep["frames"] == 6


def test_not_a_scene_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["poses", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "posenet-euler poses: error:" in err and "TrainSplit.txt" in err


def test_bad_sequence_is_rejected_by_argparse(tmp_path):
    with pytest.raises(SystemExit):
        main(["poses", str(tmp_path), "--euler-seq", "ZZX"])


def test_png_goes_beside_the_data_not_the_working_directory(tmp_path, capsys, monkeypatch):
    scene = write_7scenes(tmp_path / "spin", turn(36), turn(12))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["poses", str(scene)]) == 0
    png = scene / "poses_ZYX_camera-to-world.png"
    assert f"wrote {png}" in capsys.readouterr().out
    assert png.read_bytes()[:4] == b"\x89PNG" and not list(work.iterdir())


def test_histograms_span_the_datas_range():
    from posenet_euler.pose.report import histogram_edges
    e = histogram_edges(np.linspace(-20.0, 20.0, 50))        # the synthetic hall's headings
    assert e[0] == pytest.approx(-22.0) and e[-1] == pytest.approx(22.0) and len(e) == 23
    assert np.diff(e).max() <= 2.0 + 1e-9
    full = histogram_edges(np.linspace(-179.0, 179.5, 500))
    assert (full[0], full[-1]) == (-180.0, 180.0) and np.diff(full).max() <= 5.0 + 1e-9
    assert histogram_edges(np.linspace(80, 89.9, 9), (-90.0, 90.0))[-1] == 90.0
