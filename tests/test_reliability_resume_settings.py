"""A run interrupted by Ctrl-C resumes, through the command it printed, with every setting it was
started with: the resume rebuilds from the run folder's own solver.prototxt and
train_val.prototxt (``--beta 7777`` stays loss_weight 7777, not the shipped 2000), and a resume
that asks for another β is refused in one line."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

from posenet_euler.data.fixtures import make_7scenes

from reliability_utils import ENV, cli_cases, error_line, signal_when
from tree_hash import tree_hashes


def _weights(text: str) -> list[str]:
    return re.findall(r"loss_weight: (\S+)", text)


def test_beta_persists_through_an_interrupted_run(tmp_path):
    data, runs = tmp_path / "data", tmp_path / "runs"
    make_7scenes(data / "7scenes" / "synthetic", train=((1, 6), (2, 6)), test=((3, 3),),
                 size=(96, 72))
    base = [sys.executable, "-m", "posenet_euler", "run", "synthetic", "--model",
            "posenet_euler_small", "--data", str(data), "--runs", str(runs), "--iterations", "6",
            "--workers", "1", "--tag", "cut", "--beta", "7777"]
    proc = subprocess.Popen(base + ["--no-eval"], env=ENV, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    err = signal_when(proc, "] Iteration 0 (", within=200, wait=120)
    assert proc.returncode == 130, err[-2000:]
    m = re.search(r"resume with: (posenet-euler run .* --resume)", err)
    assert m, err[-2000:]
    folder = runs / "synthetic" / "posenet_euler_small-cut"
    net_text = (folder / "train_val.prototxt").read_text()
    started = _weights(net_text)
    assert "7777.0" in started and "2333.1" in started and "2000.0" not in started, started
    # Another β on the resume: refused, nothing in the run folder changed.
    before = tree_hashes(tmp_path)
    again = m.group(1).split()[1:]
    (r,) = cli_cases([again + ["--beta", "5", "--no-eval", "--workers", "1"]], tmp_path)
    assert "the run was started with --beta 7777.0; a resume continues" in error_line(r)
    assert tree_hashes(tmp_path) == before
    # The printed command, as printed: the run's own net, so loss_weight 7777 throughout.
    r = subprocess.run([sys.executable, "-m", "posenet_euler", *again, "--no-eval",
                        "--workers", "1"], env=ENV, capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Resuming from" in r.stderr
    assert (folder / "train_val.prototxt").read_text() == net_text
    assert f"Creating training net from net file: {folder / 'train_val.prototxt'}" in r.stderr
    # Bit for bit the weights of the same run uninterrupted (β 7777 all the way).
    whole = subprocess.run(base[:-4] + ["--tag", "whole", "--beta", "7777", "--no-eval"], env=ENV,
                           capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr[-2000:]
    name = "snapshots/posenet_euler_small_iter_6.caffemodel"
    assert (folder / name).read_bytes() == \
        (runs / "synthetic" / "posenet_euler_small-whole" / name).read_bytes()
