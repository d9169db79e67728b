"""What the tests/test_reliability_*.py files share: running several CLI cases in one interpreter
(one torch import for all of them; a signal or a traceback fails the whole run), the check of
the project's one-line error, and a tiny net and solver."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}

_RUNNER = r"""
import contextlib, io, json, sys
import torch
torch.set_num_threads(1)
from posenet_euler import cli
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:
            rc = exc.code
    print("\n" + json.dumps({"argv": argv, "rc": rc, "stderr": err.getvalue()}), flush=True)
"""


def cli_cases(cases, cwd, timeout: float = 120, preexec=None) -> list[dict]:
    """Run ``posenet-euler <argv>`` for each argv of ``cases`` in one child process; returns
    ``{"argv", "rc", "stderr"}`` per case.  The child dying (a signal, a traceback, the timeout:
    a hang) fails the caller's test with what it printed."""
    cases = [[str(a) for a in argv] for argv in cases]
    p = subprocess.run([sys.executable, "-c", _RUNNER, json.dumps(cases)], cwd=cwd, env=ENV,
                       capture_output=True, text=True, timeout=timeout, preexec_fn=preexec)
    assert p.returncode == 0, (f"the CLI runner died (exit {p.returncode}; a negative code is a "
                               f"signal):\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}")
    out = [json.loads(line) for line in p.stdout.splitlines() if line.startswith('{"argv"')]
    assert len(out) == len(cases)
    return out


def error_line(result: dict) -> str:
    """The one ``posenet-euler <cmd>: error: ...`` line of a failed case, after checking exit
    code 2, that there is exactly one such line and no traceback."""
    err = result["stderr"]
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert result["rc"] == 2 and len(lines) == 1 and "Traceback" not in err, result
    return lines[0]


def golden_solver(tmp: Path, golden_dir, *extra: str) -> Path:
    """The golden tiny solver case (HDF5Data, conv + 2 InnerProduct) copied into ``tmp``."""
    for name in ("sgd_step.solver.prototxt", "solver_net.prototxt", "solver_data.h5",
                 "solver_data_list.txt", *extra):
        shutil.copy(Path(golden_dir) / "solvers" / name, tmp / name)
    return tmp / "sgd_step.solver.prototxt"


def signal_when(proc, marker: str, *, within: float = 200, wait: float = 120, send=None,
                stop=None) -> str:
    """Read ``proc``'s stderr until a line holds ``marker``, then signal it (``send()``, default
    SIGINT to ``proc`` alone: never to the test process), wait for it to end and return all it
    wrote to stderr; ``proc`` is killed (``stop()``, default SIGKILL to ``proc``) if anything goes
    wrong first."""
    import signal
    import time
    lines, rest = [], ""
    try:
        deadline = time.monotonic() + within
        for line in proc.stderr:
            lines.append(line)
            if marker in line:
                (send or (lambda: proc.send_signal(signal.SIGINT)))()
                break
            assert time.monotonic() < deadline, "".join(lines)
        _, rest = proc.communicate(timeout=wait)
    finally:
        if proc.poll() is None:
            (stop or proc.kill)()
    return "".join(lines) + rest


@pytest.fixture
def snap(tmp_path, golden_dir, monkeypatch, logbuf):
    """A two-iteration snapshot of the golden sgd_step solver: (the case folder, its
    solverstate)."""
    from posenet_euler import get_solver
    golden_solver(tmp_path, golden_dir)
    monkeypatch.chdir(tmp_path)
    s = get_solver(tmp_path / "sgd_step.solver.prototxt")
    s.step(2)
    path = s.snapshot()
    s.release_prefix()
    return tmp_path, path
