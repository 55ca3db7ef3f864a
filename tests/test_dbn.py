"""The DBN safety model: its decision, its explanation, its calibration, its parameters."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import calibration as calibrate
from jaxcutin import cli
from jaxcutin.models import dbn
from jaxcutin.models import params as model_params
from jaxcutin.scenarios import cut_in as scenario

CASES = pd.DataFrame({
    "ego_kmh": [60, 30, 90, 130, 45.5, 40], "cut_in_kmh": [10, 10, 10, 100, 12.3, 10],
    "long_dist": [20, 9, 41, 5, 17.25, 8], "lat_vel": [1.0, 0.5, 1.7, 1.2, 2.6, 0.7],
})


@pytest.mark.slow
def test_without_lateral_evidence_it_is_cc_human_driver():
    """P(LE) < 1 always, so threshold 1 switches LE off: the decision is CC_human_driver's."""
    off = {"DBN": dataclasses.replace(dbn.DBNParams(), threshold=1.0)}
    for protocol in ("jrc", "full"):
        ours = jaxcutin.sweep(models=["DBN"], cases=CASES, params=off, protocol=protocol)
        cc = jaxcutin.sweep(models=["CC_human_driver"], cases=CASES, protocol=protocol)
        cols = ["crash", "crash_type", "min_ttc", "first_unsafe_s", "peak_decel_mps2"]
        pd.testing.assert_frame_equal(ours[cols], cc[cols])


@pytest.mark.slow
def test_lateral_evidence_brakes_earlier():
    ours = jaxcutin.sweep(models=["DBN"], cases=CASES)
    cc = jaxcutin.sweep(models=["CC_human_driver"], cases=CASES)
    both = ours["first_unsafe_s"].notna() & cc["first_unsafe_s"].notna()
    assert both.sum() >= 3
    assert (ours.loc[both, "first_unsafe_s"] <= cc.loc[both, "first_unsafe_s"]).all()
    assert (ours.loc[both, "first_unsafe_s"] < cc.loc[both, "first_unsafe_s"]).any()


def test_trace_explains_every_decision():
    p = dbn.DBNParams()
    steps, out = jaxcutin.traces("DBN", CASES)
    run = steps[steps["active"]]
    assert run["p_le"].between(0, 1).all()
    behind = run["ego_x_m"] <= run["cut_x_m"]
    danger = ~run["safe_lat"] | ((run["p_le"] >= p.threshold) & ~run["predicted_ahead"])
    assert (run["lateral_danger"] == danger).all()
    assert (run["safe"] == ~(behind & danger & ~run["safe_long"])).all()
    assert (run["safe_lat"] == (run["gap_lat_m"] > 0)).all()
    # the reaction state is CC_human_driver's: braking shows after the first unsafe step
    braked = run.groupby("case")["model_decel_mps2"].max()
    assert (braked[out["first_unsafe_s"].notna()] > 0).all()


def test_prediction_lets_the_ego_pass_instead_of_braking_alongside():
    """40/10 km/h, 8 m, 0.7 m/s: the ego passes the slower car before it reaches the
    ego's side; braking on LE there would leave the ego alongside and be hit."""
    df, out = jaxcutin.trace("DBN", 40, 10, 8, 0.7)
    assert not out["crash"]
    assert df["predicted_ahead"].any()


def test_no_crash_added_relative_to_cc_human_driver(dbn_grid, grid_results):
    """The paper's claim, on every case of both grids (jrc protocol)."""
    cc = grid_results[grid_results["model"] == "CC_human_driver"].reset_index(drop=True)
    keys = list(scenario.CASE_COLUMNS)
    pd.testing.assert_frame_equal(dbn_grid[keys], cc[keys])
    added = dbn_grid["crash"].to_numpy() & ~cc["crash"].to_numpy()
    assert added.sum() == 0
    for r in ("low", "high"):
        assert dbn_grid.loc[dbn_grid.speed_range == r, "crash"].mean() < \
            cc.loc[cc.speed_range == r, "crash"].mean() / 2


@pytest.mark.slow
def test_threshold_is_the_calibration_fit_outside_the_grids():
    grid = jaxcutin.api.case_frame("all")
    assert calibrate.EGO_KMH not in set(grid["ego_kmh"])  # the calibration cases are off-grid
    samples = calibrate.label_samples()
    prob = np.asarray(calibrate.p_le(samples))[samples.keep]
    label = samples.label[samples.keep]
    assert 0 < label.mean() < 1
    fitted, best = calibrate.fit_threshold(samples)
    assert calibrate.balanced_accuracy(prob, label, fitted) == pytest.approx(best, abs=1e-12)
    default = dbn.DBNParams().threshold
    assert calibrate.balanced_accuracy(prob, label, default) == pytest.approx(best, abs=1e-12)
    for other in (default / 3, default * 3):  # a real optimum, not a flat score
        assert calibrate.balanced_accuracy(prob, label, other) < best - 0.01


def test_p_le_is_differentiable_in_the_sigmoid_constants():
    samples = calibrate.label_samples(lat_vels=(0.3, 0.9, 1.5))
    base = dbn.DBNParams()

    @jax.jit  # one program for the nine evaluations
    def mean_p(x):
        p = dataclasses.replace(base, s_v=x[0], m_v=x[1], s_o=x[2], m_o=x[3])
        return calibrate.p_le(samples, p).mean()

    x = np.array([base.s_v, base.m_v, base.s_o, base.m_o])
    g = np.asarray(jax.grad(mean_p)(x))
    for i in range(4):
        h = 1e-6 * max(1.0, abs(x[i]))
        e = np.eye(4)[i] * h
        fd = (float(mean_p(x + e)) - float(mean_p(x - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-5, abs=1e-12)


def test_fifteen_slice_window_runs_and_stays_close():
    k15 = dataclasses.replace(dbn.DBNParams(), slices=15)
    steps15, out15 = jaxcutin.traces("DBN", CASES, params=k15)
    steps, out = jaxcutin.traces("DBN", CASES)
    assert steps15["p_le"].between(0, 1).all()
    # the readings are exact and the noise small: 15 slices already pin the state down
    np.testing.assert_allclose(steps15["p_le"], steps["p_le"], atol=0.05)


GOOD = {"threshold": 0.05, "s_v": 0.062, "m_v": 8.945, "s_o": 3.386, "m_o": 7.313}


@pytest.mark.parametrize("change, message", [
    ({"threshold": None}, "missing threshold"),
    ({"s_v": "0.1"}, "s_v must be a number, got str"),
    ({"m_o": float("nan")}, "m_o must be finite"),
    ({"threshold": 1.2}, r"threshold must be finite and in \[0, 1\]"),
    ({"s_o": 0.0}, r"s_o must be finite and in \(0, inf\)"),
    ({"dy0_sigma_m": -0.01}, r"dy0_sigma_m must be finite and in \(0, 1\]"),
    ({"v_process_sigma_mps": 0}, "v_process_sigma_mps must be"),
    ({"slices": 2.5}, "slices must be a whole number"),
    ({"thresold": 0.1}, "unknown keys"),
    ({"cc": {"critical_ttc_s": -1}}, r"cc.critical_ttc_s must be finite and in \(0, 60\]"),
    ({"s_v": True}, "s_v must be a number, got bool"),
])
def test_bad_dbn_params_name_the_field(change, message):
    d = {**GOOD, **change}
    d = {k: v for k, v in d.items() if v is not None}
    with pytest.raises(ValueError, match=message):
        model_params.from_dict(dbn.DBNParams, d)


def test_params_round_trip_and_api_validation():
    p = model_params.from_dict(dbn.DBNParams, {**GOOD, "slices": 15, "cc": {"critical_ttc_s": 2.5}})
    assert p.slices == 15 and p.cc.critical_ttc_s == 2.5
    assert model_params.from_dict(dbn.DBNParams, model_params.to_dict(p)) == p
    with pytest.raises(ValueError, match="threshold must be"):
        jaxcutin.sweep(models=["DBN"], cases=CASES,
                       params={"DBN": dataclasses.replace(p, threshold=-0.1)})


def test_cli_dbn_params(tmp_path, capsys):
    good = tmp_path / "p.json"
    good.write_text(json.dumps({**GOOD, "threshold": 1.0}))
    cases = tmp_path / "cases.csv"
    CASES.to_csv(cases, index=False)
    out = tmp_path / "out"
    assert cli.main(["sweep", "--models", "DBN", "--cases", str(cases), "--out", str(out),
                     "--dbn-params", str(good)]) == 0
    res = pd.read_csv(out / "cases_results.csv")
    cc = jaxcutin.sweep(models=["CC_human_driver"], cases=CASES)
    assert (res["crash"].to_numpy() == cc["crash"].to_numpy()).all()  # LE off: CC's outcomes

    bad = tmp_path / "bad.json"
    for text, message in [("{not json", "not valid JSON"),
                          (json.dumps({**GOOD, "m_v": "x"}), "m_v must be a number"),
                          (json.dumps([1, 2]), "must be a JSON object")]:
        bad.write_text(text)
        assert cli.main(["sweep", "--models", "DBN", "--out", str(tmp_path / "o2"),
                         "--dbn-params", str(bad)]) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "o2").exists()
    assert cli.main(["sweep", "--models", "FSM", "--out", str(tmp_path / "o3"),
                     "--dbn-params", str(good)]) == 2
    assert "not among the models" in capsys.readouterr().err
    assert cli.main(["sweep", "--models", "DBN", "--out", str(tmp_path / "o4"),
                     "--dbn-params", str(tmp_path / "missing.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_one_case_dbn_writes_its_nodes(tmp_path, capsys):
    out = tmp_path / "trace.csv"
    assert cli.main(["one-case", "--model", "DBN", "--ego-speed", "90", "--cut-in-speed", "10",
                     "--front-distance", "41", "--lateral-speed", "1.7", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "P(LE) first >= threshold" in text and "first unsafe at t = " in text
    df = pd.read_csv(out)
    for col in ("p_le", "safe_lat", "safe_long", "predicted_ahead", "lateral_danger", "safe"):
        assert col in df.columns


def test_float32_runs_and_mostly_agrees():
    f32 = jaxcutin.sweep(models=["DBN"], cases=CASES, dtype="float32")
    f64 = jaxcutin.sweep(models=["DBN"], cases=CASES)
    assert (f32["crash"] == f64["crash"]).mean() >= 0.8
    np.testing.assert_allclose(f32["min_ttc"], f64["min_ttc"], atol=0.05)
