"""posenet_euler.plots: training-log parsing (Caffe's and ours) and the PNG figures."""
from __future__ import annotations

import numpy as np
import pytest

from posenet_euler import plots
from posenet_euler.cli import main

PNG = b"\x89PNG\r\n\x1a\n"

OUR_LOG = """\
I20261212 09:00:00.000001  4242 base.py:212] Iteration 0 (0 iter/s, 0.01s/20 iters), loss = 9.5
I20261212 09:00:00.000002  4242 base.py:226]     Train net output #0: loss1_rot = 4 (* 0.3 = 1.2 loss)
I20261212 09:00:00.000003  4242 base.py:226]     Train net output #1: loss3_xyz = 2.5 (* 1 = 2.5 loss)
I20261212 09:00:00.000004  4242 sgd.py:55] Iteration 0, lr = 0.001
I20261212 09:00:01.000000  4242 base.py:237] Iteration 20, Testing net (#0)
I20261212 09:00:01.000001  4242 base.py:226]     Test net output #0: loss3_xyz = 1.75 (* 1 = 1.75 loss)
I20261212 09:00:01.000005  4242 base.py:212] Iteration 20 (12.5 iter/s, 1.6s/20 iters), loss = -nan
I20261212 09:00:01.000006  4242 base.py:226]     Train net output #0: loss1_rot = 3e-1 (* 0.3 = 0.09 loss)
I20261212 09:00:01.000007  4242 base.py:163] Iteration 40, loss = 1.25
"""


def test_parse_caffe_golden_log(golden_dir):
    lg = plots.parse_training_log(golden_dir / "solvers" / "sgd_step.caffe_train.log")
    assert lg.iterations == [0, 1, 2, 3, 4, 5]
    assert lg.loss == [5.52445, 2.81578, 3.13384, 2.13749, 2.56147, 2.73889]
    assert sorted(lg.train_outputs) == ["loss_euler", "loss_xyz"]
    assert lg.train_outputs["loss_xyz"] == ([0, 1, 2, 3, 4, 5],
                                            [1.98683, 1.62464, 2.54547, 1.2663, 1.13424, 1.55977])
    assert lg.lr[2] == 0.005
    assert lg.final == (6, 2.73263)
    assert lg.test_outputs == {}


def test_parse_our_log_with_tests_and_nan():
    lg = plots.parse_training_log(OUR_LOG.splitlines(True))
    assert lg.iterations == [0, 20]
    assert lg.loss[0] == 9.5 and np.isnan(lg.loss[1])
    assert lg.train_outputs["loss1_rot"] == ([0, 20], [4.0, 0.3])
    assert lg.test_outputs == {"loss3_xyz": ([20], [1.75])}
    assert lg.lr == {0: 0.001} and lg.final == (40, 1.25)


def test_plot_log_command_on_golden_log(golden_dir, tmp_path, capsys):
    log = golden_dir / "solvers" / "sgd_step.caffe_train.log"
    out = tmp_path / "fig2.png"
    assert main(["plot-log", str(log), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG
    assert "6 iterations (0..5)" in capsys.readouterr().out
    # Several logs: one panel each (Fig. 2 has eight).
    mine = tmp_path / "chess" / "posenet_euler" / "train.log"
    mine.parent.mkdir(parents=True)
    mine.write_text(OUR_LOG)
    assert plots.log_title(mine) == "chess/posenet_euler"
    assert main(["plot-log", str(mine), str(log), "--out", str(tmp_path / "both.png")]) == 0
    assert (tmp_path / "both.png").read_bytes()[:8] == PNG
    assert main(["plot-log", str(mine)]) == 0          # default: beside the log
    assert (mine.parent / "train.loss.png").read_bytes()[:8] == PNG
    assert main(["plot-log", str(tmp_path / "missing.log")]) == 2


def test_evaluation_figures(tmp_path):
    rng = np.random.default_rng(0)
    pos = np.abs(rng.normal(size=50))
    ori = np.abs(rng.normal(scale=10, size=50))
    xyz = np.cumsum(rng.normal(size=(50, 3)), 0)
    images = [f"seq-0{1 + (i >= 20) + (i >= 35)}/frame-{i:06d}.color.png" for i in range(50)]
    starts = plots.sequence_starts(images)
    assert starts == [20, 35] and plots.sequence_starts(["a.png", "b.png"]) == []
    for f, args in ((plots.plot_errors_per_frame, (pos, ori)), (plots.plot_error_cdf, (pos, ori)),
                    (plots.plot_trajectory, (xyz, xyz + 0.1))):
        kw = {} if f is plots.plot_error_cdf else {"starts": starts}
        p = f(*args, tmp_path / f"{f.__name__}.png", **kw)
        assert p.read_bytes()[:8] == PNG
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted(
        f"{n}.png" for n in ("plot_errors_per_frame", "plot_error_cdf", "plot_trajectory"))


def test_plot_of_an_empty_log(tmp_path):
    lg = plots.parse_training_log(["nothing here\n"])
    assert lg.iterations == [] and lg.final is None
    assert plots.plot_training_logs([("empty", lg)], tmp_path / "e.png").is_file()
    with pytest.raises(FileNotFoundError):
        plots.parse_training_log(tmp_path / "nope.log")


def test_training_log_series_are_labelled_and_wide_ranges_get_a_log_axis():
    lg = plots.parse_training_log([
        "I1215 01:00:00.000000  1 solver.py:1] Iteration 0 (0 iter/s, 0s/20 iters), loss = 15547",
        "I1215 01:00:00.000000  1 solver.py:1]     Train net output #0: loss3 = 15000",
        "I1215 01:00:00.000000  1 solver.py:1] Iteration 20, Testing net (#0)",
        "I1215 01:00:00.000000  1 solver.py:1]     Test net output #0: loss3 = 900",
        "I1215 01:00:00.000000  1 solver.py:1] Iteration 20 (1 iter/s, 20s/20 iters), loss = 612",
        "I1215 01:00:00.000000  1 solver.py:1]     Train net output #0: loss3 = 40"])
    labels = [s[0] for s in plots.log_series(lg)]
    assert labels == ["train loss (smoothed)", "train loss3", "test loss3"]
    assert plots.wants_log_scale([15547, 612, 40]) and not plots.wants_log_scale([15547, 612])
    assert not plots.wants_log_scale([0.0, 5.0]) and not plots.wants_log_scale([])


def test_trajectory_plane_is_the_floor_in_either_world():
    rng = np.random.default_rng(0)
    z_up = np.stack([rng.uniform(-5, 5, 50), rng.uniform(-4, 4, 50), 1.5 + 0.05 * rng.normal(size=50)], 1)
    assert plots.trajectory_plane(z_up) == (0, 1)                 # x-y: seen from above
    y_down = z_up[:, [1, 2, 0]]                                   # 7-Scenes: y is the vertical
    assert plots.trajectory_plane(y_down) == (0, 2)               # x-z, not the x-y side view


def _log(its, test_at=(), huge_test_at_0=False):
    lines = []
    for it in its:
        if it in test_at:
            v = 3.2e31 if (it == 0 and huge_test_at_0) else 10.0 + 100.0 / (1 + it)
            lines += [f"I1221 10:00:00.000000  1 base.py:237] Iteration {it}, Testing net (#0)",
                      f"I1221 10:00:00.000000  1 base.py:226]     Test net output #0: l = {v}"]
        lines.append(f"I1221 10:00:00.000000  1 base.py:212] Iteration {it} (1 iter/s, 1s/20 "
                     f"iters), loss = {400.0 / (1 + it)}")
    return "\n".join(lines) + "\n"


def test_the_parts_of_a_resumed_run_are_one_curve(tmp_path, capsys):
    run = tmp_path / "fire" / "posenet_euler_small"
    run.mkdir(parents=True)
    (run / "train.part1.log").write_text(_log(range(0, 50, 10), test_at=(0, 20, 40)))
    (run / "train.log").write_text(_log(range(40, 90, 10), test_at=(40, 60, 80)))
    other = tmp_path / "other.log"
    other.write_text(_log(range(0, 30, 10)))
    groups = plots.run_groups([run / "train.part1.log", run / "train.log", other])
    assert groups == [[run / "train.part1.log", run / "train.log"], [other]]
    lg, resumed = plots.stitch_logs([plots.parse_training_log(p) for p in groups[0]])
    assert resumed == [40] and lg.iterations == [0, 10, 20, 30, 40, 50, 60, 70, 80]
    assert lg.test_outputs["l"][0] == [0, 20, 40, 60, 80]          # 40 once, from the later part
    out = tmp_path / "p.png"
    assert main(["plot-log", str(run / "train.log"), str(run / "train.part1.log"),
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"{run / 'train.log'}: 5 iterations (40..80)" in text
    assert f"{run / 'train.part1.log'}: 5 iterations (0..40)" in text
    assert "one run in 2 parts, resumed at iteration 40; 9 iterations (0..80)" in text
    assert out.read_bytes()[:8] == PNG


def test_iteration_0_test_outliers_do_not_set_the_range_and_are_named(tmp_path, capsys):
    log = tmp_path / "train.log"
    log.write_text(_log(range(0, 100, 10), test_at=(0, 50), huge_test_at_0=True))
    lg = plots.parse_training_log(log)
    assert plots.outliers(lg) == [("test l", 0, 3.2e31)]
    assert main(["plot-log", str(log), "--out", str(tmp_path / "o.png")]) == 0
    assert "test l = 3.2e+31 at iteration 0 is left out of the y range" in capsys.readouterr().out
    from matplotlib.figure import Figure
    seen = {}
    real_save = plots._save

    def grab(fig: Figure, path):
        a = fig.axes[0]
        seen["ylim"], seen["title"] = a.get_ylim(), a.get_title()
        return real_save(fig, path)
    plots._save = grab
    try:
        plots.plot_training_logs([("t", lg)], tmp_path / "o2.png")
    finally:
        plots._save = real_save
    assert seen["ylim"][1] < 1e3 and "1 point(s) above the range" in seen["title"]


@pytest.mark.parametrize("content, says", [
    (b"", "empty file"), (b"I1221 \x00\x01binary", "binary file"),
    (b"I1221 10:00:00.000000  1 sgd.py:55] Iteration 20, lr = 0.001\n", "no training iterations")])
def test_plot_log_refuses_what_is_not_a_training_log(tmp_path, capsys, content, says):
    log = tmp_path / "x.log"
    log.write_bytes(content)
    assert main(["plot-log", str(log)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err and not list(tmp_path.glob("*.png"))


def _figure_of(monkeypatch, draw):
    seen = {}
    real = plots._save

    def grab(fig, path):
        seen["fig"] = fig
        fig.canvas.draw()
        return real(fig, path)
    monkeypatch.setattr(plots, "_save", grab)
    draw()
    return seen["fig"]


def test_trajectory_joins_each_prediction_to_its_frame_and_draws_sequences_apart(tmp_path,
                                                                                  monkeypatch):
    from matplotlib.collections import LineCollection
    t = np.c_[np.arange(10.0), np.zeros(10), np.arange(10.0) ** 0.5]
    p = t + 0.25
    fig = _figure_of(monkeypatch, lambda: plots.plot_trajectory(t, p, tmp_path / "t.png",
                                                                starts=[6]))
    a = fig.axes[0]
    (links,) = [c for c in a.collections if isinstance(c, LineCollection)]
    segs = links.get_segments()
    assert len(segs) == 10
    np.testing.assert_allclose(segs[3], [p[3, [0, 2]], t[3, [0, 2]]])
    truth = [ln for ln in a.lines if ln.get_linestyle() == "-" and len(ln.get_xdata()) > 1]
    assert [len(ln.get_xdata()) for ln in truth] == [6, 4]            # one line per sequence


def test_errors_per_frame_has_integer_frame_ticks(tmp_path, monkeypatch):
    fig = _figure_of(monkeypatch, lambda: plots.plot_errors_per_frame(
        [0.1, 0.5, 0.2, 0.3], [1.0, 2.0, 1.5, 1.2], tmp_path / "e.png"))
    for a in fig.axes:
        ticks = [x for x in a.get_xticks() if a.get_xlim()[0] <= x <= a.get_xlim()[1]]
        assert ticks and all(float(x).is_integer() for x in ticks), ticks
