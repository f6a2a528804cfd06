"""Small sample statistics for seed studies: summaries and paired differences (numpy only).

Used to compare benchmark rows flown over the same network seeds (issue 13): a
row's costs over ``n`` seeds are summarized by :func:`summary`, and two rows
(e.g. two simplification levels) by :func:`paired_difference` over the seeds both
flew, with a two-sided Student-t confidence interval of the mean difference.

Conventions: ``sd`` is the sample standard deviation (``ddof = 1``; NaN for one
value); a difference is ``a - b`` (a row minus its reference); the interval is
``mean +/- t_{1 - (1 - level)/2, n - 1} * sd / sqrt(n)``. The Student-t quantile
is computed here (regularized incomplete beta by its continued fraction, inverted
by bisection; no scipy): within 1e-10 relative of scipy's for the tail
probabilities used here (p <= 0.4 or p >= 0.6), within 1e-9 absolute near the median.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def summary(values: Sequence[float]) -> dict:
    """``{"n", "mean", "sd", "min", "max"}`` of a 1-D sample (``sd`` with ``ddof = 1``; NaN when n < 2).

    Raises ``ValueError`` on an empty sample or one that is not 1-D.
    """
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"summary: need a non-empty 1-D sample, got shape {x.shape}")
    return {"n": int(x.size), "mean": float(x.mean()),
            "sd": float(x.std(ddof=1)) if x.size > 1 else float("nan"),
            "min": float(x.min()), "max": float(x.max())}


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny, eps = 1e-300, 1e-16
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10000):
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
        de = d * c
        h *= de
        if abs(de - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta function ``I_x(a, b)`` for ``a, b > 0``, ``0 <= x <= 1``."""
    if not (a > 0 and b > 0):
        raise ValueError(f"betainc: a and b must be > 0, got {a}, {b}")
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(lbt) * _betacf(a, b, x) / a
    return 1.0 - math.exp(lbt) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """Student-t cumulative distribution function with ``df > 0`` degrees of freedom."""
    if not df > 0:
        raise ValueError(f"t_cdf: df must be > 0, got {df}")
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * betainc(0.5 * df, 0.5, df / (df + t * t))   # P(T > |t|)
    return 1.0 - tail if t > 0 else tail


def t_ppf(p: float, df: float) -> float:
    """Student-t quantile: the ``t`` with ``t_cdf(t, df) = p``, for ``0 < p < 1`` (bisection to ~1e-13)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_ppf: p must be in (0, 1), got {p}")
    if not df > 0:
        raise ValueError(f"t_ppf: df must be > 0, got {df}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_ppf(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:   # bracket (df = 1, p = 0.9995: t = 636.6)
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def paired_difference(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> dict:
    """Paired comparison of two samples over the same units (here: network seeds), ``d = a - b``.

    Args:
      a, b: 1-D samples of equal length ``n >= 2``; ``a[i]`` and ``b[i]`` belong to the same seed.
      level: confidence level of the two-sided interval (default 0.95).

    Returns:
      ``{"n", "mean_diff", "sd_diff", "se", "df", "t_crit", "ci_low", "ci_high", "t_stat", "p_value",
      "significant", "rel_mean_diff"}``: the mean difference, its standard error ``sd / sqrt(n)``, the
      interval ``mean +/- t_crit * se`` with ``t_crit = t_{1 - (1 - level) / 2, n - 1}``, the paired
      t statistic ``mean / se`` and its two-sided p-value, ``significant`` = the interval excludes 0,
      and ``rel_mean_diff`` = ``mean_diff / mean(b)``. When every difference is the same (``sd`` 0),
      the interval is that one value and ``significant`` is True unless it is 0.
    """
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"paired_difference: need two 1-D samples of one length, got {x.shape} and {y.shape}")
    if x.size < 2:
        raise ValueError(f"paired_difference: need at least 2 pairs, got {x.size}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"paired_difference: level must be in (0, 1), got {level}")
    d = x - y
    n = int(d.size)
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    se = sd / math.sqrt(n)
    df = n - 1
    tc = t_ppf(1.0 - 0.5 * (1.0 - level), df)
    lo, hi = mean - tc * se, mean + tc * se
    if se > 0:
        t_stat = mean / se
        p = betainc(0.5 * df, 0.5, df / (df + t_stat * t_stat))   # 2 P(T > |t|), no cancellation
    else:
        t_stat = math.copysign(math.inf, mean) if mean != 0 else float("nan")
        p = 0.0 if mean != 0 else 1.0
    ref = float(y.mean())
    return {"n": n, "mean_diff": mean, "sd_diff": sd, "se": se, "df": df, "t_crit": tc, "ci_low": lo,
            "ci_high": hi, "t_stat": t_stat, "p_value": p, "significant": bool(lo > 0 or hi < 0),
            "rel_mean_diff": mean / ref if ref != 0 else float("nan")}
