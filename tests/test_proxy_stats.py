"""The proxy study's statistics against closed forms and scipy.stats (the test-only oracle)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from posenet_euler.paper.proxy import stats as ps


@pytest.mark.parametrize("df", [1, 2, 3, 5, 10, 30, 100])
def test_t_cdf_and_ppf_against_scipy(df):
    for t in (-5.0, -1.3, -0.2, 0.0, 0.7, 2.1, 8.0):
        assert ps.t_cdf(t, df) == pytest.approx(stats.t.cdf(t, df), abs=1e-10)
    for p in (0.025, 0.3, 0.5, 0.9, 0.975, 0.999):
        assert ps.t_ppf(p, df) == pytest.approx(stats.t.ppf(p, df), abs=1e-8)


def test_t_ppf_closed_forms():
    for p in (0.6, 0.9, 0.975):
        assert ps.t_ppf(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-9)  # Cauchy
        assert ps.t_ppf(p, 2) == pytest.approx((2 * p - 1) / math.sqrt(2 * p * (1 - p)), rel=1e-9)
    assert ps.t_ppf(0.975, 2) == pytest.approx(4.302652729911275, rel=1e-10)


def test_t_interval_against_scipy():
    xs = [1.2, 0.9, 1.6]
    iv = ps.t_interval(xs)
    lo, hi = stats.t.interval(0.95, len(xs) - 1, loc=np.mean(xs), scale=stats.sem(xs))
    assert (iv["lo"], iv["hi"]) == (pytest.approx(lo, rel=1e-9), pytest.approx(hi, rel=1e-9))
    assert iv["n"] == 3 and iv["mean"] == pytest.approx(np.mean(xs))
    one = ps.t_interval([2.0])
    assert one["lo"] == one["hi"] == 2.0 and math.isnan(one["sd"])
    with pytest.raises(ValueError):
        ps.t_interval([])


def test_paired_t_against_scipy_and_edge_cases():
    a, b = [7.0, 6.1, 6.6, 7.4], [5.2, 5.0, 5.9, 5.5]
    r = ps.paired_t(a, b)
    ref = stats.ttest_rel(a, b)
    assert r["t"] == pytest.approx(ref.statistic, rel=1e-9)
    assert r["p"] == pytest.approx(ref.pvalue, rel=1e-7)
    assert r["resolved"] is bool(ref.pvalue < 0.05) is True
    d = np.subtract(a, b)
    lo, hi = stats.t.interval(0.95, 3, loc=d.mean(), scale=stats.sem(d))
    assert (r["lo"], r["hi"]) == (pytest.approx(lo), pytest.approx(hi))
    noisy = ps.paired_t([1.0, 2.0, 0.5], [1.1, 1.2, 1.4])
    assert noisy["resolved"] is False
    assert noisy["p"] == pytest.approx(stats.ttest_rel([1.0, 2.0, 0.5], [1.1, 1.2, 1.4]).pvalue)
    assert ps.paired_t([1.0, 1.0], [1.0, 1.0])["p"] == 1.0
    assert ps.paired_t([2.0, 3.0], [1.0, 2.0])["resolved"] is True      # constant +1
    assert ps.paired_t([2.0], [1.0])["resolved"] is False
    with pytest.raises(ValueError):
        ps.paired_t([1.0, 2.0], [1.0])


@pytest.mark.parametrize("pos,neg", [(7, 0), (6, 1), (5, 2), (3, 3), (1, 0), (0, 4)])
def test_sign_test_against_scipy_binomtest(pos, neg):
    from scipy.stats import binomtest

    t = ps.sign_test([1.0] * pos + [-2.0] * neg + [0.0])      # a zero difference is dropped
    assert (t["n"], t["positive"], t["negative"]) == (pos + neg, pos, neg)
    assert t["p"] == pytest.approx(binomtest(pos, pos + neg, 0.5).pvalue, rel=1e-12)
    assert ps.sign_test([7 for _ in range(7)])["p"] == pytest.approx(2 / 128)
    assert ps.sign_test([])["p"] == 1.0
