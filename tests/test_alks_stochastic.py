"""Stochastic OpenSCENARIO variation files: the same distribution as the JSON format of
jaxcutin.distributions gives the same log-densities; the discrete families."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from jaxcutin import cli, distributions, engine, openscenario
from jaxcutin import export as ex


@pytest.fixture
def template(tmp_path):
    """A concrete JRC-FSM cut-in written by jaxcutin export: its parameters are the cut-in
    columns."""
    case = pd.DataFrame({"ego_kmh": [100.0], "cut_in_kmh": [30.0], "long_dist": [20.0],
                         "lat_vel": [1.0]})
    return ex.export(case, "cut_in", tmp_path / "concrete")[0]


def variation(tmp_path, template, body, runs=500, seed=7):
    p = tmp_path / "stochastic.xosc"
    p.write_text('<OpenSCENARIO><FileHeader revMajor="1" revMinor="2" date="2026-01-01T00:00:00" '
                 'description="d" author="a"/><ParameterValueDistribution><ScenarioFile '
                 f'filepath="concrete/{template.name}"/><Stochastic numberOfTestRuns="{runs}" '
                 f'randomSeed="{seed}">{body}</Stochastic></ParameterValueDistribution>'
                 '</OpenSCENARIO>')
    return p


def dist(name, inner):
    return f'<StochasticDistribution parameterName="{name}">{inner}</StochasticDistribution>'


def test_stochastic_file_and_json_give_the_same_log_densities(tmp_path, template):
    E, V = 25.0, 80.0  # the lognormal's own mean and variance (see openscenario)
    body = (dist("ego_kmh", '<NormalDistribution expectedValue="100" variance="225">'
                 '<Range lowerLimit="60" upperLimit="130"/></NormalDistribution>')
            + dist("cut_in_kmh", '<UniformDistribution><Range lowerLimit="0" '
                   'upperLimit="60"/></UniformDistribution>')
            + dist("long_dist", f'<LogNormalDistribution expectedValue="{E}" variance="{V}">'
                   '<Range lowerLimit="1" upperLimit="130"/></LogNormalDistribution>')
            + dist("lat_vel", '<UniformDistribution><Range lowerLimit="0.1" upperLimit="1.7"/>'
                   '</UniformDistribution>'))
    st = openscenario.load_stochastic(variation(tmp_path, template, body))
    s2 = math.log(1 + V / E**2)
    doc = {"scenario": "cut_in", "columns": {
        "ego_kmh": {"dist": "normal", "mean": 100, "sd": 15, "low": 60, "high": 130},
        "cut_in_kmh": {"dist": "uniform", "low": 0, "high": 60},
        "long_dist": {"dist": "lognormal", "mu": math.log(E) - s2 / 2, "sigma": math.sqrt(s2),
                      "low": 1, "high": 130},
        "lat_vel": {"dist": "uniform", "low": 0.1, "high": 1.7}}}
    ref = distributions.from_dict(doc)
    cases = st.sample()
    assert len(cases) == 500
    np.testing.assert_allclose(st.log_pdf(cases), ref.log_pdf(cases), rtol=1e-10)
    # and on the JSON's own samples
    other = ref.sample(np.random.default_rng(3), 300)
    np.testing.assert_allclose(st.log_pdf(other), ref.log_pdf(other), rtol=1e-10)
    # the draws follow the seed
    pd.testing.assert_frame_equal(cases, st.sample())
    assert cases["long_dist"].between(1, 130).all()


def test_discrete_families(tmp_path, template):
    body = (dist("ego_kmh", '<ProbabilityDistributionSet><Element value="60" weight="1"/>'
                 '<Element value="90" weight="3"/></ProbabilityDistributionSet>')
            + dist("cut_in_kmh", '<PoissonDistribution expectedValue="20"><Range lowerLimit="0" '
                   'upperLimit="55"/></PoissonDistribution>')
            + dist("long_dist", '<Histogram><HistogramBin weight="1"><Range lowerLimit="0" '
                   'upperLimit="10"/></HistogramBin><HistogramBin weight="3"><Range '
                   'lowerLimit="10" upperLimit="40"/></HistogramBin></Histogram>'))
    st = openscenario.load_stochastic(variation(tmp_path, template, body, runs=4000))
    c = st.sample()
    assert set(c["ego_kmh"]) == {60.0, 90.0}
    assert abs((c["ego_kmh"] == 90).mean() - 0.75) < 0.03
    assert (c["lat_vel"] == 1.0).all()  # not varied: the template's value
    grid = pd.DataFrame({"ego_kmh": 90.0, "cut_in_kmh": 20.0, "lat_vel": 1.0,
                         "long_dist": np.linspace(0, 40, 400001)[:-1] + 0.5e-4})
    dens = np.exp(st.families["long_dist"].log_pdf(grid["long_dist"]))
    assert dens.sum() * 1e-4 == pytest.approx(1.0, rel=1e-6)
    assert np.exp(st.families["long_dist"].log_pdf([5.0]))[0] == pytest.approx(0.25 / 10)
    k = np.arange(0, 56)
    pmf = np.exp(st.families["cut_in_kmh"].log_pdf(k.astype(float)))
    assert pmf.sum() == pytest.approx(1.0) and pmf.argmax() in (19, 20)
    assert np.isneginf(st.families["cut_in_kmh"].log_pdf([2.5]))[0]


def test_sweep_reads_a_stochastic_file_and_refuses_bad_ones(tmp_path, template, capsys):
    body = dist("ego_kmh", '<UserDefinedDistribution type="mine">x</UserDefinedDistribution>')
    p = variation(tmp_path, template, body)
    before = list(engine._COMPILED)
    rc = cli.main(["sweep", "--cases", str(p), "--scenario", "cut_in", "--out",
                   str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "<UserDefinedDistribution>" in err[0]
    assert list(engine._COMPILED) == before
    var = openscenario.load(variation(tmp_path, template, dist(
        "lat_vel", '<UniformDistribution><Range lowerLimit="0" upperLimit="2"/>'
                   '</UniformDistribution>'), runs=50))
    assert var.kind == "stochastic" and var.combinations == 50 and len(var.cases) == 50
    assert "draws 50" in var.report()[1]
