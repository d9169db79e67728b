"""posenet_euler.paper.synth: the synthetic room in the 7-Scenes layout, at tiny sizes."""
from __future__ import annotations

import argparse
import json
import re

import cv2
import numpy as np
import pytest

from posenet_euler.paper import synth
from posenet_euler.commands import synth as synth_cmd
from posenet_euler.errors import ConfigError, PosenetEulerError
from posenet_euler.folders import MARKER

SMALL = dict(train_sequences=2, test_sequences=1, frames_per_sequence=3, width=64, height=48)


def _render(out, **kw):
    args = dict(SMALL, workers=1)
    args.update(kw)
    return synth.render_scene(out, **args)


def _files(root):
    # The folder marker holds a random token and the folder's inode by design (posenet_euler.folders).
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != MARKER}


def _headings_deg(T):
    return np.degrees(synth.pose_angles(T)[0])


def test_layout_is_exactly_7scenes(tmp_path):
    out = tmp_path / "synthetic"
    summary = _render(out, seed=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synthetic"]   # no tmp leftovers
    assert sorted(p.name for p in out.iterdir()) == [
        MARKER, "TestSplit.txt", "TrainSplit.txt", "scene.json", "seq-01", "seq-02", "seq-03"]
    assert (out / "TrainSplit.txt").read_text() == "sequence1\nsequence2\n"
    assert (out / "TestSplit.txt").read_text() == "sequence3\n"
    for split in ("TrainSplit.txt", "TestSplit.txt"):
        for line in (out / split).read_text().split():
            n = int(re.fullmatch(r"sequence(\d+)", line).group(1))
            assert (out / f"seq-{n:02d}").is_dir()
    for seq in ("seq-01", "seq-02", "seq-03"):
        names = sorted(p.name for p in (out / seq).iterdir())
        assert names == sorted(f"frame-{i:06d}.{ext}" for i in range(3)
                               for ext in ("color.png", "pose.txt"))
        for i in range(3):
            T = np.loadtxt(out / seq / f"frame-{i:06d}.pose.txt")
            assert T.shape == (4, 4)
            np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
            R = T[:3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
            img = cv2.imread(str(out / seq / f"frame-{i:06d}.color.png"), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint8 and img.shape == (48, 64, 3)
    meta = json.loads((out / "scene.json").read_text())
    assert meta["seed"] == 3 and meta["version"] == synth.GENERATOR_VERSION
    assert meta["intrinsics"] == {"fx": 58.5, "fy": 58.5, "cx": 32.0, "cy": 24.0}
    assert [s["frames"] for s in meta["sequences"]] == [3, 3, 3]
    assert [s["kind"] for s in meta["sequences"]] == ["train", "train", "test"]
    assert summary["frames"] == 9 and summary["train_sequences"] == 2
    assert summary["test_sequences"] == 1


def test_default_intrinsics_are_the_kinect():
    assert synth.intrinsics() == {"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0}


def test_pose_files_are_the_trajectories_camera_to_world(tmp_path):
    out = tmp_path / "s"
    _render(out, seed=5)
    for number, (kind, index) in enumerate([("train", 0), ("train", 1), ("test", 0)], 1):
        want = synth.trajectory(kind, 3, 5, index)
        for i in range(3):
            T = np.loadtxt(out / f"seq-{number:02d}" / f"frame-{i:06d}.pose.txt")
            np.testing.assert_allclose(T, want[i], atol=1e-6)


def test_camera_axes_and_world_z_up():
    T = synth.pose_matrix(np.array([0.0, 0.0, 1.5]), 0.0, 0.0, 0.0)
    # heading 0: optical axis (camera z) along world +x, camera x (right) is world -y, y (down) -z
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    T = synth.pose_matrix(np.zeros(3), np.pi / 2, np.radians(10), 0.0)
    assert T[1, 2] > 0.9 and T[2, 2] == pytest.approx(np.sin(np.radians(10)))   # +y, tilted up
    for kind in ("train", "test", "spin"):
        P = synth.trajectory(kind, 100, 0)
        assert (P[:, 2, 1] < -0.9).all()               # image "down" points down the world z axis
        # eye height 1.3 model units (~5.2 m in the 4x hall), +- the height field and wobble
        z = P[:, 2, 3] / synth.SCALE
        assert (z > 1.0).all() and (z < 1.6).all()


def test_pose_angles_invert_pose_matrix():
    rng = np.random.default_rng(0)
    h, p, r = rng.uniform(-3.1, 3.1, 50), rng.uniform(-1.2, 1.2, 50), rng.uniform(-1, 1, 50)
    T = synth.pose_matrix(rng.normal(size=(50, 3)), h, p, r)
    np.testing.assert_allclose(np.stack(synth.pose_angles(T)), np.stack([h, p, r]), atol=1e-9)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)


def test_same_seed_same_bytes_serial_or_parallel_other_seed_differs(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    _render(a, seed=1)
    _render(b, seed=1, workers=2)
    _render(c, seed=2)
    fa, fb, fc = _files(a), _files(b), _files(c)
    assert fa == fb
    assert fa.keys() == fc.keys()
    pngs = [k for k in fa if k.endswith(".png")]
    assert all(fa[k] != fc[k] for k in pngs)
    assert all(fa[k] != fc[k] for k in fa if k.endswith(".pose.txt"))


def test_render_frame_size_type_and_content():
    T = synth.trajectory("train", 10, 0)[4]
    img = synth.render_frame(T, 64, 48)
    assert img.dtype == np.uint8 and img.shape == (48, 64, 3)
    np.testing.assert_array_equal(img, synth.render_frame(T, 64, 48))
    assert img.std() > 20                                         # textured, not flat
    assert len(np.unique(img.reshape(-1, 3) // 32, axis=0)) > 10   # many distinct colours
    full = synth.render_frame(T, 80, 60, scale=1.0)
    assert full.shape == (60, 80, 3)


def _diff(a, b):
    return np.abs(a.astype(int) - b.astype(int)).mean()


def test_images_change_with_heading_and_with_position_parallax():
    c = np.array([-1.0, 0.0, 1.3])
    base = synth.render_frame(synth.pose_matrix(c, 0.0, 0.0, 0.0), 64, 48)
    turned = synth.render_frame(synth.pose_matrix(c, np.radians(20), 0.0, 0.0), 64, 48)
    assert _diff(base, turned) > 10
    # Same orientation, camera moved: near objects shift more than the far wall, so the image
    # changes even though every ray direction is the same.
    for step in ([0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.2]):
        moved = synth.render_frame(synth.pose_matrix(c + step, 0.0, 0.0, 0.0), 64, 48)
        assert _diff(base, moved) > 5, step
    # Opposite headings see different walls.
    back = synth.render_frame(synth.pose_matrix(c, np.pi, 0.0, 0.0), 64, 48)
    assert _diff(base, back) > 20


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_test_poses_lie_inside_the_training_region(seed):
    n = synth.DEFAULT_FRAMES
    train = np.concatenate([synth.trajectory("train", n["train"], seed, i) for i in range(4)])
    test = np.concatenate([synth.trajectory("test", n["test"], seed, i) for i in range(2)])
    dpos = np.linalg.norm(test[:, None, :3, 3] - train[None, :, :3, 3], axis=2)
    dhead = np.abs(_headings_deg(test)[:, None] - _headings_deg(train)[None])
    near = (dpos < 1.3) & (dhead < 12)              # one training frame close in both at once
    assert near.any(axis=1).all()
    lo, hi = train[:, :3, 3].min(0), train[:, :3, 3].max(0)
    assert (test[:, :3, 3] >= lo).all() and (test[:, :3, 3] <= hi).all()
    # Test trajectories are their own paths, not copies of training frames.
    assert not ((dpos < 0.005) & (dhead < 1)).any()


def test_pose_region_ranges_and_smooth_paths():
    for kind, n in (("train", 300), ("test", 200)):
        P = synth.trajectory(kind, n, 0)
        h, p, r = (np.degrees(a) for a in synth.pose_angles(P))
        assert np.abs(h).max() <= synth.HEADING_HALF + 1e-6
        assert np.abs(p).max() <= synth.PITCH_HALF + 1e-6
        assert np.abs(r).max() <= synth.ROLL_HALF + 1e-6
        xy = P[:, :2, 3] - synth.REGION_CENTER[:2]
        assert (np.abs(xy) <= synth.REGION_HALF + 1e-9).all()
        assert np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).max() < 0.3 * synth.SCALE
        assert np.abs(np.diff(h)).max() < 5
    train = synth.trajectory("train", 300, 0)
    xy = (train[:, :2, 3] - synth.REGION_CENTER[:2]) / synth.REGION_HALF
    assert xy.min(0).max() < -0.9 and xy.max(0).min() > 0.9          # reaches the box faces
    assert np.ptp(_headings_deg(train)) > 1.8 * synth.HEADING_HALF


def test_spin_covers_full_heading_turn(tmp_path):
    P = synth.trajectory("spin", 360, 0)
    h = _headings_deg(P)
    assert h.min() < -178 and h.max() > 178
    assert len(np.unique(np.floor((h + 180) / 10))) == 36
    steps = np.diff(np.unwrap(np.radians(h)))
    assert (np.abs(steps) < np.radians(2)).all()
    assert np.degrees(steps.sum()) == pytest.approx(360 * 359 / 360, abs=1e-6)
    assert (np.abs(np.diff(h)) > 300).sum() == 1                  # crosses +-180 exactly once
    out = tmp_path / "s"
    _render(out, include_spin=True, frames_per_sequence={"train": 2, "test": 2, "spin": 4})
    assert len(list((out / "seq-04").glob("*.color.png"))) == 4
    listed = (out / "TrainSplit.txt").read_text() + (out / "TestSplit.txt").read_text()
    assert "sequence4" not in listed
    meta = json.loads((out / "scene.json").read_text())
    assert meta["sequences"][-1] == {"name": "seq-04", "kind": "spin", "index": 0, "frames": 4,
                                     "split": None}
    out2 = tmp_path / "s2"
    _render(out2, include_spin=True, spin_split="test", frames_per_sequence=2)
    assert (out2 / "TestSplit.txt").read_text() == "sequence3\nsequence4\n"


class _Stop(Exception):
    pass


def _stop_at(k):
    def progress(done, total):
        if done == k:
            raise _Stop
    return progress


@pytest.mark.parametrize("workers", [1, 2])
def test_interrupted_render_leaves_nothing_at_target(tmp_path, workers):
    with pytest.raises(_Stop):
        _render(tmp_path / "s", workers=workers, progress=_stop_at(2))
    assert list(tmp_path.iterdir()) == []


def test_existing_target_refused_or_replaced_only_after_success(tmp_path):
    out = tmp_path / "s"
    _render(out, seed=1)
    before = _files(out)
    with pytest.raises(ConfigError, match="exists"):
        _render(out, seed=2)
    with pytest.raises(_Stop):
        _render(out, seed=2, overwrite=True, progress=_stop_at(4))
    assert _files(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    _render(out, seed=2, overwrite=True)
    assert json.loads((out / "scene.json").read_text())["seed"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_bad_arguments_raise_project_errors(tmp_path):
    with pytest.raises(PosenetEulerError, match="kind"):
        synth.trajectory("circle", 10, 0)
    with pytest.raises(ConfigError):
        synth.trajectory("train", 0, 0)
    with pytest.raises(ConfigError, match="spin_split"):
        _render(tmp_path / "s", spin_split="val")
    with pytest.raises(ConfigError, match="unknown kinds"):
        _render(tmp_path / "s", frames_per_sequence={"val": 3})
    assert list(tmp_path.iterdir()) == []


def test_cli_synth_renders_and_prints_summary(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="posenet-euler")
    synth_cmd.register(parser.add_subparsers(dest="command"))
    out = tmp_path / "synthetic"
    args = parser.parse_args(["synth", "--out", str(out), "--seed", "4", "--frames", "1",
                              "--width", "32", "--height", "24", "--workers", "1", "--spin"])
    assert args.func(args) == 0
    line = capsys.readouterr().out.strip()
    assert re.fullmatch(rf"Rendered 7 frames \(4 train / 2 test sequences, 1 unlisted\) to "
                        rf"{re.escape(str(out))} in \d+\.\ds \(world z-up\)", line), line
    assert (out / "seq-07" / "frame-000000.color.png").is_file()
    args = parser.parse_args(["synth", "--out", str(out), "--frames", "1", "--workers", "1"])
    with pytest.raises(ConfigError, match="exists"):
        args.func(args)
    args = parser.parse_args(["synth", "--out", str(tmp_path / "yd"), "--frames", "1",
                              "--width", "16", "--height", "12", "--workers", "1",
                              "--train-sequences", "1", "--test-sequences", "0",
                              "--world", "y-down"])
    assert args.func(args) == 0
    assert capsys.readouterr().out.strip().endswith("(world y-down)")
    assert json.loads((tmp_path / "yd" / "scene.json").read_text())["world"] == "y-down"
    with pytest.raises(SystemExit):
        parser.parse_args(["synth", "--world", "x-up"])


def _spin_scene(out, world):
    """Only a spin sequence, listed as the test split, with a few training frames."""
    return _render(out, world=world, train_sequences=1, test_sequences=0, include_spin=True,
                   spin_split="test", frames_per_sequence={"train": 1, "test": 1, "spin": 48},
                   width=16, height=12)


def test_y_down_world_is_w_times_the_pose_and_renders_the_same(tmp_path):
    _spin_scene(tmp_path / "z", "z-up")
    _spin_scene(tmp_path / "y", "y-down")
    fz, fy = _files(tmp_path / "z"), _files(tmp_path / "y")
    assert fz.keys() == fy.keys()
    assert all(fz[k] == fy[k] for k in fz if k.endswith(".png"))        # the same images
    W = synth.world_rotation("y-down")
    np.testing.assert_array_equal(W @ W.T, np.eye(3))
    assert np.linalg.det(W) == pytest.approx(1.0)
    np.testing.assert_array_equal(W @ [0.0, 0.0, 1.0], [0.0, -1.0, 0.0])   # room up is -y
    for k in fz:
        if k.endswith(".pose.txt"):
            Tz, Ty = np.loadtxt(tmp_path / "z" / k), np.loadtxt(tmp_path / "y" / k)
            np.testing.assert_allclose(Ty[:3], W @ Tz[:3], atol=1e-12)
            np.testing.assert_array_equal(synth.from_world(Ty, "y-down"), Tz)
    # A camera at heading, pitch and roll 0 has the y-down world frame's axes: R = I.
    T0 = synth.pose_matrix(np.zeros(3), 0.0, 0.0, 0.0)
    np.testing.assert_allclose(synth.to_world(T0, "y-down")[:3, :3], np.eye(3), atol=1e-12)
    mz = json.loads((tmp_path / "z" / "scene.json").read_text())
    my = json.loads((tmp_path / "y" / "scene.json").read_text())
    assert mz["world"] == "z-up" and mz["world_rotation"] == np.eye(3).tolist()
    assert my["world"] == "y-down" and my["world_rotation"] == W.tolist()
    assert "y-down" in my["world_frame"]
    with pytest.raises(ConfigError, match="world"):
        _render(tmp_path / "bad", world="x-up")
    assert not (tmp_path / "bad").exists()


def test_y_down_world_puts_the_heading_into_pitch(tmp_path):
    """Under the paper's Z-Y'-X'' labels a full heading turn wraps the yaw in the z-up world and
    passes through gimbal lock (pitch +-90) in the 7-Scenes-like y-down world."""
    from posenet_euler.pose.conventions import DEFAULT
    from posenet_euler.data import scenes
    from posenet_euler.pose.report import pose_report
    reports = {}
    for world in ("z-up", "y-down"):
        scene = scenes.load_scene(str(_spin_scene(tmp_path / world, world)["out_dir"]))
        rots, seqs = scenes.scene_rotations(scene)
        reports[world] = pose_report(rots["test"], DEFAULT, sequences=seqs["test"])
    z, y = reports["z-up"], reports["y-down"]
    assert z["gimbal_share"] == 0.0 and y["gimbal_share"] > 0.0
    assert z["angles"]["yaw"]["circular_span"] > 330 and z["angles"]["yaw"]["wrap_jumps"] == 1
    assert z["angles"]["pitch"]["range"] < 2 * synth.PITCH_HALF + 1
    assert y["angles"]["pitch"]["range"] > 150                    # the heading, folded in +-90
    assert y["angles"]["pitch"]["circular_span"] > 150
