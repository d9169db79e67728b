"""Messages that named the wrong thing: an empty path flag (``--weights ""`` said ".: is a
directory", or trained from scratch), ``eval --mean /dev/zero`` ("no such file"), ``--layout
euler,euler`` (blamed --out), ``eval`` with an output folder it cannot write (found after every
frame), and ``make train "SCENE=my scene"`` (the unquoted Makefile variable split the scene)."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from posenet_euler.errors import ConfigError
from posenet_euler.paper.evaluate import find_mean
from posenet_euler.paper.experiment import resume_command

from reliability_utils import ROOT, cli_cases, error_line, golden_solver
from tree_hash import tree_hashes


def test_empty_path_flags_are_named(tmp_path, golden_dir):
    golden_solver(tmp_path, golden_dir)
    before = tree_hashes(tmp_path)
    cases = [["train", "--solver", "sgd_step.solver.prototxt", "--weights", ""],
             ["test", "--model", "solver_net.prototxt", "--weights", ""],
             ["train", "--solver", ""],
             ["lmdb", "", "--out", "x"],
             ["eval", "--model", "m", "--weights", "w", "--lmdb", "l", "--mean", ""]]
    want = ["train: error: --weights is an empty string; give a path",
            "test: error: --weights is an empty string; give a path",
            "train: error: --solver is an empty string; give a path",
            "lmdb: error: SCENE is an empty string; give a path",
            "eval: error: --mean is an empty string; give a path"]
    for r, words in zip(cli_cases(cases, tmp_path), want):
        assert words in error_line(r)
    assert tree_hashes(tmp_path) == before        # nothing trained, nothing written


@pytest.mark.parametrize("path, words", [
    ("/dev/zero", "/dev/zero: is a character device, not a regular file; expected a mean file"),
    ("/", "/: is a directory, expected a mean file"),
    ("/nonexistent/mean.binaryproto", "/nonexistent/mean.binaryproto: no such mean file"),
])
def test_eval_mean_that_is_not_a_file_says_what_it_is(path, words):
    with pytest.raises(ConfigError) as exc:
        find_mean("lmdb", None, path)
    assert str(exc.value) == words


def test_layout_twice_names_the_layout_not_out(tmp_path):
    (r,) = cli_cases([["lmdb", "x", "--layout", "euler,euler"]], tmp_path)
    err = r["stderr"]
    assert r["rc"] == 2 and "--out" not in err.splitlines()[-1]
    assert "argument --layout: 'euler,euler' names euler more than once; give each label layout " \
           "once" in err


def test_eval_checks_its_output_folder_before_evaluating(tmp_path):
    (tmp_path / "afile").write_text("x")
    before = tree_hashes(tmp_path)
    # model, weights and LMDB do not exist: the output folder is what is checked first.
    (r,) = cli_cases([["eval", "--model", "m.prototxt", "--weights", "w.caffemodel", "--lmdb",
                       "nolmdb", "--out", "afile/results"]], tmp_path)
    assert "afile/results: cannot create the output folder: afile is not a folder; nothing was written" in \
        error_line(r)
    assert tree_hashes(tmp_path) == before


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_makefile_quotes_its_variables():
    out = subprocess.run(["make", "-n", "-C", str(ROOT), "train", "SCENE=my scene",
                          "WEIGHTS=my w.caffemodel", "GPU=0", "ITERS=5", "STAMP=Makefile"],
                         capture_output=True, text=True, timeout=60).stdout
    line = " ".join(out.replace("\\\n", " ").split())
    assert ('run "my scene" --model "posenet_euler" --data "data" --runs "runs" --gpu "0" '
            '--iterations "5" --weights "my w.caffemodel"') in line, out


def test_resume_command_quotes_what_it_prints(monkeypatch):
    from posenet_euler.paper import experiment
    monkeypatch.setattr(experiment, "run_by_make", lambda target: False)
    assert resume_command("my scene", "posenet_euler", runs="r s") == \
        "posenet-euler run 'my scene' --model posenet_euler --runs 'r s' --resume"
    monkeypatch.setattr(experiment, "run_by_make", lambda target: target == "train")
    assert resume_command("my scene", "posenet_euler") == \
        "make train SCENE='my scene' MODEL=posenet_euler RESUME=1"
