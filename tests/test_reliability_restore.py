"""Reliability of resuming: a solverstate or .resume.json that parses but holds impossible values
(a negative iteration, history blobs of the wrong size or holding NaN, random generator states of
the wrong size or type, negative batch counts) is one SolverError naming the file and the value,
and the solver is left exactly as it was (iteration, weights, history)."""
from __future__ import annotations

import base64
import copy
import json

import numpy as np
import pytest
import torch

from posenet_euler import get_solver
from posenet_euler.caffe.io import array_to_blob, read_solverstate, write_solverstate
from posenet_euler.errors import SolverError

from reliability_utils import cli_cases, error_line, golden_solver, snap  # noqa: F401 (fixture)


def _fresh(case):
    s = get_solver(case / "sgd_step.solver.prototxt")
    return s, [p.detach().clone() for p in s.params], [h.clone() for h in s.history]


def _unchanged(s, params, history):
    assert s.iter == 0 and s.current_step == 0
    assert all(torch.equal(a, b) for a, b in zip(params, s.params))
    assert all(torch.equal(a, b) for a, b in zip(history, s.history))


def _state_edit(path, how):
    st = read_solverstate(path)
    if how == "negative_iter":
        st.iter = -3
    elif how == "negative_step":
        st.current_step = -1
    elif how == "nan_history":
        st.history[1].data[0] = float("nan")
    elif how == "short_history":           # a consistent blob, of another parameter's size
        st.history[2].CopyFrom(array_to_blob(np.zeros((8, 63), np.float32)))
    write_solverstate(path, st)


STATE_CASES = {
    "negative_iter": "iteration -3 is impossible",
    "negative_step": "current_step -1 is impossible for lr policy 'step'",
    "nan_history": "history blob 1 holds 1 non-finite value(s)",
    "short_history": "history blob 2 has 504 values, the parameter it belongs to has shape (8, 64)",
}


@pytest.mark.parametrize("how", list(STATE_CASES))
def test_impossible_solverstate_values(snap, how):
    case, path = snap
    _state_edit(path, how)
    s, params, history = _fresh(case)
    with pytest.raises(SolverError) as exc:
        s.restore(path)
    assert str(exc.value).startswith(f"{path}: ") and STATE_CASES[how] in str(exc.value)
    _unchanged(s, params, history)


def _b64(n):
    return base64.b64encode(bytes(n)).decode()


RESUME_CASES = {
    "iter_text": (lambda d: d.update(iter="2"), "is for iteration '2' but the solver state for 2"),
    "iter_other": (lambda d: d.update(iter=5), "is for iteration 5 but"),
    "forwards_negative": (lambda d: d["forwards"].__setitem__(0, -4), "forwards[0] is -4"),
    "forwards_text": (lambda d: d.update(forwards="many"), "'forwards' should be a list"),
    "world_size_zero": (lambda d: d.update(world_size=0), "world_size is 0"),
    "torch_short": (lambda d: d["rng"].update(torch=_b64(100)),
                    "rng.torch holds 100 bytes; a generator state has 5056"),
    "torch_number": (lambda d: d["rng"].update(torch=42),
                     "rng.torch should be a base64 string, is int"),
    "torch_not_base64": (lambda d: d["rng"].update(torch="@@@@"), "rng.torch is not valid base64"),
    "numpy_keys": (lambda d: d["rng"]["numpy"].__setitem__(1, _b64(12)),
                   "rng.numpy keys holds 12 bytes"),
    "numpy_pos": (lambda d: d["rng"]["numpy"].__setitem__(2, 999),
                  "rng.numpy position is 999; it should be an integer 0..624"),
    "numpy_kind": (lambda d: d["rng"]["numpy"].__setitem__(0, "PCG64"), "rng.numpy should be"),
    "net_ctx": (lambda d: d["rng"]["nets"][0].update(ctx=_b64(8)), "rng.nets[0].ctx holds 8 bytes"),
    "nets_text": (lambda d: d["rng"].update(nets={"a": 1}), "rng.nets should be a list"),
    "rank_rng": (lambda d: d.update(world_size=2, rank_rng=[d["rng"]]),
                 "rank_rng should hold 2 generator sets"),
}


@pytest.mark.parametrize("how", list(RESUME_CASES))
def test_impossible_resume_values(snap, how):
    case, path = snap
    resume = case / "sgd_step_iter_2.resume.json"
    data = json.loads(resume.read_text())
    edit, words = RESUME_CASES[how]
    edit(data)
    resume.write_text(json.dumps(data))
    s, params, history = _fresh(case)
    with pytest.raises(SolverError) as exc:
        s.restore(path)
    assert str(exc.value).startswith(resume.name) and words in str(exc.value), str(exc.value)
    assert "\n" not in str(exc.value)
    _unchanged(s, params, history)


def test_a_layer_generator_of_a_missing_device_is_dropped_with_a_warning(snap, logbuf):
    """A snapshot of a GPU run resumed on a CPU-only machine: the CUDA generator of a layer is
    named in a warning and the resume goes on (before, torch raised from inside restore_rng)."""
    if torch.cuda.is_available():
        pytest.skip("needs a machine without CUDA")
    case, path = snap
    resume = case / "sgd_step_iter_2.resume.json"
    data = json.loads(resume.read_text())
    data["rng"]["nets"][0]["layers"]["data"] = {"_generators[cuda:0]": _b64(16)}
    resume.write_text(json.dumps(data))
    s, _, _ = _fresh(case)
    s.restore(path)
    assert s.iter == 2
    assert "layer 'data' generator '_generators[cuda:0]' is for cuda:0, which this machine " \
           "lacks; it starts afresh" in logbuf.getvalue()


def test_cli_resume_from_impossible_state_exits_2(snap):
    case, path = snap
    _state_edit(path, "negative_iter")
    before = {p.name: p.read_bytes() for p in case.glob("sgd_step_iter_*")}
    (r,) = cli_cases([["train", "--solver", "sgd_step.solver.prototxt", "--snapshot", path]], case)
    assert f"{path}: iteration -3 is impossible" in error_line(r)
    assert {p.name: p.read_bytes() for p in case.glob("sgd_step_iter_*")} == before
