"""Intervals for crash rates: Wilson's score interval, its clustered form (the draws of a
case are not independent), and the paired difference of two models' rates over the same
cases and perception draws."""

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


def _t_over_z(z: float, k: int) -> float:
    """The t quantile with ``k - 1`` degrees of freedom at ``z``'s level, over ``z``."""
    from scipy.special import ndtr, stdtrit  # here: scipy costs every command's start

    return float(stdtrit(k - 1, ndtr(z))) / z if k > 1 else 1.0


def _fill(caps, w, s):
    """For each total ``s``: ``sum y^2`` and ``sum y w`` of the ``y`` (``0 <= y <= caps``,
    ``sum y = s``) that fills the clusters in their order, each to its cap."""
    j = np.minimum(np.searchsorted(np.cumsum(caps), s), caps.size - 1)
    r = s - (np.cumsum(caps) - caps)[j]  # what the j-th cluster holds
    return (np.cumsum(caps * caps) - caps * caps)[j] + r * r, \
        (np.cumsum(caps * w) - caps * w)[j] + r * w[j]


def _upper(t, m, z: float) -> float:
    """The upper end of :func:`wilson_clustered` from the crashes ``t`` and the values
    ``m`` of each cluster: the largest Kish-Wilson upper end over the data with any of its
    crashes taken away (see there)."""
    n, k = float(m.sum()), m.size
    if t.sum() >= n:
        return 1.0
    s = np.arange(int(round(t.sum())) + 1, dtype=np.float64)  # crashes kept
    # q: the largest sum_c (y_c - m_c p)^2 over the y <= t with sum y = s. Exact for equal
    # m (fill the most crashed clusters first); with unequal m an upper bound (sum y^2 and
    # sum y m bounded apart), which keeps the ends monotone
    by_t = np.argsort(-t, kind="stable")
    sq, tm = _fill(t[by_t], m[by_t], s)
    if m.min() < m.max():
        by_m = np.argsort(m, kind="stable")
        tm = _fill(t[by_m], m[by_m], s)[1]
    p = s / n
    pq = p * (1 - p)
    q = sq - 2 * p * tm + p * p * float((m * m).sum())
    n_eff = np.full_like(p, float(k))  # k where deff cannot be estimated (p = 0, k = 1)
    if k > 1:
        with np.errstate(divide="ignore", invalid="ignore"):
            deff = q / pq * (k / (k - 1) * (n - 1) / (n * n))
            n_eff = np.where(pq > 0, n / (1 + np.maximum(deff - 1, 0) * _t_over_z(z, k) ** 2),
                             k)
        n_eff = np.clip(n_eff, k, n)
    zz = z * z
    hi = (p + zz / (2 * n_eff) + z * np.sqrt(pq / n_eff + zz / (4 * n_eff * n_eff)))
    return min(1.0, float((hi / (1 + zz / n_eff)).max()))


def wilson_clustered(x, cluster, z: float = Z95) -> tuple[float, float]:
    """Wilson's interval for the mean of 0/1 outcomes ``x`` that come in clusters (``cluster``
    a label per value; the draws of one case): the crash probability of a case drawn at
    random, its draws too.

    Wilson's interval on the effective sample size ``n_eff = n / deff`` (Kish), with the
    design effect ``deff`` the cluster-robust variance of the mean over the binomial one,
    ``deff = k/(k-1) (n-1)/n^2 sum_c (t_c - m_c p)^2 / (p (1-p))`` (``k`` clusters, cluster
    ``c`` with ``t_c`` crashes in ``m_c`` values, ``n`` values, ``p`` the crash rate: one
    value a cluster gives ``deff = 1``, identical draws ``m``). The excess ``deff - 1`` is
    estimated from ``k`` clusters and is scaled by ``(t_{k-1} / z)^2`` (a t correction of
    the between-case part). ``n_eff`` lies in ``[k, n]``: it is never more than the values,
    never fewer than the cases (a mean of ``k`` values in ``[0, 1]`` has at most Wilson's
    variance on ``k``), and is ``k`` where the design effect cannot be estimated (``p`` 0
    or 1, one cluster: draws of a case may agree perfectly).

    Monotone ends: adding a crash never lowers either end. Kish's interval alone does not
    have this (a crash in a clean case is evidence of less clustering and can narrow it), so
    its upper end is widened the least way that makes it monotone: the largest Kish upper
    end over the data with any of its crashes taken away (the lower end alike, over the data
    with any non-crashes made crashes; the least way where every case has as many draws, as
    in a sweep, a little more otherwise). A consequence (of monotonicity and the ``k`` at 0
    crashes): the upper end is never below Wilson's at 0 of ``k`` (``z^2 / (k + z^2)``,
    3.7 % for 100 cases): ``k`` cases cannot rule out unseen cases that crash on every
    draw. One value a cluster gives :func:`wilson` exactly, identical draws :func:`wilson`
    on the cases (the draws count once).
    """
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return (float("nan"), float("nan"))
    _, inv = np.unique(np.asarray(cluster), return_inverse=True)
    inv = inv.reshape(-1)
    m = np.bincount(inv).astype(np.float64)
    t = np.bincount(inv, weights=x)
    return (1.0 - _upper(m - t, m, z), _upper(t, m, z))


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
    """``(mean, low, high, unpaired half-width)`` of ``mean(a - b)`` for paired 0/1 outcomes
    (two models on the same cases and draws): a t interval on the paired differences, their
    standard error clustered by ``cluster`` (the case of each pair; none: every pair its
    own) (:func:`clustered_se`), the t quantile with ``k - 1`` degrees of freedom (``k``
    clusters) at ``z``'s level, the ends kept in ``[-1, 1]``.

    Where the spread cannot be estimated the interval claims no certainty: one cluster
    gives ``(mean, -1, 1, nan)``; clusters that all have the same mean difference ``d``
    (mostly: no discordant pair) give ``d`` widened by the share of cases that may differ
    unseen, Wilson's upper end at 0 of ``k`` (``f = z^2 / (k + z^2)``): ``(d - f (1 + d),
    d + f (1 - d))``.

    Pairing removes what the two models share: the last value is the half-width the same
    two rates would get as independent samples (``t sqrt(se_a^2 + se_b^2)``, clustered
    alike), for comparison.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size == 0:
        return (float("nan"),) * 4
    d = a - b
    m = float(d.mean())
    labels = np.arange(d.size) if cluster is None else np.asarray(cluster)
    _, inv = np.unique(labels, return_inverse=True)
    inv = inv.reshape(-1)
    k = int(inv.max()) + 1
    if k < 2:
        return (m, -1.0, 1.0, float("nan"))
    q = z * _t_over_z(z, k)
    alone = q * math.hypot(clustered_se(a, labels), clustered_se(b, labels))
    means = np.bincount(inv, weights=d) / np.bincount(inv)
    if np.all(means == means[0]):
        f = z * z / (k + z * z)
        return (m, m - f * (1 + m), m + f * (1 - m), alone)
    half = q * clustered_se(d, labels)
    return (m, max(-1.0, m - half), min(1.0, m + half), alone)


def wilson_table(results, by="model", cluster=None, z: float = Z95):
    """One row per group of ``results`` by its ``by`` columns (in order of first appearance):
    the ``by`` columns, ``cases``, ``crashes``, ``crash_prob`` and its 95 % Wilson interval
    ``ci_low``, ``ci_high``.

    ``results``: a 0/1 ``crash`` per row, or groups counted already (a ``cases`` and a
    ``crashes`` column, one row a group: Monte Carlo's chunks). ``cluster``: None (independent
    rows: :func:`wilson`); the columns naming a case, whose rows in a group (its draws) are one
    cluster (:func:`wilson_clustered`); or a cluster label per row (a Series on ``results``'
    index)."""
    import pandas as pd

    by = [by] if isinstance(by, str) else list(by)
    counted = "crash" not in results.columns
    rows = []
    for key, g in results.groupby(by, sort=False):
        key = key if isinstance(key, tuple) else (key,)
        if counted:
            n, k = int(g["cases"].sum()), int(g["crashes"].sum())
        else:
            n, k = len(g), int(g["crash"].sum())
        if counted or cluster is None:
            lo, hi = wilson(k, n, z)
        else:
            labels = (cluster.loc[g.index] if isinstance(cluster, pd.Series)
                      else g.groupby(list(cluster), sort=False).ngroup())
            lo, hi = wilson_clustered(g["crash"].to_numpy(), labels.to_numpy(), z)
        rows.append({**dict(zip(by, key, strict=True)), "cases": n, "crashes": k,
                     "crash_prob": k / n, "ci_low": lo, "ci_high": hi})
    return pd.DataFrame(rows, columns=[*by, "cases", "crashes", "crash_prob", "ci_low",
                                       "ci_high"])
