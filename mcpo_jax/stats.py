"""Small statistics for the experiment summaries: Welch's t-test and t-based confidence bands.

Only ``numpy`` and ``math`` are used (scipy is a test-only dependency). The Student-t distribution
function comes from the regularized incomplete beta function,

    P(|T| > |t|) = I_x(dof / 2, 1 / 2),   x = dof / (dof + t^2),

evaluated by its continued fraction (modified Lentz algorithm), with the symmetry
``I_x(a, b) = 1 - I_{1-x}(b, a)`` where the fraction converges slowly (x > (a + 1) / (a + b + 2)).

``welch_t_test(a, b, alternative)`` returns ``(t, dof, p)`` like
``scipy.stats.ttest_ind(a, b, equal_var=False, alternative=...)``:
``t = (mean(a) - mean(b)) / sqrt(var(a) / n_a + var(b) / n_b)`` (sample variances, ddof 1) and the
Welch-Satterthwaite ``dof``. Degenerate samples (documented, never a crash):

- both samples constant (zero variance) and the means differ: ``t = +-inf``, ``dof = nan`` and
  ``p = 0`` for the two-sided test and for the one-sided test in the direction of the difference,
  ``p = 1`` for the other direction (the difference is certain);
- both samples constant and equal (all ties): ``t = 0``, ``dof = nan``, ``p = 1`` two-sided and
  ``p = 0.5`` one-sided (the value of the t distribution at 0, whatever the dof);
- one sample constant, the other not: the ordinary formula applies (``dof = n - 1`` of the varying one).

A sample counts as constant when all its values are equal, so rounding in the variance of equal
values cannot turn a tie into a huge ``t``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

ALTERNATIVES = ("two-sided", "greater", "less")

_TINY = 1e-300
_EPS = 1e-15
_MAX_ITER = 20000


def _beta_cf(a: float, b: float, x: float) -> float:
    """Continued fraction of I_x(a, b) (modified Lentz), without the prefactor; converges for
    x < (a + 1) / (a + b + 2)."""
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, _MAX_ITER + 1):
        m2 = 2.0 * m
        # Even step: d_{2m} = m (b - m) x / ((a + 2m - 1)(a + 2m)).
        coef = m * (b - m) * x / ((a + m2 - 1.0) * (a + m2))
        d = 1.0 + coef * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + coef / c
        c = c if abs(c) > _TINY else _TINY
        h *= d * c
        # Odd step: d_{2m+1} = -(a + m)(a + b + m) x / ((a + 2m)(a + 2m + 1)).
        coef = -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1.0))
        d = 1.0 + coef * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + coef / c
        c = c if abs(c) > _TINY else _TINY
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            return h
    return h  # pragma: no cover - not reached for the dofs of a t-test


def betainc(a: float, b: float, x: float, y: float | None = None) -> float:
    """Regularized incomplete beta function ``I_x(a, b)`` for ``a, b > 0``, ``0 <= x <= 1``.

    ``y`` may pass ``1 - x`` computed without cancellation (used when x is close to 1).
    """
    if not (a > 0 and b > 0):
        raise ValueError(f"betainc needs a > 0 and b > 0, got a={a!r}, b={b!r}")
    if math.isnan(x) or not 0.0 <= x <= 1.0:
        raise ValueError(f"betainc needs x in [0, 1], got x={x!r}")
    y = 1.0 - x if y is None else y
    if x == 0.0:
        return 0.0
    if y == 0.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(y))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_cf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_cf(b, a, y) / b


def _check_dof(dof: float) -> None:
    if not dof > 0:  # also catches nan
        raise ValueError(f"dof must be > 0, got {dof!r}")


def t_sf2(t: float, dof: float) -> float:
    """Two-sided tail ``P(|T| >= |t|)`` of Student's t with ``dof`` degrees of freedom."""
    _check_dof(dof)
    if math.isnan(t):
        return math.nan
    if math.isinf(t):
        return 0.0
    t2 = t * t
    return betainc(0.5 * dof, 0.5, dof / (dof + t2), t2 / (dof + t2))


def t_cdf(t: float, dof: float) -> float:
    """``P(T <= t)`` for Student's t with ``dof`` (> 0, need not be an integer) degrees of freedom."""
    tail = 0.5 * t_sf2(t, dof)
    if math.isnan(tail):
        return math.nan
    return 1.0 - tail if t > 0 else tail


def t_sf(t: float, dof: float) -> float:
    """``P(T > t)`` (the upper tail, computed without cancellation for large t)."""
    tail = 0.5 * t_sf2(t, dof)
    if math.isnan(tail):
        return math.nan
    return tail if t > 0 else 1.0 - tail


def t_ppf(q: float, dof: float) -> float:
    """The ``q`` quantile of Student's t (``0 < q < 1``), by bisection on :func:`t_cdf`."""
    _check_dof(dof)
    if not 0.0 < q < 1.0:
        raise ValueError(f"q must be in (0, 1), got {q!r}")
    if q == 0.5:
        return 0.0
    if q < 0.5:
        return -t_ppf(1.0 - q, dof)
    target = 1.0 - q  # upper tail, accurate for q close to 1
    hi = 1.0
    while t_sf(hi, dof) > target:
        hi *= 2.0
        if hi > 1e300:  # pragma: no cover - q within float range always brackets earlier
            return math.inf
    lo = 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_sf(mid, dof) > target:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def _sample(name: str, values: Sequence[float] | np.ndarray) -> np.ndarray:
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


def welch_t_test(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray,
                 alternative: str = "two-sided") -> tuple[float, float, float]:
    """Welch's unequal-variance t-test of ``mean(a)`` against ``mean(b)``: ``(t, dof, p)``.

    ``alternative``: ``"greater"`` tests ``mean(a) > mean(b)``, ``"less"`` tests ``mean(a) < mean(b)``,
    ``"two-sided"`` tests ``mean(a) != mean(b)``. Each sample needs at least 2 finite values
    (else ``ValueError`` naming ``a`` or ``b``). Zero-variance samples: see the module docstring.
    """
    if alternative not in ALTERNATIVES:
        raise ValueError(f"alternative must be one of {', '.join(ALTERNATIVES)}; got {alternative!r}")
    xa, xb = _sample("a", a), _sample("b", b)
    na, nb = xa.size, xb.size
    const_a, const_b = bool(np.all(xa == xa[0])), bool(np.all(xb == xb[0]))
    # A constant sample's mean is its value (np.mean of equal values may be off in the last bit).
    ma = float(xa[0]) if const_a else float(np.mean(xa))
    mb = float(xb[0]) if const_b else float(np.mean(xb))
    va = 0.0 if const_a else float(np.var(xa, ddof=1))
    vb = 0.0 if const_b else float(np.var(xb, ddof=1))
    sa, sb = va / na, vb / nb
    se2 = sa + sb
    if se2 == 0.0:
        diff = ma - mb
        if diff == 0.0:
            return 0.0, math.nan, 1.0 if alternative == "two-sided" else 0.5
        t = math.copysign(math.inf, diff)
        if alternative == "two-sided":
            p = 0.0
        elif alternative == "greater":
            p = 0.0 if diff > 0 else 1.0
        else:
            p = 0.0 if diff < 0 else 1.0
        return t, math.nan, p
    t = (ma - mb) / math.sqrt(se2)
    dof = se2 * se2 / (sa * sa / (na - 1) + sb * sb / (nb - 1))
    if alternative == "two-sided":
        p = t_sf2(t, dof)
    elif alternative == "greater":
        p = t_sf(t, dof)
    else:
        p = t_cdf(t, dof)
    return t, dof, min(max(p, 0.0), 1.0)


def mean_ci(values: Sequence[float] | np.ndarray, level: float = 0.95,
            axis: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean and a t-based ``level`` confidence interval along ``axis``, ignoring NaN.

    Returns ``(mean, low, high, n)``: ``mean +- t_{(1 + level) / 2, n - 1} * std / sqrt(n)`` with the
    sample std (ddof 1) and ``n`` the count of finite values. Where ``n < 2`` the band collapses to the
    mean (NaN where ``n == 0``).
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    x = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(x)
    n = np.sum(finite, axis=axis)
    xs = np.where(finite, x, 0.0)
    safe_n = np.maximum(n, 1)
    mean = np.where(n > 0, np.sum(xs, axis=axis) / safe_n, np.nan)
    dev = np.where(finite, x - np.expand_dims(mean, axis), 0.0)
    var = np.sum(dev * dev, axis=axis) / np.maximum(n - 1, 1)
    q = 0.5 * (1.0 + level)
    tq = np.vectorize(lambda k: t_ppf(q, float(k - 1)) if k >= 2 else 0.0, otypes=[np.float64])(n)
    half = np.where(n >= 2, tq * np.sqrt(var / safe_n), 0.0)
    return mean, mean - half, mean + half, n
