"""bench/run.py's choices that no timing shows: which variants a part is asked to time."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))

import bench_infer  # noqa: E402
import run  # noqa: E402


def test_infer_times_bf16_only_where_the_cpu_has_it():
    without = run.infer_cmd(quick=False, bf16=False)
    assert without[-2:] == ["--variants", "fp32,channels_last"]
    assert set(without[-1].split(",")) < set(bench_infer.VARIANTS)     # names it knows
    assert "--variants" not in run.infer_cmd(quick=False, bf16=True)   # all of them
    assert run.infer_cmd(quick=True, bf16=True)[1:] == ["--frames", "10", "--warmup", "2"]
    assert run.native_bf16(["avx2", "amx_bf16"]) and not run.native_bf16(["avx2", "avx512f"])
