"""What a training needs is checked before iteration 0: a snapshot folder that does not exist
(also with snapshot: 0, for the after-train snapshot), a solver that asks for a GPU this machine
lacks (solver_mode: GPU, device_id: 9; Caffe refuses both; --cpu-procs 1 is the explicit CPU
override).  One line, exit 2, no file written."""
from __future__ import annotations

import pytest
import torch

from reliability_utils import cli_cases, error_line, golden_solver
from tree_hash import tree_hashes

SOLVER = "sgd_step.solver.prototxt"


@pytest.fixture
def case(tmp_path, golden_dir):
    golden_solver(tmp_path, golden_dir)
    return tmp_path


def _variant(case, name, extra, prefix=None):
    text = (case / SOLVER).read_text()
    if prefix:
        text = text.replace('snapshot_prefix: "sgd_step"', f'snapshot_prefix: "{prefix}"')
    (case / name).write_text(text + extra)
    return name


def test_missing_snapshot_folder_is_found_before_training(case):
    cases = [["train", "--solver", _variant(case, "a.prototxt", "", "no/such/s")],
             ["train", "--solver", _variant(case, "b.prototxt", "snapshot: 2\n", "no/such/s")],
             ["train", "--solver", _variant(case, "c.prototxt", "", "a.prototxt/s")]]
    before = tree_hashes(case)
    for r, folder in zip(cli_cases(cases, case), ("no/such", "no/such", "a.prototxt")):
        line = error_line(r)
        assert f"make sure that the folder '{folder}' exists and is writable" in line, line
        assert "Iteration" not in r["stderr"]          # refused before iteration 0
    assert tree_hashes(case) == before


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")
def test_a_solver_asking_for_a_missing_gpu_is_refused(case):
    cases = [["train", "--solver", _variant(case, "gpu.prototxt", "solver_mode: GPU\n")],
             ["train", "--solver", _variant(case, "d9.prototxt", "device_id: 9\n")],
             ["train", "--solver", _variant(case, "gd.prototxt", "solver_mode: GPU device_id: 9\n")]]
    before = tree_hashes(case)
    results = cli_cases(cases, case)
    for r, (name, dev) in zip(results, (("gpu", 0), ("d9", 9), ("gd", 9))):
        line = error_line(r)
        assert (f"{name}.prototxt: solver_mode: GPU, device_id: {dev}, but CUDA is not available "
                f"on this machine (Caffe refuses it too); give --cpu-procs 1") in line, line
    assert tree_hashes(case) == before


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")
def test_cpu_override_and_cpu_mode_train(case):
    cases = [["train", "--solver", _variant(case, "d9.prototxt", "device_id: 9\n"),
              "--cpu-procs", "1", "--iterations", "1"],
             ["train", "--solver", _variant(case, "cpu.prototxt", "solver_mode: CPU device_id: 9\n"),
              "--iterations", "1"]]
    for r in cli_cases(cases, case):
        assert r["rc"] == 0 and "Use CPU." in r["stderr"], r["stderr"][-1500:]


def test_a_negative_device_id_is_refused(case):
    solver = _variant(case, "neg.prototxt", "device_id: -1\n")
    before = tree_hashes(case)
    (r,) = cli_cases([["train", "--solver", solver]], case)
    assert "neg.prototxt: device_id: -1 is not a device (ids are 0, 1, ...)" in error_line(r)
    assert tree_hashes(case) == before
