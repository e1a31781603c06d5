"""mcpo_jax.report.significance against independent references: scipy's Welch t-test and its confidence interval, the
Welch-Satterthwaite interval written out with numpy, a Monte Carlo coverage check, the t band of
``mean_ci``; degenerate samples and bad input.

(Named ``test_stats_welch.py``: without ``__init__.py`` files pytest needs unique test-file basenames.)
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.stats

from mcpo_jax.report import significance as stats


def _close(x: float, y: float, rtol: float = 1e-9, atol: float = 1e-300) -> bool:
    return bool(np.isclose(x, y, rtol=rtol, atol=atol))


def _welch_ci_by_hand(a: np.ndarray, b: np.ndarray, level: float) -> tuple[float, float, float]:
    va, vb = np.var(a, ddof=1) / a.size, np.var(b, ddof=1) / b.size
    dof = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    diff = a.mean() - b.mean()
    half = scipy.stats.t.ppf(0.5 + 0.5 * level, dof) * math.sqrt(va + vb)
    return diff, diff - half, diff + half


def test_welch_matches_scipy_on_random_samples() -> None:
    rng = np.random.default_rng(0)
    for _ in range(120):
        na, nb = rng.integers(2, 30, size=2)
        a = rng.normal(rng.normal(0, 2), rng.uniform(0.01, 20), na)
        b = rng.normal(rng.normal(0, 2), rng.uniform(0.01, 20), nb)
        if rng.random() < 0.2:  # well separated samples: tiny p values
            b = b + 50.0
        for alt in stats.ALTERNATIVES:
            t, dof, p = stats.welch_t_test(a, b, alt)
            ref = scipy.stats.ttest_ind(a, b, equal_var=False, alternative=alt)
            assert _close(t, ref.statistic, 1e-10), (alt, t, ref)
            assert _close(dof, ref.df, 1e-10), (alt, dof, ref.df)
            assert _close(p, ref.pvalue, 1e-8, 1e-280), (alt, p, ref.pvalue)


def test_welch_matches_scipy_with_ties_and_one_constant_sample() -> None:
    cases = [([1.0, 1.0, 2.0, 2.0], [1.0, 2.0, 2.0]),  # ties inside samples
             ([3.0, 3.0, 3.0], [1.0, 2.0, 4.0, 2.5]),  # a is constant
             ([0.1, 0.7, 0.4], [0.5, 0.5])]  # b is constant
    for a, b in cases:
        for alt in stats.ALTERNATIVES:
            t, dof, p = stats.welch_t_test(a, b, alt)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # scipy's "precision loss" on constant samples
                ref = scipy.stats.ttest_ind(a, b, equal_var=False, alternative=alt)
            assert _close(t, ref.statistic) and _close(dof, ref.df) and _close(p, ref.pvalue), (a, b, alt)


def test_both_samples_constant_is_documented_not_a_crash() -> None:
    # Different constants: the difference is certain.
    assert stats.welch_t_test([2.0, 2.0], [1.0, 1.0, 1.0], "greater")[::2] == (math.inf, 0.0)
    assert stats.welch_t_test([2.0, 2.0], [1.0, 1.0, 1.0], "less")[::2] == (math.inf, 1.0)
    assert stats.welch_t_test([0.0, 0.0], [1.0, 1.0], "two-sided")[::2] == (-math.inf, 0.0)
    assert stats.welch_t_test([0.0, 0.0], [1.0, 1.0], "less")[::2] == (-math.inf, 0.0)
    assert math.isnan(stats.welch_t_test([0.0, 0.0], [1.0, 1.0])[1])
    assert stats.welch_diff_ci([2.0, 2.0], [1.0, 1.0, 1.0]) == (1.0, 1.0, 1.0)
    # All ties: no evidence either way.
    t, dof, p = stats.welch_t_test([0.1, 0.1, 0.1], [0.1, 0.1], "two-sided")
    assert (t, p) == (0.0, 1.0) and math.isnan(dof)
    assert stats.welch_t_test([0.1, 0.1, 0.1], [0.1, 0.1], "greater")[2] == 0.5
    # Equal values whose floating-point mean is off in the last bit still tie.
    assert np.mean([0.1] * 7) != np.mean([0.1] * 5)
    assert stats.welch_t_test([0.1] * 7, [0.1] * 5, "less")[::2] == (0.0, 0.5)
    assert stats.welch_diff_ci([0.1] * 7, [0.1] * 5) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(("a", "b", "alternative", "field"), [
    ([1.0], [1.0, 2.0], "greater", "a"),
    ([1.0, 2.0], [], "greater", "b"),
    ([1.0, float("nan")], [1.0, 2.0], "greater", "a"),
    ([1.0, 2.0], [1.0, float("inf")], "less", "b"),
    ([[1.0, 2.0]], [1.0, 2.0], "less", "a"),
    (["x", "y"], [1.0, 2.0], "less", "a"),
    ([1.0, 2.0], [1.0, 3.0], "bigger", "alternative"),
])
def test_bad_input_raises_value_error_naming_it(a, b, alternative, field) -> None:
    with pytest.raises(ValueError, match=f"^{field}"):
        stats.welch_t_test(a, b, alternative)
    if field != "alternative":
        with pytest.raises(ValueError, match=f"^{field}"):
            stats.welch_diff_ci(a, b)


@pytest.mark.parametrize("level", [0.0, 1.0, 1.5, -0.1, float("nan")])
def test_bad_level_raises(level: float) -> None:
    with pytest.raises(ValueError, match="level"):
        stats.welch_diff_ci([1.0, 2.0], [3.0, 5.0], level)
    with pytest.raises(ValueError, match="level"):
        stats.mean_ci([1.0, 2.0], level=level)


def test_welch_diff_ci_matches_the_formula_and_scipy() -> None:
    rng = np.random.default_rng(3)
    has_ci = hasattr(scipy.stats.ttest_ind([1.0, 2.0], [1.0, 3.0], equal_var=False), "confidence_interval")
    for _ in range(100):
        na, nb = rng.integers(2, 15, size=2)
        a = rng.normal(rng.normal(0, 5), rng.uniform(0.01, 10), na)
        b = rng.normal(rng.normal(0, 5), rng.uniform(0.01, 10), nb)
        for level in (0.5, 0.9, 0.95, 0.999):
            diff, lo, hi = stats.welch_diff_ci(a, b, level)
            ref = _welch_ci_by_hand(a, b, level)
            assert _close(diff, ref[0], 1e-12, 1e-12) and _close(lo, ref[1], 1e-9) and _close(hi, ref[2], 1e-9)
            assert lo < diff < hi
            if has_ci:
                ci = scipy.stats.ttest_ind(a, b, equal_var=False).confidence_interval(level)
                assert _close(lo, ci.low, 1e-9) and _close(hi, ci.high, 1e-9), (level, lo, hi, ci)
    # The interval and the two-sided test agree: 0 lies outside the 95% interval exactly when p < 0.05.
    for shift in np.linspace(0.0, 3.0, 31):
        a, b = np.array([0.1, 0.5, 0.9, 1.3]) + shift, np.array([0.0, 0.4, 1.1])
        _, lo, hi = stats.welch_diff_ci(a, b, 0.95)
        p = stats.welch_t_test(a, b, "two-sided")[2]
        assert (p < 0.05) == (not lo <= 0.0 <= hi), (shift, p, lo, hi)


def test_welch_diff_ci_covers_the_true_difference_at_its_level() -> None:
    # Small, unequal samples with unequal variances (where a pooled interval would be wrong).
    rng = np.random.default_rng(4)
    reps, true_diff = 2000, 1.5
    a = rng.normal(1.5, 4.0, size=(reps, 4))
    b = rng.normal(0.0, 0.5, size=(reps, 12))
    for level in (0.8, 0.95):
        hits = 0
        for i in range(reps):
            _, lo, hi = stats.welch_diff_ci(a[i], b[i], level)
            hits += lo <= true_diff <= hi
        se = math.sqrt(level * (1 - level) / reps)
        assert abs(hits / reps - level) < 4 * se + 0.01, (level, hits / reps)


def test_mean_ci_is_the_t_interval_and_skips_nan() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(6, 4))
    x[2, 1] = np.nan
    x[:, 3] = np.nan
    x[1:, 2] = np.nan  # one value: the band collapses to it
    mean, lo, hi, n = stats.mean_ci(x, axis=0)
    assert n.tolist() == [6, 5, 1, 0]
    for j in (0, 1):
        col = x[:, j][np.isfinite(x[:, j])]
        ref = scipy.stats.t.interval(0.95, len(col) - 1, loc=col.mean(), scale=scipy.stats.sem(col))
        assert _close(lo[j], ref[0], 1e-10) and _close(hi[j], ref[1], 1e-10) and _close(mean[j], col.mean())
    assert lo[2] == hi[2] == mean[2] == x[0, 2]
    assert np.isnan(mean[3]) and np.isnan(lo[3])
    # Along axis 1 and at another level.
    mean1, lo1, hi1, n1 = stats.mean_ci(x[1:3, :2], level=0.8, axis=1)
    assert n1.tolist() == [2, 1]
    ref = scipy.stats.t.interval(0.8, 1, loc=x[1, :2].mean(), scale=scipy.stats.sem(x[1, :2]))
    assert _close(lo1[0], ref[0], 1e-10) and _close(hi1[0], ref[1], 1e-10)
    assert lo1[1] == hi1[1] == mean1[1] == x[2, 0]
