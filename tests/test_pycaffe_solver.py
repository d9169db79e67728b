"""pycaffe's solvers: net / test_nets views that follow the solver's own forwards, step, solve,
iter, lr, snapshot / restore, apply_update and add_callback at Caffe's points of Solver::Step."""
import os

import numpy as np
import pytest

import posenet_euler.pycaffe as caffe

NET = """name: "reg"
layer { name: "data" type: "DummyData" top: "x" top: "y"
        dummy_data_param { shape { dim: 8 dim: 3 } shape { dim: 8 dim: 1 }
                           data_filler { type: "gaussian" } data_filler { type: "constant" } } }
layer { name: "ip" type: "InnerProduct" bottom: "x" top: "p"
        inner_product_param { num_output: 1 weight_filler { type: "gaussian" std: 0.1 } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "p" bottom: "y" top: "loss" }
"""


@pytest.fixture
def solver_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "net.prototxt").write_text(NET)
    path = tmp_path / "solver.prototxt"
    path.write_text('net: "net.prototxt" test_iter: 2 test_interval: 5 base_lr: 0.05 momentum: 0.9 '
                    'lr_policy: "step" gamma: 0.5 stepsize: 4 display: 0 max_iter: 10 '
                    'snapshot_after_train: false snapshot_prefix: "model" random_seed: 3 '
                    'type: "Nesterov"\n')
    return str(path)


def test_types_views_and_steps(solver_file, logbuf):
    s = caffe.SGDSolver(solver_file)
    assert type(s.core).__name__ == "SGDSolver", "the class asked for, as Caffe"
    assert type(caffe.get_solver(solver_file).core).__name__ == "NesterovSolver"
    assert len(s.test_nets) == 1 and s.iter == 0 and s.param.max_iter == 10
    assert s.lr == pytest.approx(0.05)
    s.step(5)
    assert s.iter == 5 and s.lr == pytest.approx(0.025)
    # the views show the solver's last forward
    net = s.net
    p = net.blobs["p"].data
    w = net.params["ip"][0].data
    expect = net.blobs["x"].data @ w.T + net.params["ip"][1].data
    assert p.shape == (8, 1) and float(net.blobs["loss"].data) > 0
    # the weights moved after the last forward, so p is the forward before the last update
    assert not np.allclose(p, expect)
    s.solve()
    assert s.iter == 10


def test_callbacks_run_where_caffe_runs_them(solver_file):
    s = caffe.SGDSolver(solver_file)
    events = []
    s.add_callback(lambda: events.append(("start", s.iter)),
                   lambda: events.append(("gradients", s.iter, bool(s.net.params["ip"][0].diff.any()))))
    s.step(3)
    assert events == [("start", 0), ("gradients", 0, True), ("start", 1), ("gradients", 1, True),
                      ("start", 2), ("gradients", 2, True)]


def test_apply_update_snapshot_restore(solver_file):
    s = caffe.SGDSolver(solver_file)
    data = s.net.layers[1].blobs[0].data
    data[...] = 0
    s.net.layers[1].blobs[0].diff[...] = 1
    s.apply_update()
    np.testing.assert_allclose(data, -0.05, rtol=1e-6)
    s.step(2)
    s.snapshot()
    assert os.path.isfile("model_iter_2.caffemodel") and os.path.isfile("model_iter_2.solverstate")
    w = s.net.params["ip"][0].data.copy()
    s.step(3)
    fresh = caffe.SGDSolver(solver_file)
    fresh.restore("model_iter_2.solverstate")
    assert fresh.iter == 2
    np.testing.assert_array_equal(fresh.net.params["ip"][0].data, w)
    # test nets share the train net's weights
    np.testing.assert_array_equal(fresh.test_nets[0].params["ip"][0].data, w)
    other = caffe.Net("net.prototxt", caffe.TEST)
    fresh.share_weights(other)
    np.testing.assert_array_equal(other.params["ip"][0].data, w)
