"""Reliability after kill -9: what a killed run leaves (its lock, its half-built LMDB folder, its
half-rendered scene, snapshot temporaries) is removed by the next run of the same kind when it
is recognisably that kind's, whatever target it had; anything else is left alone."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from posenet_euler import get_solver
from posenet_euler.data import lmdb_writer, scenes
from posenet_euler.data.fixtures import make_7scenes
from posenet_euler.folders import make_folder
from posenet_euler.paper import synth

from reliability_utils import ENV, golden_solver


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _kill_when(p, ready, timeout=60):
    t0 = time.monotonic()
    try:
        while not ready():
            assert p.poll() is None, p.stderr.read()[-2000:]
            assert time.monotonic() - t0 < timeout, "the child never got there"
            time.sleep(0.02)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()


def test_killed_lmdb_build_is_removed_by_the_next_build_of_another_scene(tmp_path):
    fire = make_7scenes(tmp_path / "src" / "fire", train=((1, 60),), test=((2, 4),),
                        size=(160, 120))
    lmdbs = tmp_path / "lmdb"
    p = subprocess.Popen([sys.executable, "-m", "posenet_euler", "lmdb", str(fire), "--out",
                          str(lmdbs / "fire"), "--workers", "1", "--resize", "320x240"],
                         env=ENV, stderr=subprocess.PIPE, text=True)
    half = lmdbs / f"fire.tmp-{p.pid}"
    _kill_when(p, lambda: (half / "train_lmdb" / "data.mdb").exists())
    assert half.is_dir() and not (lmdbs / "fire").exists()
    chess = make_7scenes(tmp_path / "src" / "chess", size=(16, 12))
    lmdb_writer.build_scene(scenes.load_scene(str(chess)), lmdbs / "chess",
                            lmdb_writer.BuildOptions(resize=(16, 12), workers=1, progress=False,
                                                     pose_plot=False))
    assert sorted(q.name for q in lmdbs.iterdir()) == ["chess"]


def test_killed_render_of_another_scene_is_removed_foreign_folders_kept(tmp_path):
    dead = _dead_pid()
    half = tmp_path / f"hall.tmp-{dead}"                   # a render killed half-way
    make_folder(half, synth.RENDER_KIND)
    (half / "seq-01").mkdir(parents=True)
    (half / "seq-01" / "frame-000000.color.png").write_bytes(b"png")
    (half / "TrainSplit.txt").write_text("sequence1\n")
    foreign = tmp_path / f"notes.tmp-{dead}"               # someone else's folder
    foreign.mkdir()
    (foreign / "todo.txt").write_text("keep me")
    synth.render_scene(tmp_path / "synthetic", train_sequences=1, test_sequences=1,
                       frames_per_sequence=2, width=32, height=24, workers=1)
    assert sorted(q.name for q in tmp_path.iterdir()) == [foreign.name, "synthetic"]


KILLED_TRAINER = """
import torch
from posenet_euler import get_solver
torch.set_num_threads(1)
s = get_solver("sgd_step.solver.prototxt")
print("ready", flush=True)
while True:
    s.step(1)
    s.snapshot()
"""


def test_training_killed_mid_snapshots_leaves_a_lock_the_next_run_takes_over(tmp_path,
                                                                             golden_dir,
                                                                             monkeypatch,
                                                                             logbuf):
    golden_solver(tmp_path, golden_dir)
    monkeypatch.chdir(tmp_path)
    p = subprocess.Popen([sys.executable, "-c", KILLED_TRAINER], cwd=tmp_path, env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    _kill_when(p, lambda: len(list(tmp_path.glob("sgd_step_iter_*.solverstate"))) >= 3)
    assert json.loads((tmp_path / "sgd_step.lock").read_text())["pid"] == p.pid
    s = get_solver(tmp_path / "sgd_step.solver.prototxt")
    s.step(1)
    assert f"taking over the stale lock of process {p.pid}" in logbuf.getvalue()
    assert not [q.name for q in tmp_path.iterdir() if ".tmp-" in q.name]
    s.release_prefix()
    assert not (tmp_path / "sgd_step.lock").exists()
