"""The relaxed DBN simulator: its zero-temperature limit is the hard simulator, and its
gradients are the finite differences of its objective."""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import relaxed
from jaxcutin import tuning as tune
from jaxcutin.models import dbn


@pytest.fixture(scope="module")
def cases() -> pd.DataFrame:
    rng = np.random.default_rng(7)
    n = 600
    ego = rng.choice([35, 45, 55, 75, 85, 95, 105, 115, 125], n)
    return pd.DataFrame({"ego_kmh": ego, "cut_in_kmh": np.floor(rng.uniform(0.05, 0.95, n) * ego),
                         "long_dist": rng.uniform(1, 100, n).round(1),
                         "lat_vel": rng.uniform(0.1, 1.7, n).round(2)})


@pytest.mark.parametrize("protocol", ["full", "jrc"])
def test_zero_temperature_is_the_hard_simulator(cases, protocol):
    hard = jaxcutin.sweep(models=["DBN"], cases=cases, protocol=protocol)
    out = relaxed.run(relaxed.cases(cases, protocol), dbn.DBNParams(), 0.0)
    np.testing.assert_array_equal(np.asarray(out.crash) > 0.5, hard["crash"].to_numpy())
    np.testing.assert_allclose(np.asarray(out.peak_decel), hard["peak_decel_mps2"], atol=1e-9)


def test_relaxed_outcomes_converge_as_temperature_falls(cases):
    hard = jaxcutin.sweep(models=["DBN"], cases=cases, protocol="full")["crash"].to_numpy()
    table = relaxed.agreement(relaxed.cases(cases), hard, dbn.DBNParams(), [0.1, 0.03, 0.01])
    assert (np.diff(table["mean_abs_diff"]) < 0).all()
    assert table["agreement"].iloc[-1] >= 0.999 and table["agreement"].min() >= 0.98


def test_crash_objective_gradient_equals_finite_differences(cases):
    base = dbn.DBNParams()
    loss = jax.jit(tune.crash_loss_fn(base, cases))
    x0 = np.asarray(tune._to_x(base, threshold=True))
    g = np.asarray(jax.grad(loss)(x0))
    assert np.abs(g).max() > 0
    for i in range(5):  # log s_v, m_v, log s_o, m_o, logit threshold
        h = 1e-5
        e = np.eye(5)[i] * h
        fd = (float(loss(x0 + e)) - float(loss(x0 - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-4), i


def test_the_relaxation_is_the_models_own_code(cases):
    """CC_human_driver relaxes through the same engine and code as the DBN: exact at
    tau 0, and its critical TTC gets a gradient at tau > 0."""
    from jaxcutin.models import cc_human_driver

    c = relaxed.cases(cases, "full")
    hard = jaxcutin.sweep(models=["CC_human_driver"], cases=cases, protocol="full")
    out = relaxed.run(c, cc_human_driver.CCParams(), 0.0, model="CC_human_driver")
    np.testing.assert_array_equal(np.asarray(out.crash) > 0.5, hard["crash"].to_numpy())
    np.testing.assert_allclose(np.asarray(out.peak_decel), hard["peak_decel_mps2"], atol=1e-9)

    def loss(ttc):
        p = cc_human_driver.CCParams(critical_ttc_s=ttc)
        return relaxed.objective(c, p, 0.1, model="CC_human_driver")

    g = float(jax.grad(loss)(2.0))
    fd = (float(loss(2.0 + 1e-5)) - float(loss(2.0 - 1e-5))) / 2e-5
    assert g < 0 and g == pytest.approx(fd, rel=1e-4)  # a longer critical TTC: fewer crashes


@pytest.mark.parametrize("model", ["RSS", "Reg157"])
def test_other_smooth_models_relax_exactly_at_zero_temperature(cases, model):
    c = relaxed.cases(cases, "full")
    p = jaxcutin.models.get(model).params_cls()
    hard = jaxcutin.sweep(models=[model], cases=cases, protocol="full")
    out = relaxed.run(c, p, 0.0, model=model)
    np.testing.assert_array_equal(np.asarray(out.crash) > 0.5, hard["crash"].to_numpy())
    np.testing.assert_allclose(np.asarray(out.peak_decel), hard["peak_decel_mps2"], atol=1e-9)
    soft = relaxed.run(c, p, 0.01, model=model)
    assert np.mean((np.asarray(soft.crash) > 0.5) == hard["crash"].to_numpy()) >= 0.99


def test_a_model_not_written_with_ops_is_refused(cases):
    with pytest.raises(ValueError, match="FSM is not written with jaxcutin.ops"):
        relaxed.run(relaxed.cases(cases.iloc[:5]), jaxcutin.models.fsm.FSMParams(), 0.1,
                    model="FSM")
