"""Shared pytest fixtures."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    """Caffe's golden outputs: $POSENET_EULER_GOLDEN or <repo>/../shared/caffe_golden.

    A missing folder fails the test (never a silent skip): the golden data is the reference.
    """
    env = os.environ.get("POSENET_EULER_GOLDEN")
    path = Path(env) if env else REPO.parent / "shared" / "caffe_golden"
    if not (path / "README.md").is_file():
        pytest.fail(f"golden data not found at {path} (set POSENET_EULER_GOLDEN to the "
                    "caffe_golden folder)", pytrace=False)
    return path
