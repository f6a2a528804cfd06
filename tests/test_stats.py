"""mpnc_jax.stats against scipy.stats (an independent implementation), and its edge cases."""
from __future__ import annotations

import numpy as np
import pytest

from mpnc_jax import stats

scipy_stats = pytest.importorskip("scipy.stats")

DFS = [1, 2, 3, 4, 5, 7, 9, 15, 30, 100, 1000]


@pytest.mark.parametrize("df", DFS)
def test_t_ppf_matches_scipy_in_the_tails(df):
    for p in (0.6, 0.75, 0.9, 0.95, 0.975, 0.995, 0.9995, 0.4, 0.025, 1e-6):
        assert stats.t_ppf(p, df) == pytest.approx(scipy_stats.t.ppf(p, df), rel=1e-10), p


@pytest.mark.parametrize("df", DFS)
def test_t_ppf_near_the_median_and_t_cdf(df):
    # near p = 0.5 the quantile is ~1e-4: absolute accuracy (the cdf is computed as 1 - tail)
    for p in (0.5, 0.5001, 0.4999):
        assert stats.t_ppf(p, df) == pytest.approx(scipy_stats.t.ppf(p, df), abs=1e-9)
    for t in (-50.0, -3.0, -0.1, 0.0, 0.7, 2.2, 12.0):
        assert stats.t_cdf(t, df) == pytest.approx(scipy_stats.t.cdf(t, df), rel=1e-11, abs=1e-15)


def test_betainc_matches_scipy():
    special = pytest.importorskip("scipy.special")
    for a, b, x in [(0.5, 0.5, 0.3), (2.0, 3.0, 0.9), (15.0, 0.5, 0.99), (0.5, 7.0, 1e-4), (50.0, 50.0, 0.5)]:
        assert stats.betainc(a, b, x) == pytest.approx(special.betainc(a, b, x), rel=1e-11)


@pytest.mark.parametrize("n,shift", [(2, 0.3), (3, -1.0), (8, 0.05), (8, 2.0), (31, 0.0)])
def test_paired_difference_matches_ttest_rel(n, shift):
    rng = np.random.default_rng(n)
    b = 500 + 10 * rng.normal(size=n)
    a = b + shift + rng.normal(scale=0.5, size=n)
    got = stats.paired_difference(a, b)
    ref = scipy_stats.ttest_rel(a, b)
    assert got["t_stat"] == pytest.approx(ref.statistic, rel=1e-12)
    assert got["p_value"] == pytest.approx(ref.pvalue, rel=1e-8, abs=1e-300)
    d = a - b
    sem = scipy_stats.sem(d)
    lo, hi = scipy_stats.t.interval(0.95, n - 1, loc=d.mean(), scale=sem)
    assert (got["ci_low"], got["ci_high"]) == (pytest.approx(lo, rel=1e-10), pytest.approx(hi, rel=1e-10))
    assert got["significant"] == (ref.pvalue < 0.05)
    assert got["mean_diff"] == pytest.approx(d.mean(), rel=1e-14)
    assert got["rel_mean_diff"] == pytest.approx(d.mean() / b.mean(), rel=1e-14)


def test_paired_difference_other_level_and_order():
    a, b = [1.0, 2.0, 4.0, 3.5], [0.5, 1.9, 3.0, 3.6]
    g90 = stats.paired_difference(a, b, level=0.90)
    lo, hi = scipy_stats.t.interval(0.90, 3, loc=np.mean(np.subtract(a, b)), scale=scipy_stats.sem(np.subtract(a, b)))
    assert (g90["ci_low"], g90["ci_high"]) == (pytest.approx(lo, rel=1e-10), pytest.approx(hi, rel=1e-10))
    rev = stats.paired_difference(b, a, level=0.90)
    assert rev["mean_diff"] == pytest.approx(-g90["mean_diff"]) and rev["ci_low"] == pytest.approx(-g90["ci_high"])


def test_paired_difference_constant_differences():
    same = stats.paired_difference([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert same["mean_diff"] == 0.0 and not same["significant"] and same["p_value"] == 1.0
    shifted = stats.paired_difference([2.0, 3.0, 4.0], [1.0, 2.0, 3.0])
    assert shifted["significant"] and shifted["ci_low"] == shifted["ci_high"] == pytest.approx(1.0)


def test_summary_matches_numpy_and_scipy():
    x = [561.0, 578.0, 578.5, 574.0, 570.0]
    s = stats.summary(x)
    d = scipy_stats.describe(x)
    assert s["n"] == 5 and s["mean"] == pytest.approx(d.mean) and s["sd"] == pytest.approx(np.sqrt(d.variance))
    assert (s["min"], s["max"]) == d.minmax
    assert np.isnan(stats.summary([3.0])["sd"])


@pytest.mark.parametrize("call", [
    lambda: stats.summary([]),
    lambda: stats.summary([[1.0, 2.0]]),
    lambda: stats.paired_difference([1.0], [2.0]),
    lambda: stats.paired_difference([1.0, 2.0], [2.0, 3.0, 4.0]),
    lambda: stats.paired_difference([1.0, 2.0], [2.0, 3.0], level=1.0),
    lambda: stats.t_ppf(1.0, 3),
    lambda: stats.t_ppf(0.9, 0),
])
def test_bad_input_raises(call):
    with pytest.raises(ValueError):
        call()
