"""posenet_euler/processes.py: a worker never outlives the process that started it."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from posenet_euler.processes import run_in_fresh_process

REPO = Path(__file__).resolve().parent.parent

STUDY = """
import os, sys, time
from posenet_euler.processes import run_in_fresh_process

def work(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    run_in_fresh_process(work, sys.argv[1])
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:          # a zombie is gone for our purpose
        return f.read().split(")")[-1].split()[0] != "Z"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_the_worker_dies_with_its_parent(tmp_path, sig):
    script, pidfile = tmp_path / "study.py", tmp_path / "worker.pid"
    script.write_text(STUDY)
    parent = subprocess.Popen([sys.executable, str(script), str(pidfile)], cwd=tmp_path,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        deadline = time.monotonic() + 60
        while not (pidfile.is_file() and pidfile.read_text()) and time.monotonic() < deadline:
            time.sleep(0.1)
        worker = int(pidfile.read_text())
        assert _alive(worker)
        parent.send_signal(sig)                    # `kill PID` of the study, or kill -9
        parent.wait(timeout=30)
        deadline = time.monotonic() + 10
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(worker), f"worker {worker} outlived its parent ({sig.name})"
    finally:
        parent.kill()


def _boom(x):
    raise ValueError(f"bad {x}")


def test_the_result_and_the_exception_come_back():
    assert run_in_fresh_process(os.getpid) != os.getpid()
    with pytest.raises(ValueError, match="bad 3"):
        run_in_fresh_process(_boom, 3)


def _die():
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_worker_that_dies_raises_instead_of_hanging():
    from concurrent.futures.process import BrokenProcessPool

    with pytest.raises(BrokenProcessPool):
        run_in_fresh_process(_die)


def test_a_study_cell_whose_process_dies_is_a_clear_error(monkeypatch):
    from posenet_euler.errors import SolverError
    from posenet_euler.paper.proxy import train
    from posenet_euler.paper.proxy.study import Cell

    import posenet_euler.processes as pr
    monkeypatch.setattr(pr, "run_in_fresh_process", lambda fn, *a: run_in_fresh_process(_die))
    with pytest.raises(SolverError, match=r"^proxy-study heads/euler/adam/s0: the cell's process "
                                          r"died before it finished \(killed, or out of memory\)"):
        train.train_in_process(Cell("heads", "euler", "adam", 0), {})
