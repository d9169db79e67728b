"""PNG figures of an evaluation (the paper's Fig. 3 and companions) and of training logs (Fig. 2).

matplotlib's object API on the Agg canvas only: no pyplot, so no global backend or figure state,
and the plots work on machines without a display. Files are written to a temporary name in the
target folder, then ``os.replace``d.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DataError
from .files import atomic_path
from .inputs import check_input

EVAL_PLOTS = ("errors_per_frame.png", "errors_cdf.png", "trajectory.png")
# A training log's losses span this ratio before the y axis turns logarithmic: the first
# iterations of the paper nets start at ~1e4 and fall to ~1e2, which a linear axis flattens.
LOG_SCALE_RATIO = 100.0


def _figure(rows: int = 1, cols: int = 1, size=(8.0, 4.5)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig, path) -> Path:
    path = Path(path)
    fig.tight_layout()
    with atomic_path(path, what="plot") as tmp:
        fig.savefig(tmp, format="png")
    return path


# Public names for other modules' figures (pose_report.py uses the underscored ones).
new_figure = _figure
save_figure = _save


def _stat_lines(ax, values, unit: str) -> None:
    med, mean = float(np.median(values)), float(np.mean(values))
    ax.axhline(med, color="tab:green", lw=1, ls="--", label=f"median {med:.3g}{unit}")
    ax.axhline(mean, color="tab:red", lw=1, ls=":", label=f"mean {mean:.3g}{unit}")
    ax.legend(loc="upper right", fontsize=8)


# -- evaluation --------------------------------------------------------------------------------

def sequence_starts(images) -> list[int]:
    """Indices where the folder part of the image path changes (7-Scenes seq-NN/ boundaries)."""
    folders = [str(p).rsplit("/", 1)[0] if "/" in str(p) else "" for p in images]
    return [i for i in range(1, len(folders)) if folders[i] != folders[i - 1]]


def plot_errors_per_frame(pos_err, ori_err, path, title: str | None = None,
                          starts=()) -> Path:
    """Fig. 3: position and orientation error of every test frame, in sequence order; ``starts``
    (frame indices) are drawn as thin vertical lines where a new sequence begins."""
    pos_err, ori_err = np.asarray(pos_err, float), np.asarray(ori_err, float)
    fig, ax = _figure(2, 1, (9.0, 5.5))
    idx = np.arange(pos_err.size)
    for a in ax[:, 0]:
        for s in starts:
            a.axvline(s - 0.5, color="0.7", lw=0.6)
    ax[0, 0].plot(idx, pos_err, lw=0.8, color="tab:blue")
    ax[0, 0].set_ylabel("position error (m)")
    _stat_lines(ax[0, 0], pos_err, " m")
    ax[1, 0].plot(idx, ori_err, lw=0.8, color="tab:orange")
    ax[1, 0].set_ylabel("orientation error (°)")
    ax[1, 0].set_xlabel("test frame")
    _stat_lines(ax[1, 0], ori_err, "°")
    ax[0, 0].set_title(title or "Orientation and position errors of the test frames")
    return _save(fig, path)


def plot_error_cdf(pos_err, ori_err, path, title: str | None = None) -> Path:
    """Cumulative distributions of both errors (fraction of frames with error <= x)."""
    fig, ax = _figure(1, 2, (9.0, 4.0))
    for a, v, name, unit in ((ax[0, 0], pos_err, "position error", "m"),
                             (ax[0, 1], ori_err, "orientation error", "°")):
        v = np.sort(np.asarray(v, float))
        a.step(v, np.arange(1, v.size + 1) / v.size, where="post")
        a.axvline(np.median(v), color="tab:green", lw=1, ls="--", label="median")
        a.axvline(np.mean(v), color="tab:red", lw=1, ls=":", label="mean")
        a.set_xlabel(f"{name} ({unit})")
        a.set_ylim(0, 1.01)
        a.grid(alpha=0.3)
        a.legend(loc="lower right", fontsize=8)
    ax[0, 0].set_ylabel("fraction of frames")
    fig.suptitle(title or "Cumulative error distributions")
    return _save(fig, path)


def trajectory_plane(xyz) -> tuple[int, int]:
    """The two world axes along which the positions spread most, in axis order: a top view for a
    camera moving at nearly one height (x-y in a z-up world, x-z in 7-Scenes' y-down world)."""
    spread = np.nanstd(np.asarray(xyz, float).reshape(-1, 3), axis=0)
    a, b = sorted(np.argsort(-spread, kind="stable")[:2])
    return int(a), int(b)


def plot_trajectory(true_xyz, pred_xyz, path, title: str | None = None, starts=()) -> Path:
    """The test trajectory in the plane of its two axes of largest spread
    (:func:`trajectory_plane`), named in the title and the axis labels: ground truth against the
    predictions; the ground-truth line is broken at ``starts`` so sequences are not joined."""
    t, p = np.asarray(true_xyz, float), np.asarray(pred_xyz, float)
    i, j = trajectory_plane(t)
    names = "xyz"
    fig, ax = _figure(1, 1, (6.5, 6.0))
    a = ax[0, 0]
    pts = t[:, [i, j]]
    line = np.insert(pts, list(starts), np.nan, axis=0) if len(starts) else pts
    a.plot(line[:, 0], line[:, 1], "-", lw=1.2, color="k", label="ground truth")
    a.plot(p[:, i], p[:, j], ".", ms=3, color="tab:red", alpha=0.7, label="predicted")
    a.set_xlabel(f"{names[i]} (m)")
    a.set_ylabel(f"{names[j]} (m)")
    a.set_aspect("equal", adjustable="datalim")
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    a.set_title(f"{title or 'Trajectory'}: world {names[i]}-{names[j]} plane (the two axes of "
                f"largest spread)", fontsize=9)
    return _save(fig, path)


def evaluation_plots(res, out) -> list[str]:
    """The three figures of an :class:`~posenet_euler.paper.evaluate.EvalResult` into ``out``."""
    out = Path(out)
    scene = res.summary.get("scene")
    tag = f" ({scene})" if scene else ""
    starts = sequence_starts(res.images)
    plot_errors_per_frame(res.position_errors, res.orientation_errors, out / EVAL_PLOTS[0],
                          "Orientation and position errors of the test frames" + tag, starts)
    plot_error_cdf(res.position_errors, res.orientation_errors, out / EVAL_PLOTS[1],
                   "Cumulative error distributions" + tag)
    plot_trajectory(res.true_pos, res.pred_pos, out / EVAL_PLOTS[2], "Trajectory" + tag, starts)
    return list(EVAL_PLOTS)


# -- training logs -----------------------------------------------------------------------------

_NUM = r"([-+]?(?:nan|inf|\d+\.?\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?))"
_RE_ITER = re.compile(r"Iteration (\d+) \([^)]*\), loss = " + _NUM)
_RE_TESTING = re.compile(r"Iteration (\d+), Testing net \(#(\d+)\)")
_RE_OUTPUT = re.compile(r"(Train|Test) net output #(\d+): (\S+) = " + _NUM)
_RE_LR = re.compile(r"Iteration (\d+), lr = " + _NUM)
_RE_FINAL = re.compile(r"Iteration (\d+), loss = " + _NUM)


@dataclass
class TrainingLog:
    """What a Caffe-format training log says, per iteration (in log order, restarts included)."""
    iterations: list[int] = field(default_factory=list)
    loss: list[float] = field(default_factory=list)           # the displayed (smoothed) loss
    lr: dict[int, float] = field(default_factory=dict)
    train_outputs: dict[str, tuple[list[int], list[float]]] = field(default_factory=dict)
    test_outputs: dict[str, tuple[list[int], list[float]]] = field(default_factory=dict)
    final: tuple[int, float] | None = None                    # "Iteration N, loss = X" at the end


def parse_training_log(source) -> TrainingLog:
    """A log file path (or an iterable of lines) in Caffe's / our glog form."""
    if isinstance(source, (str, os.PathLike)):
        if os.path.lexists(source):
            check_input(source, "log", None, DataError)  # a FIFO would block the open
        with open(source, errors="replace") as fh:
            lines = fh.readlines()
    else:
        lines = list(source)
    out = TrainingLog()
    cur_iter, test_iter, test_net = None, None, 0
    for line in lines:
        m = _RE_ITER.search(line)
        if m:
            cur_iter = int(m.group(1))
            out.iterations.append(cur_iter)
            out.loss.append(float(m.group(2)))
            continue
        m = _RE_OUTPUT.search(line)
        if m:
            kind, _, name, v = m.groups()
            if kind == "Train":
                if cur_iter is None:
                    continue
                series, it = out.train_outputs.setdefault(name, ([], [])), cur_iter
            else:
                if test_iter is None:
                    continue
                key = name if test_net == 0 else f"#{test_net} {name}"
                series, it = out.test_outputs.setdefault(key, ([], [])), test_iter
            series[0].append(it)
            series[1].append(float(v))
            continue
        m = _RE_TESTING.search(line)
        if m:
            test_iter, test_net = int(m.group(1)), int(m.group(2))
            continue
        m = _RE_LR.search(line)
        if m:
            out.lr[int(m.group(1))] = float(m.group(2))
            continue
        m = _RE_FINAL.search(line)
        if m:
            out.final = (int(m.group(1)), float(m.group(2)))
    return out


def log_title(path) -> str:
    """A subplot title: the run folder (<scene>/<model>) for generic names like train.log."""
    p = Path(path)
    stem = p.name.split(".")[0]
    if stem in ("train", "log", "caffe", "training", "") and p.parent.name:
        return f"{p.parent.parent.name}/{p.parent.name}" if p.parent.parent.name else p.parent.name
    return stem


def log_series(lg: TrainingLog) -> list[tuple[str, list, list, str]]:
    """(label, iterations, values, style) of everything a log's panel draws: the displayed
    (smoothed) training loss, each train output, each test output, labelled train / test."""
    out = []
    if lg.iterations:
        out.append(("train loss (smoothed)", lg.iterations, lg.loss, "train-loss"))
    out += [(f"train {name}", its, vals, "train") for name, (its, vals) in lg.train_outputs.items()]
    out += [(f"test {name}", its, vals, "test") for name, (its, vals) in lg.test_outputs.items()]
    return out


def wants_log_scale(values, ratio: float = LOG_SCALE_RATIO) -> bool:
    """Whether positive values span more than ``ratio`` (the y axis is then logarithmic)."""
    v = np.asarray([x for x in values if np.isfinite(x) and x > 0], float)
    return v.size > 1 and v.max() > ratio * v.min()


def plot_training_logs(logs, path) -> Path:
    """Fig. 2: one panel per (title, TrainingLog): loss, its terms and any test outputs, train
    and test series labelled; a log-scale y axis when the values span more than 100x."""
    logs = list(logs)
    n = max(len(logs), 1)
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    fig, ax = _figure(rows, cols, (7.0 * cols, 3.6 * rows))
    for i, a in enumerate(ax.ravel()):
        if i >= len(logs):
            a.set_visible(False)
            continue
        title, lg = logs[i]
        series = log_series(lg)
        for label, its, vals, style in series:
            if style == "train-loss":
                a.plot(its, vals, lw=1.4, color="k", label=label)
            elif style == "train":
                a.plot(its, vals, lw=0.8, alpha=0.8, label=label)
            else:
                a.plot(its, vals, "o--", ms=3, lw=0.8, label=label)
        if not series:
            a.text(0.5, 0.5, "no iterations in the log", ha="center", va="center",
                   transform=a.transAxes)
        log_y = wants_log_scale([v for _, _, vals, _ in series for v in vals])
        if log_y:
            a.set_yscale("log")
        a.set_title(title)
        a.set_xlabel("iteration")
        a.set_ylabel("loss" + (" (log scale)" if log_y else ""))
        a.grid(alpha=0.3)
        if series:
            a.legend(fontsize=7, loc="upper right")
    return _save(fig, path)


__all__ = ["EVAL_PLOTS", "TrainingLog", "log_series", "wants_log_scale", "trajectory_plane", "sequence_starts", "new_figure", "save_figure", "parse_training_log", "plot_training_logs", "log_title",
           "plot_errors_per_frame", "plot_error_cdf", "plot_trajectory", "evaluation_plots"]
