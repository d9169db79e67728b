"""Non-finite hyperparameters: a NaN or infinite float in any solver field or net field (gamma,
base_lr, momentum, delta, lr_mult, decay_mult, loss_weight, a filler's std) is refused when the
file is read, one line naming the field (and the layer); a parameter that becomes non-finite
during training stops the run naming the iteration, the layer and the blob, and no snapshot holds
it.  A singular field given twice is refused as Caffe's TextFormat::Parse refuses it."""
from __future__ import annotations

import math

import pytest
import torch

from posenet_euler import get_solver
from posenet_euler.errors import SolverError

from reliability_utils import cli_cases, error_line, golden_solver
from tree_hash import tree_hashes

SOLVER = "sgd_step.solver.prototxt"
NET = "solver_net.prototxt"

# (file, text to replace, replacement, what the one line must name)
CASES = [
    (SOLVER, "gamma: 0.5", "gamma: nan", "gamma is nan"),
    (SOLVER, "base_lr: 0.01", "base_lr: nan", "base_lr is nan"),
    (SOLVER, "momentum: 0.9", "momentum: inf", "momentum is inf"),
    (SOLVER, "weight_decay: 0.005", "weight_decay: -inf", "weight_decay is -inf"),
    (SOLVER, 'type: "SGD"', 'type: "AdaDelta" delta: nan', "delta is nan"),
    (SOLVER, "max_iter: 6", "max_iter: 6 clip_gradients: nan", "clip_gradients is nan"),
    (SOLVER, "max_iter: 6", "max_iter: 6 power: inf", "power is inf"),
    (NET, "param { lr_mult: 2 decay_mult: 0 }\n  convolution_param",
     "param { lr_mult: inf decay_mult: 0 }\n  convolution_param",
     "layer 'conv1': param[1].lr_mult is inf"),
    (NET, 'top: "ip1" param { lr_mult: 1 decay_mult: 1 }',
     'top: "ip1" param { lr_mult: 1 decay_mult: nan }', "layer 'ip1': param[0].decay_mult is nan"),
    (NET, 'top: "loss_xyz" loss_weight: 1', 'top: "loss_xyz" loss_weight: inf',
     "layer 'loss_xyz': loss_weight[0] is inf"),
    (NET, "std: 0.3", "std: nan", "layer 'ip2': inner_product_param.weight_filler.std is nan"),
    (NET, "value: 0.1 } } }\nlayer { name: \"relu1\"", "value: -inf } } }\nlayer { name: \"relu1\"",
     "layer 'conv1': convolution_param.bias_filler.value is -inf"),
]


@pytest.fixture
def case(tmp_path, golden_dir):
    golden_solver(tmp_path, golden_dir)
    return tmp_path


def test_non_finite_fields_are_refused_when_read(case):
    # Each case in its own folder, none in the working directory (a solver's net path is looked
    # up in the working directory first, as Caffe does).
    originals = {name: (case / name).read_text() for name in (SOLVER, NET)}
    data = {name: (case / name).read_bytes() for name in ("solver_data.h5", "solver_data_list.txt")}
    for name in (*originals, *data):
        (case / name).unlink()
    argvs = []
    for i, (name, old, new, _) in enumerate(CASES):
        assert old in originals[name], old
        sub = case / f"c{i}"
        sub.mkdir()
        for other, text in originals.items():
            (sub / other).write_text(text.replace(old, new, 1) if other == name else text)
        for other, raw in data.items():
            (sub / other).write_bytes(raw)
        argvs.append(["train", "--solver", f"c{i}/{SOLVER}"])
    before = tree_hashes(case)
    results = cli_cases([argv for argv in argvs], case)
    for (name, _, _, named), r in zip(CASES, results):
        line = error_line(r)
        assert named in line and "must be a finite number" in line, line
        assert name in line, line
    assert tree_hashes(case) == before       # no snapshot, no lock, nothing else written


def test_a_parameter_that_becomes_non_finite_stops_before_any_snapshot(case):
    # 3e38 * lr_mult 2 overflows float32 in the first update of conv1's bias (a finite loss).
    (case / SOLVER).write_text((case / SOLVER).read_text().replace("base_lr: 0.01",
                                                                   "base_lr: 3e38")
                               + "snapshot: 1\n")
    before = tree_hashes(case)
    (r,) = cli_cases([["train", "--solver", SOLVER]], case)
    line = error_line(r)
    assert ("Iteration 0: layer 'conv1' blob 1 holds 4 non-finite value(s) of 4 after the "
            "update") in line and "no snapshot was written" in line, line
    assert tree_hashes(case) == before


def test_snapshot_refuses_non_finite_weights(case, monkeypatch, logbuf):
    monkeypatch.chdir(case)
    s = get_solver(case / SOLVER)
    s.step(1)
    with torch.no_grad():
        s.net.params["ip1"][0][0, 0] = math.nan
    before = tree_hashes(case)
    with pytest.raises(SolverError, match=r"layer 'ip1' blob 0 holds 1 non-finite value\(s\)"):
        s.snapshot()
    assert tree_hashes(case) == before


def test_a_singular_field_given_twice_is_refused(case):
    net = case / NET
    net.write_text(net.read_text().replace("num_output: 8", "num_output: 8 num_output: 5"))
    before = tree_hashes(case)
    (r,) = cli_cases([["train", "--solver", SOLVER]], case)
    line = error_line(r)
    assert f"{NET}:8:51:" in line and 'should not have multiple "num_output" fields' in line, line
    assert tree_hashes(case) == before


_IP = ('layer { name: "in" type: "Input" top: "x" input_param { shape { dim: 1 dim: 3 } } }\n'
       'layer { name: "fc" type: "InnerProduct" bottom: "x" top: "y" '
       'inner_product_param { num_output: 2 weight_filler { type: "gaussian" } } BLOBS }')
_W = "blobs { shape { dim: 2 dim: 3 } data: [1, 2, 3, 4, 5, 6] }"
_B = "blobs { shape { dim: 2 } data: [7, 8] }"


def test_prototxt_blobs_are_the_initial_parameters():
    import numpy as np
    from posenet_euler import Net
    net = Net(_IP.replace("BLOBS", _W + " " + _B), phase="TEST")
    y = net.forward(x=torch.ones(1, 3))["y"]
    assert y.detach().numpy().tolist() == [[13.0, 23.0]]     # [1+2+3+7, 4+5+6+8]
    legacy = "blobs { num: 1 channels: 1 height: 2 width: 3 data: [1, 2, 3, 4, 5, 6] }"
    net = Net(_IP.replace("BLOBS", legacy + " " + _B), phase="TEST")
    assert np.array_equal(net.params["fc"][0].detach().numpy(), [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize("blobs, words", [
    ("blobs { shape { dim: 3 dim: 2 } data: [1, 2, 3, 4, 5, 6] } " + _B,
     "blobs { } 0 has shape (3, 2), the layer's parameter 0 is (2, 3)"),
    (_W, "the prototxt gives 1 blobs { } but the layer has 2 parameter blobs"),
    ("blobs { shape { dim: 2 dim: 3 } data: [1, 2] } " + _B,
     "blobs { } 0: shape (2, 3) holds 6 values but data has 2"),
    (_W + " blobs { shape { dim: 2 } data: [7, nan] }", "blobs { } 1 holds NaN or infinite values"),
])
def test_prototxt_blobs_that_do_not_fit_name_the_layer(blobs, words):
    from posenet_euler import Net
    from posenet_euler.errors import NetError
    with pytest.raises(NetError) as exc:
        Net(_IP.replace("BLOBS", blobs), phase="TEST")
    assert str(exc.value) == f"layer 'fc' (type InnerProduct): {words}"
