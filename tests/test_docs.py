"""README.md and docs/ against the committed results files (tools/docs.py, ``make docs``)."""
from __future__ import annotations

import importlib.util
import json
import re
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from posenet_euler.results import Provenance, make_invocation, read_results, write_results

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("docs_tool", REPO / "tools" / "docs.py")
docs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(docs)
needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")


@pytest.mark.parametrize("doc", [d for d in docs.documents() if d.is_file()],
                         ids=lambda d: str(d.relative_to(REPO)))
def test_every_rendered_block_is_what_its_results_file_renders(doc):
    _, changed = docs.render_text(doc.read_text())
    assert changed == [], f"{doc}: run `make docs`; stale blocks: {changed}"


@pytest.mark.parametrize("doc", [d for d in docs.documents() if d.is_file()],
                         ids=lambda d: str(d.relative_to(REPO)))
def test_no_table_of_numbers_outside_a_rendered_block(doc):
    assert docs.unbacked_tables(doc) == []


@needs_make
def test_every_results_file_names_the_command_its_make_target_runs_today():
    assert docs.results_files(), "no document renders from a results file"
    assert docs.stale_commands() == []


def test_every_results_file_has_its_meta():
    for path in docs.results_files():
        meta = read_results(REPO / path)["meta"]
        assert meta["command"] and meta["date"] and meta["load"], path


# --- the checks themselves fail when they should ------------------------------------------------

TABLE = "| scene | error |\n|---|---|\n| fire | 0.32 m |\n"


def _repo(tmp_path, doc_text, meta_command, make_vars):
    (tmp_path / "docs").mkdir(parents=True)
    shutil.copy(REPO / "Makefile", tmp_path / "Makefile")
    (tmp_path / "README.md").write_text(doc_text)
    prov = Provenance(meta_command, {}, {"target": "demo", "vars": make_vars})
    write_results(tmp_path / "experiments" / "demo" / "results.json", {"x": 1}, prov)
    return tmp_path


def test_a_numbers_table_outside_a_block_is_found_and_inside_one_is_not(tmp_path):
    block = ("<!-- results: experiments/demo/results.json render: m:f -->\n" + TABLE
             + "<!-- /results -->\n")
    (tmp_path / "README.md").write_text("text\n\n" + TABLE + "\n" + block)
    bad = docs.unbacked_tables(tmp_path / "README.md", tmp_path)
    assert len(bad) == 1 and bad[0].startswith("README.md:3:")
    (tmp_path / "README.md").write_text("| command | what |\n|---|---|\n| `make 8` | `x 1` |\n")
    assert docs.unbacked_tables(tmp_path / "README.md", tmp_path) == []   # digits in code only


def test_a_stale_block_is_reported(tmp_path):
    text = ("<!-- results: experiments/solver_readings.json render: "
            "experiments.solver_readings:cost_md -->\n| old | 1 |\n<!-- /results -->\n")
    new, changed = docs.render_text(text)
    assert changed and "| `posenet_euler` (GoogLeNet, 224 crops) | 64 |" in new


@needs_make
def test_make_command_reads_what_make_runs():
    words = docs.make_command("demo", {"ITERS": "8", "RESUME": "1"})
    assert words[:2] == ["posenet-euler", "demo"]
    assert words[words.index("--iterations") + 1] == "8" and "--resume" in words
    assert words[words.index("--results") + 1] == "experiments/demo/results.json"
    base = docs.make_command("baselines", {"TRAINVAL": "/x y"})
    assert base[:3] == ["posenet-euler", "real-baselines", "/x y"]   # the recipe quotes it


@needs_make
def test_a_results_file_whose_iterations_differ_from_the_makefile_is_stale(tmp_path):
    block = "<!-- results: experiments/demo/results.json render: m:f -->\n<!-- /results -->\n"
    today = docs.make_command("demo", {"ITERS": "8"})
    root = _repo(tmp_path, block, today, {"ITERS": "8"})
    assert docs.stale_commands(root) == []
    old = [w if w != "8" else "5" for w in today]
    root = _repo(tmp_path / "b", block, old, {"ITERS": "8"})
    (bad,) = docs.stale_commands(root)
    assert "--iterations 5" in bad and "--iterations 8" in bad


def test_make_invocation_reads_the_command_line_variables(monkeypatch, tmp_path):
    monkeypatch.delenv("MAKELEVEL", raising=False)
    assert make_invocation("demo") is None
    # MAKELEVEL and MAKEFLAGS alone (what `make test` passes to every test) are not make running
    # this command: a results file written in-process under `make test` names no make target.
    monkeypatch.setenv("MAKELEVEL", "1")
    monkeypatch.setenv("MAKEFLAGS", "s -- RESUME=1")
    assert make_invocation("demo") is None
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    monkeypatch.delenv("MAKELEVEL")
    monkeypatch.delenv("MAKEFLAGS")
    (tmp_path / "Makefile").write_text(
        "demo:\n\t@" + sys.executable + " -c 'import json; from posenet_euler.results import "
        "make_invocation as m; print(json.dumps([m(\"demo\"), m(\"other\")]))'\n")
    out = subprocess.run(["make", "-s", "demo", "RESUME=1", "ITERS=8", "TRAINVAL=/a b"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0, out.stderr
    demo, other = json.loads(out.stdout)
    assert demo == {"target": "demo", "vars": {"RESUME": "1", "ITERS": "8", "TRAINVAL": "/a b"}}
    assert other is None                        # make runs target demo, not other


def test_results_file_round_trip_and_a_file_without_meta_is_refused(tmp_path):
    from posenet_euler.errors import ConfigError
    p = write_results(tmp_path / "r" / "results.json", {"rows": [1.5]},
                      Provenance(["posenet-euler", "demo"], {"seed": 0}))
    got = read_results(p)
    assert got["rows"] == [1.5] and got["meta"]["command"] == ["posenet-euler", "demo"]
    assert got["meta"]["load"]["cpus"] >= 1 and got["meta"]["wall_s"] >= 0
    (tmp_path / "bad.json").write_text(json.dumps({"rows": [1]}))
    with pytest.raises(ConfigError, match="without meta command"):
        read_results(tmp_path / "bad.json")


def test_the_makefile_lines_quoted_in_readme_are_todays():
    """`make: *** [Makefile:N: target] Error 130` in README: N is the line of the target's
    command (what make reports), so an edit of the Makefile above it shows here."""
    make = (REPO / "Makefile").read_text().splitlines()
    quoted = re.findall(r"Makefile:(\d+): (\w[\w-]*)\]", (REPO / "README.md").read_text())
    assert quoted
    for line, target in quoted:
        start = make.index(next(m for m in make if m.startswith(f"{target}:")))
        recipe = next(i for i in range(start + 1, len(make)) if "$(CLI)" in make[i])
        assert int(line) == recipe + 1, f"README quotes Makefile:{line} for {target}"


def test_git_state_does_not_count_the_results_file_being_written(tmp_path):
    from posenet_euler.results import git_state
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    run = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)
    run("init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "results.json").write_text("{}\n")
    run("add", "."), run("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    assert git_state(tmp_path)[1] is False
    (tmp_path / "results.json").write_text('{"a": 1}\n')      # rewritten part by part by the run
    assert git_state(tmp_path)[1] is True
    assert git_state(tmp_path, exclude=[tmp_path / "results.json"])[1] is False
    (tmp_path / "code.py").write_text("x = 2\n")               # the code itself changed: dirty
    assert git_state(tmp_path, exclude=[tmp_path / "results.json"])[1] is True
