"""Falsification: the searches find exact crashes, count their simulations, write their
files; the gradient's score is the exact simulator's, its derivative a finite difference's."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from jaxcutin import api, falsify, rare
from jaxcutin import distributions as dists
from jaxcutin import models as model_registry
from jaxcutin.cli import main
from jaxcutin.scenarios import cut_in as sc

HARSH = {"scenario": "cut_in", "columns": {
    "ego_kmh": {"dist": "normal", "mean": 100, "sd": 15, "low": 60, "high": 130},
    "delta_v_kmh": {"dist": "exponential", "scale": 20, "low": 1, "high": 60},
    "long_dist": {"dist": "lognormal", "mu": 3.0, "sigma": 0.5, "low": 1, "high": 130},
    "lat_vel": {"dist": "uniform", "low": 0.3, "high": 1.7}}}


@pytest.fixture(scope="module")
def dist():
    return dists.from_dict(HARSH)


@pytest.mark.parametrize("method", ["random", "ce"])
def test_search_finds_exact_crashes(dist, method, tmp_path):
    df = falsify.falsify(dist, tmp_path / method, models=["RSS"], method=method, budget=1500,
                         seed=1)
    row = df.iloc[0]
    assert row["found"] and row["simulations"] <= 1500
    assert 1 <= row["simulations_to_first_crash"] <= row["simulations"]
    case = pd.DataFrame([row[list(dists.CASE_COLUMNS)].astype(float)])
    assert api.sweep(models=["RSS"], cases=case)["crash"].iloc[0]  # an exact crash
    assert row["best_log_density"] == pytest.approx(dist.log_pdf(case)[0])
    assert (tmp_path / method / "failures.png").stat().st_size > 0
    steps = pd.read_csv(tmp_path / method / "traces" / "RSS.csv")
    assert steps["crash_after"].any()


def test_relaxed_score_at_zero_is_exact_and_its_gradient_a_difference(dist):
    """At tau = 0 the gradient search's score is the exact simulator's danger score, and
    its derivative along the gap matches a central difference (a case whose decisions
    do not flip within the step)."""
    cases = pd.DataFrame({"ego_kmh": [100.0, 90.0, 120.0], "cut_in_kmh": [70.0, 80.0, 60.0],
                          "long_dist": [30.0, 25.0, 60.0], "lat_vel": [0.8, 1.2, 0.5]})
    m = model_registry.get("RSS")
    static = sc.bucket_lead(int(sc.lead_in_length(np.array([1.7]))[0]))
    lead, lat = falsify._integers(cases)
    stop = np.ones(3, bool)
    x = jnp.asarray(cases.to_numpy())
    score, g = falsify._score_grad(x, lead, lat, stop, m.params_cls(), jnp.asarray(1.0), m,
                                   static, False)
    exact = rare.Simulator("RSS", batch=256)(cases)[1]
    np.testing.assert_allclose(np.asarray(score), exact, rtol=1e-9, atol=1e-9)
    h = 1e-4
    up = rare.Simulator("RSS", batch=256)(cases.assign(long_dist=cases["long_dist"] + h))[1]
    dn = rare.Simulator("RSS", batch=256)(cases.assign(long_dist=cases["long_dist"] - h))[1]
    np.testing.assert_allclose(np.asarray(g)[:, 2], (up - dn) / (2 * h), rtol=1e-3, atol=1e-4)


@pytest.mark.slow
def test_gradient_search_counts_its_cost(dist, tmp_path):
    g = falsify.Gradient(starts=16, confirm_every=2)
    df = falsify.falsify(dist, tmp_path, models=["RSS", "FSM"], method="gradient",
                         budget=3000, seed=2, gradient=g)
    assert df["found"].all() and (df["simulations"] <= 3000).all()
    assert (df["gradient_factor"] >= 1).all()
    assert list(df["gradient_mode"]) == ["relaxed", "exact (FSM: not smooth)"]


@pytest.mark.parametrize("args, flag", [
    (["--method", "sgd"], "--method"),
    (["--budget", "0"], "--budget"),
    (["--seed", "-1"], "--seed"),
    (["--models", "NOPE"], "--models"),
])
def test_cli_bad_input(tmp_path, capsys, monkeypatch, args, flag):
    path = tmp_path / "d.json"
    path.write_text(json.dumps(HARSH))
    monkeypatch.setattr(api, "prepare", lambda *a, **k: pytest.fail("compiled"))
    rc = main(["falsify", "--distribution", str(path), "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and flag in err[0], err
