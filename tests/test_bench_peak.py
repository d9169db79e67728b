"""bench/bench_peak.py: a GEMM size that would overrun the part's budget is not timed."""
from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))

import bench_peak  # noqa: E402


def test_sizes_within_the_budget_are_timed_and_the_rest_are_not():
    got = bench_peak.gemm_rates((64, 128), reps=1, budget_s=30.0)
    assert set(got) == {"64", "128"} and all(v and v > 0 for v in got.values())
    # A budget no size fits: even the first listed size is skipped (the probe's rate says so)
    got = bench_peak.gemm_rates((4096,), reps=1, dtype=torch.float32, budget_s=1e-3)
    assert got == {"4096": None}
