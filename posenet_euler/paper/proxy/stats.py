"""Statistics of the proxy study over seeds: Student's t intervals and the paired t-test.

A cell (scene x method x solver) holds one figure per seed. :func:`t_interval` is its mean and the
95 % interval ``mean +- t(0.975, n-1) s / sqrt(n)`` (Student's t, n - 1 degrees of freedom; the
seeds as independent draws of the training's randomness, renders fixed). :func:`paired_t` tests an
Euler - quaternion difference paired over seeds (seed k of both methods shares its initialisation
seed and data order): t = mean(d) / (s_d / sqrt(n)), two-sided p from Student's t with n - 1
degrees of freedom; a difference is *resolved* when p < 0.05, i.e. when the 95 % t-interval of the
paired differences excludes 0. The t distribution is computed here (the regularized incomplete
beta function by its continued fraction, Numerical Recipes §6.4) because scipy is a test-only
dependency; tests/test_proxy_stats.py checks it against scipy.stats.
"""
from __future__ import annotations

import math

LEVEL = 0.95
ALPHA = 1.0 - LEVEL


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (Lentz's method)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
          + a * math.log(x) + b * math.log1p(-x))
    front = math.exp(ln)
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` degrees of freedom."""
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def t_ppf(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t (bisection on :func:`t_cdf`, to 1e-12)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_ppf: p must be in (0, 1), got {p}")
    if p < 0.5:
        return -t_ppf(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = (lo + hi) / 2.0
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12:
            break
    return (lo + hi) / 2.0


def _mean_sd(xs) -> tuple[int, float, float]:
    xs = [float(x) for x in xs]
    n = len(xs)
    m = sum(xs) / n
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1)) if n > 1 else float("nan")
    return n, m, sd


def t_interval(xs, level: float = LEVEL) -> dict:
    """{"n", "mean", "sd", "lo", "hi"}: the mean of ``xs`` and its ``level`` Student-t interval
    (lo = hi = mean for one value: no interval, ``sd`` NaN)."""
    if not len(xs):
        raise ValueError("t_interval: no values")
    n, m, sd = _mean_sd(xs)
    if n < 2:
        return {"n": n, "mean": m, "sd": sd, "lo": m, "hi": m}
    half = t_ppf(0.5 + level / 2.0, n - 1) * sd / math.sqrt(n)
    return {"n": n, "mean": m, "sd": sd, "lo": m - half, "hi": m + half}


def paired_t(a, b, alpha: float = ALPHA) -> dict:
    """The paired t-test of a - b (equal-length sequences, paired by position): {"n", "mean_diff",
    "lo", "hi" (its 1 - alpha interval), "t", "p" (two-sided), "resolved" (p < alpha)}. With
    fewer than 2 pairs, or all differences equal to 0, nothing is resolved (p = 1 for no
    difference; a constant non-zero difference has p = 0)."""
    if len(a) != len(b):
        raise ValueError(f"paired_t: {len(a)} values against {len(b)}")
    d = [float(x) - float(y) for x, y in zip(a, b)]
    if len(d) < 2:
        return {"n": len(d), "mean_diff": d[0] if d else float("nan"), "lo": float("nan"),
                "hi": float("nan"), "t": float("nan"), "p": float("nan"), "resolved": False}
    n, m, sd = _mean_sd(d)
    iv = t_interval(d, 1.0 - alpha)
    if sd == 0.0:
        t, p = (0.0, 1.0) if m == 0.0 else (math.copysign(math.inf, m), 0.0)
    else:
        t = m / (sd / math.sqrt(n))
        p = 2.0 * (1.0 - t_cdf(abs(t), n - 1))
    return {"n": n, "mean_diff": m, "lo": iv["lo"], "hi": iv["hi"], "t": t, "p": p,
            "resolved": bool(p < alpha)}


def sign_test(diffs) -> dict:
    """The two-sided sign test of "a - b is as often positive as negative" over ``diffs`` (one
    per scene: scenes as the units): {"n" (non-zero diffs), "positive", "negative", "p"}, p =
    min(1, 2 P(X <= min(pos, neg))) for X ~ Binomial(n, 1/2). Seven of seven alike: p = 0.0156."""
    pos = sum(1 for d in diffs if d > 0)
    neg = sum(1 for d in diffs if d < 0)
    n = pos + neg
    if n == 0:
        return {"n": 0, "positive": 0, "negative": 0, "p": 1.0}
    tail = sum(math.comb(n, k) for k in range(min(pos, neg) + 1)) / 2.0 ** n
    return {"n": n, "positive": pos, "negative": neg, "p": min(1.0, 2.0 * tail)}
