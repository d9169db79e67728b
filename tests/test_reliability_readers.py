"""Reliability of the readers: FIFOs, devices, directories and files far larger than their format
allows are refused before anything reads them (no hang, no unbounded read); HDF5 models and
solver states take no bytes from other files (external links, external storage, virtual
datasets) and allocate nothing the file does not hold; nothing is loaded into the net."""
from __future__ import annotations

import os
import signal
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import posenet_euler
from posenet_euler.caffe.io import (read_binaryproto, read_caffemodel, read_prototxt,
                                    read_solverstate)
from posenet_euler.errors import ModelFileError, PosenetEulerError
from posenet_euler.solver.snapshot_files import read_resume

from reliability_utils import cli_cases, error_line, golden_solver


@pytest.fixture
def alarm():
    """A reader that blocks (a FIFO opened for reading) fails the test instead of hanging it."""
    def ring(*_):
        raise TimeoutError("the reader blocked")
    old = signal.signal(signal.SIGALRM, ring)
    signal.alarm(20)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


READERS = {
    "caffemodel": read_caffemodel,
    "solverstate": read_solverstate,
    "binaryproto": read_binaryproto,
    "prototxt": read_prototxt,
    "resume": read_resume,
}


def _special(tmp: Path, kind: str, name: str) -> Path:
    path = tmp / name
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "directory":
        path.mkdir()
    elif kind == "device":
        path.symlink_to("/dev/zero")
    elif kind == "huge":
        with open(path, "wb") as fh:          # sparse: costs no disk
            fh.truncate((1 << 31) + 16)
    return path


KIND_WORDS = {"fifo": "is a FIFO (named pipe), not a regular file",
              "directory": "is a directory",
              "device": "is a character device, not a regular file",
              "huge": "2.0 GiB is more than a"}


@pytest.mark.parametrize("kind", list(KIND_WORDS))
@pytest.mark.parametrize("what", list(READERS))
def test_not_regular_or_oversized_inputs_are_refused(tmp_path, alarm, what, kind):
    path = _special(tmp_path, kind, f"x.{what}")
    with pytest.raises(PosenetEulerError) as exc:
        READERS[what](path)
    msg = str(exc.value)
    assert str(path) in msg and KIND_WORDS[kind] in msg and "\n" not in msg, msg


def test_prototxt_limit_is_far_above_any_net(tmp_path):
    big = tmp_path / "big.prototxt"
    with open(big, "wb") as fh:
        fh.truncate((256 << 20) + 1)
    with pytest.raises(PosenetEulerError, match=r"big\.prototxt: 256\.0 MiB is more than a "
                                                r"prototxt file can hold \(256\.0 MiB at most\)"):
        read_prototxt(big)


# -- HDF5: nothing from other files, nothing unbounded ---------------------------------------------
def _h5_model(path: Path, how: str, other: Path) -> None:
    """A caffemodel.h5 of the golden solver net whose layer ip2 is made unsafe in way ``how``."""
    with h5py.File(other, "w") as f:
        f["x/0"] = np.zeros((6, 8), np.float32)
        f["x/1"] = np.zeros(6, np.float32)
    with h5py.File(path, "w") as f:
        f["data/ip1/0"] = np.ones((8, 16), np.float32)
        f["data/ip1/1"] = np.ones(8, np.float32)
        if how == "external_link":
            f["data/ip2"] = h5py.ExternalLink(str(other), "/x")
        elif how == "soft_link":
            f["data/ip2"] = h5py.SoftLink("/data/ip1")
        elif how == "cycle":
            f["data/ip2/loop"] = f["data"]
        elif how == "external_storage":
            raw = other.with_suffix(".raw")
            raw.write_bytes(np.zeros(48, np.float32).tobytes())
            f.create_dataset("data/ip2/0", (6, 8), "f4", external=[(str(raw), 0, 192)])
        elif how == "virtual":
            layout = h5py.VirtualLayout((6, 8), "f4")
            layout[:] = h5py.VirtualSource(str(other), "x/0", (6, 8))
            f.create_group("data/ip2").create_virtual_dataset("0", layout)
        elif how == "huge_fill":       # 4 GiB of fill values that the file does not hold
            f.create_dataset("data/ip2/0", (1 << 30,), "f4", chunks=(1 << 16,))
        elif how == "over_int_max":
            f.create_dataset("data/ip2/0", (1 << 31,), "u1", chunks=(1 << 16,))


H5_CASES = {"external_link": "is an external link to", "soft_link": "is a soft link",
            "cycle": "links back to a group already read (a cycle)",
            "external_storage": "stored in an external raw file",
            "virtual": "a virtual dataset", "huge_fill": "declares 4294967296 bytes but the file",
            "over_int_max": "more than a Caffe blob can hold"}


@pytest.mark.parametrize("how", list(H5_CASES))
def test_hdf5_caffemodel_takes_nothing_from_elsewhere(tmp_path, golden_dir, how, logbuf,
                                                      monkeypatch):
    monkeypatch.chdir(tmp_path)
    golden_solver(tmp_path, golden_dir)
    model = tmp_path / "w.caffemodel.h5"
    _h5_model(model, how, tmp_path / "other.h5")
    net = posenet_euler.Net(str(tmp_path / "solver_net.prototxt"), phase="TRAIN")
    before = [p.detach().clone() for p in net.learnable_params()]
    with pytest.raises(ModelFileError) as exc:
        net.copy_from(model)
    assert str(model) in str(exc.value) and H5_CASES[how] in str(exc.value), str(exc.value)
    assert all(torch.equal(a, b) for a, b in zip(before, net.learnable_params()))


@pytest.mark.parametrize("how", ["external_history", "huge_iter", "virtual_history"])
def test_hdf5_solverstate_takes_nothing_from_elsewhere(tmp_path, how):
    other, state = tmp_path / "other.h5", tmp_path / "s.solverstate.h5"
    with h5py.File(other, "w") as f:
        f["h/0"] = np.zeros(4, np.float32)
    with h5py.File(state, "w") as f:
        f["current_step"] = np.array([0], np.int32)
        if how == "huge_iter":
            f.create_dataset("iter", (1 << 30,), "i4", chunks=(1 << 16,))
        else:
            f["iter"] = np.array([3], np.int32)
        if how == "external_history":
            f["history"] = h5py.ExternalLink(str(other), "/h")
        elif how == "virtual_history":
            layout = h5py.VirtualLayout((4,), "f4")
            layout[:] = h5py.VirtualSource(str(other), "h/0", (4,))
            f.create_group("history").create_virtual_dataset("0", layout)
    with pytest.raises(ModelFileError, match=rf"^{state}: .*(external link|declares|virtual)"):
        read_solverstate(state)


# -- the commands, as a user runs them -------------------------------------------------------------
def test_cli_refuses_fifos_devices_and_oversized_files(tmp_path, golden_dir):
    golden_solver(tmp_path, golden_dir, "sgd_step_iter_3.caffemodel")
    fifo = _special(tmp_path, "fifo", "fifo.caffemodel")
    huge = _special(tmp_path, "huge", "huge.caffemodel")
    pfifo = _special(tmp_path, "fifo", "net.prototxt")
    cases = {
        ("test", "--model", "solver_net.prototxt", "--weights", fifo, "--iterations", 1):
            "fifo.caffemodel: is a FIFO (named pipe), not a regular file; expected a caffemodel",
        ("train", "--solver", "sgd_step.solver.prototxt", "--weights", huge, "--iterations", 1):
            "huge.caffemodel: 2.0 GiB is more than a caffemodel file can hold",
        ("time", "--model", pfifo, "--iterations", 1):
            "net.prototxt: is a FIFO (named pipe), not a regular file; expected a prototxt",
        ("test", "--model", "solver_net.prototxt", "--weights", "/dev/zero", "--iterations", 1):
            "/dev/zero: is a character device, not a regular file",
    }
    results = cli_cases(list(cases), tmp_path, timeout=90)
    for (argv, words), r in zip(cases.items(), results):
        assert words in error_line(r), r
    assert sorted(p.name for p in tmp_path.glob("sgd_step_iter_*")) == [
        "sgd_step_iter_3.caffemodel"], "a refused run wrote or removed snapshots"


def test_cli_data_layers_predict_and_plot_log_refuse_fifos(tmp_path, golden_dir):
    """The other readers: HDF5Data sources, ImageData images, predict's images, plot-log's log."""
    import cv2

    from test_reliability_weights import DEPLOY
    from posenet_euler.caffe.io import write_caffemodel

    os.mkfifo(tmp_path / "fifo.h5")
    (tmp_path / "h5_list.txt").write_text("fifo.h5\n")
    (tmp_path / "h5net.prototxt").write_text(
        'layer { name: "d" type: "HDF5Data" top: "data" top: "label" '
        'hdf5_data_param { source: "h5_list.txt" batch_size: 2 } }\n')
    cv2.imwrite(str(tmp_path / "ok.png"), np.zeros((8, 8, 3), np.uint8))
    os.mkfifo(tmp_path / "fifo.png")
    (tmp_path / "img_list.txt").write_text("ok.png 0\nfifo.png 1\n")
    (tmp_path / "imgnet.prototxt").write_text(
        'layer { name: "d" type: "ImageData" top: "data" top: "label" '
        'image_data_param { source: "img_list.txt" batch_size: 2 } }\n')
    (tmp_path / "deploy.prototxt").write_text(DEPLOY)
    write_caffemodel(tmp_path / "w.caffemodel", {
        "ip1": [np.zeros((4, 192), np.float32), np.zeros(4, np.float32)],
        "cls3_fc_xyz": [np.zeros((3, 4), np.float32), np.zeros(3, np.float32)],
        "cls3_fc_euler": [np.zeros((3, 4), np.float32), np.zeros(3, np.float32)]})
    os.mkfifo(tmp_path / "train.log")
    cases = {
        ("time", "--model", "h5net.prototxt", "--iterations", 1): "fifo.h5: is a FIFO",
        ("time", "--model", "imgnet.prototxt", "--iterations", 1): "fifo.png: is a FIFO",
        ("predict", "fifo.png", "--model", "deploy.prototxt", "--weights", "w.caffemodel",
         "--resize", "8x8", "--mean", "/dev/null"): "/dev/null: is a character device",
        ("predict", "fifo.png", "--model", "deploy.prototxt", "--weights", "w.caffemodel",
         "--resize", "8x8"): "fifo.png: is a FIFO",
        ("plot-log", "train.log", "--out", "p.png"): "train.log: is a FIFO",
    }
    for (argv, words), r in zip(cases.items(), cli_cases(list(cases), tmp_path, timeout=90)):
        assert words in error_line(r), (argv, r["stderr"][-500:])


def test_train_with_a_fifo_solver(tmp_path):
    os.mkfifo(tmp_path / "s.prototxt")
    (r,) = cli_cases([["train", "--solver", "s.prototxt"]], tmp_path)
    assert "s.prototxt: is a FIFO (named pipe), not a regular file; expected a solver file" in \
        error_line(r)
