"""The solver on tiny HDF5Data nets: policies, update formulas, iter_size, smoothing, seeds, tests,
snapshots, restore errors, NaN losses and requested actions."""
from __future__ import annotations

import math
import os
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from posenet_euler import get_solver, log
from posenet_euler.caffe import read_solverstate, read_solver_param
from posenet_euler.errors import SolverError
from posenet_euler.solver import SOLVERS, SolverAction, learning_rate

from case_utils import write_hdf5_sources

NET = """name: "tiny"
layer { name: "data" type: "HDF5Data" top: "data" top: "label" include { phase: TRAIN }
  hdf5_data_param { source: "train_list.txt" batch_size: BATCH } }
layer { name: "data" type: "HDF5Data" top: "data" top: "label" include { phase: TEST }
  hdf5_data_param { source: "test_list.txt" batch_size: 2 } }
layer { name: "ip1" type: "InnerProduct" bottom: "data" top: "ip1"
  param { lr_mult: 1 decay_mult: 1 } param { lr_mult: 2 decay_mult: 0 }
  inner_product_param { num_output: 5 weight_filler { type: "gaussian" std: 0.3 }
                        bias_filler { type: "constant" value: 0.1 } } }
layer { name: "relu1" type: "ReLU" bottom: "ip1" top: "ip1" }
layer { name: "ip2" type: "InnerProduct" bottom: "ip1" top: "pred" param { lr_mult: 0 }
  inner_product_param { num_output: 3 weight_filler { type: "gaussian" std: 0.3 } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "pred" bottom: "label" top: "loss" }
"""


@pytest.fixture(autouse=True)
def quiet_one_thread(logbuf):
    """Every test here runs on one thread with its log lines in a buffer (conftest's logbuf)."""
    return logbuf


def make_case(folder: Path, solver_text: str, batch: int = 4, rows: int = 12, nan_row=None) -> Path:
    rng = np.random.default_rng(0)
    data = rng.normal(size=(rows, 6)).astype(np.float32)
    label = rng.normal(size=(rows, 3)).astype(np.float32)
    if nan_row is not None:
        label[nan_row] = np.nan
    write_hdf5_sources(folder, {"train": (data, label), "test": (data[:4], label[:4])})
    (folder / "net.prototxt").write_text(NET.replace("BATCH", str(batch)))
    path = folder / "solver.prototxt"
    path.write_text('net: "net.prototxt"\nrandom_seed: 3\nsnapshot_after_train: false\n'
                    + solver_text)
    return path


def weights(solver) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in solver.net.learnable_params()]


# -- learning-rate policies ---------------------------------------------------------------------
@pytest.mark.parametrize("text, expect", [
    ('lr_policy: "fixed"', lambda it: 0.1),
    ('lr_policy: "step" gamma: 0.5 stepsize: 3', lambda it: 0.1 * 0.5 ** (it // 3)),
    ('lr_policy: "exp" gamma: 0.9', lambda it: 0.1 * 0.9 ** it),
    ('lr_policy: "inv" gamma: 0.1 power: 0.75', lambda it: 0.1 * (1 + 0.1 * it) ** -0.75),
    ('lr_policy: "poly" power: 2 max_iter: 10', lambda it: 0.1 * (1 - it / 10) ** 2),
    ('lr_policy: "sigmoid" gamma: 0.5 stepsize: 4',
     lambda it: 0.1 / (1 + math.exp(-0.5 * (it - 4)))),
])
def test_lr_policies(text, expect):
    param = read_solver_param("base_lr: 0.1 " + text)
    step = 0
    for it in range(10):
        rate, step, _ = learning_rate(param, it, step)
        assert rate == pytest.approx(expect(it), rel=1e-6)


def test_multistep_advances_once_per_stepvalue_and_logs():
    param = read_solver_param('base_lr: 1 lr_policy: "multistep" gamma: 0.1 stepvalue: 2 stepvalue: 5')
    step, rates, msgs = 0, [], []
    for it in range(7):
        rate, step, msg = learning_rate(param, it, step)
        rates.append(rate)
        msgs.append(msg)
    assert rates == pytest.approx([1, 1, 0.1, 0.1, 0.1, 0.01, 0.01])
    assert msgs[2] == "MultiStep Status: Iteration 2, step = 1" and msgs[3] is None


# -- the update formulas, on hand-set gradients ---------------------------------------------------
def _with_grads(solver, seed=1):
    gen = torch.Generator().manual_seed(seed)
    ps = solver.net.learnable_params()
    grads = [torch.randn(p.shape, generator=gen) for p in ps]
    for p, g in zip(ps, grads):
        p.grad = g.clone()
    return [g.numpy().astype(np.float64) for g in grads], [p.detach().numpy().astype(np.float64)
                                                         for p in ps]


def _local(solver):
    ps = solver.net.learnable_params()
    return [p.lr_mult for p in ps], [p.decay_mult for p in ps]


@pytest.mark.parametrize("kind", ["SGD", "Nesterov", "AdaGrad", "RMSProp", "AdaDelta", "Adam"])
def test_update_formulas(tmp_path, kind):
    extra = {"SGD": "momentum: 0.9", "Nesterov": "momentum: 0.9", "AdaGrad": "delta: 1e-6",
             "RMSProp": "rms_decay: 0.9 delta: 1e-6", "AdaDelta": "momentum: 0.9 delta: 1e-6",
             "Adam": "momentum: 0.9 momentum2: 0.99 delta: 1e-6"}[kind]
    path = make_case(tmp_path, f'type: "{kind}" base_lr: 0.1 lr_policy: "fixed" weight_decay: 0.01 '
                               f'max_iter: 5 {extra}\n')
    s = get_solver(path)
    assert type(s) is SOLVERS[kind] and len(s.history) == len(s.params) * s.HISTORY_COPIES
    lr_mult, decay_mult = _local(s)
    n = len(lr_mult)
    hist = [np.zeros(tuple(p.shape)) for _ in range(s.HISTORY_COPIES) for p in s.params]
    for it in range(3):
        g, w = _with_grads(s, seed=it + 1)
        s.apply_update()
        s.iter += 1
        for i in range(n):
            gi = g[i] + 0.01 * decay_mult[i] * w[i]
            lr = 0.1 * lr_mult[i]
            if kind == "SGD":
                hist[i] = 0.9 * hist[i] + lr * gi
                upd = hist[i]
            elif kind == "Nesterov":
                old = hist[i].copy()
                hist[i] = 0.9 * hist[i] + lr * gi
                upd = 1.9 * hist[i] - 0.9 * old
            elif kind == "AdaGrad":
                hist[i] = hist[i] + gi ** 2
                upd = lr * gi / (np.sqrt(hist[i]) + 1e-6)
            elif kind == "RMSProp":
                hist[i] = 0.9 * hist[i] + 0.1 * gi ** 2
                upd = lr * gi / (np.sqrt(hist[i]) + 1e-6)
            elif kind == "AdaDelta":
                hist[i] = 0.9 * hist[i] + 0.1 * gi ** 2
                step = gi * np.sqrt((hist[n + i] + 1e-6) / (hist[i] + 1e-6))
                hist[n + i] = 0.9 * hist[n + i] + 0.1 * step ** 2
                upd = lr * step
            else:
                t = it + 1
                hist[i] = 0.9 * hist[i] + 0.1 * gi
                hist[n + i] = 0.99 * hist[n + i] + 0.01 * gi ** 2
                upd = lr * math.sqrt(1 - 0.99 ** t) / (1 - 0.9 ** t) * hist[i] / (
                    np.sqrt(hist[n + i]) + 1e-6)
            np.testing.assert_allclose(s.params[i].detach().numpy(), w[i] - upd, rtol=1e-5,
                                       atol=1e-6, err_msg=f"{kind} param {i} iteration {it}")
        for h_ours, h_ref in zip(s.history, hist):
            np.testing.assert_allclose(h_ours.numpy(), h_ref, rtol=1e-5, atol=1e-6)
    assert lr_mult == [1, 2, 0, 1]   # ip2.weight (lr_mult 0) still has its history


def test_l1_regularization_and_clipping(tmp_path):
    path = make_case(tmp_path, 'base_lr: 0.1 lr_policy: "fixed" weight_decay: 0.2 '
                               'regularization_type: "L1" clip_gradients: 0.5 max_iter: 2\n')
    s = get_solver(path)
    g, w = _with_grads(s)
    norm = math.sqrt(sum(float((x ** 2).sum()) for x in g))
    s.param.display = 1
    s.apply_update()
    lr_mult, decay_mult = _local(s)
    for i, p in enumerate(s.params):
        expect = w[i] - 0.1 * lr_mult[i] * (g[i] * 0.5 / norm + 0.2 * decay_mult[i] * np.sign(w[i]))
        np.testing.assert_allclose(p.detach().numpy(), expect, rtol=1e-5, atol=1e-7)
    assert "Gradient clipping: scaling down gradients (L2 norm" in log._stream.getvalue()


def test_iter_size_accumulates_like_a_bigger_batch(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    text = 'base_lr: 0.05 momentum: 0.9 lr_policy: "fixed" weight_decay: 0.01 max_iter: 4\n'
    big = get_solver(make_case(tmp_path / "a", text, batch=4))
    small = get_solver(make_case(tmp_path / "b", text + "iter_size: 2\n", batch=2))
    big.step(3)
    small.step(3)
    for a, b in zip(weights(big), weights(small)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert big.smoothed_loss == pytest.approx(small.smoothed_loss, rel=1e-5)


def test_average_loss_smooths_over_the_last_iterations(tmp_path):
    s = get_solver(make_case(tmp_path, 'base_lr: 0.01 lr_policy: "fixed" average_loss: 3 '
                                        'max_iter: 9\n'))
    seen = []
    orig = s._update_smoothed_loss

    def spy(loss, start, avg):
        seen.append(loss)
        orig(loss, start, avg)
    s._update_smoothed_loss = spy
    s.step(5)
    assert s.smoothed_loss == pytest.approx(np.mean(seen[-3:]), rel=1e-6)


def test_same_seed_same_run_and_other_seed_other_init(tmp_path):
    path = make_case(tmp_path, 'base_lr: 0.05 momentum: 0.9 lr_policy: "fixed" max_iter: 3\n')
    a, b = get_solver(path), get_solver(path)
    a.step(3)
    b.step(3)
    for x, y in zip(weights(a), weights(b)):
        assert np.array_equal(x, y)
    param = read_solver_param(str(path))
    param.random_seed = 4
    c = SOLVERS["SGD"](param, source=str(path))
    assert not np.array_equal(weights(c)[0], get_solver(path).net.learnable_params()[0]
                              .detach().numpy())


# -- test nets, snapshots, restore ------------------------------------------------------------------
def test_test_nets_share_weights_and_log(tmp_path, quiet_one_thread):
    path = make_case(tmp_path, 'base_lr: 0.05 lr_policy: "fixed" max_iter: 4 display: 2 '
                               'test_iter: 2 test_interval: 2 test_compute_loss: true\n')
    s = get_solver(path)
    assert s.test_nets[0].layer_dict["ip1"].blobs[0] is s.net.layer_dict["ip1"].blobs[0]
    s.solve()
    text = quiet_one_thread.getvalue()
    for line in ("Iteration 0, Testing net (#0)", "Iteration 2, Testing net (#0)",
                 "Iteration 4, Testing net (#0)", "Test loss: ", "    Test net output #0: loss = ",
                 "    Train net output #0: loss = ", "Iteration 2, lr = 0.05",
                 "Optimization Done."):
        assert line in text, line
    assert len(s.test_scores[0]) == 1 and np.isfinite(s.test_scores[0][0])


def test_snapshot_files_and_restore(tmp_path):
    path = make_case(tmp_path, 'type: "Adam" base_lr: 0.01 lr_policy: "fixed" max_iter: 4 '
                               'snapshot: 2 snapshot_prefix: "snap/run"\n')
    (tmp_path / "snap").mkdir()
    s = get_solver(path)
    s.step(2)
    state_file = tmp_path / "snap" / "run_iter_2.solverstate"
    assert state_file.exists() and (tmp_path / "snap" / "run_iter_2.caffemodel").exists()
    assert (tmp_path / "snap" / "run_iter_2.resume.json").exists()
    state = read_solverstate(state_file)
    assert state.iter == 2 and len(state.history) == 2 * len(s.params)
    assert state.learned_net.endswith("snap/run_iter_2.caffemodel")
    t = get_solver(path)
    t.restore(state_file)
    assert t.iter == 2
    for x, y in zip(weights(s), weights(t)):
        assert np.array_equal(x, y)
    s.step(2)
    t.step(2)
    for x, y in zip(weights(s), weights(t)):
        assert np.array_equal(x, y)
    sgd = SOLVERS["SGD"](read_solver_param(str(path)), source=str(path))
    with pytest.raises(SolverError, match="incorrect length of history blobs"):
        sgd.restore(state_file)


def test_hdf5_snapshot_and_default_prefix(tmp_path):
    path = make_case(tmp_path, 'base_lr: 0.01 lr_policy: "fixed" max_iter: 1 '
                               'snapshot_format: HDF5\n')
    s = get_solver(path)
    s.step(1)
    state = s.snapshot()
    assert state == str(tmp_path / "solver_iter_1.solverstate.h5")
    with h5py.File(state, "r") as f:
        assert sorted(f) == ["current_step", "history", "iter", "learned_net"]
        assert f["learned_net"][()].decode().endswith("solver_iter_1.caffemodel.h5")
    with h5py.File(tmp_path / "solver_iter_1.caffemodel.h5", "r") as f:
        assert sorted(f["data"]) == ["data", "ip1", "ip2", "loss", "relu1"]
    t = get_solver(path)
    t.restore(state)
    for x, y in zip(weights(s), weights(t)):
        assert np.array_equal(x, y)


def test_nan_loss_stops_with_the_iteration_and_blob(tmp_path):
    path = make_case(tmp_path, 'base_lr: 0.01 lr_policy: "fixed" max_iter: 6 snapshot: 1\n',
                     nan_row=9)
    s = get_solver(path)
    nan = r"Iteration 2: the loss is nan \(loss blob 'loss' = nan\)"
    with pytest.raises(SolverError, match=nan):
        s.solve()
    good = tmp_path / "solver_iter_2.solverstate"
    assert s.iter == 2 and good.exists() and not (tmp_path / "solver_iter_3.solverstate").exists()
    assert all(np.isfinite(w).all() for w in weights(s))
    get_solver(path).restore(good)


def test_requested_stop_snapshots_after_train(tmp_path, quiet_one_thread):
    path = make_case(tmp_path, 'base_lr: 0.01 lr_policy: "fixed" max_iter: 50\n')
    param = read_solver_param(str(path))
    param.snapshot_after_train = True
    s = SOLVERS["SGD"](param, source=str(path))
    s.set_action_function(lambda: SolverAction.STOP if s.iter == 3 else SolverAction.NONE)
    s.solve()
    assert s.iter == 3 and (tmp_path / "solver_iter_3.solverstate").exists()
    assert "Optimization stopped early." in quiet_one_thread.getvalue()


_SIGNAL_CHILD = r"""
import os, signal, sys
from posenet_euler.solver.signals import SignalHandler
with SignalHandler("stop", "snapshot") as h:
    print("ready", h.requested_action().value, flush=True)
    # The parent signals this process, then writes a line and waits for the answer (the kernel
    # delivers the signal before the read returns, so its handler has run by then).
    for _ in range(2):
        sys.stdin.readline()
        print(h.requested_action().value, h.requested_action().value, flush=True)
"""


def test_signal_handler_maps_signals_to_actions():
    """SIGHUP snapshots, SIGTERM stops, each pending action is returned once.  The signals go to
    a child process: a signal sent to the test process itself reaches whatever Python code runs
    there next (hypothesis' gc callback printed a KeyboardInterrupt traceback at the end of
    `make test`)."""
    import signal
    import subprocess
    import sys
    p = subprocess.Popen([sys.executable, "-c", _SIGNAL_CHILD], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    try:
        ready, first = p.stdout.readline().split()
        assert ready == "ready"
        out = [first]
        for signum in (signal.SIGHUP, signal.SIGTERM):
            p.send_signal(signum)
            p.stdin.write("next\n")
            p.stdin.flush()
            out += p.stdout.readline().split()      # one answer per line: no read-ahead race
        p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert out == ["none", "snapshot", "none", "stop", "none"]


@pytest.mark.parametrize("text, match", [
    ('type: "Foo" base_lr: 0.1 lr_policy: "fixed"', "unknown solver type 'Foo'"),
    ('base_lr: 0.1 lr_policy: "cosine"', "unknown learning rate policy 'cosine'"),
    ('type: "AdaGrad" base_lr: 0.1 lr_policy: "fixed" momentum: 0.9', "momentum cannot be used"),
    ('base_lr: 0.1 lr_policy: "step"', "stepsize > 0"),
])
def test_bad_configurations(tmp_path, text, match):
    path = make_case(tmp_path, text + "\n")
    with pytest.raises(SolverError, match=match):
        get_solver(path)


def test_missing_net_file_names_both_places(tmp_path, monkeypatch):
    (tmp_path / "s.prototxt").write_text('net: "nowhere.prototxt" base_lr: 0.1 lr_policy: "fixed"')
    monkeypatch.chdir(tmp_path.parent)
    with pytest.raises(SolverError) as e:
        get_solver(tmp_path / "s.prototxt")
    assert "working directory" in str(e.value) and str(tmp_path / "nowhere.prototxt") in str(e.value)


def test_each_prototxt_is_parsed_once(tmp_path, monkeypatch):
    """The solver file once, the net file once for the train net and its test net; the nets get
    the parsed message and still name their file."""
    from posenet_euler.caffe import io
    solver = make_case(tmp_path, 'base_lr: 0.1 lr_policy: "fixed" max_iter: 1 test_iter: 1 '
                                 'test_interval: 1\n')
    parsed = []
    real = io.read_prototxt
    monkeypatch.setattr(io, "read_prototxt", lambda src, *a, **k: parsed.append(str(src))
                        or real(src, *a, **k))
    monkeypatch.chdir(tmp_path)
    s = get_solver(str(solver))
    assert sorted(Path(p).name for p in parsed) == ["net.prototxt", "solver.prototxt"]
    assert Path(s.net.source).name == Path(s.test_nets[0].source).name == "net.prototxt"


def test_net_from_a_parsed_message_names_its_source():
    from posenet_euler import Net
    from posenet_euler.caffe.io import read_net_param
    from posenet_euler.errors import NetError
    msg = read_net_param('layer { name: "a" type: "Input" top: "x" input_param { shape { dim: 1 } } }'
                         'layer { name: "b" type: "ReLU" bottom: "nope" top: "y" }')
    with pytest.raises(NetError, match=r"layer 'b' \(type ReLU\) in nets/given\.prototxt: unknown "
                                       r"bottom blob 'nope'"):
        Net(msg, source="nets/given.prototxt")
