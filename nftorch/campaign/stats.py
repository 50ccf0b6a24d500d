"""Exact (Clopper-Pearson) confidence bounds on a binomial rate, without scipy.

With ``k`` events in ``n`` trials, the Clopper-Pearson bounds are beta quantiles::

    lower = Beta^-1(alpha_lo; k, n - k + 1)        (0 when k = 0)
    upper = Beta^-1(1 - alpha_hi; k + 1, n - k)    (1 when k = n)

with ``alpha_lo = alpha_hi = (1 - confidence) / 2`` for the two-sided interval and
``alpha_hi = 1 - confidence`` for the one-sided upper bound ("the rate is below ``upper`` at 95 %").
For ``k = 0`` the one-sided upper bound has the closed form ``1 - (1 - confidence)^(1/n)``
(0 in 3,000 at 95 %: 9.98e-4). The beta quantile is found by bisection on the regularized
incomplete beta function ``I_x(a, b)``, evaluated by its continued fraction (Numerical Recipes,
section 6.4), to about 1e-12 absolute.
"""

from __future__ import annotations

import math

from ..errors import ConfigError

_EPS = 1e-15
_TINY = 1e-300


def _beta_continued_fraction(x: float, a: float, b: float) -> float:
    """The continued fraction of ``I_x(a, b)`` (modified Lentz), converging for ``x < (a+1)/(a+b+2)``."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + aa / c
        c = c if abs(c) > _TINY else _TINY
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + aa / c
        c = c if abs(c) > _TINY else _TINY
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            return h
    raise ArithmeticError(f"incomplete beta continued fraction did not converge (x={x}, a={a}, b={b})")


def regularized_incomplete_beta(x: float, a: float, b: float) -> float:
    """``I_x(a, b)``, the beta(a, b) distribution function at ``x`` (a, b > 0, 0 <= x <= 1)."""
    if not (a > 0 and b > 0):
        raise ConfigError(f"incomplete beta: a and b must be > 0, got a={a}, b={b}")
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    front = math.exp(log_front)
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _beta_continued_fraction(x, a, b) / a
    return 1.0 - front * _beta_continued_fraction(1.0 - x, b, a) / b


def beta_quantile(q: float, a: float, b: float) -> float:
    """The ``x`` in [0, 1] with ``I_x(a, b) = q`` (bisection; ``I_x`` increases in ``x``)."""
    if not 0.0 <= q <= 1.0:
        raise ConfigError(f"beta quantile: q must be in [0, 1], got {q}")
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if regularized_incomplete_beta(mid, a, b) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-14:
            break
    return 0.5 * (lo + hi)


def _check(k: int, n: int, confidence: float) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"Clopper-Pearson: n must be a positive integer, got {n!r}")
    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= n:
        raise ConfigError(f"Clopper-Pearson: k must be an integer in [0, n={n}], got {k!r}")
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"Clopper-Pearson: confidence must be in (0, 1), got {confidence!r}")


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided exact interval ``(lower, upper)`` on the rate of ``k`` events in ``n`` trials."""
    _check(k, n, confidence)
    alpha = (1.0 - confidence) / 2.0
    lower = 0.0 if k == 0 else beta_quantile(alpha, k, n - k + 1)
    upper = 1.0 if k == n else beta_quantile(1.0 - alpha, k + 1, n - k)
    return lower, upper


def upper_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact upper bound: the rate is below it with probability ``confidence``."""
    _check(k, n, confidence)
    if k == n:
        return 1.0
    if k == 0:
        return 1.0 - (1.0 - confidence) ** (1.0 / n)
    return beta_quantile(confidence, k + 1, n - k)
