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
    lo = 0.0 if crashes <= 0 else max(0.0, centre - half)  # exact ends (no rounding above 0)
    hi = 1.0 if crashes >= cases else min(1.0, centre + half)
    return (lo, hi)


def wilson_clustered(x, cluster, z: float = Z95) -> tuple[float, float]:
    """Wilson's interval for the mean of 0/1 outcomes ``x`` that come in clusters (the
    draws of one case): the effective sample size is ``n / deff``, the design effect
    ``deff`` the clustered variance of the mean over the independent one (Kish). Identical
    draws count as one case; independent ones as many."""
    x = np.asarray(x, np.float64)
    n = x.size
    if n == 0:
        return (float("nan"), float("nan"))
    p = float(x.mean())
    n_eff = float(n)
    if 0 < p < 1 and n > 1:
        # against the same small-sample convention: one value a cluster gives deff = 1
        deff = clustered_se(x, cluster) ** 2 / (p * (1 - p) / (n - 1))
        n_eff = min(float(n), n / max(deff, 1e-12))
    return wilson(p * n_eff, n_eff, z)


def clustered_se(x, cluster=None) -> float:
    """The standard error of ``mean(x)``; with ``cluster`` (a label per value) the
    cluster-robust one, ``sqrt(k / (k - 1) sum_c (sum_{i in c} (x_i - m))^2) / N`` over the
    ``k`` clusters (values of one cluster, the draws of one case, are not independent)."""
    x = np.asarray(x, np.float64)
    n = x.size
    if n < 2:
        return float("nan")
    if cluster is None:
        return float(x.std(ddof=1) / math.sqrt(n))
    _, inv = np.unique(np.asarray(cluster), return_inverse=True)
    sums = np.bincount(inv.reshape(-1), weights=x - x.mean())
    k = sums.size
    return float(math.sqrt((sums ** 2).sum() * k / max(k - 1, 1)) / n)


def paired_difference(a, b, cluster=None, z: float = Z95) -> tuple[float, float, float, float]:
    """``(mean, low, high, unpaired half-width)`` of ``mean(a - b)`` for paired outcomes
    (two models on the same cases and draws): a normal interval on the paired
    differences, its standard error clustered by ``cluster`` (the case of each pair)
    where given (:func:`clustered_se`).

    Pairing removes what the two models share: the last value is the half-width the same
    two rates would get as independent samples (``z sqrt(se_a^2 + se_b^2)``, clustered
    alike), for comparison.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size == 0:
        return (float("nan"),) * 4
    m = float((a - b).mean())
    half = z * clustered_se(a - b, cluster)
    alone = z * math.sqrt(clustered_se(a, cluster) ** 2 + clustered_se(b, cluster) ** 2)
    return m, m - half, m + half, alone
