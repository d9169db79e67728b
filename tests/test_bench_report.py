"""bench/report.py: make bench's table prints Caffe only as a dated reference measured elsewhere,
every ratio between two figures of the same run, and memory beside speed."""
import re
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.fixture
def report(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    import report
    yield report
    sys.modules.pop("report", None)


def _results():
    step = lambda ms, mib: {"median_ms": ms, "peak_rss_mib": mib, "loadavg_1min": 1.0}  # noqa: E731
    return {
        "date": "2026-12-15T10:00:00", "machine": {"cpu_model": "x", "logical_cpus": 2,
                                                   "torch": "2.13.0", "torch_threads": 2},
        "steps": {"8": {"ours": step(700.0, 900), "handwritten": step(800.0, 1000)},
                  "64": {"ours": step(5000.0, 3000), "handwritten": {"status": "timed out"}}},
        "infer": {"variants": {"fp32": {
            "label": "fp32", "ours_vs_handwritten_latency": 0.9,
            "ours": {"median_ms": 18.0, "p90_ms": 20.0, "frames_per_s": 55.0},
            "handwritten": {"median_ms": 20.0, "p90_ms": 22.0, "frames_per_s": 50.0}}}},
    }


def test_caffe_is_a_dated_reference_row_and_never_a_denominator(report):
    text = report.table(_results())
    caffe = [line for line in text.splitlines() if "Caffe" in line]
    assert len(caffe) == 1
    assert "MEASURED ELSEWHERE" in caffe[0] and "2026-12" in caffe[0] and "9312 ms" in caffe[0]
    assert "4986 MiB" in caffe[0]
    # the only ratios printed: hand-written / ours of the same run, and latency ours / hand-written
    assert "1.14" in text and "0.90" in text
    assert not re.search(r"(?i)caffe\W*=|vs caffe|/ caffe", text)


def test_memory_is_printed_beside_speed_and_missing_runs_say_why(report):
    text = report.table(_results())
    row8 = next(line for line in text.splitlines() if line.strip().startswith("8 |"))
    assert "700" in row8 and "900" in row8 and "800" in row8 and "1,000" in row8
    row64 = next(line for line in text.splitlines() if line.strip().startswith("64 |"))
    assert "5,000" in row64 and "3,000" in row64 and "timed out" in row64


def test_summary_checks_the_issue_goals(report):
    s = report.summary(_results())
    assert s["fwd_bwd_ms_batch64"] == 5000.0 and s["goal_fwd_bwd_ms_batch64_met"]
    assert s["goal_peak_rss_mib_batch64_met"] and "ours_vs_handwritten_speed_batch64" not in s
    assert s["ours_vs_handwritten_speed_batch8"] == pytest.approx(800 / 700, abs=1e-3)
    assert s["deploy_latency_vs_handwritten_fp32"] == 0.9
