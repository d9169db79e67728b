"""An evaluation's output: ``per_frame.csv`` (one row per test frame: positions, camera-to-world
quaternions, the Euler angles of the LMDB's convention, both errors), ``summary.json`` and the
plots, each written atomically; and reading a ``per_frame.csv`` back."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..files import OutputError, atomic_group, atomic_write, describe_os_error
from ..pose import geometry
from ..pose.conventions import DEFAULT, EulerConvention

SUMMARY_KEYS = ("frames", "median_position_m", "mean_position_m", "median_orientation_deg",
                "mean_orientation_deg")


def csv_columns(convention: EulerConvention = DEFAULT) -> list[str]:
    """per_frame.csv's header; the Euler columns are named by the convention's angle names."""
    names = convention.angle_names()
    return (["frame", "key", "image"]
            + [f"true_{c}" for c in "xyz"] + [f"pred_{c}" for c in "xyz"]
            + [f"true_q{c}" for c in "wxyz"] + [f"pred_q{c}" for c in "wxyz"]
            + [f"true_{c}" for c in names] + [f"pred_{c}" for c in names]
            + ["position_error_m", "orientation_error_deg"])


CSV_COLUMNS = csv_columns(DEFAULT)


def euler_columns(quat: np.ndarray, convention: EulerConvention) -> np.ndarray:
    """(n, 3) angles under ``convention`` of camera-to-world quaternions."""
    return convention.label_from_matrix(geometry.quat_to_matrix(quat), tol=None)


def per_frame_csv(res) -> str:
    """The CSV text of an :class:`~posenet_euler.paper.evaluate.EvalResult`."""
    te = euler_columns(res.true_quat, res.convention)
    pe = euler_columns(res.pred_quat, res.convention)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(csv_columns(res.convention))
    for i, key in enumerate(res.keys):
        nums = np.concatenate([res.true_pos[i], res.pred_pos[i], res.true_quat[i], res.pred_quat[i],
                               te[i], pe[i], [res.position_errors[i], res.orientation_errors[i]]])
        w.writerow([i, key, res.images[i]] + [repr(float(v)) for v in nums])
    return buf.getvalue()


def write_results(res, out, plots: bool = True) -> dict:
    """The plots, then per_frame.csv and summary.json together (files.atomic_group): a full disk
    or a read-only folder is one OutputError and never leaves a new csv beside an old summary."""
    out = Path(out)
    kept = ("the earlier per_frame.csv and summary.json there are unchanged"
            if (out / "summary.json").exists() else "nothing was written")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create the output folder: {describe_os_error(exc)}; "
                          f"nothing was written") from None
    res.summary["per_frame"] = "per_frame.csv"
    if plots:
        from .. import plots as _plots
        res.summary["plots"] = _plots.evaluation_plots(res, out)
    with atomic_group([out / "per_frame.csv", out / "summary.json"], kept=kept,
                      what=["per-frame errors", "summary"]) as (csv_, js):
        atomic_write(csv_, per_frame_csv(res))
        atomic_write(js, json.dumps(res.summary, indent=2) + "\n")
    return res.summary


def read_per_frame(path) -> dict[str, np.ndarray]:
    """A per_frame.csv back as columns (numbers as float64, key/image as str arrays), the Euler
    columns under whichever names the file's header gives them."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        header = list(reader.fieldnames or [])
    missing = [c for c in CSV_COLUMNS[:17] + CSV_COLUMNS[-2:] if c not in header]
    if missing or len(header) != len(CSV_COLUMNS):
        raise DataError(f"{path}: not a per_frame.csv (header {header})")
    cols = {}
    for c in header:
        vals = [r[c] for r in rows]
        cols[c] = np.asarray(vals) if c in ("key", "image") else np.asarray(vals, dtype=np.float64)
    return cols


def summary_lines(summary: dict) -> list[str]:
    return [f"Median error: {summary['median_position_m']:.2f} m, "
            f"{summary['median_orientation_deg']:.2f}°",
            f"Mean error: {summary['mean_position_m']:.2f} m, "
            f"{summary['mean_orientation_deg']:.2f}°"]
