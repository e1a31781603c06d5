"""mcpo_jax.stats against scipy: Welch's t-test (every alternative), the Student-t functions, the
incomplete beta function, the t-based confidence band; degenerate samples and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.special
import scipy.stats

from mcpo_jax import stats


def _close(x: float, y: float, rtol: float = 1e-9, atol: float = 1e-300) -> bool:
    return bool(np.isclose(x, y, rtol=rtol, atol=atol))


def test_welch_matches_scipy_on_random_samples() -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        na, nb = rng.integers(2, 30, size=2)
        a = rng.normal(rng.normal(0, 2), rng.uniform(0.01, 20), na)
        b = rng.normal(rng.normal(0, 2), rng.uniform(0.01, 20), nb)
        if rng.random() < 0.2:  # large, well separated samples: tiny p values
            b = b + 50.0
        for alt in stats.ALTERNATIVES:
            t, dof, p = stats.welch_t_test(a, b, alt)
            ref = scipy.stats.ttest_ind(a, b, equal_var=False, alternative=alt)
            assert _close(t, ref.statistic, 1e-10), (alt, t, ref)
            assert _close(dof, ref.df, 1e-10), (alt, dof, ref.df)
            assert _close(p, ref.pvalue, 1e-8, 1e-280), (alt, p, ref.pvalue)


@pytest.mark.filterwarnings("ignore:Precision loss:RuntimeWarning")
def test_welch_matches_scipy_with_ties_and_one_constant_sample() -> None:
    cases = [([1.0, 1.0, 2.0, 2.0], [1.0, 2.0, 2.0]),  # ties inside samples
             ([3.0, 3.0, 3.0], [1.0, 2.0, 4.0, 2.5]),  # a is constant
             ([0.1, 0.7, 0.4], [0.5, 0.5])]  # b is constant
    for a, b in cases:
        for alt in stats.ALTERNATIVES:
            t, dof, p = stats.welch_t_test(a, b, alt)
            ref = scipy.stats.ttest_ind(a, b, equal_var=False, alternative=alt)
            assert _close(t, ref.statistic) and _close(dof, ref.df) and _close(p, ref.pvalue), (a, b, alt)


def test_both_samples_constant_is_documented_not_a_crash() -> None:
    # Different constants: the difference is certain.
    assert stats.welch_t_test([2.0, 2.0], [1.0, 1.0, 1.0], "greater")[::2] == (math.inf, 0.0)
    assert stats.welch_t_test([2.0, 2.0], [1.0, 1.0, 1.0], "less")[::2] == (math.inf, 1.0)
    assert stats.welch_t_test([0.0, 0.0], [1.0, 1.0], "two-sided")[::2] == (-math.inf, 0.0)
    assert math.isnan(stats.welch_t_test([0.0, 0.0], [1.0, 1.0])[1])
    # All ties: no evidence either way.
    t, dof, p = stats.welch_t_test([0.1, 0.1, 0.1], [0.1, 0.1], "two-sided")
    assert (t, p) == (0.0, 1.0) and math.isnan(dof)
    assert stats.welch_t_test([0.1, 0.1, 0.1], [0.1, 0.1], "greater")[2] == 0.5
    # Equal values whose floating-point mean is off in the last bit still tie.
    assert np.mean([0.1] * 7) != np.mean([0.1] * 5)
    t, _, p = stats.welch_t_test([0.1] * 7, [0.1] * 5, "less")
    assert (t, p) == (0.0, 0.5)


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
    with pytest.raises(ValueError, match=field):
        stats.welch_t_test(a, b, alternative)


def test_t_distribution_functions_match_scipy() -> None:
    for dof in (0.7, 1.0, 2.0, 3.5, 9.0, 30.0, 250.0, 1e4):
        for t in (-40.0, -3.0, -0.5, 0.0, 0.2, 1.96, 8.0, 1e3):
            assert _close(stats.t_cdf(t, dof), scipy.stats.t.cdf(t, dof), 1e-9), (t, dof)
            assert _close(stats.t_sf(t, dof), scipy.stats.t.sf(t, dof), 1e-8), (t, dof)
        for q in (1e-6, 0.025, 0.3, 0.5, 0.9, 0.975, 0.999999):
            assert _close(stats.t_ppf(q, dof), scipy.stats.t.ppf(q, dof), 1e-8, 1e-12), (q, dof)
    assert stats.t_cdf(math.inf, 3.0) == 1.0 and stats.t_cdf(-math.inf, 3.0) == 0.0
    with pytest.raises(ValueError, match="dof"):
        stats.t_cdf(1.0, 0.0)
    with pytest.raises(ValueError, match="q"):
        stats.t_ppf(1.0, 3.0)


def test_betainc_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        a, b = np.exp(rng.uniform(-2, 5, size=2))
        x = rng.uniform()
        assert _close(stats.betainc(a, b, x), scipy.special.betainc(a, b, x), 1e-9, 1e-14), (a, b, x)
    assert stats.betainc(2.0, 3.0, 0.0) == 0.0 and stats.betainc(2.0, 3.0, 1.0) == 1.0
    with pytest.raises(ValueError, match="x"):
        stats.betainc(1.0, 1.0, 1.5)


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
        assert _close(lo[j], ref[0], 1e-8) and _close(hi[j], ref[1], 1e-8) and _close(mean[j], col.mean())
    assert lo[2] == hi[2] == mean[2] == x[0, 2]
    assert np.isnan(mean[3]) and np.isnan(lo[3])
    with pytest.raises(ValueError, match="level"):
        stats.mean_ci(x, level=1.5)
