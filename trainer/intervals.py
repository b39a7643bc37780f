"""The 95% confidence intervals the evaluations and reports print, from scipy's distributions.

    wilson_interval(98, 100)          # a success rate over seeded episodes (Wilson score; fine at 0% and 100%)
    paired_difference(a, b)           # mean of a_i - b_i over the same episodes, normal approximation
    mean_ci95([0.2, 0.4, 0.6])        # a mean over seeds with its Student-t half-width

scipy.stats is imported on first use, not with this module: it takes about a second to import, and evaluation
(imported by every training run and by replay) needs an interval only once its episodes are done.
"""
from __future__ import annotations

import functools
import math

CONFIDENCE = 0.95


@functools.cache
def _stats():
    from scipy import stats

    return stats


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (well-behaved at 0% and 100%); (0, 0) for n = 0."""
    if n == 0:
        return (0.0, 0.0)
    ci = _stats().binomtest(successes, n).proportion_ci(confidence_level=CONFIDENCE, method="wilson")
    return (float(ci.low), float(ci.high))


def paired_difference(a: list[int], b: list[int]) -> tuple[float, float, float]:
    """Mean of a_i - b_i over paired episodes and its 95% interval (normal approximation), within [-1, 1].
    One pair has no spread to estimate: its interval is the mean itself."""
    d = [x - y for x, y in zip(a, b, strict=True)]
    mean = sum(d) / len(d)
    half = float(_stats().norm.ppf(0.5 + CONFIDENCE / 2)) * _sample_sd(d, mean) / math.sqrt(len(d))
    return mean, max(mean - half, -1.0), min(mean + half, 1.0)


def mean_ci95(values: list[float]) -> tuple[float, float]:
    """(mean, half-width of the 95% Student-t interval with n - 1 degrees of freedom); NaN half-width for a
    single value."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan")
    return mean, float(_stats().t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * _sample_sd(values, mean) / math.sqrt(n)


def _sample_sd(values: list[float], mean: float) -> float:
    """The sample standard deviation (n - 1 in the denominator); 0 for a single value."""
    return math.sqrt(sum((v - mean) ** 2 for v in values) / max(len(values) - 1, 1))
