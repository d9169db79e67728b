"""Reliability: truncated, bit-flipped and empty model/state/mean files and bad LMDBs give a
PosenetEulerError naming the file or key, and nothing is half-loaded into the net."""
from __future__ import annotations

import io
import shutil
from pathlib import Path

import lmdb
import numpy as np
import pytest
import torch

import posenet_euler
from posenet_euler import get_solver, log
from posenet_euler.caffe import caffe_pb2
from posenet_euler.caffe.io import (read_binaryproto, read_caffemodel, read_solverstate,
                                    write_binaryproto)
from posenet_euler.errors import PosenetEulerError

SOLVERS = ("sgd_step.solver.prototxt", "solver_net.prototxt", "solver_data.h5",
           "solver_data_list.txt", "sgd_step_iter_3.caffemodel", "sgd_step_iter_3.solverstate",
           "sgd_step_hdf5_iter_3.caffemodel.h5", "sgd_step_hdf5_iter_3.solverstate.h5",
           "sgd_step_hdf5.solver.prototxt")


@pytest.fixture(autouse=True)
def _quiet():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    log.set_stream(io.StringIO())
    yield
    log.set_stream(None)
    torch.set_num_threads(n)


@pytest.fixture
def case(tmp_path, golden_dir):
    for name in SOLVERS:
        shutil.copy(Path(golden_dir) / "solvers" / name, tmp_path / name)
    write_binaryproto(tmp_path / "mean.binaryproto", np.arange(24, dtype=np.float32).reshape(1, 2, 3, 4))
    return tmp_path


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "empty":
        data = b""
    elif how == "truncated":
        data = data[: len(data) // 2]
    elif how == "truncated_tail":
        data = data[:-7]
    elif how == "bitflip":
        b = bytearray(data)
        # Flip bits in the first bytes (tags and lengths): values alone can flip silently.
        for i in (0, 1, 2, 5, 9):
            if i < len(b):
                b[i] ^= 0xA5
        data = bytes(b)
    elif how == "garbage":
        data = bytes(np.random.default_rng(0).integers(0, 256, 200, dtype=np.uint8))
    path.write_bytes(data)


def _params(net):
    return [p.detach().clone() for p in net.learnable_params()]


HOWS = ("empty", "truncated", "truncated_tail", "bitflip", "garbage")


@pytest.mark.parametrize("how", HOWS)
@pytest.mark.parametrize("name", ["sgd_step_iter_3.caffemodel", "sgd_step_hdf5_iter_3.caffemodel.h5"])
def test_damaged_caffemodel_names_file_and_loads_nothing(case, name, how):
    path = case / name
    _damage(path, how)
    net = posenet_euler.Net(str(case / "solver_net.prototxt"), phase="TRAIN", root=case)
    before = _params(net)
    with pytest.raises(PosenetEulerError, match=name.replace(".", r"\.")):
        read_caffemodel(path)
    with pytest.raises(PosenetEulerError, match=name.replace(".", r"\.")):
        net.copy_from(path)
    for a, b in zip(before, _params(net)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("how", HOWS)
def test_damaged_binaryproto_names_file(case, how):
    path = case / "mean.binaryproto"
    _damage(path, how)
    with pytest.raises(PosenetEulerError, match=r"mean\.binaryproto"):
        read_binaryproto(path)


@pytest.mark.parametrize("how", HOWS)
@pytest.mark.parametrize("state, solver", [
    ("sgd_step_iter_3.solverstate", "sgd_step.solver.prototxt"),
    ("sgd_step_hdf5_iter_3.solverstate.h5", "sgd_step_hdf5.solver.prototxt"),
])
def test_damaged_solverstate_names_file(case, monkeypatch, state, solver, how):
    monkeypatch.chdir(case)
    path = case / state
    _damage(path, how)
    with pytest.raises(PosenetEulerError, match=state.replace(".", r"\.")):
        read_solverstate(path)
    s = get_solver(case / solver)
    before = _params(s.net)
    with pytest.raises(PosenetEulerError, match=state.replace(".", r"\.")):
        s.restore(path)
    assert s.iter == 0
    for a, b in zip(before, _params(s.net)):
        assert torch.equal(a, b)


def test_restore_with_damaged_learned_net_names_the_model(case, monkeypatch):
    monkeypatch.chdir(case)
    _damage(case / "sgd_step_iter_3.caffemodel", "truncated")
    s = get_solver(case / "sgd_step.solver.prototxt")
    before = _params(s.net)
    with pytest.raises(PosenetEulerError, match=r"sgd_step_iter_3\.caffemodel"):
        s.restore(case / "sgd_step_iter_3.solverstate")
    for a, b in zip(before, _params(s.net)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("what", ["directory", "missing"])
def test_directory_or_missing_file(case, what):
    path = case / "x.caffemodel"
    if what == "directory":
        path.mkdir()
    for fn in (read_caffemodel, read_solverstate, read_binaryproto):
        with pytest.raises(PosenetEulerError, match=r"x\.caffemodel"):
            fn(path)


# -- LMDB ----------------------------------------------------------------------------------------
DATA_NET = """layer {{ name: "data" type: "Data" top: "data" top: "label"
  data_param {{ source: "{src}" batch_size: 2 backend: LMDB }} }}
layer {{ name: "slice_label" type: "Slice" bottom: "label" top: "xyz" top: "rot"
  slice_param {{ axis: 1 slice_point: 3 }} }}
layer {{ name: "ip" type: "InnerProduct" bottom: "data" top: "pred_rot"
  inner_product_param {{ num_output: 3 }} }}
layer {{ name: "loss_rot" type: "EuclideanLoss" bottom: "pred_rot" bottom: "rot" top: "loss" }}
layer {{ name: "s" type: "Silence" bottom: "xyz" }}
"""


def _datum(c=3, h=4, w=5, labels=6, data=None):
    d = caffe_pb2.Datum(channels=c, height=h, width=w)
    d.data = data if data is not None else bytes(range(c * h * w))
    d.float_data.extend(float(i) for i in range(labels))
    return d.SerializeToString()


def _write_lmdb(path: Path, values: list[bytes]) -> Path:
    env = lmdb.open(str(path), map_size=1 << 22)
    with env.begin(write=True) as txn:
        for i, v in enumerate(values):
            txn.put(f"{i:08d}".encode(), v)
    env.close()
    return path


def _build_and_forward(path: Path):
    net = posenet_euler.Net(DATA_NET.format(src=path), phase="TRAIN")
    try:
        for _ in range(3):
            net.forward()
    finally:
        for layer in net.layers:
            close = getattr(layer, "close", None)
            if callable(close):
                close()


@pytest.mark.parametrize("values, match", [
    ([_datum(), b"\xff\xfe garbage not a datum", _datum()], r"00000001"),
    ([_datum(), _datum(data=bytes(10)), _datum()], r"00000001"),
    ([], r"empty|no record|no data|0 record"),
    ([_datum(labels=7)] * 3, r"rot"),
    ([_datum(), _datum(labels=4), _datum()], r"00000001|label"),
])
def test_bad_lmdb_names_key_or_blob(tmp_path, values, match):
    path = _write_lmdb(tmp_path / "db", values)
    with pytest.raises(PosenetEulerError, match=match) as e:
        _build_and_forward(path)
