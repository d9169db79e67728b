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
    from matplotlib.ticker import MaxNLocator
    for a in ax[:, 0]:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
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
    (:func:`trajectory_plane`), named in the title and the axis labels: the ground truth one line
    per sequence (``starts``: where each later one begins; a dot marks each start), each
    prediction a dot joined to its ground-truth frame by a thin line (its error in this plane)."""
    from matplotlib.collections import LineCollection
    t, p = np.asarray(true_xyz, float), np.asarray(pred_xyz, float)
    i, j = trajectory_plane(t)
    names = "xyz"
    fig, ax = _figure(1, 1, (6.5, 6.0))
    a = ax[0, 0]
    bounds = [0, *sorted(int(s) for s in starts if 0 < s < len(t)), len(t)]
    a.add_collection(LineCollection(np.stack([p[:, [i, j]], t[:, [i, j]]], 1), colors="tab:red",
                                    linewidths=0.5, alpha=0.35, label="prediction → its frame"))
    for k, (b, e) in enumerate(zip(bounds[:-1], bounds[1:])):
        a.plot(t[b:e, i], t[b:e, j], "-", lw=1.2, color="k",
               label=f"ground truth ({len(bounds) - 1} sequence(s))" if k == 0 else None)
        a.plot(t[b, i], t[b, j], "o", ms=4, color="k", mfc="w",
               label="first frame of a sequence" if k == 0 else None)
    a.plot(p[:, i], p[:, j], ".", ms=3, color="tab:red", alpha=0.8, label="predicted")
    a.set_xlabel(f"{names[i]} (m)")
    a.set_ylabel(f"{names[j]} (m)")
    a.set_aspect("equal", adjustable="datalim")
    a.autoscale_view()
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


# A point this many times the panel's median is left out of the y range (and named on the plot):
# the iteration-0 TEST losses of the small BatchNorm nets are 1e20-1e32 (no statistics yet, as in
# Caffe) against ~1e2 later, and set a log axis of 30 decades that flattens the curve.
OUTLIER_RATIO = 1e6
_PART = re.compile(r"^(?P<stem>.+)\.part(?P<k>\d+)\.log$")


def run_groups(paths) -> list[list[Path]]:
    """The logs of one run together, in order: ``<stem>.part1.log``, ``<stem>.part2.log``, …,
    ``<stem>.log`` of one folder (what ``run --resume`` leaves); any other log on its own."""
    groups: dict[tuple, list] = {}
    for p in map(Path, paths):
        m = _PART.match(p.name)
        stem = m["stem"] if m else (p.name[:-4] if p.name.endswith(".log") else p.name)
        groups.setdefault((str(p.parent.resolve()), stem), []).append(
            (int(m["k"]) if m else 1 << 30, p))
    return [[p for _, p in sorted(g, key=lambda x: x[0])] for g in groups.values()]


def _until(series: tuple[list, list], first: int) -> tuple[list, list]:
    keep = [(i, v) for i, v in zip(*series) if i < first]
    return [i for i, _ in keep], [v for _, v in keep]


def stitch_logs(parts) -> tuple[TrainingLog, list[int]]:
    """One continued :class:`TrainingLog` from the logs of one run's parts, in order, and the
    iterations where each later part resumed (the earlier part is cut there: a resumed run
    repeats the iterations after its snapshot)."""
    out, resumed = TrainingLog(), []
    for lg in parts:
        heads = [s[0] for s in [lg.iterations] + [v[0] for v in (*lg.train_outputs.values(),
                                                                  *lg.test_outputs.values())] if s]
        if heads and (out.iterations or out.train_outputs or out.test_outputs):
            first = min(heads)
            resumed.append(first)
            out.iterations, out.loss = _until((out.iterations, out.loss), first)
            for d in (out.train_outputs, out.test_outputs):
                for k in d:
                    d[k] = _until(d[k], first)
        out.iterations += lg.iterations
        out.loss += lg.loss
        for mine, theirs in ((out.train_outputs, lg.train_outputs),
                             (out.test_outputs, lg.test_outputs)):
            for k, (its, vals) in theirs.items():
                a, b = mine.setdefault(k, ([], []))
                mine[k] = (a + its, b + vals)
        out.lr.update(lg.lr)
        out.final = lg.final or out.final
    return out, resumed


def outliers(lg: TrainingLog) -> list[tuple[str, int, float]]:
    """(series label, iteration, value) of the points above ``OUTLIER_RATIO`` × the median of
    all the log's positive values: left out of the plot's range."""
    series = log_series(lg)
    v = np.asarray([x for _, _, vals, _ in series for x in vals if np.isfinite(x) and x > 0])
    if v.size < 3:
        return []
    limit = OUTLIER_RATIO * float(np.median(v))
    return [(label, it, x) for label, its, vals, _ in series for it, x in zip(its, vals)
            if np.isfinite(x) and x > limit]


def plot_training_logs(logs, path, resumed=None) -> Path:
    """Fig. 2: one panel per (title, TrainingLog): loss, its terms and any test outputs, train
    and test series labelled; a log-scale y axis when the values span more than 100x;
    :func:`outliers` left out of the range and named in the panel; ``resumed`` (a list of
    iterations per log) drawn where a stitched run resumed."""
    from matplotlib.transforms import blended_transform_factory
    logs = list(logs)
    n = max(len(logs), 1)
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    fig, ax = _figure(rows, cols, (7.0 * cols, 3.8 * rows))
    for i, a in enumerate(ax.ravel()):
        if i >= len(logs):
            a.set_visible(False)
            continue
        title, lg = logs[i]
        series = log_series(lg)
        out = outliers(lg)
        bad = {(label, it) for label, it, _ in out}
        kept = []
        for label, its, vals, style in series:
            pts = [(t, v) for t, v in zip(its, vals) if (label, t) not in bad]
            kept += [v for _, v in pts]
            x, y = [t for t, _ in pts], [v for _, v in pts]
            if style == "train-loss":
                a.plot(x, y, lw=1.4, color="k", label=label)
            elif style == "train":
                a.plot(x, y, lw=0.8, alpha=0.8, label=label)
            else:
                a.plot(x, y, "o--", ms=5, mec="k", mew=0.5, lw=0.8, zorder=4, label=label)
        for k, it in enumerate((resumed or [[]] * len(logs))[i]):
            a.axvline(it, color="0.45", ls=":", lw=1.2, label="resumed here" if k == 0 else None)
        if not series:
            a.text(0.5, 0.5, "no iterations in the log", ha="center", va="center",
                   transform=a.transAxes)
        log_y = wants_log_scale(kept)
        if log_y:
            a.set_yscale("log")
        if out:
            top = blended_transform_factory(a.transData, a.transAxes)
            a.plot([it for _, it, _ in out], [0.97] * len(out), "^", color="tab:red", ms=6,
                   transform=top, clip_on=False, zorder=5)
            worst = max(out, key=lambda o: o[2])
            title = (f"{title}\n▲ {len(out)} point(s) above the range, not to scale "
                     f"(> {OUTLIER_RATIO:.0e} × the median):\nup to {worst[2]:.2g}, {worst[0]} at "
                     f"iteration {worst[1]}")
        a.set_title(title, fontsize=9 if out else None)
        a.set_xlabel("iteration")
        a.set_ylabel("loss" + (" (log scale)" if log_y else ""))
        a.grid(alpha=0.3)
        if series:
            a.legend(fontsize=7, loc="upper right")
    return _save(fig, path)


__all__ = ["EVAL_PLOTS", "TrainingLog", "log_series", "wants_log_scale", "trajectory_plane", "sequence_starts", "new_figure", "save_figure", "parse_training_log", "plot_training_logs", "log_title",
           "run_groups", "stitch_logs", "outliers",
           "plot_errors_per_frame", "plot_error_cdf", "plot_trajectory", "evaluation_plots"]
