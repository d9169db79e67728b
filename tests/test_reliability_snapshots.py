"""Reliability of snapshots and outputs: one training per snapshot prefix (a second one refuses,
naming the process that holds it; a lock a kill -9 left is taken over); a snapshot set that fails
half-way (disk full) is removed whole and the earlier sets stay; temporaries of any iteration a
killed run left are removed by the next run on the prefix; snapshots follow the umask end to end;
`eval --out` on a full disk or a folder that cannot be created is one line."""
from __future__ import annotations

import errno
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from posenet_euler import get_solver
from posenet_euler.caffe.io import read_solverstate
from posenet_euler.errors import SolverError
from posenet_euler.files import OutputError
from posenet_euler.solver import lock, snapshots as state_mod

from reliability_utils import ENV, cli_cases, error_line, golden_solver

HOLD = ("import sys, time; from posenet_euler.solver import lock; lock.acquire(sys.argv[1]); "
        "print('held', flush=True); time.sleep(60)")


@pytest.fixture
def case(tmp_path, golden_dir, monkeypatch, logbuf):
    golden_solver(tmp_path, golden_dir)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _holder(prefix):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(prefix)], env=ENV,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_run_on_a_prefix_refuses_naming_the_holder(case):
    (case / "sgd_step_iter_2.caffemodel").write_bytes(b"the other run's snapshot")
    p = _holder(case / "sgd_step")
    try:
        s = get_solver(case / "sgd_step.solver.prototxt")
        with pytest.raises(SolverError) as exc:
            s.step(2)
        (r,) = cli_cases([["train", "--solver", "sgd_step.solver.prototxt"]], case)
    finally:
        p.kill()
        p.wait()
    msg = str(exc.value)
    assert msg.startswith(f"snapshot prefix 'sgd_step' is in use by process {p.pid} (python -c "
                          f"import sys, time; from posenet_euler.solver import lock;")
    assert "it holds sgd_step.lock" in msg and s.iter == 0
    assert f"snapshot prefix 'sgd_step' is in use by process {p.pid} (" in error_line(r)
    assert (case / "sgd_step_iter_2.caffemodel").read_bytes() == b"the other run's snapshot"
    assert sorted(x.name for x in case.glob("sgd_step_iter_*")) == ["sgd_step_iter_2.caffemodel"]


def test_one_process_may_hold_a_prefix_twice_and_releases_it(case):
    a = get_solver(case / "sgd_step.solver.prototxt")
    b = get_solver(case / "sgd_step.solver.prototxt")
    a.step(1)
    b.step(1)
    assert json.loads((case / "sgd_step.lock").read_text())["pid"] == os.getpid()
    a.release_prefix()
    assert (case / "sgd_step.lock").exists()
    b.solve()              # solve() gives its hold back when it ends
    assert not (case / "sgd_step.lock").exists()


def test_stale_lock_and_killed_temporaries_are_cleaned(case, logbuf):
    dead = _dead_pid()
    (case / "sgd_step.lock").write_text(json.dumps({"pid": dead, "started": "earlier"}))
    left = [case / f".sgd_step_iter_{it}.{ext}.tmp-{dead}-{n}"
            for it, ext, n in ((40, "caffemodel", 0), (40, "resume.json", 1), (7, "solverstate", 2))]
    left.append(case / f"..sgd_step_iter_40.caffemodel.tmp-{dead}-0.tmp-{dead}-3")
    live = case / f".sgd_step_iter_40.caffemodel.tmp-{os.getppid()}-0"
    other = case / f".other_iter_40.caffemodel.tmp-{dead}-0"
    for f in (*left, live, other):
        f.write_bytes(b"partial")
    get_solver(case / "sgd_step.solver.prototxt").step(1)
    assert not any(f.exists() for f in left) and live.exists() and other.exists()
    log = logbuf.getvalue()
    assert f"sgd_step.lock: taking over the stale lock of process {dead}, which is no longer " \
           f"running" in log
    assert log.count("left by an earlier run killed while snapshotting") == 4


@pytest.mark.parametrize("fails", ["write_resume", "write_solverstate"])
def test_snapshot_set_failing_half_way_is_removed_whole(case, monkeypatch, fails):
    s = get_solver(case / "sgd_step.solver.prototxt")
    s.step(2)
    good = s.snapshot()
    earlier = {p.name: p.read_bytes() for p in case.glob("sgd_step_iter_2.*")}
    s.step(1)
    owner = state_mod._snap if fails == "write_resume" else state_mod

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")
    real = getattr(owner, fails)
    monkeypatch.setattr(owner, fails, full)
    with pytest.raises(OutputError) as exc:
        s.snapshot()
    name, what = (("resume.json", "resume file") if fails == "write_resume"
                  else ("solverstate", "solverstate"))
    assert str(exc.value) == (f"sgd_step_iter_3.{name}: cannot write {what}: No space left on "
                              f"device; no file of the iteration 3 snapshot was kept; the last "
                              f"snapshot, {good}, is unchanged")
    assert not list(case.glob("sgd_step_iter_3*")) and not list(case.glob(".*tmp*"))
    assert {p.name: p.read_bytes() for p in case.glob("sgd_step_iter_2.*")} == earlier
    monkeypatch.setattr(owner, fails, real)
    t = get_solver(case / "sgd_step.solver.prototxt")
    t.restore(good)
    assert t.iter == 2


def test_rewriting_a_set_that_fails_keeps_the_complete_earlier_one(case, monkeypatch):
    s = get_solver(case / "sgd_step.solver.prototxt")
    s.step(2)
    s.snapshot()
    earlier = {p.name: p.read_bytes() for p in case.glob("sgd_step_iter_2.*")}
    with torch.no_grad():
        s.net.params["ip2"][0].add_(1.0)          # the same iteration, other weights
    monkeypatch.setattr(state_mod, "write_solverstate", lambda *a, **k: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(OutputError):
        s.snapshot()
    assert {p.name: p.read_bytes() for p in case.glob("sgd_step_iter_2.*")} == earlier


@pytest.mark.parametrize("umask, mode", [(0o027, 0o640), (0o002, 0o664)])
def test_snapshots_follow_the_umask_end_to_end(case, umask, mode):
    text = (case / "sgd_step.solver.prototxt").read_text()
    (case / "h5.solver.prototxt").write_text(
        text.replace('snapshot_prefix: "sgd_step"', 'snapshot_prefix: "h5s" snapshot_format: HDF5'))
    res = cli_cases([["train", "--solver", solver, "--iterations", 2]
                     for solver in ("sgd_step.solver.prototxt", "h5.solver.prototxt")], case,
                    preexec=lambda: os.umask(umask))
    assert [r["rc"] for r in res] == [0, 0], res
    files = sorted(case.glob("sgd_step_iter_2.*")) + sorted(case.glob("h5s_iter_2.*"))
    assert len(files) == 6
    assert {f.name: f.stat().st_mode & 0o777 for f in files} == {f.name: mode for f in files}


def test_eval_out_that_cannot_be_written_is_one_line(case, monkeypatch):
    from test_reliability_weights import DEPLOY, _eval_lmdb
    from posenet_euler.caffe.io import write_caffemodel

    (case / "deploy.prototxt").write_text(DEPLOY)
    _eval_lmdb(case / "test_lmdb")
    rng = np.random.default_rng(0)
    write_caffemodel(case / "w.caffemodel", {
        "ip1": [rng.normal(size=(4, 192)).astype(np.float32), np.zeros(4, np.float32)],
        "cls3_fc_xyz": [rng.normal(size=(3, 4)).astype(np.float32), np.zeros(3, np.float32)],
        "cls3_fc_euler": [rng.normal(size=(3, 4)).astype(np.float32), np.zeros(3, np.float32)]})
    (case / "afile").write_text("")
    base = ["eval", "--model", "deploy.prototxt", "--weights", "w.caffemodel", "--lmdb",
            "test_lmdb", "--no-mean", "--no-plots", "--label", "euler", "--out"]
    res = cli_cases([base + ["afile/out"], base + ["/proc/self/evalout"]], case)
    assert "afile/out: cannot create the output folder: " in error_line(res[0])
    assert "/proc/self/evalout: cannot create the output folder: " in error_line(res[1])


def test_eval_results_failing_half_way_keep_the_earlier_pair(case, monkeypatch):
    from test_reliability_weights import DEPLOY, _eval_lmdb
    from posenet_euler.caffe.io import write_caffemodel
    from posenet_euler.paper import eval_results, evaluate

    (case / "deploy.prototxt").write_text(DEPLOY)
    _eval_lmdb(case / "test_lmdb")
    write_caffemodel(case / "w.caffemodel", {
        "ip1": [np.full((4, 192), 0.01, np.float32), np.zeros(4, np.float32)],
        "cls3_fc_xyz": [np.ones((3, 4), np.float32), np.zeros(3, np.float32)],
        "cls3_fc_euler": [np.ones((3, 4), np.float32), np.zeros(3, np.float32)]})
    res = evaluate.evaluate(case / "deploy.prototxt", str(case / "w.caffemodel"),
                            case / "test_lmdb", no_mean=True, label="euler")
    out = case / "ev"
    evaluate.write_results(res, out, plots=False)
    earlier = {p.name: p.read_bytes() for p in out.iterdir()}
    calls = []

    def second_fails(path, data, **kw):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data, **kw)
    real = eval_results.atomic_write
    monkeypatch.setattr(eval_results, "atomic_write", second_fails)
    res.summary["created"] = "later"
    with pytest.raises(OutputError) as exc:
        evaluate.write_results(res, out, plots=False)
    assert str(exc.value) == (f"{out}/summary.json: cannot write summary: No space left on "
                              f"device; the earlier per_frame.csv and summary.json there are "
                              f"unchanged")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == earlier


def test_snapshot_set_whose_last_rename_fails_is_removed_whole(case, monkeypatch):
    s = get_solver(case / "sgd_step.solver.prototxt")
    s.step(1)
    real = os.replace

    def replace(src, dst, *a, **k):
        if str(dst).endswith("_iter_1.solverstate"):     # the set's last rename, not a temporary
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        return real(src, dst, *a, **k)
    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OutputError, match=r"^sgd_step_iter_1\.solverstate: cannot write "
                                          r"solverstate: No space left on device; no file of the "
                                          r"iteration 1 snapshot was kept$"):
        s.snapshot()
    assert sorted(p.name for p in case.iterdir() if "iter" in p.name) == []
