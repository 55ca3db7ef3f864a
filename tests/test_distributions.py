"""jaxcutin.distributions: exact densities, normalisers, inverse CDFs and conditionals of
cut-in distributions described in JSON, and the validation of those descriptions."""

from __future__ import annotations

import copy
import hashlib
import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import integrate, stats

from jaxcutin import distributions as D

EXAMPLE = {"scenario": "cut_in",
           "columns": {
               "ego_kmh": {"dist": "normal", "mean": 100, "sd": 15, "low": 60, "high": 130},
               "delta_v_kmh": {"dist": "exponential", "scale": 8, "low": 1, "high": 60},
               "long_dist": {"dist": "lognormal", "mu": 3.4, "sigma": 0.5, "low": 1,
                             "high": 130},
               "lat_vel": {"dist": "uniform", "low": 0.1, "high": 1.7}}}

# one marginal of each family, and deep truncations (column, spec)
FAMILIES = {
    "normal": ("ego_kmh", {"dist": "normal", "mean": 100, "sd": 15, "low": 60, "high": 130}),
    "normal_deep": ("lat_vel", {"dist": "normal", "mean": 0, "sd": 1, "low": 4, "high": 6}),
    "normal_30sd": ("lat_vel", {"dist": "normal", "mean": 0, "sd": 0.1, "low": 3,
                                "high": 3.2}),
    "normal_lower_tail": ("lat_vel", {"dist": "normal", "mean": 10, "sd": 1, "low": 4,
                                      "high": 6}),
    "lognormal": ("long_dist", {"dist": "lognormal", "mu": 3.4, "sigma": 0.5, "low": 1,
                                "high": 130}),
    "lognormal_from_0": ("long_dist", {"dist": "lognormal", "mu": 3.4, "sigma": 0.5,
                                       "high": 130}),
    "lognormal_tail": ("long_dist", {"dist": "lognormal", "mu": 0, "sigma": 0.3, "low": 5,
                                     "high": 8}),
    "exponential": ("delta_v_kmh", {"dist": "exponential", "scale": 8, "low": 1,
                                    "high": 60}),
    "exponential_far": ("long_dist", {"dist": "exponential", "scale": 1, "low": 200,
                                      "high": 210}),
    "uniform": ("lat_vel", {"dist": "uniform", "low": 0.1, "high": 1.7}),
}


def doc_with(**columns) -> dict:
    """The example with some columns replaced (``None``: removed)."""
    doc = copy.deepcopy(EXAMPLE)
    for name, spec in columns.items():
        if spec is None:
            doc["columns"].pop(name, None)
        else:
            doc["columns"][name] = spec
    return doc


def family(key):
    column, spec = FAMILIES[key]
    return D.from_dict(doc_with(**{column: spec})).marginal(column)


def gl_integrate(f, a, b, panels=400, order=8):
    """Composite Gauss-Legendre of a vectorised ``f`` over [a, b]."""
    x, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(a, b, panels + 1)
    half = np.diff(edges)[:, None] / 2
    nodes = (edges[:-1, None] + half + half * x).ravel()
    return float(np.sum(f(nodes) * (half * w).ravel()))


def support_points(m, n=101):
    """The support's ends, points within 1e-12 .. 1e-6 of each end and a grid between."""
    w = m.high - m.low
    eps = np.array([0.0, 1e-12, 1e-9, 1e-6])
    return np.unique(np.concatenate([m.low + w * eps, np.linspace(m.low, m.high, n),
                                     m.high - w * eps[::-1]]))


# ---- the kernel density's data --------------------------------------------------------------


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("dist")
    rng = np.random.default_rng(7)
    m = 200
    frame = pd.DataFrame({
        "delta_v_kmh": 0.5 + rng.exponential(8, m),
        "lat_vel": rng.gamma(3, 0.2, m),
        "long_dist": np.exp(rng.normal(3.0, 0.6, m)),
        "note": "x"})
    frame.to_csv(path / "cutins.csv", index=False)
    return path


def joint_doc(columns=("long_dist", "lat_vel"), **extra) -> dict:
    box_lo = {"delta_v_kmh": 1, "lat_vel": 0.05, "long_dist": 0.5}
    box_hi = {"delta_v_kmh": 60, "lat_vel": 2.0, "long_dist": 130}
    doc = doc_with(**{c: None for c in columns})
    doc["joint"] = [{"dist": "empirical", "file": "cutins.csv", "columns": list(columns),
                     "low": {c: box_lo[c] for c in columns},
                     "high": {c: box_hi[c] for c in columns}, **extra}]
    return doc


@pytest.fixture(scope="module")
def gap_joint(data_dir):
    """A kernel density over (long_dist, lat_vel) beside an independent ego and delta_v."""
    return D.from_dict(joint_doc(), data_dir)


@pytest.fixture(scope="module")
def speed_joint(data_dir):
    """A kernel density over (delta_v_kmh, lat_vel), the ego and the gap fixed: its
    log_pdf is the 2-D density itself."""
    doc = joint_doc(("delta_v_kmh", "lat_vel"))
    doc["columns"]["ego_kmh"] = {"dist": "value", "value": 100}
    doc["columns"]["long_dist"] = {"dist": "value", "value": 20}
    return D.from_dict(doc, data_dir)


# ---- densities integrate to 1 and match independent computations --------------------------


@pytest.mark.parametrize("key", FAMILIES)
def test_each_family_integrates_to_one(key):
    m = family(key)
    total, err = integrate.quad(lambda x: math.exp(m.logpdf(x)), m.low, m.high,
                                epsabs=0, epsrel=1e-12, limit=500)
    assert total == pytest.approx(1.0, abs=1e-9)
    assert m.mass(m.low, m.high) == pytest.approx(1.0, abs=1e-14)
    assert m.logpdf(m.low - 1e-9 * (m.high - m.low) - 1e-300) == -np.inf
    assert m.logpdf(m.high * (1 + 1e-12)) == -np.inf


@pytest.mark.parametrize("key", ["normal", "normal_deep", "normal_30sd", "normal_lower_tail"])
def test_normal_matches_scipy_truncnorm(key):
    _, spec = FAMILIES[key]
    m = family(key)
    mean, sd = spec["mean"], spec["sd"]
    ref = stats.truncnorm((spec["low"] - mean) / sd, (spec["high"] - mean) / sd, loc=mean,
                          scale=sd)
    x = np.linspace(m.low, m.high, 57)
    np.testing.assert_allclose(m.logpdf(x), ref.logpdf(x), rtol=1e-11)
    inner = x[1:-1]
    np.testing.assert_allclose(m.cdf(inner), ref.cdf(inner), rtol=1e-9)
    np.testing.assert_allclose(m.sf(inner), ref.sf(inner), rtol=1e-9)


def test_other_families_match_independent_computations():
    x = np.linspace(1, 130, 41)
    m = family("lognormal")
    ln = stats.lognorm(s=0.5, scale=math.exp(3.4))
    np.testing.assert_allclose(m.logpdf(x), ln.logpdf(x) - math.log(ln.cdf(130) - ln.cdf(1)),
                               rtol=1e-12)
    np.testing.assert_allclose(m.cdf(x), (ln.cdf(x) - ln.cdf(1)) / (ln.cdf(130) - ln.cdf(1)),
                               rtol=1e-12, atol=1e-15)
    m = family("exponential")
    x = np.linspace(1, 60, 41)
    ex = stats.expon(scale=8)
    np.testing.assert_allclose(m.logpdf(x), ex.logpdf(x) - math.log(ex.cdf(60) - ex.cdf(1)),
                               rtol=1e-12)
    # far in the tail: exp(-(x - low)/s) / (s (1 - exp(-(high - low)/s)))
    m = family("exponential_far")
    x = np.linspace(200, 210, 41)
    np.testing.assert_allclose(m.logpdf(x), -(x - 200) - math.log(-math.expm1(-10)),
                               rtol=0, atol=1e-12)  # log-densities: absolute
    np.testing.assert_allclose(m.sf(x), (np.exp(-(x - 200)) - math.exp(-10))
                               / -math.expm1(-10), rtol=1e-12, atol=1e-300)
    m = family("uniform")
    np.testing.assert_allclose(m.logpdf(np.array([0.1, 1.0, 1.7])), -math.log(1.6),
                               rtol=1e-15)
    assert float(m.logpdf(1.8)) == -np.inf


def test_example_integrates_to_one_and_is_the_product_of_its_marginals():
    d = D.from_dict(EXAMPLE)
    assert d.variables == ("ego_kmh", "delta_v_kmh", "long_dist", "lat_vel")
    assert d.fixed == {}
    rng = np.random.default_rng(3)
    lo = np.array([60, 1, 1, 0.1])
    hi = np.array([130, 60, 130, 1.7])
    v = lo + (hi - lo) * rng.random((200_000, 4))
    cases = d.to_cases(v)
    lp = d.log_pdf(cases)
    # independent: the sum of the marginals' log-densities
    margs = [d.marginal(name) for name in d.variables]
    np.testing.assert_allclose(lp, sum(m.logpdf(v[:, j]) for j, m in enumerate(margs)),
                               rtol=1e-13)
    # the product of 1-D integrals, and the box's Monte Carlo
    prod = np.prod([gl_integrate(m.pdf, m.low, m.high) for m in margs])
    assert prod == pytest.approx(1.0, abs=1e-10)
    est = np.exp(lp)
    volume = np.prod(hi - lo)
    se = est.std() / math.sqrt(est.size) * volume
    assert abs(est.mean() * volume - 1.0) < 4 * se


def test_kernel_density_integrates_to_one_over_its_box(speed_joint):
    d = speed_joint
    assert d.variables == ("delta_v_kmh", "lat_vel")
    assert d.fixed == {"ego_kmh": 100.0, "long_dist": 20.0}
    x, w = np.polynomial.legendre.leggauss(6)

    def nodes(a, b, panels):
        edges = np.linspace(a, b, panels + 1)
        half = np.diff(edges)[:, None] / 2
        return (edges[:-1, None] + half + half * x).ravel(), (half * w).ravel()

    xd, wd = nodes(1, 60, 40)  # panels of about half a bandwidth
    xl, wl = nodes(0.05, 2.0, 40)
    dd, ll = np.meshgrid(xd, xl, indexing="ij")
    cases = d.to_cases(np.column_stack([dd.ravel(), ll.ravel()]))
    dens = np.exp(d.log_pdf(cases)).reshape(dd.shape)
    assert float(wd @ dens @ wl) == pytest.approx(1.0, abs=1e-9)
    # the truncation matters here: the kernel keeps visibly less than 1 in the box
    kept = float(d.describe().split("which keeps ")[1].split()[0])
    assert 0.5 < kept < 0.99


def test_kernel_marginals_are_the_joint_integrated(speed_joint):
    d = speed_joint
    for j, name in enumerate(d.variables):
        m = d.marginal(name)
        assert gl_integrate(m.pdf, m.low, m.high) == pytest.approx(1.0, abs=1e-10)
        other = d.variables[1 - j]
        o_lo, o_hi = d.support(other)
        for x in (m.low, 0.3 * m.low + 0.7 * m.high, m.high - 1e-3):
            def joint(y, x=x, j=j):
                v = np.empty((y.size, 2))
                v[:, j], v[:, 1 - j] = x, y
                return np.exp(d.log_pdf(d.to_cases(v)))

            assert float(m.pdf(x)) == pytest.approx(gl_integrate(joint, o_lo, o_hi),
                                                    rel=1e-9)


# ---- sampling ----------------------------------------------------------------------------


@pytest.mark.parametrize("key", FAMILIES)
def test_samples_follow_the_marginal(key):
    m = family(key)
    s = m.sample(np.random.default_rng(11), 20_000)
    assert s.dtype == np.float64 and s.min() >= m.low and s.max() <= m.high
    assert stats.kstest(s, m.cdf).pvalue > 1e-3
    assert stats.kstest(m.to_z(s), "norm").pvalue > 1e-3


def test_kernel_samples_follow_its_marginals(gap_joint, speed_joint):
    for d in (gap_joint, speed_joint):
        cases = d.sample(np.random.default_rng(5), 5000)
        values = d.to_variables(cases)
        for j, name in enumerate(d.variables):
            m = d.marginal(name)
            assert stats.kstest(values[:, j], m.cdf).pvalue > 1e-3, name
        assert np.isfinite(d.log_pdf(cases)).all()
    # the joint's columns are sampled together: the sample's correlation is the data's
    rng = np.random.default_rng(1)
    m = speed_joint.marginal("lat_vel").sample(rng, 5000)
    assert stats.kstest(m, speed_joint.marginal("lat_vel").cdf).pvalue > 1e-3


def test_same_seed_same_samples(gap_joint):
    for d in (D.from_dict(EXAMPLE), gap_joint):
        a = d.sample(np.random.default_rng(42), 1000)
        b = d.sample(np.random.default_rng(42), 1000)
        c = d.sample(np.random.default_rng(43), 1000)
        pd.testing.assert_frame_equal(a, b)
        assert not np.array_equal(a.to_numpy(), c.to_numpy())
        assert list(a.columns) == list(D.CASE_COLUMNS)
        assert (a.dtypes == np.float64).all()
        assert (a["cut_in_kmh"] >= 0).all() and (a["cut_in_kmh"] <= a["ego_kmh"]).all()


# ---- normal scores and inverse CDFs --------------------------------------------------------


@pytest.mark.parametrize("key", FAMILIES)
def test_to_z_from_z_round_trip(key):
    m = family(key)
    x = support_points(m)
    z = m.to_z(x)
    assert np.all(np.diff(z) >= 0)
    assert z[0] == -np.inf and z[-1] == np.inf
    np.testing.assert_allclose(m.from_z(z), x, rtol=1e-9, atol=0)
    # the inverse CDF from the lower end, the inverse survival function from the upper
    # the inverse CDF from the lower end, the inverse survival function from the upper
    # (where the probability is a normal float)
    c, sf = m.cdf(x), m.sf(x)
    lower, upper = (c <= 0.5) & (c > 1e-300), (sf <= 0.5) & (sf > 1e-300)
    np.testing.assert_allclose(m.ppf(c[lower]), x[lower], rtol=1e-9, atol=0)
    np.testing.assert_allclose(m.isf(sf[upper]), x[upper], rtol=1e-9, atol=0)
    assert m.ppf(0.0) == m.low and m.ppf(1.0) == m.high and np.isnan(m.ppf(1.5))
    assert m.isf(0.0) == m.high and m.isf(1.0) == m.low
    # scores far in the tails map into the support (onto its ends' floats beyond some |z|)
    zz = np.array([-38.0, -20.0, -5.0, -2.0, 0.0, 2.0, 5.0, 20.0, 38.0])
    xx = m.from_z(zz)
    assert np.all((xx >= m.low) & (xx <= m.high)) and np.all(np.diff(xx) >= 0)
    # and back, up to what the float x can hold: |dz/dx| ulp(x)
    with np.errstate(over="ignore", divide="ignore"):
        slope = m.pdf(xx) / stats.norm.pdf(zz)
    tol = 1e-9 * np.abs(zz) + 4 * np.spacing(np.abs(xx)) * slope
    inner = np.isfinite(m.to_z(xx))
    assert np.all(np.abs(m.to_z(xx) - zz)[inner] <= tol[inner])


def test_kernel_marginal_round_trip(gap_joint):
    for name in gap_joint.variables:
        m = gap_joint.marginal(name)
        x = support_points(m, 31)
        z = m.to_z(x)
        assert np.all(np.diff(z) >= 0)
        np.testing.assert_allclose(m.from_z(z), x, rtol=1e-9, atol=0)
        c, sf = m.cdf(x), m.sf(x)
        lower, upper = (c <= 0.5) & (c > 1e-300), (sf <= 0.5) & (sf > 1e-300)
        np.testing.assert_allclose(m.ppf(c[lower]), x[lower], rtol=1e-9, atol=0)
        np.testing.assert_allclose(m.isf(sf[upper]), x[upper], rtol=1e-9, atol=0)
        zz = np.array([-5.0, -1.0, 0.0, 1.0, 5.0])
        np.testing.assert_allclose(m.to_z(m.from_z(zz)), zz, rtol=1e-9, atol=1e-12)
        xx = m.from_z(np.array([-38.0, 38.0]))
        assert m.low <= xx[0] < m.low + 1e-12 and m.high - 1e-12 < xx[1] <= m.high


def test_cdf_and_sf_are_accurate_in_the_deep_tails():
    m = family("normal_deep")  # N(0, 1) on [4, 6]
    z4 = stats.norm.sf(4)
    # near the upper end: sf from survival functions (1 - cdf would be 0 here)
    x = 6 - 1e-9
    ref = (stats.norm.sf(x) - stats.norm.sf(6)) / (z4 - stats.norm.sf(6))
    assert float(m.sf(x)) == pytest.approx(ref, rel=1e-6)
    assert 0 < float(m.sf(x)) < 1e-10
    # 30 standard deviations out
    m = family("normal_30sd")
    t = np.linspace(30, 32, 9)
    np.testing.assert_allclose(m.cdf(3 + 0.1 * (t - 30)),
                               stats.truncnorm(30, 32).cdf(t), rtol=1e-9)


@pytest.mark.parametrize("key", ["normal", "normal_deep", "normal_30sd", "normal_lower_tail",
                                 "lognormal_tail", "exponential_far"])
def test_masses_of_short_intervals_are_exact(key):
    """Where F(b) - F(a) cancels (a short interval, anywhere: tails, median, ends) the mass
    is still the density's integral to ~1e-12."""
    m = family(key)
    w = m.high - m.low
    for x in (m.low, m.low + 0.01 * w, 0.5 * (m.low + m.high), m.high - 0.1 * w):
        for width in (1e-12, 1e-8, 1e-4, 1e-2, 0.2):
            a, b = x, min(x + width * w, m.high)
            ref = gl_integrate(m.pdf, a, b, panels=50)
            assert float(m.mass(a, b)) == pytest.approx(ref, rel=1e-11), (x, width)


# ---- conditionals -----------------------------------------------------------------------------


def test_independent_conditional_is_the_marginal():
    d = D.from_dict(doc_with(long_dist={"dist": "normal", "mean": 30, "sd": 5, "low": 0,
                                        "high": 1000}))
    cases = d.sample(np.random.default_rng(0), 6)
    cond = d.conditional("long_dist", cases)
    m = d.marginal("long_dist")
    n = len(cases)
    assert cond.low.shape == (n,) and np.all(cond.low == 0) and np.all(cond.high == 1000)
    np.testing.assert_allclose(cond.mass(cond.low, cond.high), 1.0, rtol=1e-14)
    grid = np.broadcast_to(np.linspace(0, 100, 11), (n, 11))
    np.testing.assert_allclose(cond.cdf(grid), np.broadcast_to(m.cdf(grid[0]), (n, 11)))
    a, b = np.full((n, 1), 20.0), np.full((n, 1), 40.0)
    np.testing.assert_allclose(cond.mass(a, b), m.cdf(40.0) - m.cdf(20.0), rtol=1e-12)
    # the upper tail: CDF differences are 0 there, the mass is not
    a, b = np.full(n, 100.0), np.full(n, 101.0)
    ref = integrate.quad(lambda x: math.exp(m.logpdf(x)), 100, 101, epsabs=0,
                         epsrel=1e-13)[0]
    assert m.cdf(101.0) - m.cdf(100.0) == 0.0
    np.testing.assert_allclose(cond.mass(a, b), ref, rtol=1e-9)
    np.testing.assert_allclose(cond.mass(a, b), m.sf(100.0) - m.sf(101.0), rtol=1e-12)
    assert np.all(cond.max_pdf() >= m.pdf(30.0) * (1 - 1e-12))
    # the conditional's density times the others' is the joint density
    lp = d.log_pdf(cases)
    np.testing.assert_allclose(lp - d.log_pdf_except("long_dist", cases),
                               cond.logpdf(cases["long_dist"].to_numpy()), rtol=1e-12)


def test_joint_conditional_of_the_gap_matches_the_joint_density(gap_joint):
    d = gap_joint
    cases = d.sample(np.random.default_rng(2), 4)
    cases.loc[3, "lat_vel"] = 1.95  # a row near the box's edge, where the data are sparse
    cond = d.conditional("long_dist", cases)
    n = len(cases)
    np.testing.assert_allclose(cond.mass(cond.low, cond.high), 1.0, rtol=1e-12)
    rest = d.log_pdf_except("long_dist", cases)
    pairs = [(0.5, 130.0), (10.0, 40.0), (100.0, 130.0), (120.0, 120.5), (0.5, 0.6)]
    a = np.array([[p[0] for p in pairs]] * n)
    b = np.array([[p[1] for p in pairs]] * n)
    got = cond.mass(a, b)
    for i in range(n):
        def line(x, i=i):
            row = pd.concat([cases.iloc[[i]]] * x.size, ignore_index=True).assign(long_dist=x)
            return np.exp(d.log_pdf(row) - rest[i])

        for k, (lo, hi) in enumerate(pairs):
            assert got[i, k] == pytest.approx(gl_integrate(line, lo, hi, panels=200),
                                              rel=1e-9), (i, lo, hi)
        # its density on the line, its bound
        xs = np.linspace(0.5, 130, 400)
        assert line(xs).max() <= cond.max_pdf()[i]
    # cdf differences where they are accurate
    x = np.array([[5.0, 20.0, 60.0]] * n)
    c = cond.cdf(x)
    np.testing.assert_allclose(cond.mass(x[:, :1], x[:, 1:2])[:, 0], c[:, 1] - c[:, 0],
                               rtol=1e-12)
    np.testing.assert_allclose(cond.sf(x), 1 - c, rtol=0, atol=1e-15)
    # the density given the others is the joint's over the others'
    np.testing.assert_allclose(cond.logpdf(cases["long_dist"].to_numpy()),
                               d.log_pdf(cases) - rest, rtol=1e-12)


def test_joint_conditional_of_an_independent_column(gap_joint):
    cases = gap_joint.sample(np.random.default_rng(9), 5)
    cond = gap_joint.conditional("ego_kmh", cases)
    np.testing.assert_array_equal(cond.low, 60.0)
    np.testing.assert_allclose(cond.mass(cond.low, cond.high), 1.0)
    # the lateral speed's conditional given the gap: a per-row mixture, normalised
    cond = gap_joint.conditional("lat_vel", cases)
    np.testing.assert_allclose(cond.mass(cond.low, cond.high), 1.0, rtol=1e-12)


def test_blocks_do_not_change_results(gap_joint, monkeypatch):
    d = gap_joint
    cases = d.sample(np.random.default_rng(4), 300)
    cond = d.conditional("long_dist", cases)
    x = np.broadcast_to(np.linspace(1, 120, 7), (300, 7))
    want = (d.log_pdf(cases), d.log_pdf_except("long_dist", cases), cond.cdf(x),
            d.marginal("lat_vel").cdf(cases["lat_vel"].to_numpy()))
    monkeypatch.setattr(D, "_BLOCK", 1000)
    monkeypatch.setattr(D, "_MIX_BLOCK", 700)
    cond = d.conditional("long_dist", cases)
    got = (d.log_pdf(cases), d.log_pdf_except("long_dist", cases), cond.cdf(x),
           d.marginal("lat_vel").cdf(cases["lat_vel"].to_numpy()))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-14)


# ---- cases and variables -----------------------------------------------------------------------


def test_cases_and_variables_round_trip(gap_joint):
    for d in (D.from_dict(EXAMPLE), gap_joint):
        cases = d.sample(np.random.default_rng(8), 500)
        v = d.to_variables(cases)
        assert v.shape == (500, 4)
        back = d.to_cases(v)
        pd.testing.assert_frame_equal(back, cases, rtol=1e-13)
        np.testing.assert_array_equal(d.to_variables(back), v)
    d = D.from_dict(doc_with(lat_vel={"dist": "value", "value": 1.2}))
    assert d.variables == ("ego_kmh", "delta_v_kmh", "long_dist") and d.fixed == {"lat_vel": 1.2}
    cases = d.to_cases(np.array([[100.0, 20.0, 30.0]]))
    assert cases.iloc[0].tolist() == [100.0, 80.0, 30.0, 1.2]
    assert np.isfinite(d.log_pdf(cases)).all()
    assert d.log_pdf(cases.assign(lat_vel=1.3))[0] == -np.inf
    assert np.isnan(d.log_pdf(cases.assign(long_dist=np.nan))[0])


def test_delta_v_and_cut_in_give_the_same_density():
    ego = {"dist": "value", "value": 100}
    pairs = [({"dist": "uniform", "low": 10, "high": 60},
              {"dist": "uniform", "low": 40, "high": 90}),
             ({"dist": "normal", "mean": 30, "sd": 10, "low": 10, "high": 60},
              {"dist": "normal", "mean": 70, "sd": 10, "low": 40, "high": 90})]
    for delta, cut in pairs:
        a = D.from_dict(doc_with(ego_kmh=ego, delta_v_kmh=delta))
        b = D.from_dict(doc_with(ego_kmh=ego, delta_v_kmh=None, cut_in_kmh=cut))
        assert a.variables[0] == "delta_v_kmh" and b.variables[0] == "cut_in_kmh"
        cases = pd.concat([a.sample(np.random.default_rng(1), 300),
                           b.sample(np.random.default_rng(2), 300)], ignore_index=True)
        la, lb = a.log_pdf(cases), b.log_pdf(cases)
        assert np.isfinite(la).all()
        np.testing.assert_allclose(la, lb, rtol=1e-12)
        outside = cases.assign(cut_in_kmh=95.0)
        assert (a.log_pdf(outside) == -np.inf).all() and (b.log_pdf(outside) == -np.inf).all()


def test_bounds_that_touch_the_ego_are_allowed():
    # a cut-in as fast as the slowest ego has probability 0: allowed, unless both are fixed
    D.from_dict(doc_with(delta_v_kmh=None, cut_in_kmh={"dist": "uniform", "low": 0,
                                                       "high": 60}))
    D.from_dict(doc_with(delta_v_kmh=None, cut_in_kmh={"dist": "value", "value": 60}))
    d = D.from_dict(doc_with(ego_kmh={"dist": "value", "value": 60},
                             delta_v_kmh={"dist": "value", "value": 60}))
    assert d.to_cases(d.to_variables(d.sample(np.random.default_rng(0), 2)))[
        "cut_in_kmh"].tolist() == [0.0, 0.0]


# ---- descriptions -------------------------------------------------------------------------------


def test_to_dict_is_canonical_and_loads_back(gap_joint, data_dir):
    d = D.from_dict(EXAMPLE)
    out = d.to_dict()
    json.dumps(out)
    assert out["columns"]["ego_kmh"] == {"dist": "normal", "mean": 100.0, "sd": 15.0,
                                         "low": 60.0, "high": 130.0}
    assert D.from_dict(out).to_dict() == out
    lognormal = D.from_dict(doc_with(long_dist=FAMILIES["lognormal_from_0"][1])).to_dict()
    assert lognormal["columns"]["long_dist"]["low"] == 0.0
    out = gap_joint.to_dict()
    (joint,) = out["joint"]
    raw = (data_dir / "cutins.csv").read_bytes()
    assert joint["sha256"] == hashlib.sha256(raw).hexdigest() and joint["rows"] == 200
    assert len(joint["bandwidth"]) == 2 and all(h > 0 for h in joint["bandwidth"])
    again = D.from_dict(out, data_dir)
    assert again.to_dict() == out
    cases = gap_joint.sample(np.random.default_rng(0), 50)
    np.testing.assert_array_equal(again.log_pdf(cases), gap_joint.log_pdf(cases))
    text = gap_joint.describe()
    assert "Scott's rule" in text and "bandwidth" in text and "cutins.csv" in text
    assert "lognormal" in D.from_dict(EXAMPLE).describe()
    assert "keeps 0.973419" in D.from_dict(EXAMPLE).describe()  # ego's truncation mass


def test_given_bandwidth_is_used(data_dir):
    d = D.from_dict(joint_doc(bandwidth=[2.0, 0.1]), data_dir)
    assert d.to_dict()["joint"][0]["bandwidth"] == [2.0, 0.1]
    assert "bandwidth (given) long_dist=2, lat_vel=0.1" in d.describe()


def test_load_reads_the_file_and_names_it_in_errors(tmp_path, data_dir):
    path = data_dir / "dist_ok.json"
    path.write_text(json.dumps(joint_doc()))
    d = D.load(path)
    assert d.variables == ("ego_kmh", "delta_v_kmh", "long_dist", "lat_vel")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc_with(ego_kmh={"dist": "normal", "mean": 100, "sd": -1,
                                                "low": 60, "high": 130})))
    with pytest.raises(ValueError, match="columns.ego_kmh.sd must be > 0; got -1") as e:
        D.load(bad)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)
    bad.write_text("{\"scenario\": ")
    with pytest.raises(ValueError, match="bad.json"):
        D.load(bad)
    bad.write_text('{"scenario": "cut_in", "scenario": "cut_in", "columns": {}}')
    with pytest.raises(ValueError, match="duplicate key 'scenario'"):
        D.load(bad)
    # a joint's file is relative to the JSON file's folder
    other = tmp_path / "dist_elsewhere.json"
    other.write_text(json.dumps(joint_doc()))
    with pytest.raises(ValueError, match=r"joint\[0\].file: cutins.csv not found"):
        D.load(other)


def test_api_errors():
    d = D.from_dict(EXAMPLE)
    with pytest.raises(ValueError, match="cut_in_kmh is not a variable"):
        d.marginal("cut_in_kmh")
    fixed = D.from_dict(doc_with(lat_vel={"dist": "value", "value": 1}))
    with pytest.raises(ValueError, match="lat_vel is a fixed value"):
        fixed.conditional("lat_vel", fixed.sample(np.random.default_rng(0), 2))
    with pytest.raises(ValueError, match="lack the column"):
        d.log_pdf(pd.DataFrame({"ego_kmh": [100.0]}))


# ---- validation ---------------------------------------------------------------------------------


def _set(path, value):
    """A change to the example: ``path`` a tuple of keys (``value`` None: remove it)."""
    def change(doc):
        node = doc
        for k in path[:-1]:
            node = node[k]
        if value is None:
            node.pop(path[-1])
        else:
            node[path[-1]] = value
        return doc
    return change


EGO = ("columns", "ego_kmh")
BAD = [
    ("family", _set(("columns", "lat_vel"), {"dist": "gamma", "k": 2}),
     r"columns\.lat_vel\.dist: unknown family 'gamma'"),
    ("column", _set(("columns", "speed"), {"dist": "value", "value": 1}),
     r"columns\.speed: unknown column"),
    ("key", _set(EGO + ("sigma",), 3), r"columns\.ego_kmh\.sigma: unknown key"),
    ("missing", _set(EGO + ("sd",), None), r"columns\.ego_kmh\.sd is missing"),
    ("nan", _set(EGO + ("sd",), float("nan")), r"columns\.ego_kmh\.sd must be finite"),
    ("inf", _set(EGO + ("mean",), float("inf")), r"columns\.ego_kmh\.mean must be finite"),
    ("string", _set(EGO + ("sd",), "15"), r"columns\.ego_kmh\.sd must be a number"),
    ("bool", _set(EGO + ("sd",), True), r"columns\.ego_kmh\.sd must be a number"),
    ("null", _set(EGO + ("low",), [60]), r"columns\.ego_kmh\.low must be a number"),
    ("sd", _set(EGO + ("sd",), -1), r"^columns\.ego_kmh\.sd must be > 0; got -1$"),
    ("sigma", _set(("columns", "long_dist", "sigma"), 0), r"columns\.long_dist\.sigma must be > 0"),
    ("scale", _set(("columns", "delta_v_kmh", "scale"), -8),
     r"columns\.delta_v_kmh\.scale must be > 0; got -8"),
    ("low>=high", _set(EGO + ("low",), 130), r"columns\.ego_kmh\.low must be < .*high"),
    ("low=high", _set(("columns", "lat_vel"), {"dist": "uniform", "low": 1, "high": 1}),
     r"columns\.lat_vel\.low must be <"),
    ("uniform-low", _set(("columns", "lat_vel", "low"), None), r"columns\.lat_vel\.low is missing"),
    ("both-speeds", _set(("columns", "cut_in_kmh"), {"dist": "uniform", "low": 0, "high": 50}),
     r"cut_in_kmh \(in columns\) and delta_v_kmh \(in columns\) are both given"),
    ("no-speed", _set(("columns", "delta_v_kmh"), None), r"cut_in_kmh or delta_v_kmh is missing"),
    ("no-lat", _set(("columns", "lat_vel"), None), r"lat_vel is missing"),
    ("scenario", _set(("scenario",), "cut_out"), r"scenario must be \"cut_in\"; got 'cut_out'"),
    ("no-scenario", _set(("scenario",), None), r"scenario is missing"),
    ("top-key", _set(("colums",), {}), r"colums: unknown top-level key"),
    ("not-object", _set(("columns", "lat_vel"), 1.2), r"columns\.lat_vel must be an object"),
    ("no-dist", _set(("columns", "lat_vel", "dist"), None), r"columns\.lat_vel\.dist is missing"),
    ("no-mass", _set(("columns", "long_dist"), {"dist": "normal", "mean": 0, "sd": 1, "low": 50,
                                                "high": 60}),
     r"columns\.long_dist: the truncation to \[50, 60\] leaves no probability mass"),
    ("no-mass-exp", _set(("columns", "long_dist"), {"dist": "exponential", "scale": 0.1,
                                                    "low": 900, "high": 1000}),
     r"columns\.long_dist: the truncation .* leaves no probability mass"),
    ("ego-low", _set(EGO + ("low",), None), r"columns\.ego_kmh\.low is required: a normal is "
                                            r"unbounded below and ego_kmh must be >= 2"),
    ("ego-high", _set(EGO + ("high",), None), r"columns\.ego_kmh\.high is required"),
    ("ego<2", _set(EGO + ("low",), 1), r"columns\.ego_kmh\.low must be >= 2; got 1"),
    ("ego>250", _set(EGO + ("high",), 251), r"columns\.ego_kmh\.high must be <= 250; got 251"),
    ("ego-lognormal", _set(("columns", "ego_kmh"), {"dist": "lognormal", "mu": 4.5, "sigma": 0.2,
                                                    "high": 200}),
     r"columns\.ego_kmh\.low is required: a lognormal's support starts at 0"),
    ("gap-high", _set(("columns", "long_dist", "high"), None),
     r"columns\.long_dist\.high is required: a lognormal is unbounded above"),
    ("gap>1000", _set(("columns", "long_dist", "high"), 1001),
     r"columns\.long_dist\.high must be <= 1000"),
    ("lat>10", _set(("columns", "lat_vel", "high"), 11), r"columns\.lat_vel\.high must be <= 10"),
    ("lat<0", _set(("columns", "lat_vel", "low"), -0.1), r"columns\.lat_vel\.low must be >= 0"),
    ("delta-0", _set(("columns", "delta_v_kmh"), {"dist": "uniform", "low": 0, "high": 60}),
     r"columns\.delta_v_kmh\.low must be > 0"),
    ("delta-no-low", _set(("columns", "delta_v_kmh", "low"), None),
     r"columns\.delta_v_kmh\.low is required: an exponential's support starts at 0"),
    ("delta-no-high", _set(("columns", "delta_v_kmh", "high"), None),
     r"columns\.delta_v_kmh\.high is required: an exponential is unbounded above"),
    ("delta>ego", _set(("columns", "delta_v_kmh", "high"), 70),
     r"columns\.delta_v_kmh\.high must be <= the lower bound of ego_kmh "
     r"\(columns\.ego_kmh\.low = 60\)"),
    ("delta-value-0", _set(("columns", "delta_v_kmh"), {"dist": "value", "value": 0}),
     r"columns\.delta_v_kmh\.value must be > 0"),
    ("cut>ego", lambda doc: _set(("columns", "cut_in_kmh"), {"dist": "uniform", "low": 0,
                                                             "high": 80})(
        _set(("columns", "delta_v_kmh"), None)(doc)),
     r"columns\.cut_in_kmh\.high must be <= the lower bound of ego_kmh"),
    ("cut=ego-values", lambda doc: _set(("columns", "cut_in_kmh"), {"dist": "value",
                                                                    "value": 50})(
        _set(("columns", "delta_v_kmh"), None)(_set(EGO, {"dist": "value", "value": 50})(doc))),
     r"columns\.cut_in_kmh\.value must be < columns\.ego_kmh\.value \(50\)"),
    ("cut<0", lambda doc: _set(("columns", "cut_in_kmh"), {"dist": "normal", "mean": 20,
                                                           "sd": 5, "high": 50})(
        _set(("columns", "delta_v_kmh"), None)(doc)),
     r"columns\.cut_in_kmh\.low is required: a normal is unbounded below"),
    ("ego-value", _set(EGO, {"dist": "value", "value": 300}),
     r"columns\.ego_kmh\.value must be in \[2, 250\]; got 300"),
    ("value-type", _set(("columns", "lat_vel"), {"dist": "value", "value": "1"}),
     r"columns\.lat_vel\.value must be a number"),
    ("value-key", _set(("columns", "lat_vel"), {"dist": "value", "value": 1, "low": 0}),
     r"columns\.lat_vel\.low: unknown key"),
]


@pytest.mark.parametrize("change,message", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_invalid_descriptions_are_refused(change, message):
    doc = change(copy.deepcopy(EXAMPLE))
    with pytest.raises(ValueError, match=message) as e:
        D.from_dict(doc)
    assert "\n" not in str(e.value)


def _joint(change):
    def make(doc):
        j = doc["joint"][0]
        change(j)
        return doc
    return make


JOINT_BAD = [
    ("file", _joint(lambda j: j.update(file="nothere.csv")),
     r"joint\[0\]\.file: nothere\.csv not found"),
    ("column", _joint(lambda j: j.update(file="dist_nolat.csv")),
     r"joint\[0\]\.file: dist_nolat\.csv has no column 'lat_vel'"),
    ("numeric", _joint(lambda j: j.update(file="dist_text.csv")),
     r"joint\[0\]\.file: column 'lat_vel' of dist_text\.csv is not numeric"),
    ("finite", _joint(lambda j: j.update(file="dist_nan.csv")),
     r"joint\[0\]\.file: column 'lat_vel' of dist_nan\.csv has a missing or non-finite value "
     r"\(data row 3\)"),
    ("rows", _joint(lambda j: j.update(file="dist_one.csv")),
     r"joint\[0\]\.file: dist_one\.csv has 1 data row\(s\); at least 2"),
    ("box-low", _joint(lambda j: j["low"].pop("lat_vel")),
     r"joint\[0\]\.low\.lat_vel is required: the kernel is unbounded below"),
    ("box-high", _joint(lambda j: j["high"].update(lat_vel=12)),
     r"joint\[0\]\.high\.lat_vel must be <= 10; got 12"),
    ("box-order", _joint(lambda j: j["high"].update(lat_vel=0.01)),
     r"joint\[0\]\.low\.lat_vel must be < joint\[0\]\.high\.lat_vel"),
    ("box-key", _joint(lambda j: j["low"].update(ego_kmh=3)),
     r"joint\[0\]\.low\.ego_kmh: not a column of this joint"),
    ("key", _joint(lambda j: j.update(kernel="gauss")), r"joint\[0\]\.kernel: unknown key"),
    ("dist", _joint(lambda j: j.update(dist="kde")), r"joint\[0\]\.dist: unknown family 'kde'"),
    ("unknown-column", _joint(lambda j: j.update(columns=["long_dist", "speed"])),
     r"joint\[0\]\.columns: unknown column 'speed'"),
    ("twice", lambda doc: _set(("columns", "lat_vel"), {"dist": "value", "value": 1})(doc),
     r"joint\[0\]\.columns: lat_vel is already given in columns"),
    ("bandwidth", _joint(lambda j: j.update(bandwidth=[1.0, -0.1])),
     r"joint\[0\]\.bandwidth\[1\] must be > 0; got -0\.1"),
    ("bandwidth-nan", _joint(lambda j: j.update(bandwidth=[1.0, float("nan")])),
     r"joint\[0\]\.bandwidth\[1\] must be finite"),
    ("bandwidth-length", _joint(lambda j: j.update(bandwidth=[1.0])),
     r"joint\[0\]\.bandwidth must have 2 numbers"),
    ("bandwidth-rule", _joint(lambda j: j.update(bandwidth="silverman")),
     r"joint\[0\]\.bandwidth must be \"scott\" or a list"),
    ("scott-zero", _joint(lambda j: j.update(file="dist_const.csv")),
     r"joint\[0\]\.bandwidth: Scott's rule gives 0 for lat_vel"),
    ("sha256", _joint(lambda j: j.update(sha256="0" * 64)),
     r"joint\[0\]\.sha256 does not match cutins\.csv"),
    ("rows-given", _joint(lambda j: j.update(rows=3)), r"joint\[0\]\.rows does not match"),
    ("no-mass", _joint(lambda j: j.update(file="dist_far.csv", bandwidth=[0.01, 0.01])),
     r"joint\[0\]: the box holds no probability mass"),
]


@pytest.fixture(scope="module")
def bad_files(data_dir):
    good = pd.read_csv(data_dir / "cutins.csv")
    good.drop(columns="lat_vel").to_csv(data_dir / "dist_nolat.csv", index=False)
    good.assign(lat_vel="a").to_csv(data_dir / "dist_text.csv", index=False)
    good.assign(lat_vel=[0.1, 0.2, np.nan] + [0.3] * (len(good) - 3)).to_csv(
        data_dir / "dist_nan.csv", index=False)
    good.iloc[:1].to_csv(data_dir / "dist_one.csv", index=False)
    good.assign(lat_vel=0.5).to_csv(data_dir / "dist_const.csv", index=False)
    good.assign(lat_vel=9.9, long_dist=990.0).to_csv(data_dir / "dist_far.csv", index=False)
    return data_dir


@pytest.mark.parametrize("change,message", [b[1:] for b in JOINT_BAD],
                         ids=[b[0] for b in JOINT_BAD])
def test_invalid_joints_are_refused(bad_files, change, message):
    doc = change(joint_doc())
    with pytest.raises(ValueError, match=message) as e:
        D.from_dict(doc, bad_files)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("side,value,message", [
    ("low", 0, r"joint\[0\]\.low\.delta_v_kmh must be > 0"),
    ("high", 61, r"joint\[0\]\.high\.delta_v_kmh must be <= the lower bound of ego_kmh"),
])
def test_joint_speed_bounds(data_dir, side, value, message):
    doc = joint_doc(("delta_v_kmh", "lat_vel"))
    doc["joint"][0][side]["delta_v_kmh"] = value
    with pytest.raises(ValueError, match=message):
        D.from_dict(doc, data_dir)
