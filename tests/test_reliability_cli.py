"""Reliability of the command line: a missing file, a directory instead of a file or conflicting
flags give one error line and the usage, exit code 2, no traceback; a snapshot that cannot be
written (full disk) or is killed mid-write leaves the previous snapshot intact and loadable."""
from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from posenet_euler.files import OutputError
import torch

from posenet_euler import get_solver
from posenet_euler.caffe import read_caffemodel, read_solverstate

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def _cli(*argv, cwd):
    return subprocess.run([sys.executable, "-m", "posenet_euler", *map(str, argv)], cwd=cwd,
                          env=ENV, capture_output=True, text=True, timeout=120)


def _cases(tmp: Path):
    missing, folder = tmp / "missing.prototxt", tmp / "adir"
    folder.mkdir(exist_ok=True)
    solver = tmp / "s.prototxt"
    solver.write_text('net: "n.prototxt" base_lr: 0.1 lr_policy: "fixed"\n')
    deploy = ROOT / "caffe_models/posenet_euler_small/deploy.prototxt"
    rows = []
    for bad in (missing, folder):
        rows += [
            ("train", "--solver", bad),
            ("test", "--model", bad, "--weights", tmp / "w.caffemodel", "--iterations", 1),
            ("time", "--model", bad, "--iterations", 1),
            ("lmdb", bad, "--out", tmp / "out_lmdb", "--quiet"),
            ("run", bad, "--runs", tmp / "runs", "--data", tmp / "data"),
            ("baseline", bad, "--runs", tmp / "runs", "--data", tmp / "data"),
            ("eval", "--model", bad, "--weights", bad, "--lmdb", bad, "--no-plots"),
            ("predict", bad, "--model", deploy, "--weights", bad),
            ("plot-log", bad, "--out", tmp / "p.png"),
            ("poses", bad),
        ]
    rows += [
        ("table1", "--runs", tmp / "runs", "--paper", missing, "--no-write"),
        ("train", "--solver", solver, "--weights", tmp / "w.caffemodel", "--snapshot",
         tmp / "x.solverstate"),
        ("synth", "--out", missing, "--frames", -3, "--workers", 1),
        ("time", "--model", deploy, "--weights", folder, "--iterations", 1),
        ("test", "--model", deploy, "--weights", folder, "--iterations", 1),
    ]
    return rows


def _check(rows, tmp_path):
    """Exit 2, one error line, no traceback; the usage only for arguments that do not go
    together (--weights with --snapshot), not for a runtime error (issue 20)."""
    bad = []
    for argv in rows:
        r = _cli(*argv, cwd=tmp_path)
        err_lines = [line for line in r.stderr.splitlines() if "error:" in line]
        usage = "--snapshot" in argv and "--weights" in argv
        if (r.returncode != 2 or "Traceback" in r.stderr or len(err_lines) != 1
                or ("usage:" in r.stderr) != usage):
            bad.append((argv[0], [str(a) for a in argv[1:]], r.returncode, r.stderr[-600:]))
    assert not bad, "\n\n".join(map(str, bad))


def test_conflicting_flags_and_missing_solver(tmp_path):
    rows = [r for r in _cases(tmp_path) if r[0] == "train"]
    assert len(rows) == 3
    _check(rows, tmp_path)


@pytest.mark.slow
def test_every_command_fails_with_one_line(tmp_path):
    rows = _cases(tmp_path)
    assert len(rows) >= 20 and {r[0] for r in rows} >= {
        "train", "test", "time", "lmdb", "synth", "run", "baseline", "eval", "table1",
        "predict", "plot-log", "poses"}
    _check(rows, tmp_path)


# -- training: full disk and kill -9 during a snapshot --------------------------------------------
@pytest.fixture
def case(tmp_path, golden_dir, monkeypatch, logbuf):
    for name in ("sgd_step.solver.prototxt", "solver_net.prototxt", "solver_data.h5",
                 "solver_data_list.txt"):
        shutil.copy(Path(golden_dir) / "solvers" / name, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _weights(s):
    return [p.detach().clone() for p in s.net.learnable_params()]


def test_full_disk_during_snapshot_keeps_previous_snapshot(case, monkeypatch):
    s = get_solver(case / "sgd_step.solver.prototxt")
    s.step(2)
    good = s.snapshot()
    at_two = _weights(s)
    s.step(1)
    real = os.replace

    def full(src, dst, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(dst))
    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OutputError) as e:
        s.snapshot()
    assert "sgd_step_iter_3.caffemodel: cannot write caffemodel: No space left on device" in str(e.value)
    monkeypatch.setattr(os, "replace", real)
    assert not list(case.glob("sgd_step_iter_3.*")), "a half-written iteration-3 snapshot"
    assert not [p for p in case.iterdir() if ".tmp" in p.name or p.name.startswith(".")]
    t = get_solver(case / "sgd_step.solver.prototxt")
    t.restore(good)
    assert t.iter == 2
    for a, b in zip(at_two, _weights(t)):
        assert torch.equal(a, b)


def test_resume_repeats_and_skips_no_iteration(case):
    s = get_solver(case / "sgd_step.solver.prototxt")
    seen = []
    s.callbacks.append(lambda sv: seen.append(sv.iter))
    s.step(3)
    state = s.snapshot()
    s.step(2)
    t = get_solver(case / "sgd_step.solver.prototxt")
    t.restore(state)
    assert t.iter == 3
    resumed = []
    t.callbacks.append(lambda sv: resumed.append(sv.iter))
    t.step(2)
    assert seen[:3] + resumed == seen
    for a, b in zip(_weights(s), _weights(t)):
        assert torch.equal(a, b)


KILLER = """
import sys, torch
from posenet_euler import get_solver
torch.set_num_threads(1)
s = get_solver("sgd_step.solver.prototxt")
s.step(1)
s.snapshot()
print("ready", flush=True)   # after one complete set: the kill lands among later ones, not before
for i in range(400):
    s.step(1)
    s.snapshot()
"""


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.3, 0.9])
def test_kill_9_during_snapshots_leaves_loadable_files(case, delay):
    p = subprocess.Popen([sys.executable, "-c", KILLER], cwd=case, env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        time.sleep(delay)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    models = sorted(case.glob("*.caffemodel"))
    states = sorted(case.glob("*.solverstate"))
    assert models, "the child wrote no snapshot before the kill"
    for m in models:
        read_caffemodel(m)
    for st in states:
        read_solverstate(st)
    newest = max(states, key=lambda x: read_solverstate(x).iter)
    t = get_solver(case / "sgd_step.solver.prototxt")
    t.restore(newest)
    assert t.iter == read_solverstate(newest).iter
