"""Pose lists that would give silently wrong labels: a value a float32 label cannot hold (1e39
would be stored as inf; 1e300 overflows the quaternion's norm), a Cambridge file without its 3
header lines (its first 3 frames would be skipped as headers), are refused naming the file and
line; frames listed twice in a split and frames in both splits are counted into the pose report
and logged as warnings."""
from __future__ import annotations

import json

import pytest

from posenet_euler.data import scenes
from posenet_euler.data.fixtures import make_7scenes, make_cambridge
from posenet_euler.data.scene_checks import add_to_reports, frame_counts
from posenet_euler.errors import DataError

from reliability_utils import cli_cases, error_line
from tree_hash import tree_hashes


def _lines(path):
    return path.read_text().splitlines()


def _edit_line(path, lineno, fn):
    lines = _lines(path)
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines) + "\n")


def _set_field(i, value):
    def fn(line):
        toks = line.split()
        toks[i] = value
        return " ".join(toks)
    return fn


@pytest.mark.parametrize("field, value, shown", [
    (1, "1e39", "1e+39"), (3, "-4e38", "-4e+38"), (4, "1e300", "1e+300"), (7, "-1e309", None)])
def test_values_beyond_float32_are_refused_naming_the_line(tmp_path, field, value, shown):
    root = make_cambridge(tmp_path / "Kings", size=(8, 6))
    _edit_line(root / "dataset_train.txt", 5, _set_field(field, value))
    with pytest.raises(DataError) as exc:
        scenes.load_scene(str(root))
    msg = str(exc.value)
    assert msg.startswith(f"{root / 'dataset_train.txt'}:5: "), msg
    if shown:       # -1e309 is -inf to Python's float(): the non-finite check names it
        assert f"{shown} is beyond what a float32 label holds" in msg, msg
    else:
        assert "non-finite" in msg, msg


def test_huge_quaternion_of_the_issue_is_refused(tmp_path):
    root = make_cambridge(tmp_path / "Kings", size=(8, 6))
    _edit_line(root / "dataset_test.txt", 4, lambda l: " ".join(l.split()[:4] + ["1e300", "1e300", "0", "0"]))
    with pytest.raises(DataError, match=r"dataset_test.txt:4: 1e\+300 is beyond"):
        scenes.load_scene(str(root))


def test_7scenes_pose_matrix_beyond_float32_is_refused(tmp_path):
    root = make_7scenes(tmp_path / "chess", train=((1, 1),), test=((2, 1),), size=(8, 6))
    pose = root / "seq-01" / "frame-000000.pose.txt"
    _edit_line(pose, 1, _set_field(3, "5e38"))
    with pytest.raises(DataError, match=rf"{pose}:1: 5e\+38 is beyond what a float32 label holds"):
        scenes.load_scene(str(root))


def test_headerless_cambridge_file_is_refused(tmp_path):
    root = make_cambridge(tmp_path / "Kings", size=(8, 6))
    path = root / "dataset_train.txt"
    path.write_text("\n".join(_lines(path)[3:]) + "\n")
    with pytest.raises(DataError) as exc:
        scenes.load_scene(str(root))
    assert str(exc.value).startswith(f"{path}:1: a pose line where PoseNet's format has its 3 "
                                     "header lines"), exc.value


def test_duplicates_and_overlap_are_counted_and_warned(tmp_path, logbuf):
    root = make_cambridge(tmp_path / "Kings", size=(8, 6))
    train, test = root / "dataset_train.txt", root / "dataset_test.txt"
    lines = _lines(train)
    train.write_text("\n".join(lines + [lines[3], lines[3], lines[4]]) + "\n")   # 3 repeats
    test.write_text("\n".join(_lines(test) + [lines[5]]) + "\n")                # 1 train frame
    scene = scenes.load_scene(str(root))
    counts = frame_counts(scene)
    assert (counts["train"]["duplicate_frames"], counts["train"]["frames_in_both_splits"]) == (3, 1)
    assert (counts["test"]["duplicate_frames"], counts["test"]["frames_in_both_splits"]) == (0, 1)
    reports = {"train": {}, "test": {}}
    said = add_to_reports(scene, reports)
    assert reports["train"]["duplicate_frames"] == 3 and reports["test"]["frames_in_both_splits"] == 1
    assert said == [
        f"Kings train: 3 frame listing(s) repeat a frame already listed (first: seq1/frame00001.png, "
        f"at {train}:4 and {train}:9); each is used as often as it is listed",
        "Kings: 1 test frame(s) are also train frames (first: seq1/frame00003.png); the test error "
        "on them is not a relocalization error"]
    assert said[0] in logbuf.getvalue()


def test_7scenes_sequence_listed_twice_is_counted(tmp_path):
    root = make_7scenes(tmp_path / "chess", train=((1, 2),), test=((2, 1),), size=(8, 6))
    (root / "TrainSplit.txt").write_text("sequence1\nsequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\nsequence1\n")
    counts = frame_counts(scenes.load_scene(str(root)))
    assert counts["train"]["duplicate_frames"] == 2 and counts["test"]["frames_in_both_splits"] == 2


def test_lmdb_command_refuses_and_reports(tmp_path):
    bad = make_cambridge(tmp_path / "bad" / "Kings", size=(8, 6))
    _edit_line(bad / "dataset_train.txt", 4, _set_field(2, "1e39"))
    dup = make_cambridge(tmp_path / "dup" / "Kings", size=(8, 6))
    lines = _lines(dup / "dataset_train.txt")
    (dup / "dataset_train.txt").write_text("\n".join(lines + [lines[3]]) + "\n")
    before = tree_hashes(tmp_path)
    r_bad, r_dup = cli_cases([
        ["lmdb", bad, "--out", tmp_path / "out_bad", "--workers", 1, "--quiet"],
        ["lmdb", dup, "--out", tmp_path / "out_dup", "--workers", 1, "--resize", "8x6",
         "--quiet"]], tmp_path, timeout=120)
    assert f"{bad / 'dataset_train.txt'}:4: 1e+39 is beyond" in error_line(r_bad)
    assert not (tmp_path / "out_bad").exists()
    assert r_dup["rc"] == 0, r_dup["stderr"][-2000:]
    assert "Kings train: 1 frame listing(s) repeat a frame already listed" in r_dup["stderr"]
    report = json.loads((tmp_path / "out_dup" / "manifest.json").read_text())["pose_report"]
    assert report["train"]["duplicate_frames"] == 1
    after = tree_hashes(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith("out_dup")} == before


def test_poses_command_prints_the_counts(tmp_path):
    from posenet_euler.paper.poses import scene_poses
    root = make_cambridge(tmp_path / "Kings", size=(8, 6))
    lines = _lines(root / "dataset_train.txt")
    (root / "dataset_train.txt").write_text("\n".join(lines + [lines[3]]) + "\n")
    out = scene_poses(str(root), png=tmp_path / "p.png")
    warned = [l for l in out.lines if l.startswith("warning: ")]
    assert len(warned) == 1 and "Kings train: 1 frame listing(s) repeat a frame" in warned[0]
