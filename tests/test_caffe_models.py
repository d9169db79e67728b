"""caffe_models/ as shipped: every train_val reads the LMDB that ``make lmdb`` / ``posenet-euler
run`` writes for its label layout, trains through ``posenet-euler train`` with its own Data
layers, and both paper nets learn with their shipped solvers (PoseNet's AdaGrad)."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from posenet_euler import log
from posenet_euler.caffe.io import read_net_param, read_solver_param
from posenet_euler.cli import main
from posenet_euler.data.fixtures import make_7scenes, write_pose
from posenet_euler.paper.experiment import ensure_lmdb, lmdb_dir, model_spec
from posenet_euler.paper.net_edits import retarget_data
from posenet_euler.pose import geometry
from posenet_euler.solver import get_solver

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "caffe_models"
PAPER_NETS = ("posenet_euler", "posenet_quaternion")
TRAIN_VAL_MODELS = ("posenet_euler", "posenet_quaternion", "posenet_euler_small",
                    "posenet_quaternion_small")
# (model folder, solver file): every shipped solver and so every shipped train_val.
SHIPPED = [(m, "solver.prototxt") for m in TRAIN_VAL_MODELS] + [
    ("posenet_original", "solver_posenet.prototxt")]


def _data_layers(path):
    return [lp for lp in read_net_param(path).layer if lp.type == "Data"]


def _scene(root: Path, train=6, test=2, seed=0) -> Path:
    """A tiny 7-Scenes-layout 'synthetic' scene whose poses lie near one pose (as the synthetic
    hall's do: a few metres and degrees around a mean far from zero), so a net learns it fast."""
    scene = make_7scenes(root / "7scenes" / "synthetic", train=((1, train),), test=((2, test),),
                         size=(64, 48), seed=seed)
    rng = np.random.default_rng(seed)
    for pose in sorted(scene.glob("seq-*/frame-*.pose.txt")):
        T = np.eye(4)
        angles = np.array([-90.0, 0.0, -90.0]) + rng.uniform(-5, 5, 3)
        T[:3, :3] = geometry.euler_to_matrix(angles)
        T[:3, 3] = np.array([4.0, -2.0, 1.5]) + rng.uniform(-0.5, 0.5, 3)
        write_pose(pose, T)
    return scene


# -- every shipped train_val reads the LMDB of its label layout ------------------------------------

@pytest.mark.parametrize("model, solver", SHIPPED)
def test_data_layers_name_the_lmdb_built_for_their_labels(model, solver):
    """posenet_quaternion used to read the 6-float Euler LMDB: its EuclideanLoss then failed on
    'cls1_fc_rot' (N, 4) against 'label_rot' (N, 3)."""
    net = read_solver_param(MODELS / model / solver).net
    spec = model_spec(model) if (MODELS / model / "model.json").is_file() else \
        model_spec("posenet_quaternion")   # PoseNet's own net: 7-float labels, 455x256
    db = lmdb_dir("data", "synthetic", spec)
    layers = _data_layers(REPO / net)
    assert len(layers) == 2
    for lp in layers:
        split = "train" if lp.include[0].phase == 0 else "test"
        assert lp.data_param.source == f"{db}/{split}_lmdb"
        assert lp.transform_param.mean_file == f"{db}/mean.binaryproto"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A working directory as a user's: caffe_models/ (the repository's, unchanged, through a
    link), data/lmdb/ built as ``make lmdb SCENE=synthetic`` builds it (both label layouts,
    455x256) and the small nets' 85x64 LMDBs as ``posenet-euler run`` builds them."""
    root = tmp_path_factory.mktemp("user")
    (root / "caffe_models").symlink_to(MODELS, target_is_directory=True)
    data = root / "data"
    _scene(data, train=6, test=2)
    for layout, out in (("euler", "synthetic"), ("quaternion", "synthetic_quaternion")):
        # The Makefile's `lmdb` target, word for word but for --workers / --quiet.
        assert main(["lmdb", "synthetic", "--data", str(data), "--layout", layout, "--out",
                     str(data / "lmdb" / out), "--workers", "1", "--quiet"]) == 0
    for model in ("posenet_euler_small", "posenet_quaternion_small"):
        ensure_lmdb("synthetic", model_spec(model), data, workers=1)
    return root


@pytest.mark.slow
@pytest.mark.parametrize("model, solver", SHIPPED)
def test_shipped_solver_trains_with_its_own_data_layers(workdir, model, solver, monkeypatch,
                                                        logbuf):
    """``posenet-euler train --solver caffe_models/<model>/<solver>`` from the working
    directory, as shipped (batch 64 at 224 for the GoogLeNets: the costliest test here), then
    Caffe's ``test`` of the snapshot it wrote, through the train_val's TEST Data layer."""
    monkeypatch.chdir(workdir)
    rel = f"caffe_models/{model}/{solver}"
    prefix = read_solver_param(MODELS / model / solver).snapshot_prefix
    # As in Caffe, the snapshot folder must exist (the model card's command makes it).
    (workdir / prefix).parent.mkdir(parents=True, exist_ok=True)
    # PoseNet's released solver says solver_mode: GPU; on a machine without CUDA that is refused,
    # as Caffe refuses it, until the user says CPU (tests/test_reliability_setup.py).
    param = read_solver_param(MODELS / model / solver)
    cpu = (["--cpu-procs", "1"] if param.HasField("solver_mode") and param.solver_mode == param.GPU
           and not torch.cuda.is_available() else [])
    assert main(["train", "--solver", rel, "--iterations", "1", *cpu]) == 0
    text = logbuf.getvalue()
    assert "Optimization Done." in text
    losses = [float(v) for v in
              re.findall(r"Train net output #\d+: \S+ = ([-+0-9.eEnaif]+)", text)]
    assert losses and all(math.isfinite(v) for v in losses), text[-2000:]
    weights = f"{prefix}_iter_1.caffemodel"
    assert (workdir / weights).is_file()
    train_val = read_solver_param(MODELS / model / solver).net
    logbuf.seek(0)
    logbuf.truncate()
    assert main(["test", "--model", train_val, "--weights", weights, "--iterations", "1"]) == 0
    scores = re.findall(r"\] Batch 0, ([\w/]+) = ([-+0-9.eEnaif]+)", logbuf.getvalue())
    names = {name.rsplit("/", 1)[-1] for name, _ in scores}   # PoseNet's: loss3/loss3_wpqr
    assert "loss3_xyz" in names and names & {"loss3_rot", "loss3_wpqr"}, logbuf.getvalue()[-2000:]
    assert all(math.isfinite(float(v)) for _, v in scores)


# -- both paper nets learn with their shipped solvers ---------------------------------------------

@pytest.fixture(scope="module")
def tiny_lmdbs(tmp_path_factory):
    data = tmp_path_factory.mktemp("paper") / "data"
    _scene(data, train=4, test=2, seed=1)
    return {m: ensure_lmdb("synthetic", model_spec(m), data, workers=1) for m in PAPER_NETS}


@pytest.mark.slow
@pytest.mark.parametrize("model", PAPER_NETS)
def test_paper_net_learns_with_its_shipped_solver(tiny_lmdbs, model, logbuf):
    """The full GoogLeNet at batch 2, from random init, 10 iterations of the shipped solver
    (every setting as shipped but the batch and the data): every loss finite, the last below
    half the first.  With solver_sgd.prototxt the same run is NaN by iteration 2
    (experiments/solver_readings.md)."""
    param = read_solver_param(MODELS / model / "solver.prototxt")
    net = read_net_param(MODELS / model / "train_val.prototxt")
    db = tiny_lmdbs[model]
    retarget_data(net, str(db / "train_lmdb"), str(db / "test_lmdb"), str(db / "mean.binaryproto"),
                  batch_size=(2, None))
    param.ClearField("net")
    param.net_param.CopyFrom(net)
    del param.test_iter[:]
    param.test_interval, param.snapshot, param.snapshot_after_train = 0, 0, False
    solver = get_solver(param)
    losses = []
    for _ in range(10):
        solver.step(1)
        losses.append(solver.smoothed_loss)      # average_loss 1: that iteration's loss
    log.info(f"{model}: losses {losses}")
    assert param.type == "AdaGrad"
    assert all(math.isfinite(v) for v in losses), losses
    assert losses[-1] < 0.5 * losses[0], losses


def test_testing_during_training_changes_no_weight(workdir):
    """The paper nets' solvers test every 1000 iterations where PoseNet's file never tests; that
    is harmless only if a test draws nothing the training uses (random crops, dropout masks)."""
    model = "posenet_euler_small"
    db = workdir / lmdb_dir("data", "synthetic", model_spec(model))

    def weights(test_interval):
        param = read_solver_param(MODELS / model / "solver.prototxt")
        net = read_net_param(MODELS / model / "train_val.prototxt")
        retarget_data(net, str(db / "train_lmdb"), str(db / "test_lmdb"),
                      str(db / "mean.binaryproto"), batch_size=(4, 2))
        param.ClearField("net")
        param.net_param.CopyFrom(net)
        param.snapshot, param.snapshot_after_train = 0, False
        param.test_interval, param.test_initialization = test_interval, True
        del param.test_iter[:]
        if test_interval:
            param.test_iter.append(2)
        solver = get_solver(param)
        solver.step(5)
        return [p.detach().clone() for p in solver.params]

    tested, untested = weights(2), weights(0)
    assert all(bool((a == b).all()) for a, b in zip(tested, untested))
