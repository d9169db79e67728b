"""``posenet-euler train`` / ``test``: Caffe-shaped log lines, flag errors, exact resume in a fresh
process, and a SIGINT that leaves a loadable snapshot."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from posenet_euler import cli, get_solver
from posenet_euler.caffe import read_solverstate
from reliability_utils import signal_when

REPO = Path(__file__).resolve().parent.parent

# A net with a test phase, a shuffled reader and Dropout, so an exact resume needs the data position
# and the random generators, not only Caffe's SolverState.
NET = """name: "tiny_cli"
layer { name: "data" type: "HDF5Data" top: "data" top: "label" include { phase: TRAIN }
  hdf5_data_param { source: "train_list.txt" batch_size: 4 shuffle: true } }
layer { name: "data" type: "HDF5Data" top: "data" top: "label" include { phase: TEST }
  hdf5_data_param { source: "test_list.txt" batch_size: 2 } }
layer { name: "ip1" type: "InnerProduct" bottom: "data" top: "ip1"
  inner_product_param { num_output: 8 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "relu1" type: "ReLU" bottom: "ip1" top: "ip1" }
layer { name: "drop1" type: "Dropout" bottom: "ip1" top: "ip1" dropout_param { dropout_ratio: 0.3 } }
layer { name: "ip2" type: "InnerProduct" bottom: "ip1" top: "pred"
  inner_product_param { num_output: 3 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "pred" bottom: "label" top: "loss" }
"""

# Caffe's tools/extra/parse_log.py patterns.
PARSE_LOG = {
    "iteration": re.compile(r"Iteration (\d+)"),
    "train_output": re.compile(r"Train net output #(\d+): (\S+) = ([.\deE+-]+)"),
    "test_output": re.compile(r"Test net output #(\d+): (\S+) = ([.\deE+-]+)"),
    "lr": re.compile(r"lr = ([-+]?[0-9]*\.?[0-9]+([eE]?[-+]?[0-9]+)?)"),
}


def make_case(folder: Path, extra: str = "") -> Path:
    rng = np.random.default_rng(1)
    for name, n in (("train", 10), ("test", 4)):
        with h5py.File(folder / f"{name}.h5", "w") as f:
            f["data"] = rng.normal(size=(n, 5)).astype(np.float32)
            f["label"] = rng.normal(size=(n, 3)).astype(np.float32)
        (folder / f"{name}_list.txt").write_text(f"{name}.h5\n")
    (folder / "net.prototxt").write_text(NET)
    path = folder / "solver.prototxt"
    path.write_text('net: "net.prototxt"\nbase_lr: 0.05 momentum: 0.9 lr_policy: "step" gamma: 0.5 '
                    'stepsize: 3 weight_decay: 0.001\nrandom_seed: 5\nsolver_mode: CPU\n' + extra)
    return path


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return env


def _train(cwd: Path, *args, timeout=120):
    return subprocess.run([sys.executable, "-m", "posenet_euler", "train", *args], cwd=cwd,
                          env=_env(), capture_output=True, text=True, timeout=timeout)


def test_train_prints_caffe_shaped_train_and_test_lines(tmp_path, logbuf, monkeypatch):
    solver = make_case(tmp_path, "max_iter: 4 display: 2 test_iter: 2 test_interval: 2 "
                                 'snapshot_prefix: "tiny"\n')
    monkeypatch.chdir(tmp_path)
    assert cli.main(["train", "--solver", str(solver), "--progress_seconds", "1e-9"]) == 0
    text = logbuf.getvalue()
    msgs = [re.sub(r"^[IWE]\d{4} [\d:.]+ +\d+ [^\]]+\] ", "", l) for l in text.splitlines()]
    assert re.match(r"^I\d{4} \d\d:\d\d:\d\d\.\d{6} +\d+ \S+:\d+\] Use CPU\.$", text.splitlines()[0])
    expected_in_order = [
        r"Initializing solver from parameters: ", r"Creating training net from net file: ",
        r"Creating test net \(#0\) specified by net file: ", r"Solver scaffolding done\.",
        r"Starting Optimization", r"Solving tiny_cli", r"Learning Rate Policy: step",
        r"Iteration 0, Testing net \(#0\)", r"    Test net output #0: loss = [-\d.e]+ "
        r"\(\* 1 = [-\d.e]+ loss\)",
        r"Iteration 0 \([\d.e+-]+ iter/s, [\d.e+-]+s/2 iters\), loss = [\d.e+-]+$",
        r"    Train net output #0: loss = [\d.e+-]+ \(\* 1 = [\d.e+-]+ loss\)$",
        r"Iteration 0, lr = 0\.05$", r"Iteration 2, Testing net \(#0\)", r"Iteration 2 \(",
        r"Iteration 2, lr = 0\.05$", r"Snapshotting to binary proto file tiny_iter_4\.caffemodel$",
        r"Snapshotting solver state to binary proto file tiny_iter_4\.solverstate$",
        r"Iteration 4, loss = [\d.e+-]+$", r"Iteration 4, Testing net \(#0\)",
        r"Optimization Done\.$", r"Optimization Done\.$"]
    pos = 0
    for pattern in expected_in_order:
        while pos < len(msgs) and not re.match(pattern, msgs[pos]):
            pos += 1
        assert pos < len(msgs), f"no line matching {pattern!r} (in order) in:\n{text}"
        pos += 1
    iters = [int(m.group(1)) for l in msgs if (m := PARSE_LOG["iteration"].search(l))]
    assert sorted(set(iters)) == [0, 2, 4]
    assert any(PARSE_LOG["train_output"].search(l) for l in msgs)
    assert any(PARSE_LOG["test_output"].search(l) for l in msgs)
    assert [float(m.group(1)) for l in msgs if (m := PARSE_LOG["lr"].search(l))] == [0.05, 0.05]
    assert (tmp_path / "tiny_iter_4.caffemodel").exists()
    progress = [l for l in msgs if l.startswith("Progress: ")]
    assert progress and re.match(r"Progress: iteration 2/4 \(50\.0%\), loss [\d.e+-]+, "
                                 r"lr 0\.05, [\d.e+-]+ iter/s, about \d\d:\d\d:\d\d left$",
                                 progress[0]), progress
    # A long TEST phase says how far it is (here every batch: --progress_seconds 1e-9).
    testing = [l for l in msgs if l.startswith("Testing net (#0): batch ")]
    assert testing and re.match(r"Testing net \(#0\): batch 1/2, [\d.e+-]+ batches/s, about "
                                r"\d\d:\d\d:\d\d left$", testing[0]), testing


def test_test_command_prints_batches_and_means(tmp_path, logbuf, monkeypatch):
    solver = make_case(tmp_path, 'max_iter: 1 snapshot_prefix: "m"\n')
    monkeypatch.chdir(tmp_path)
    assert cli.main(["train", "--solver", str(solver)]) == 0
    logbuf.seek(0)
    logbuf.truncate(0)
    assert cli.main(["test", "--model", "net.prototxt", "--weights", "m_iter_1.caffemodel",
                     "--iterations", "2"]) == 0
    msgs = [re.sub(r"^[IWE]\d{4} [\d:.]+ +\d+ [^\]]+\] ", "", l)
            for l in logbuf.getvalue().splitlines()]
    batches = [float(m.group(1)) for l in msgs if (m := re.match(r"Batch \d, loss = (\S+)$", l))]
    assert len(batches) == 2 and "Running for 2 iterations." in msgs and "Use CPU." in msgs
    mean = [l for l in msgs if l.startswith("loss = ")]
    assert len(mean) == 1
    assert float(mean[0].split()[2]) == pytest.approx(np.mean(batches), rel=1e-5)
    assert mean[0].endswith("loss)") and any(l.startswith("Loss: ") for l in msgs)


@pytest.mark.parametrize("args, message", [
    (["--weights", "a.caffemodel", "--snapshot", "b.solverstate"], "but not both"),
])   # several GPUs / processes: tests/test_distributed.py
def test_train_flag_errors(tmp_path, logbuf, capsys, args, message):
    solver = make_case(tmp_path, "max_iter: 1\n")
    assert cli.main(["train", "--solver", str(solver), *args]) == 2
    assert message in capsys.readouterr().err


def test_own_snapshot_resumes_bitwise_in_a_fresh_process(tmp_path):
    solver = make_case(tmp_path, 'max_iter: 7 snapshot: 3 display: 0 snapshot_prefix: "full"\n')
    r = _train(tmp_path, "--solver", str(solver))
    assert r.returncode == 0, r.stderr
    second = tmp_path / "resume.prototxt"
    second.write_text(solver.read_text().replace('"full"', '"resumed"'))
    r = _train(tmp_path, "--solver", str(second), "--snapshot", "full_iter_3.solverstate")
    assert r.returncode == 0, r.stderr
    assert "Resuming from full_iter_3.solverstate" in r.stderr
    assert (tmp_path / "full_iter_7.caffemodel").read_bytes() == \
        (tmp_path / "resumed_iter_7.caffemodel").read_bytes()
    a = read_solverstate(tmp_path / "full_iter_7.solverstate")
    b = read_solverstate(tmp_path / "resumed_iter_7.solverstate")
    assert (a.iter, a.current_step, b.learned_net) == (7, 2, "resumed_iter_7.caffemodel")
    assert [h.SerializeToString() for h in a.history] == [h.SerializeToString() for h in b.history]


def test_sigint_leaves_a_loadable_snapshot(tmp_path, logbuf):
    solver = make_case(tmp_path, 'max_iter: 1000000 display: 1 snapshot_prefix: "sig"\n')
    proc = subprocess.Popen([sys.executable, "-m", "posenet_euler", "train", "--solver",
                             str(solver)], cwd=tmp_path, env=_env(), stderr=subprocess.PIPE,
                            text=True)
    out = signal_when(proc, "] Iteration 5 (", within=90, wait=60)
    assert proc.returncode == 0, out
    assert "Optimization stopped early." in out
    m = re.search(r"Snapshotting solver state to binary proto file (sig_iter_(\d+)\.solverstate)",
                  out)
    assert m, out
    state = tmp_path / m.group(1)
    assert state.exists() and not list(tmp_path.glob(".*.tmp"))
    s = get_solver(solver)
    s.restore(state)
    assert s.iter == int(m.group(2)) >= 5
