"""Our training log read by the rules of BVLC Caffe's tools/extra/parse_log.py (and
extract_seconds.py), re-implemented here: the first token minus its level letter is %m%d, the
second %H:%M:%S.%f, the year is the log file's; seconds count from the line saying "Solving";
rows come from the "Iteration N", "lr = X", "Train net output #k" and "Test net output #k" lines."""
import datetime as dt
import math
import re
import time
from collections import OrderedDict

import numpy as np
import pytest

from posenet_euler import get_solver, log

ITERATION = re.compile(r"Iteration (\d+)")
TRAIN_OUT = re.compile(r"Train net output #(\d+): (\S+) = ([\.\deE+-]+)")
TEST_OUT = re.compile(r"Test net output #(\d+): (\S+) = ([\.\deE+-]+)")
LR = re.compile(r"lr = ([-+]?[0-9]*\.?[0-9]+([eE]?[-+]?[0-9]+)?)")


def line_time(line: str, year: int) -> dt.datetime:
    first, clock = line.split()[:2]
    month, day = int(first[1:3]), int(first[3:])
    whole, frac = clock.rsplit(".", 1)
    h, m, s = (int(x) for x in whole.split(":"))
    return dt.datetime(year, month, day, h, m, s, int(frac))


def _add_output(regex, row, rows, line, iteration, seconds, lr):
    match = regex.search(line)
    if match:
        if not row or row["NumIters"] != iteration:
            if row:
                rows.append(row)
            row = OrderedDict(NumIters=iteration, Seconds=seconds, LearningRate=lr)
        row[match.group(2)] = float(match.group(3))
    if row and rows and len(row) == len(rows[0]):
        rows.append(row)
        row = None
    return row


def parse_log(lines, year):
    """parse_log.py's parse_log: (train rows, test rows)."""
    it = iter(lines)
    start = next(line_time(l, year) for l in it if "Solving" in l)
    iteration, lr, last = -1.0, float("nan"), start
    train, test, train_row, test_row = [], [], None, None
    for line in it:
        m = ITERATION.search(line)
        if m:
            iteration = float(m.group(1))
        if iteration == -1:
            continue
        try:
            t = line_time(line, year)
        except ValueError:
            continue
        if t.month < last.month:
            year += 1
            t = line_time(line, year)
        last = t
        seconds = (t - start).total_seconds()
        m = LR.search(line)
        if m:
            lr = float(m.group(1))
        train_row = _add_output(TRAIN_OUT, train_row, train, line, iteration, seconds, lr)
        test_row = _add_output(TEST_OUT, test_row, test, line, iteration, seconds, lr)
    for rows in (train, test):
        if len(rows) > 1:
            rows[0]["LearningRate"] = rows[1]["LearningRate"]
    return train, test


NET = """name: "tiny_log"
layer { name: "data" type: "DummyData" top: "x" top: "y" include { phase: TRAIN }
        dummy_data_param { shape { dim: 6 dim: 4 } shape { dim: 6 dim: 2 }
                           data_filler { type: "gaussian" } data_filler { type: "constant" value: 0.5 } } }
layer { name: "data" type: "DummyData" top: "x" top: "y" include { phase: TEST }
        dummy_data_param { shape { dim: 6 dim: 4 } shape { dim: 6 dim: 2 }
                           data_filler { type: "gaussian" } data_filler { type: "constant" value: 0.5 } } }
layer { name: "ip" type: "InnerProduct" bottom: "x" top: "p"
        inner_product_param { num_output: 2 weight_filler { type: "gaussian" std: 0.5 } } }
layer { name: "loss" type: "EuclideanLoss" bottom: "p" bottom: "y" top: "loss" }
"""


def test_parse_log_rules_read_our_training_log(tmp_path, monkeypatch):
    monkeypatch.delenv("GLOG_log_year_in_prefix", raising=False)
    (tmp_path / "net.prototxt").write_text(NET)
    (tmp_path / "solver.prototxt").write_text(
        'net: "net.prototxt" base_lr: 0.1 lr_policy: "step" gamma: 0.5 stepsize: 4 max_iter: 12 '
        'display: 2 test_iter: 1 test_interval: 6 snapshot_after_train: false random_seed: 2\n')
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "train.log"
    f = log.add_file(path)
    try:
        solver = get_solver("solver.prototxt")
        losses = {}
        solver.callbacks.append(lambda s: losses.__setitem__(s.iter - 1, float(s.net.blobs["loss"].detach())))
        t0 = time.time()
        solver.solve()
        elapsed = time.time() - t0
    finally:
        log.remove_file(f)
    lines = path.read_text().splitlines()
    train, test = parse_log(lines, dt.datetime.fromtimestamp(path.stat().st_ctime).year)
    assert [r["NumIters"] for r in train] == [0, 2, 4, 6, 8, 10]
    for r in train:
        it = int(r["NumIters"])
        # Caffe prints an iteration's outputs before its "lr =" line, so parse_log gives each row
        # the rate of the display before (the first row copies the second's), on Caffe's logs too.
        assert r["LearningRate"] == pytest.approx(0.1 * 0.5 ** (max(it - 2, 0) // 4)), r
        assert r["loss"] == pytest.approx(losses[it], rel=1e-5), r
    assert [r["NumIters"] for r in test] == [0, 6, 12]
    assert test[-1]["loss"] == pytest.approx(solver.test_scores[0][0], rel=1e-5)
    seconds = [r["Seconds"] for r in train + test]
    assert min(seconds) >= 0 and max(seconds) <= elapsed + 1e-3
    assert [r["Seconds"] for r in train] == sorted(r["Seconds"] for r in train)


def test_year_in_prefix_is_what_parse_log_cannot_read(monkeypatch):
    import io
    buf = io.StringIO()
    log.set_stream(buf)
    try:
        monkeypatch.setenv("GLOG_log_year_in_prefix", "1")
        log.info("Iteration 5, lr = 0.1")
        monkeypatch.delenv("GLOG_log_year_in_prefix")
        log.info("Iteration 6, lr = 0.1")
    finally:
        log.set_stream(None)
    with_year, classic = buf.getvalue().splitlines()
    year = dt.date.today().year
    with pytest.raises(ValueError, match="month must be in 1..12"):
        line_time(with_year, year)
    assert abs((line_time(classic, year) - dt.datetime.now()).total_seconds()) < 60
    assert not math.isnan(float(LR.search(classic).group(1)))
    assert np.isfinite(float(ITERATION.search(classic).group(1)))
