"""Small statistics for the experiment summaries: Welch's t-test, the Welch confidence interval of a
difference of means, and t-based confidence bands. The Student-t distribution is ``scipy.stats.t``.

``welch_t_test(a, b, alternative)`` returns ``(t, dof, p)`` like
``scipy.stats.ttest_ind(a, b, equal_var=False, alternative=...)``:
``t = (mean(a) - mean(b)) / sqrt(var(a) / n_a + var(b) / n_b)`` (sample variances, ddof 1) and the
Welch-Satterthwaite ``dof = se^4 / ((var(a) / n_a)^2 / (n_a - 1) + (var(b) / n_b)^2 / (n_b - 1))``.

``welch_diff_ci(a, b, level)`` returns ``(diff, low, high)``: ``diff = mean(a) - mean(b)`` and the
two-sided interval ``diff +- t_{(1 + level) / 2, dof} * se`` with the same ``se`` and ``dof``
(what ``scipy.stats.ttest_ind(..., equal_var=False).confidence_interval(level)`` gives).

Degenerate samples (documented, never a crash):

- both samples constant (zero variance) and the means differ: ``t = +-inf``, ``dof = nan`` and
  ``p = 0`` for the two-sided test and for the one-sided test in the direction of the difference,
  ``p = 1`` for the other direction (the difference is certain); the interval is the point ``diff``;
- both samples constant and equal (all ties): ``t = 0``, ``dof = nan``, ``p = 1`` two-sided and
  ``p = 0.5`` one-sided (the value of the t distribution at 0, whatever the dof); the interval is
  the point 0;
- one sample constant, the other not: the ordinary formulas apply (``dof = n - 1`` of the varying one).

A sample counts as constant when all its values are equal, so rounding in the variance of equal
values cannot turn a tie into a huge ``t``. Each sample needs at least 2 finite values, else
``ValueError`` naming ``a`` or ``b``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import scipy.stats

ALTERNATIVES = ("two-sided", "greater", "less")

ArrayLike = Sequence[float] | np.ndarray


def _sample(name: str, values: ArrayLike) -> np.ndarray:
    """``values`` as a 1-D float64 array of at least 2 finite values (else ``ValueError`` naming ``name``)."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 1-D sequence of numbers, got {values!r}") from None
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.size < 2:
        raise ValueError(f"{name} needs at least 2 values for a t-test, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (drop NaN/inf values first), got {arr.tolist()}")
    return arr


def _check_level(level: float) -> None:
    if not 0.0 < level < 1.0:  # also catches nan
        raise ValueError(f"level must be in (0, 1), got {level!r}")


@dataclasses.dataclass(frozen=True)
class _Welch:
    diff: float  # mean(a) - mean(b)
    se: float  # sqrt(var(a) / n_a + var(b) / n_b); 0 when both samples are constant
    dof: float  # Welch-Satterthwaite; nan when se == 0


def _welch(a: ArrayLike, b: ArrayLike) -> _Welch:
    xa, xb = _sample("a", a), _sample("b", b)
    na, nb = xa.size, xb.size
    const_a, const_b = bool(np.all(xa == xa[0])), bool(np.all(xb == xb[0]))
    # A constant sample's mean is its value (np.mean of equal values may be off in the last bit).
    ma = float(xa[0]) if const_a else float(np.mean(xa))
    mb = float(xb[0]) if const_b else float(np.mean(xb))
    sa = 0.0 if const_a else float(np.var(xa, ddof=1)) / na
    sb = 0.0 if const_b else float(np.var(xb, ddof=1)) / nb
    se2 = sa + sb
    if se2 == 0.0:
        return _Welch(ma - mb, 0.0, math.nan)
    dof = se2 * se2 / (sa * sa / (na - 1) + sb * sb / (nb - 1))
    return _Welch(ma - mb, math.sqrt(se2), dof)


def welch_t_test(a: ArrayLike, b: ArrayLike, alternative: str = "two-sided") -> tuple[float, float, float]:
    """Welch's unequal-variance t-test of ``mean(a)`` against ``mean(b)``: ``(t, dof, p)``.

    ``alternative``: ``"greater"`` tests ``mean(a) > mean(b)``, ``"less"`` tests ``mean(a) < mean(b)``,
    ``"two-sided"`` tests ``mean(a) != mean(b)``. Each sample needs at least 2 finite values
    (else ``ValueError`` naming ``a`` or ``b``). Zero-variance samples: see the module docstring.
    """
    if alternative not in ALTERNATIVES:
        raise ValueError(f"alternative must be one of {', '.join(ALTERNATIVES)}; got {alternative!r}")
    w = _welch(a, b)
    if w.se == 0.0:
        if w.diff == 0.0:
            return 0.0, math.nan, 1.0 if alternative == "two-sided" else 0.5
        t = math.copysign(math.inf, w.diff)
        if alternative == "two-sided":
            p = 0.0
        elif alternative == "greater":
            p = 0.0 if w.diff > 0 else 1.0
        else:
            p = 0.0 if w.diff < 0 else 1.0
        return t, math.nan, p
    t = w.diff / w.se
    if alternative == "two-sided":
        p = 2.0 * float(scipy.stats.t.sf(abs(t), w.dof))
    elif alternative == "greater":
        p = float(scipy.stats.t.sf(t, w.dof))
    else:
        p = float(scipy.stats.t.cdf(t, w.dof))
    return t, w.dof, min(max(p, 0.0), 1.0)


def welch_diff_ci(a: ArrayLike, b: ArrayLike, level: float = 0.95) -> tuple[float, float, float]:
    """The difference of means ``mean(a) - mean(b)`` and its two-sided Welch ``level`` confidence interval.

    Returns ``(diff, low, high)`` with ``diff +- t_{(1 + level) / 2, dof} * se`` (``se`` and the
    Welch-Satterthwaite ``dof`` as in :func:`welch_t_test`). When both samples are constant the
    interval is the point ``diff``. Input rules as :func:`welch_t_test`; ``level`` must be in (0, 1).
    """
    _check_level(level)
    w = _welch(a, b)
    if w.se == 0.0:
        return w.diff, w.diff, w.diff
    half = float(scipy.stats.t.ppf(0.5 * (1.0 + level), w.dof)) * w.se
    return w.diff, w.diff - half, w.diff + half


def mean_ci(values: ArrayLike, level: float = 0.95,
            axis: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean and a t-based ``level`` confidence interval along ``axis``, ignoring NaN.

    Returns ``(mean, low, high, n)``: ``mean +- t_{(1 + level) / 2, n - 1} * std / sqrt(n)`` with the
    sample std (ddof 1) and ``n`` the count of finite values. Where ``n < 2`` the band collapses to the
    mean (NaN where ``n == 0``).
    """
    _check_level(level)
    x = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(x)
    n = np.sum(finite, axis=axis)
    xs = np.where(finite, x, 0.0)
    safe_n = np.maximum(n, 1)
    mean = np.where(n > 0, np.sum(xs, axis=axis) / safe_n, np.nan)
    dev = np.where(finite, x - np.expand_dims(mean, axis), 0.0)
    var = np.sum(dev * dev, axis=axis) / np.maximum(n - 1, 1)
    tq = scipy.stats.t.ppf(0.5 * (1.0 + level), np.maximum(n - 1, 1).astype(np.float64))
    half = np.where(n >= 2, tq * np.sqrt(var / safe_n), 0.0)
    return mean, mean - half, mean + half, n
