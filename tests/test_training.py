"""posenet_euler/training.py: train() as a library call (the command and the experiment driver
both use it), its overrides, the children's flags, the snapshot it ends on and its hints."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from posenet_euler import training
from posenet_euler.caffe.io import read_net_param
from posenet_euler.errors import ConfigError, UsageError
from posenet_euler.fastpath import FastPath

from test_train_cli import make_case


def test_train_returns_where_it_ended(tmp_path, logbuf, monkeypatch):
    solver = make_case(tmp_path, 'max_iter: 3 snapshot_prefix: "lib"\n')
    monkeypatch.chdir(tmp_path)
    res = training.train(str(solver), iterations=2, progress_seconds=0)
    assert (res.iterations, res.max_iter, res.stopped_early) == (2, 2, False)
    assert res.snapshot == "lib_iter_2.solverstate" and res.weights == "lib_iter_2.caffemodel"
    assert training.latest_snapshot(tmp_path / "lib") == str(tmp_path / "lib_iter_2.solverstate")
    again = training.train(str(solver), snapshot=res.snapshot, progress_seconds=0)
    assert again.iterations == 3 and "Resuming from lib_iter_2.solverstate" in logbuf.getvalue()


def test_overrides_and_argument_errors(tmp_path):
    solver = make_case(tmp_path, "max_iter: 9\n")
    param, source = training.read_solver(str(solver), weights="w.caffemodel", iterations=4,
                                         level=2, stages=["a", "b"])
    assert (param.max_iter, list(param.weights), source) == (4, ["w.caffemodel"], str(solver))
    assert param.train_state.level == 2 and list(param.train_state.stage) == ["a", "b"]
    with pytest.raises(UsageError, match="but not both"):
        training.read_solver(str(solver), weights="w", snapshot="s")
    with pytest.raises(UsageError, match="--iterations must be >= 0"):
        training.read_solver(str(solver), iterations=-1)
    with pytest.raises(ConfigError, match="no such solver file"):
        training.read_solver(str(tmp_path / "none.prototxt"))
    with pytest.raises(UsageError, match="either it or --gpu"):
        training.processes("0", 2, param)


def test_children_get_every_flag():
    argv = training.child_argv("s.prototxt", weights="w", iterations=5, cpu_procs=2,
                               stages=["", "x"], progress_seconds=1.5,
                               fastpath=FastPath(channels_last=True, amp="bf16"))
    assert argv[:4] == ["--solver=s.prototxt", "--weights=w", "--iterations=5", "--cpu_procs=2"]
    assert {"--stage=,x", "--progress_seconds=1.5", "--channels-last", "--amp=bf16"} <= set(argv)


@pytest.mark.parametrize("model,words", [
    ("posenet_euler", "bvlc_googlenet.caffemodel (BVLC model zoo, http://dl.caffe.berkeleyvision"),
    ("posenet_original", "Places205-GoogLeNet (http://places.csail.mit.edu/model/googlenet_places"),
])
def test_a_googlenet_without_weights_names_the_weights_that_fit(model, words, logbuf):
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "caffe_models" / model
    net = read_net_param(next(p for p in sorted(root.glob("train*.prototxt"))))
    fake = SimpleNamespace(net=SimpleNamespace(net_param=net, name=net.name))
    training._pretrained_hint(fake)
    lines = [l for l in logbuf.getvalue().splitlines() if "No --weights" in l]
    assert len(lines) == 1 and words in lines[0] and "fine-tuned a pretrained GoogLeNet" in lines[0]
    small = read_net_param(root.parent / "posenet_euler_small" / "train_val.prototxt")
    training._pretrained_hint(SimpleNamespace(net=SimpleNamespace(net_param=small, name="s")))
    assert logbuf.getvalue().count("No --weights") == 1             # not for the small nets
