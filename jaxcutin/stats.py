"""Intervals for crash rates: Wilson's score interval, and the paired difference of two
models' rates over the same cases and perception draws."""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson(crashes, cases, z: float = Z95) -> tuple[float, float]:
    """Wilson's score interval for a binomial proportion."""
    if cases == 0:
        return (float("nan"), float("nan"))
    p = crashes / cases
    d = 1 + z * z / cases
    centre = (p + z * z / (2 * cases)) / d
    half = z * math.sqrt(p * (1 - p) / cases + z * z / (4 * cases * cases)) / d
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_difference(a, b, cluster=None, z: float = Z95) -> tuple[float, float, float]:
    """``(mean, low, high)`` of ``mean(a - b)`` for paired 0/1 outcomes (two models on the
    same cases and draws), a normal interval on the paired differences.

    With ``cluster`` (the case of each pair), the standard error is the cluster-robust one
    (the draws of a case are independent given the case, but a case's pairs are not
    independent of each other through the case): ``sqrt(sum_c (sum_{i in c} (d_i - m))^2) / N``.
    Pairing removes what the two models share, so the interval is narrower than the one
    of two independent rates whenever their outcomes agree more than by chance.
    """
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    n = d.size
    if n == 0:
        return (float("nan"),) * 3
    m = float(d.mean())
    if cluster is None:
        se = float(d.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    else:
        _, inv = np.unique(np.asarray(cluster), return_inverse=True)
        sums = np.bincount(inv.reshape(-1), weights=d - m)
        k = sums.size
        se = float(math.sqrt((sums ** 2).sum() * k / max(k - 1, 1)) / n)
    return m, m - z * se, m + z * se
