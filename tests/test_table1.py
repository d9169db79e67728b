"""posenet_euler.paper.table1, caffe_models/paper_table1.csv and ``posenet-euler table1``."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from posenet_euler.paper import table1
from posenet_euler.cli import main

REPO = Path(__file__).resolve().parent.parent
PAPER_TEXT = REPO.parent / "shared" / "paper" / "000_a36a740125e44cd7.txt"
SCENES = ["King's College", "Chess", "Fire", "Heads", "Office", "Pumpkin", "RedKitchen", "Stairs"]
FOLDERS = ["cambridge/KingsCollege", "7scenes/chess", "7scenes/fire", "7scenes/heads",
           "7scenes/office", "7scenes/pumpkin", "7scenes/redkitchen", "7scenes/stairs"]


def _rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in text.splitlines() if line.startswith("| ") and "---" not in line]


def _summary(path: Path, **kw):
    path.mkdir(parents=True, exist_ok=True)
    s = {"frames": 200, "median_position_m": 0.5, "mean_position_m": 0.75,
         "median_orientation_deg": 6.0, "mean_orientation_deg": 9.5, "label_layout": "euler"}
    s.update(kw)
    (path / "summary.json").write_text(json.dumps(s))


def test_paper_csv_rows_and_mapping():
    paper = table1.load_paper()
    assert [r.scene for r in paper.rows] == SCENES
    assert [r.folder for r in paper.rows] == FOLDERS
    assert paper.source.startswith("Fang & Hu, Table 1")
    assert any("3.84" in n and "7.68" in n for n in paper.notes)
    chess = paper.rows[1]
    assert (chess.train_frames, chess.test_frames) == ("4000", "2000")
    assert chess.cell("posenet", "median") == "0.32 m, 8.12°"
    assert chess.cell("euler", "mean") == "0.6208 m, 7.7281°"
    assert paper.rows[2].values["posenet_median_ori_deg"] == "14.4"     # kept as printed


def test_paper_csv_matches_the_paper_text():
    if not PAPER_TEXT.is_file():
        pytest.skip(f"paper text not at {PAPER_TEXT}")
    printed = {}
    for line in PAPER_TEXT.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 7 and cells[0] in SCENES:
            nums = [re.findall(r"[\d.]+", c) for c in cells[1:]]
            printed[cells[0]] = [cells[1], cells[2]] + [n for pair in nums[2:] for n in pair]
    assert set(printed) == set(SCENES)
    order = ["posenet_median_pos_m", "posenet_median_ori_deg", "euler_median_pos_m",
             "euler_median_ori_deg", "posenet_mean_pos_m", "posenet_mean_ori_deg",
             "euler_mean_pos_m", "euler_mean_ori_deg"]
    for r in table1.load_paper().rows:
        assert [r.train_frames, r.test_frames] + [r.values[k] for k in order] == printed[r.scene]


def test_a_missing_runs_folder_is_an_error_not_a_table(tmp_path, capsys):
    assert main(["table1", "--runs", str(tmp_path / "nonexistent")]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert cap.err.count("\n") == 1 and "nonexistent: no such runs folder" in cap.err


def test_empty_runs_prints_paper_and_no_data(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    assert main(["table1", "--runs", str(runs)]) == 0
    out = capsys.readouterr().out
    rows = _rows(out)
    assert rows[0][0] == "Scene"
    body = rows[1:]
    assert [r[0] for r in body] == [s for s in SCENES for _ in range(2)]
    assert all(r[3] == "—" and r[6] == "no data" and r[9] == "no data" for r in body)
    assert "0.32 m, 8.12°" in out and "0.5623 m, 5.8011°" in out
    assert (runs / "table1.md").read_text() == out


def test_runs_beside_the_paper_with_differences(tmp_path, capsys):
    runs = tmp_path / "runs"
    real = {"iterations": 30000, "data": "real"}
    _summary(runs / "chess" / "posenet_euler", frames=2000, run={"model": "posenet_euler", **real})
    _summary(runs / "chess" / "posenet_quaternion", median_position_m=0.30, frames=2000,
             run={"model": "posenet_quaternion", **real})
    _summary(runs / "chess" / "mean_pose_baseline", median_position_m=1.5)
    _summary(runs / "synthetic" / "posenet_euler_small")
    (runs / "synthetic" / "not_a_run").mkdir()
    (runs / "fire" / "posenet_euler").mkdir(parents=True)
    (runs / "fire" / "posenet_euler" / "summary.json").write_text("{not json")
    assert main(["table1", "--runs", str(runs), "--no-write"]) == 0
    cap = capsys.readouterr()
    rows = {(r[0], r[1], r[2]): r[:3] + r[4:] for r in _rows(cap.out)[1:]}   # r[3]: trained
    eul = rows[("Chess", "Euler", "posenet_euler")]
    assert eul[3] == "2000 / 2000"
    assert eul[4:7] == ["0.5623 m, 5.8011°", "0.5000 m, 6.0000°", "-0.0623 m, +0.1989°"]
    assert eul[7:10] == ["0.6208 m, 7.7281°", "0.7500 m, 9.5000°", "+0.1292 m, +1.7719°"]
    quat = rows[("Chess", "PoseNet (quaternion)", "posenet_quaternion")]
    assert quat[6] == "-0.0200 m, -2.1200°"
    base = rows[("Chess", "mean-pose baseline", "mean_pose_baseline")]
    assert base[4] == "—" and base[5] == "1.5000 m, 6.0000°" and base[6] == "—"
    syn = rows[("synthetic", "Euler loss, small net (not the paper's)", "posenet_euler_small")]
    assert syn[3] == "— / 200" and syn[4] == "—" and syn[5] == "0.5000 m, 6.0000°"
    assert syn[6] == "—"
    assert list(rows)[-1][0] == "synthetic"        # extra scenes after the paper's
    fire = rows[("Fire", "Euler (unknown data, not the paper's)", "posenet_euler")]
    assert "unreadable" in fire[5] and fire[6] == "—"
    assert ("Fire", "PoseNet (quaternion)", "—") in rows
    assert "summary.json" in cap.err
    assert not (runs / "table1.md").exists()


def test_rows_name_model_iterations_and_data_and_only_the_papers_nets_get_a_delta(tmp_path,
                                                                                  capsys):
    """A small net or synthetic data on a paper scene is never placed as 'our method' beside the
    paper's numbers; every row says what was trained, how long, on what."""
    runs = tmp_path / "runs"
    run = {"model": "posenet_euler", "iterations": 30000, "data": "real"}
    _summary(runs / "fire" / "posenet_euler", run=run, frames=2000)
    _summary(runs / "fire" / "posenet_euler_small", run={**run, "model": "posenet_euler_small",
                                                         "iterations": 2400})
    _summary(runs / "fire" / "posenet_quaternion", run={**run, "model": "posenet_quaternion",
                                                        "data": "synthetic"})
    (runs / "fire" / "posenet_quaternion_small").mkdir(parents=True)    # summary without 'run'
    _summary(runs / "fire" / "posenet_quaternion_small")
    (runs / "fire" / "posenet_quaternion_small" / "run.json").write_text(json.dumps(
        {"model": "posenet_quaternion_small", "max_iter": 7, "data": "real"}))
    assert main(["table1", "--runs", str(runs), "--no-write"]) == 0
    out = capsys.readouterr().out
    rows = {(r[1], r[2]): r for r in _rows(out)[1:] if r[0] == "Fire"}
    assert rows[("Euler", "posenet_euler")][3] == "30000 it., real"
    assert rows[("Euler", "posenet_euler")][7].startswith(("+", "-"))          # Δ median
    small = rows[("Euler loss, small net (not the paper's)", "posenet_euler_small")]
    assert small[3] == "2400 it., real" and small[5] == "—" and small[7] == "—"
    syn = rows[("PoseNet (quaternion) (synthetic data, not the paper's)", "posenet_quaternion")]
    assert syn[3] == "30000 it., synthetic" and syn[5] == "—" and syn[7] == "—"
    assert rows[("PoseNet (quaternion)", "—")][6] == "no data"       # no comparable run
    q = rows[("quaternion loss, small net (not the paper's)", "posenet_quaternion_small")]
    assert q[3] == "7 it., real"
    assert "Only the paper's nets trained on real data" in out


def _lmdb_of(folder: Path, source: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "manifest.json").write_text(json.dumps({"scene": "fire", "label_layout": "euler",
                                                      "source": str(source)}))
    return folder


def test_a_short_run_is_marked_partial_and_gets_no_delta(tmp_path, capsys):
    """8 of 30,000 iterations and 20 of Fire's 2,000 test frames: beside the paper, marked,
    without Δ (the issue's `+6.0795 m, +4.9114°` row)."""
    runs = tmp_path / "runs"
    real_scene = tmp_path / "data" / "7scenes" / "fire"
    (real_scene / "seq-01").mkdir(parents=True)
    (real_scene / "seq-01" / "frame-000000.depth.png").write_bytes(b"")
    lmdb = _lmdb_of(tmp_path / "lmdb" / "fire", real_scene)
    _summary(runs / "fire" / "posenet_euler", frames=20,
             run={"model": "posenet_euler", "iterations": 8, "data": "real"})
    (runs / "fire" / "posenet_euler" / "run.json").write_text(json.dumps(
        {"model": "posenet_euler", "max_iter": 8, "lmdb": str(lmdb)}))
    assert main(["table1", "--runs", str(runs), "--no-write"]) == 0
    row = next(r for r in _rows(capsys.readouterr().out) if r[:3] == ["Fire", "Euler",
                                                                      "posenet_euler"])
    assert row[3] == "partial: 8 of 30,000 iterations, 20 of 2,000 frames; real"
    assert row[5] == "0.6362 m, 9.7375°" and row[7] == "— (partial)" and row[10] == "— (partial)"


def test_the_data_kind_comes_from_the_manifest_and_scene_folder_not_the_name(tmp_path, capsys):
    """A data/7scenes/fire folder holding renders (scene.json of posenet_euler.synth) is
    synthetic; one with neither a generator's file nor 7-Scenes' depth frames is unknown."""
    from posenet_euler.paper.run_folder import data_kind
    runs = tmp_path / "runs"
    fake = tmp_path / "data" / "7scenes" / "fire"
    fake.mkdir(parents=True)
    (fake / "scene.json").write_text(json.dumps({"generator": "posenet_euler.synth"}))
    bare = tmp_path / "data2" / "7scenes" / "fire"
    bare.mkdir(parents=True)
    assert (data_kind(fake), data_kind(bare)) == ("synthetic", "unknown")
    for name, src in (("posenet_euler", fake), ("posenet_quaternion", bare)):
        lmdb = _lmdb_of(tmp_path / "lmdb" / name, src)
        _summary(runs / "fire" / name, frames=2000,          # the summary claims real data
                 run={"model": name, "iterations": 30000, "data": "real"})
        (runs / "fire" / name / "run.json").write_text(json.dumps({"model": name,
                                                                    "lmdb": str(lmdb)}))
    assert main(["table1", "--runs", str(runs), "--no-write"]) == 0
    rows = {(r[1], r[2]): r for r in _rows(capsys.readouterr().out) if r[0] == "Fire"}
    syn = rows[("Euler (synthetic data, not the paper's)", "posenet_euler")]
    unk = rows[("PoseNet (quaternion) (unknown data, not the paper's)", "posenet_quaternion")]
    assert syn[3] == "30000 it., synthetic" and syn[7] == "—"
    assert unk[3] == "30000 it., unknown" and unk[7] == "—"


def test_results_file_renders_the_printed_table(tmp_path, capsys):
    runs = tmp_path / "runs"
    _summary(runs / "synthetic" / "posenet_euler_small")
    res = tmp_path / "experiments" / "table1" / "results.json"
    assert main(["table1", "--runs", str(runs), "--no-write", "--results", str(res)]) == 0
    printed = capsys.readouterr().out
    from posenet_euler.results import read_results
    got = read_results(res)
    assert got["meta"]["command"][1:3] == ["table1", "--runs"]
    md = table1.table1_md(got)
    assert md.startswith(printed) and "`posenet-euler table1 --runs" in md
