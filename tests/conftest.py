"""Shared pytest fixtures."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# Each pytest-xdist worker is one process per core (the Makefile's JOBS: the cores available):
# torch's own thread pool inside each would oversubscribe the cores, and OpenMP spin-waiting then
# slows tiny ops by 10-30x. So workers x threads <= cores: one thread per worker, and the same for
# the commands a test starts (OMP_NUM_THREADS is inherited; the command's thread policy keeps a
# value the user set). Threads with no work sleep (PASSIVE), set before torch loads OpenMP.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _no_flush_denormal_leak():
    """The solver turns on flush-to-zero for its process; later tests in the same worker (e.g.
    hypothesis with subnormal floats) must see the default again."""
    yield
    torch_mod = sys.modules.get("torch")
    if torch_mod is not None:
        torch_mod.set_flush_denormal(False)


@pytest.fixture
def logbuf():
    """Tiny nets run fastest on one thread; log lines go to a buffer the test can read."""
    import io

    import torch

    from posenet_euler import log

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    buf = io.StringIO()
    log.set_stream(buf)
    yield buf
    log.set_stream(None)
    torch.set_num_threads(threads)


def golden_root() -> Path:
    """Caffe's golden outputs: $POSENET_EULER_GOLDEN, else tests/caffe_golden (shipped with the
    repository, so a clone with nothing beside it runs every test)."""
    env = os.environ.get("POSENET_EULER_GOLDEN")
    return Path(env) if env else REPO / "tests" / "caffe_golden"


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    """:func:`golden_root`; a missing folder fails the test (never a silent skip): the golden
    data is the reference."""
    path = golden_root()
    if not (path / "README.md").is_file():
        pytest.fail(f"golden data not found at {path} (set POSENET_EULER_GOLDEN to the "
                    "caffe_golden folder)", pytrace=False)
    return path
