"""bench/report/: make bench's table prints Caffe only as a dated reference measured elsewhere,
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
    sys.modules.pop("report.markdown", None)


@pytest.fixture
def report_md(report):
    import report.markdown
    return report.markdown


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


def _full_results():
    res = _results()
    res["meta"] = {"date": "2026-12-21T15:00:00Z", "commit": "abcdef0123", "dirty": False,
                   "wall_s": 400.0, "load": {"start": 0.2, "end": 1.9, "cpus": 2}}
    res["machine"]["cpu_flags"] = ["avx2", "avx512f"]
    res["peak"] = {"peak_fp32_gflops": 100.0, "peak_bf16_gflops": 20.0, "sizes": [2048, 4096],
                   "threads": 2, "load_start": 0.3, "load_end": 0.5,
                   "net": {"forward_gflop_per_image": 3.0, "backward_gflop_per_image": 6.0,
                           "forward_backward_gflop_per_image": 9.0, "conv_ip_share": 0.99}}
    res["fastpaths"] = {"batch": 8, "fastpaths": {
        "fp32": {"label": "ours fp32", "images_per_s": 10.0},
        "channels_last_bf16": {"label": "ours cl+bf16", "images_per_s": 2.0,
                               "speedup_vs_fp32": 0.2, "vs_fp32": {"losses_max_rel_diff": 5e-3}}}}
    res["load"] = {"hogs": 2, "hog_command": "yes > /dev/null", "workloads": {"small": {
        "label": "small net", "iterations": 60, "policies": {
            "default": {"idle": {"train_s": 5.0, "load_start": 0.1,
                                 "threads_line": "Threads: 2 intra-op (x)"},
                        "loaded": {"train_s": 10.0, "load_start": 2.1,
                                   "threads_line": "Threads: 1 intra-op (y)"}, "kept": 0.5,
                        "late": {"train_s": 8.0, "hogs_after_s": 1.2}, "kept_late": 0.63},
            "torch": {"idle": {"train_s": 5.0}, "loaded": {"status": "timed out after 120 s"}}}}}}
    return res


def test_limits_divide_achieved_rates_by_the_peak_of_the_same_run(report):
    lim = report.limits(_full_results())
    # batch 8: 9 GFLOP x 8 images in 0.7 s = 102.9 GFLOP/s of a 100 GFLOP/s peak
    assert lim["fwd_bwd_batch8_gflops"] == 102.9 and lim["fwd_bwd_batch8_of_fp32_peak"] == 1.029
    assert lim["fwd_bwd_batch64_gflops"] == round(9 * 64 / 5.0, 1)
    assert lim["fast_path_of_peak"]["fp32"] == {"gflops": 90.0, "peak": "fp32", "of_peak": 0.9}
    # bf16 paths against the bf16 peak
    assert lim["fast_path_of_peak"]["channels_last_bf16"]["of_peak"] == 0.9
    assert report.limits({"steps": {}}) == {}


def test_under_load_rows_and_the_target(report):
    out = report.under_load(_full_results())
    assert out == {"under_load_small_default_kept": 0.5, "under_load_small_default_kept_late": 0.63,
                   "under_load_small_target_met": True}


def test_rendered_blocks_state_the_load_and_every_part(report, report_md):
    res = _full_results()
    text = report_md.readme_md(res)
    assert "1-minute load 0.2 at the start, 1.9 at the end" in text
    assert "commit abcdef0" in text
    assert "| 700 ms, 900 MiB | 5,000 ms, 3,000 MiB |" in text
    assert "103 (1.03)" in text                              # achieved GFLOP/s (of the peak)
    assert "fp32 100.0 GFLOP/s, bf16 20.0 GFLOP/s" in text
    assert ("| small net, 60 iterations, default policy | 5.00 | 10.00 | 0.50 | 8.00 (after 1.2 s), "
            "0.63 | 0.1 / 2.1 |") in text
    assert "| 5.00 | timed out after 120 s | — | — |" in text
    assert "timed out after 120 s" in text                 # a run that did not finish says so
    assert "`Threads: 1 intra-op (y)`" in text
    assert "Data pipeline: not run." in text
    full = report_md.benchmarks_md(res)
    assert full.startswith(text) and "Per layer type: not run." in full
    # the make bench table carries the same rows
    assert "kept" in report.table(res)
