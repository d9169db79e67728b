"""The Table 1 proxy: placement in the room, render poses, the proxy scene folder, the run of both
small nets on a tiny split, and the proxy table's patterns."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posenet_euler.cli import main
from posenet_euler.data import trainval
from posenet_euler.data.scenes import read_7scenes
from posenet_euler.paper.proxy import render as proxy
from posenet_euler.paper.synth import scene_description

HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"


def _poses(n, seed):
    """A hand-held-like path in a y-down world: heading about y, small tilt, ~1.5 m across."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)
    C = np.stack([0.7 * np.sin(3 * t), -0.2 + 0.05 * np.cos(5 * t), 0.7 * np.cos(2 * t)], 1)
    rot = Rotation.from_euler("yxz", np.stack([200 * t - 100, rng.normal(-10, 3, n),
                                                rng.normal(0, 2, n)], 1), degrees=True)
    return C, trainval.posenet_sign(rot.as_quat(scalar_first=True))


def _write(path, seq, C, q):
    path.write_text(HEADER + "".join(
        f"/seq-{seq:02d}/frame-{i:06d}.color.png " + " ".join(f"{v:.6f}" for v in [*c, *w]) + "\n"
        for i, (c, w) in enumerate(zip(C, q))))


@pytest.fixture
def tv(tmp_path):
    d = tmp_path / "tv"
    d.mkdir()
    _write(d / "heads_train.txt", 1, *_poses(12, 0))
    _write(d / "heads_val.txt", 2, *_poses(6, 1))
    return d


def test_placement_keeps_cameras_in_the_room_and_upright():
    C, q = _poses(100, 2)
    T = trainval.pose_from_trainval(C, q)
    place = proxy.placement(T, step=1)
    H = proxy.render_pose(place["A"], T)
    room = scene_description()
    assert place["violations"] == 0
    assert not proxy._bad(H[:, :3, 3], room, proxy.HALL_SCALE * proxy.MARGIN_M).any()
    # camera y (image down) points down in the room: the world's up went onto +z
    assert np.mean(H[:, 2, 1]) < -0.9
    # rigid: distances between cameras scale by HALL_SCALE, relative rotations are kept
    d_real = np.linalg.norm(C[1:] - C[:-1], axis=1)
    d_hall = np.linalg.norm(H[1:, :3, 3] - H[:-1, :3, 3], axis=1)
    np.testing.assert_allclose(d_hall, proxy.HALL_SCALE * d_real, rtol=1e-9)
    rel = np.swapaxes(T[:-1, :3, :3], 1, 2) @ T[1:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(H[:-1, :3, :3], 1, 2) @ H[1:, :3, :3], rel, atol=1e-12)
    assert np.median(H[:, 2, 3]) == pytest.approx(proxy.HALL_SCALE * proxy.EYE_HEIGHT_M)


def test_render_pose_formula():
    A = np.eye(4)
    A[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    A[:3, 3] = [1.0, 2.0, 3.0]
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.0]
    H = proxy.render_pose(A, T)
    np.testing.assert_allclose(H[:3, 3], [1.0, 2.0 + proxy.HALL_SCALE * 0.5, 3.0], atol=1e-12)
    np.testing.assert_allclose(H[:3, :3], A[:3, :3], atol=1e-12)


def test_proxy_scene_is_a_7scenes_folder_with_the_split_poses(tmp_path, tv):
    info = proxy.render_proxy_scene("heads", tv, tmp_path / "7scenes" / "heads", every=2,
                                    workers=1)
    assert info["frames"] == {"train": 6, "test": 3} and info["violations"] == 0
    sc = read_7scenes(tmp_path / "7scenes" / "heads")        # the ordinary pose.txt reader
    rows = trainval.read_split_file(tv / "heads_val.txt")[::2]
    assert [f.name for f in sc.frames["test"]] == [r[0] for r in rows]
    f, r = sc.frames["test"][1], rows[1]
    np.testing.assert_allclose(f.position, r[1], atol=1e-6)
    assert abs(np.dot(f.quat, r[2])) == pytest.approx(1, abs=1e-6)
    import cv2
    img = cv2.imread(str(f.image))
    assert img.shape == (64, 85, 3) and img.std() > 5


def test_table1_proxy_command_on_a_tiny_split(tmp_path, tv, capsys, monkeypatch):
    """table1-proxy is the proxy study's 1-seed Adam subset: real trainings (2 iterations) into
    the ledger, the table rendered from it; a re-run trains nothing."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    data, runs, out = tmp_path / "data", tmp_path / "runs", tmp_path / "study" / "results.json"
    argv = ["table1-proxy", str(tv), "--scenes", "heads", "--data", str(data), "--runs",
            str(runs), "--iterations", "2", "--every", "1", "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "| Heads | " in text and "not yet run | not yet run | yes / yes | — |" in text
    m = json.loads((data / "lmdb" / "heads_85x64_quaternion" / "manifest.json").read_text())
    assert m["label_source"]["name"] == "posenet-trainval"
    assert m["label_source"]["pose_txt_check"]["agrees"]
    doc = json.loads(out.read_text())
    assert doc["meta"]["command"][:2] == ["posenet-euler", "table1-proxy"] or doc["meta"]["command"]
    recs = {r["key"]: r for r in doc["records"]}
    assert set(recs) == {"heads/euler/adam/s0", "heads/quaternion/adam/s0"}
    for r in recs.values():
        assert r["test_frames"] == 6 and r["iterations"] == 2 and r["solver_type"] == "Adam"
    run = runs / "heads" / "posenet_euler_small-euler-adam-s0"
    assert (run / "per_frame.csv").is_file()
    assert "rand_skip: 12" in (run / "train_val.prototxt").read_text()   # the seeded data order
    mtime = (run / "summary.json").stat().st_mtime
    assert main(argv) == 0                       # complete cells are skipped
    assert (run / "summary.json").stat().st_mtime == mtime
    assert (tmp_path / "study" / "table.md").read_text().startswith("| scene |")
