"""The intervals of jaxcutin.stats: their coverage of a known truth over 2,000 simulated data
sets a regime (seeded, so deterministic), and their edge cases (no crash, every crash, one
cluster, monotone ends)."""

from __future__ import annotations

import numpy as np
import pytest

from jaxcutin import stats

R = 2000  # data sets a regime: a coverage of 0.95 is estimated to +-0.01 (two sd)
NOMINAL = (0.93, 0.97)


def _case_probabilities(rng, p, rho, shape):
    """Case-level crash probabilities with mean ``p`` and intra-case correlation ``rho``
    (a Beta; ``rho = 0``: every case ``p``)."""
    if rho == 0:
        return np.full(shape, p)
    return rng.beta(p * (1 / rho - 1), (1 - p) * (1 / rho - 1), shape)


def clustered_coverage(k, m, p, rho, identical, seed):
    """Coverage of ``wilson_clustered`` for ``k`` cases of ``m`` draws: a case's draws are
    Bernoulli of its Beta probability, or (``identical``) all one Bernoulli."""
    rng = np.random.default_rng(seed)
    pi = _case_probabilities(rng, p, rho, (R, k))
    crashes = m * (rng.uniform(size=(R, k)) < pi) if identical else rng.binomial(m, pi)
    cluster, draw = np.repeat(np.arange(k), m), np.arange(m)
    ends = np.array([stats.wilson_clustered((draw < t[:, None]).ravel(), cluster)
                     for t in crashes])
    return float(np.mean((ends[:, 0] <= p) & (p <= ends[:, 1])))


def paired_coverage(k, m, p, rho, ratio, shared, identical, seed):
    """Coverage of ``paired_difference`` for two models on the same ``k`` cases x ``m``
    draws: model a's case probability from a Beta, b's ``ratio`` times it; b reuses a's
    uniform draw with probability ``shared`` (correlated models), the draws of a case
    identical where ``identical``. The truth: ``(1 - ratio) p``."""
    rng = np.random.default_rng(seed)
    pa = _case_probabilities(rng, p, rho, (R, k, 1))
    draws = (R, k, 1) if identical else (R, k, m)
    u = np.broadcast_to(rng.uniform(size=draws), (R, k, m))
    v = np.where(rng.uniform(size=draws) < shared, u, rng.uniform(size=draws))
    a, b = (u < pa).reshape(R, -1), (np.broadcast_to(v, (R, k, m)) < ratio * pa).reshape(R, -1)
    cluster = np.repeat(np.arange(k), m)
    ends = np.array([stats.paired_difference(a[r], b[r], cluster)[1:3] for r in range(R)])
    truth = (1 - ratio) * p
    return float(np.mean((ends[:, 0] <= truth) & (truth <= ends[:, 1])))


# Wilson's own coverage swings with n and p (it is that of a discrete count); these are
# points where its exact coverage is within 0.942-0.951, so the simulated one tests the code
@pytest.mark.parametrize("n, p", [(50, 0.2), (200, 0.3), (400, 0.05), (1000, 0.02)])
def test_wilson_covers_the_truth(n, p):
    crashes = np.random.default_rng(n).binomial(n, p, R)
    ends = np.array([stats.wilson(c, n) for c in crashes])
    assert NOMINAL[0] <= np.mean((ends[:, 0] <= p) & (p <= ends[:, 1])) <= NOMINAL[1]


@pytest.mark.slow  # 2,000 simulated data sets a regime
@pytest.mark.parametrize("k, m, p, rho, identical", [
    (100, 10, 0.2, 0.0, False),   # independent draws
    (100, 10, 0.2, 0.1, False),   # partly correlated
    (100, 10, 0.4, 0.3, True),    # identical draws (Wilson on the cases: 0.948 exactly)
    (20, 20, 0.3, 0.15, False),   # few clusters
    (15, 20, 0.4, 0.6, False),
    (10, 20, 0.5, 0.3, False),
    (20, 20, 0.5, 0.3, True),     # (Wilson on 20 cases: 0.959 exactly)
])
def test_clustered_wilson_covers_the_truth(k, m, p, rho, identical):
    cov = clustered_coverage(k, m, p, rho, identical, seed=k * m)
    assert NOMINAL[0] <= cov <= NOMINAL[1], cov


@pytest.mark.slow  # 2,000 simulated data sets a regime
@pytest.mark.parametrize("k, m, p, rho", [
    (100, 10, 0.02, 0.05),  # rare: the truth is below the upper end's floor (3.7 % at k = 100)
    (10, 20, 0.5, 0.02),    # few clusters, draws almost independent
])
def test_clustered_wilson_is_conservative_where_monotone_ends_cost(k, m, p, rho):
    """Stated bound, not 93-97 %: monotone ends keep the upper end at or above Wilson's at 0
    of ``k`` (a truth below it is always under it) and widen Kish's interval most where its
    design effect is least certain (few clusters, little correlation): 0.972 and 0.978
    here (up to 0.99 with 10 cases of 50 draws)."""
    assert clustered_coverage(k, m, p, rho, False, seed=k * m) >= 0.95


def test_clustered_wilson_at_no_and_every_crash_counts_the_cases():
    cluster = np.repeat(np.arange(100), 50)
    zero, every = np.zeros(5000), np.ones(5000)
    # 0 crashes in 100 cases x 50 draws: Wilson at 0 of 100, not of 5,000 (3.7 %, not 0.08 %)
    assert stats.wilson_clustered(zero, cluster) == pytest.approx(stats.wilson(0, 100))
    assert stats.wilson_clustered(zero, cluster)[1] == pytest.approx(0.0370, abs=1e-4)
    assert stats.wilson_clustered(every, cluster) == pytest.approx(stats.wilson(100, 100))
    # a truth of 0 (or 1): every data set is this one, its end exact, so all are covered
    assert stats.wilson_clustered(zero, cluster)[0] == 0.0
    assert stats.wilson_clustered(every, cluster)[1] == 1.0
    # one cluster: as little as one value
    assert stats.wilson_clustered([0, 1, 1, 0], [7] * 4) == pytest.approx(stats.wilson(0.5, 1))


def test_wilson_at_a_truth_of_zero():
    ends = np.array([stats.wilson(c, 50) for c in np.random.default_rng(0).binomial(50, 0.0, R)])
    assert np.mean(ends[:, 0] <= 0.0) >= 0.95 and (ends[:, 0] == 0).all()


def test_clustered_wilson_lies_between_the_values_and_the_cases():
    rng = np.random.default_rng(3)
    for k, m in [(30, 5), (100, 10), (8, 40)]:
        cluster = np.repeat(np.arange(k), m)
        for rho in (0.0, 0.2, 0.9):
            x = rng.binomial(1, np.repeat(_case_probabilities(rng, 0.3, rho, k), m))
            lo, hi = stats.wilson_clustered(x, cluster)
            n_lo, n_hi = stats.wilson(x.sum(), k * m)
            k_lo, k_hi = stats.wilson(x.mean() * k, k)
            assert k_lo - 1e-12 <= lo <= n_lo + 1e-12 and n_hi - 1e-12 <= hi <= k_hi + 1e-12
        # one value a case: Wilson itself
        x = rng.binomial(1, 0.3, k)
        assert stats.wilson_clustered(x, np.arange(k)) == pytest.approx(stats.wilson(x.sum(), k))


@pytest.mark.parametrize("k, m", [(100, 10), (10, 20), (5, 3)])
def test_clustered_wilson_ends_rise_with_every_crash(k, m):
    """Crashes added one at a time to a fixed design, in three orders (case after case, at
    random, into a few cases first): neither end ever falls."""
    rng = np.random.default_rng(k)
    cluster, n = np.repeat(np.arange(k), m), k * m
    few = np.argsort(np.repeat(rng.permutation(k), m) + 0.9 * rng.uniform(size=n))
    for order in (np.arange(n), rng.permutation(n), few):
        x, ends = np.zeros(n), [stats.wilson_clustered(np.zeros(n), cluster)]
        for i in order[:min(n, 600)]:
            x[i] = 1
            ends.append(stats.wilson_clustered(x, cluster))
        assert (np.diff(np.array(ends), axis=0) >= -1e-12).all()


@pytest.mark.slow  # 2,000 simulated data sets a regime
@pytest.mark.parametrize("k, m, p, rho, ratio, shared, identical", [
    (100, 10, 0.3, 0.1, 0.7, 0.8, False),   # correlated models, partly correlated draws
    (100, 10, 0.3, 0.3, 0.7, 0.8, True),    # identical draws
    (300, 1, 0.3, 0.1, 0.7, 0.8, False),    # one pair a case
    (20, 20, 0.3, 0.1, 0.7, 0.8, False),    # few clusters
    (10, 20, 0.4, 0.2, 0.7, 0.7, False),
])
def test_paired_difference_covers_the_truth(k, m, p, rho, ratio, shared, identical):
    cov = paired_coverage(k, m, p, rho, ratio, shared, identical, seed=k + m)
    assert NOMINAL[0] <= cov <= NOMINAL[1], cov


@pytest.mark.slow  # 2,000 simulated data sets a regime
def test_paired_difference_where_discordance_is_rare_in_few_clusters():
    """Stated bounds, not 93-97 %. With 20 cases and 2 % of pairs discordant the mean
    difference is skewed and the symmetric t interval covers about 92 %. With 10 cases of
    identical draws about one case is discordant, often none, and no discordant pair gives
    the wide interval of the share of cases that may differ unseen: 99.6 %."""
    assert paired_coverage(20, 20, 0.1, 0.1, 0.8, 0.9, False, seed=40) >= 0.90
    assert paired_coverage(10, 20, 0.3, 0.3, 0.7, 0.8, True, seed=30) >= 0.95


def test_paired_difference_claims_no_certainty_it_lacks():
    a, b = np.array([1, 0, 1, 1], float), np.array([0, 0, 1, 0], float)
    m, lo, hi, alone = stats.paired_difference(a, b, [3, 3, 3, 3])  # one cluster
    assert (m, lo, hi) == (0.5, -1.0, 1.0) and np.isnan(alone)
    assert stats.paired_difference(a[:1], b[:1])[1:3] == (-1.0, 1.0)  # one pair
    # no discordant pair in 100 cases: the share of cases that may differ unseen
    same = np.tile([0, 1, 1, 0, 0], 100).astype(float)
    m, lo, hi, _ = stats.paired_difference(same, same, np.repeat(np.arange(100), 5))
    assert m == 0 and -lo == hi == pytest.approx(stats.wilson(0, 100)[1])
    # the ends stay in [-1, 1]
    _, lo, hi, _ = stats.paired_difference([1, 1, 1, 0], [0, 0, 0, 0], [0, 1, 2, 3])
    assert -1 <= lo < hi <= 1
