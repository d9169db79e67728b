"""Bayesian PoseNet (Kendall & Cipolla, ICRA 2016): Monte Carlo dropout at test time.

Each frame is run ``samples`` times with dropout masks drawn in TEST (caffe-posenet's
``DropoutParameter.sample_weights_test``; when the net sets it on no Dropout layer, every Dropout
layer samples, as MC dropout does). The prediction is the samples' mean (a quaternion head's mean
is normalised by the evaluation, as test_bayesian_posenet.py normalises it), and a frame's
uncertainty is the trace of the samples' covariance (numpy's ``cov``, N - 1), for the position in
m² and for the orientation output in its units squared (degrees² for Euler angles; quaternion
units for a quaternion head), as test_bayesian_posenet.py computes them. What is printed and
plotted is its square root, a standard deviation in the output's own unit (m; ° for an Euler
head; quaternion units for a quaternion head), as the script's ``results.txt`` stores it; the
traces themselves (m², deg²) are in uncertainty.csv and the summary.

Unlike the script, which also draws a random crop for each sample, every sample here sees the
evaluation's centre crop: the spread measured is the dropout's alone.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from .. import log
from ..errors import ConfigError, NetError
from ..files import atomic_write

UNCERTAINTY_CSV = "uncertainty.csv"
UNCERTAINTY_PNG = "uncertainty.png"


def trace_of_covariance(samples: np.ndarray) -> np.ndarray:
    """(frames, S, d) samples -> (frames,) trace of each frame's d x d sample covariance (N-1)."""
    return samples.var(axis=1, ddof=1).sum(axis=1)


class MCDropout:
    """A predictor for :func:`posenet_euler.paper.evaluate.evaluate`: called as
    ``(net, feed, xyz_blob, rot_blob, n)`` it returns the mean (n, 3) and (n, k) predictions and
    keeps each frame's traces in ``position_trace`` / ``orientation_trace``."""

    def __init__(self, samples: int):
        if samples < 2:
            raise ConfigError(f"--mc-samples needs at least 2 samples for a covariance, got "
                              f"{samples}")
        self.samples = int(samples)
        self.position_trace: list[np.ndarray] = []
        self.orientation_trace: list[np.ndarray] = []
        self.sampling: list[str] | None = None

    def _enable(self, net) -> None:
        drops = [layer for layer in net.layer_list if layer.TYPE == "Dropout"]
        if not drops:
            raise NetError(f"--mc-samples samples dropout masks, but net '{net.name}' has no "
                           f"Dropout layer")
        chosen = [d for d in drops if d.sample_test] or drops
        for d in chosen:
            d.sample_test = True
        self.sampling = [d.name for d in chosen]
        log.info(f"Monte Carlo dropout: {self.samples} samples per frame, dropout sampled in "
                 f"{', '.join(self.sampling)}")

    def __call__(self, net, feed, xyz_blob: str, rot_blob: str, n: int):
        import torch
        if self.sampling is None:
            self._enable(net)
        pos, rot = [], []
        for _ in range(self.samples):
            net.forward(**feed)
            pos.append(net.blobs[xyz_blob].detach().to("cpu", torch.float64).numpy().reshape(n, -1))
            rot.append(net.blobs[rot_blob].detach().to("cpu", torch.float64).numpy().reshape(n, -1))
        pos, rot = np.stack(pos, axis=1), np.stack(rot, axis=1)
        self.position_trace.append(trace_of_covariance(pos))
        self.orientation_trace.append(trace_of_covariance(rot))
        return pos.mean(axis=1), rot.mean(axis=1)


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation (ties get their mean rank)."""
    def ranks(x):
        order = np.argsort(x, kind="mergesort")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for v in np.unique(x):
            same = x == v
            r[same] = r[same].mean()
        return r
    if len(a) < 2:
        return float("nan")
    ra, rb = ranks(np.asarray(a)), ranks(np.asarray(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def write_uncertainty(res, mc: MCDropout, out, plots: bool = True) -> dict:
    """uncertainty.csv (and uncertainty.png), and the summary's ``mc_dropout`` entry. Call before
    write_results, which writes summary.json last."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pt, ot = np.concatenate(mc.position_trace), np.concatenate(mc.orientation_trace)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["index", "key", "position_error_m", "orientation_error_deg",
                "position_trace_cov", "orientation_trace_cov", "position_sigma",
                "orientation_sigma"])
    for i, key in enumerate(res.keys):
        w.writerow([i, key] + [repr(float(v)) for v in (
            res.position_errors[i], res.orientation_errors[i], pt[i], ot[i], np.sqrt(pt[i]),
            np.sqrt(ot[i]))])
    atomic_write(out / UNCERTAINTY_CSV, buf.getvalue())
    entry = {
        "samples": mc.samples, "dropout_sampled_in": mc.sampling, "per_frame": UNCERTAINTY_CSV,
        "median_position_trace_cov": float(np.median(pt)),
        "median_orientation_trace_cov": float(np.median(ot)),
        "median_position_sigma": float(np.median(np.sqrt(pt))),
        "median_orientation_sigma": float(np.median(np.sqrt(ot))),
        "units": {"position_trace_cov": "m²", "position_sigma": "m",
                  "orientation_trace_cov": orientation_unit(res.summary.get("prediction"))[1],
                  "orientation_sigma": orientation_unit(res.summary.get("prediction"))[0]},
        "spearman_position_error_vs_uncertainty": _spearman(res.position_errors, pt),
        "spearman_orientation_error_vs_uncertainty": _spearman(res.orientation_errors, ot),
    }
    if plots:
        entry["plot"] = plot_uncertainty(res.position_errors, np.sqrt(pt), res.orientation_errors,
                                         np.sqrt(ot), out / UNCERTAINTY_PNG,
                                         entry["units"]["orientation_sigma"]).name
    res.summary["mc_dropout"] = json.loads(json.dumps(entry))
    return entry


def orientation_unit(prediction: str | None) -> tuple[str, str]:
    """(unit of a standard deviation, of a trace) of the orientation head's output."""
    return ("°", "deg²") if prediction == "euler" else ("quaternion units", "quaternion units²")


def plot_uncertainty(pos_err, pos_sigma, ori_err, ori_sigma, path, ori_unit: str = "°") -> Path:
    """Error against uncertainty, one labelled panel per quantity: the position error (m)
    against the position standard deviation sqrt(trace of the xyz samples' covariance) in m, the
    orientation error (°) against the orientation output's, in ``ori_unit``."""
    from ..plots import new_figure, save_figure
    fig, axes = new_figure(1, 2, size=(10.0, 4.2))
    for ax, err, sig, what, eunit, sunit in (
            (axes[0][0], pos_err, pos_sigma, "position", "m", "m"),
            (axes[0][1], ori_err, ori_sigma, "orientation", "°", ori_unit)):
        ax.scatter(sig, err, s=8, alpha=0.5)
        ax.set_xlabel(f"{what} uncertainty σ = √trace(cov of the samples) ({sunit})")
        ax.set_ylabel(f"{what} error ({eunit})")
        ax.set_title(f"{what.capitalize()}: error against MC-dropout σ", fontsize=10)
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def summary_line(entry: dict) -> str:
    u = entry.get("units") or {"orientation_sigma": "°"}
    pos = entry.get("median_position_sigma", float(np.sqrt(entry["median_position_trace_cov"])))
    ori = entry.get("median_orientation_sigma",
                    float(np.sqrt(entry["median_orientation_trace_cov"])))
    return (f"MC dropout ({entry['samples']} samples): median standard deviation (√ of the trace "
            f"of the samples' covariance) {pos:.4g} m (position), {ori:.4g}"
            f"{'' if u['orientation_sigma'] == '°' else ' '}{u['orientation_sigma']} "
            f"(orientation output); rank correlation with the error "
            f"{entry['spearman_position_error_vs_uncertainty']:.2f} (position) / "
            f"{entry['spearman_orientation_error_vs_uncertainty']:.2f} (orientation)")


__all__ = ["MCDropout", "trace_of_covariance", "write_uncertainty", "plot_uncertainty",
           "summary_line", "orientation_unit"]
