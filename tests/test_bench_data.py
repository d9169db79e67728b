"""bench/bench_data.py runs end to end on a tiny scene and reports the figures #4's targets read."""
from __future__ import annotations

import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent.parent / "bench"


def test_bench_data_reports_every_figure(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    import bench_data

    from posenet_euler.layers.data import DataLayer
    monkeypatch.setattr(DataLayer, "PREFETCH_WORKERS", DataLayer.PREFETCH_WORKERS)   # restored
    figs = bench_data.run(images=12, workers=1, batch=4, iters=3, step_ms=1.0, root=str(tmp_path),
                          rounds=2)
    assert figs["rounds"] == 2 and figs["build_images"] == 20
    for key in ("lmdb_build_images_per_s", "raw_cursor_read_images_per_s",
                "data_layer_images_per_s", "data_layer_numpy_reference_images_per_s"):
        assert figs[key] > 0, key
    lo, hi = figs["data_layer_vs_raw_read_range"]
    assert lo <= figs["data_layer_vs_raw_read"] <= hi
    assert figs["data_layer_kernel"].startswith(("numba", "numpy"))
    assert list(tmp_path.iterdir()) == []                  # its scene and LMDB are cleaned up
    sys.modules.pop("bench_data", None)
