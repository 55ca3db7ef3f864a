"""Cut-out and car-following: equal to JRC-FSM's outputs, and behaving as the reference says."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import cli, scenarios
from jaxcutin.models import cc_human_driver, fsm, rss

from conftest import DATA

LANE_MODELS = ["FSM", "CC_human_driver", "RSS"]
KEYS = {"cut_out": ["velocity", "front_distance", "lateral_velocities"],
        "car_following": ["max_deceleration", "velocity"]}
FIELDS = {"cut_out": ["crash", "crash_front", "initial_distance", "pfs", "cfs"],
          "car_following": ["crash", "initial_distance", "speed_difference", "pfs", "cfs"]}
FIXTURE = {"cut_out": "cut_out_subset.csv.gz", "car_following": "car_following_subset.csv.gz"}


@pytest.fixture(scope="module", params=["cut_out", "car_following"])
def scenario_results(request):
    return request.param, jaxcutin.sweep(scenario=request.param)


def test_grid_sizes():
    cut_out = scenarios.get("cut_out").grid_frame()
    assert len(cut_out) == 13 * 30 * 15 == 5_850
    assert len(scenarios.get("car_following").grid_frame()) == 19 * 59 == 1_121
    assert cut_out["lateral_velocities"].iloc[1] == -0.30000000000000004


def test_jrc_layout_is_pandas(scenario_results, tmp_path):
    from test_io import assert_layout_is_pandas

    assert_layout_is_pandas(scenario_results[1], scenario_results[0], tmp_path)


def test_equal_to_reference_subsets(scenario_results):
    scenario, ours = scenario_results
    ref = pd.read_csv(DATA / FIXTURE[scenario]).rename(columns=str.lower)
    keys = ["model", *KEYS[scenario]]
    for d in (ours, ref):
        for k in KEYS[scenario]:
            d[k] = d[k].round(6)
    m = ref.merge(ours, on=keys, suffixes=("_ref", "_our"), how="left", indicator=True)
    assert (m["_merge"] == "both").all()
    assert len(m) == {"cut_out": 8_100, "car_following": 1_770}[scenario]
    for f in FIELDS[scenario]:
        a, b = m[f + "_ref"], m[f + "_our"]
        if a.dtype == bool:
            assert (a == b).all(), f
        else:
            a, b = a.to_numpy(float), b.to_numpy(float)
            fsm_only = f in ("pfs", "cfs")
            sel = (m["model"] == "FSM").to_numpy() if fsm_only else np.ones(len(m), bool)
            assert (np.abs(a[sel] - b[sel]) <= 1e-9).all(), f


def test_models_and_columns(scenario_results):
    scenario, ours = scenario_results
    assert list(ours["model"].unique()) == LANE_MODELS
    assert list(ours.columns) == list(scenarios.get(scenario).result_columns)
    assert ours.loc[ours["model"] != "FSM", "pfs"].isna().all()


def test_initial_gaps_by_hand():
    v = 100 / 3.6
    assert cc_human_driver.initial_gap_m(None, v) == pytest.approx(2 * v)
    assert fsm.initial_gap_m(fsm.FSMParams(), v) == pytest.approx(
        v * 0.75 + v**2 / 8 - v**2 / 14 + 4)
    lead = v - 0.75 * 6
    assert rss.initial_gap_m(rss.RSSParams(), v) == pytest.approx(
        v * 0.75 + 3 * 0.5625 / 2 + (v + 2.25) ** 2 / 12 - lead**2 / 12 + 3 * 0.5625)


def test_cc_brakes_from_the_first_step_in_car_following():
    """CC_human_driver's lane check is always unsafe: 8 release steps, then jerk."""
    df, out = jaxcutin.lane_trace("car_following", "CC_human_driver", velocity=60,
                                  max_deceleration=0.3)
    assert not df["safe"].any()
    dv = (df["ego_v_mps"] - df["ego_v_next_mps"]).to_numpy()
    np.testing.assert_allclose(dv[:8], 0.04, atol=1e-12)
    assert dv[8] == pytest.approx((0.4 + 1.265) / 10)
    assert df["ego_v_next_mps"].iloc[-1] == 0  # the case ends once the ego has stopped
    assert not out["crash"]


def test_cut_out_follows_the_plan_until_the_car_leaves_the_wandering_zone():
    df, out = jaxcutin.lane_trace("cut_out", "RSS", velocity=60, front_distance=40,
                                  lateral_velocities=-1.0)
    watching = df["watching"].to_numpy()
    first = int(np.argmax(watching > 0))
    assert (watching[:first] == 0).all()
    assert df["ahead_y_m"].iloc[first] < -0.375 <= df["ahead_y_m"].iloc[first - 1]
    assert (df["ego_v_mps"].iloc[: first + 1] == 60 / 3.6).all()
    assert out["initial_distance"] == pytest.approx(
        rss.initial_gap_m(rss.RSSParams(), 60 / 3.6))


@pytest.mark.parametrize("scenario, case", [
    ("cut_out", {"velocity": 90, "front_distance": 7, "lateral_velocities": -0.5}),
    ("car_following", {"velocity": 120, "max_deceleration": 0.9}),
])
@pytest.mark.parametrize("model", LANE_MODELS)
def test_invariants_and_trace_equals_sweep(scenario, case, model):
    df, out = jaxcutin.lane_trace(scenario, model, **case)
    assert (df["ego_v_next_mps"] >= 0).all()
    v = df["ego_v_next_mps"].to_numpy()
    first = np.flatnonzero(~df["safe"].to_numpy())
    if len(first):
        assert (np.diff(v[first[0]:]) <= 0).all()
    assert (np.diff(df["crash_after"].astype(int)) >= 0).all()
    row = jaxcutin.sweep(scenario=scenario, models=[model], cases=pd.DataFrame([case])).iloc[0]
    assert row["crash"] == out["crash"] == df["crash_after"].iloc[-1]


def test_vmap_equals_loop():
    cases = scenarios.get("cut_out").grid_frame().iloc[::487].reset_index(drop=True)
    batch = jaxcutin.sweep(scenario="cut_out", models=["FSM"], cases=cases)
    single = pd.concat([jaxcutin.sweep(scenario="cut_out", models=["FSM"],
                                       cases=cases.iloc[[i]]) for i in range(len(cases))],
                       ignore_index=True)
    pd.testing.assert_frame_equal(batch, single)


def test_bad_input():
    with pytest.raises(ValueError, match="Reg157 has no cut_out check"):
        jaxcutin.sweep(scenario="cut_out", models=["Reg157"])
    with pytest.raises(ValueError, match=r"lateral_velocities must be finite and in \[-10, -0.05"):
        jaxcutin.sweep(scenario="cut_out", cases=pd.DataFrame(
            {"velocity": [50], "front_distance": [10], "lateral_velocities": [0.5]}))
    with pytest.raises(ValueError, match=r"max_deceleration must be finite and in \(0, 1.5\] g"):
        jaxcutin.sweep(scenario="car_following", cases=pd.DataFrame(
            {"velocity": [50], "max_deceleration": [-0.2]}))
    with pytest.raises(ValueError, match=r"missing column\(s\) \['max_deceleration'\]"):
        jaxcutin.sweep(scenario="car_following", cases=pd.DataFrame({"velocity": [50]}))


def test_cli_lane_scenarios(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["sweep", "--scenario", "car_following", "--out", str(out)]) == 0
    f = out / "car_following" / "FSM_car_following.csv"
    assert f.read_text().splitlines()[0] == (
        "max_deceleration,velocity,Crash,initial_distance,speed_difference,CFS,PFS")
    rss_header = (out / "car_following" / "RSS_car_following.csv").read_text().splitlines()[0]
    assert rss_header == "max_deceleration,velocity,Crash,initial_distance,speed_difference"
    assert cli.main(["sweep", "--scenario", "cut_out", "--models", "RSS", "--out", str(out)]) == 0
    head = (out / "cut_out" / "RSS_cut_out.csv").read_text().splitlines()[0]
    assert head == "velocity,front_distance,lateral_velocities,Crash,Crash_front,initial_distance"
    summ = pd.read_csv(out / "summary.csv")
    assert set(summ["scenario"]) == {"car_following", "cut_out"}  # both kept
    capsys.readouterr()
    assert cli.main(["one-case", "--scenario", "cut_out", "--model", "FSM", "--ego-speed", "60",
                     "--front-distance", "12", "--lateral-speed", "1",
                     "--out", str(tmp_path / "t.csv")]) == 0
    assert "the car moving out hit the stopped car" in capsys.readouterr().out
    assert cli.main(["one-case", "--scenario", "car_following", "--model", "RSS",
                     "--ego-speed", "60"]) == 2
    assert "car_following needs --max-deceleration" in capsys.readouterr().err
    assert cli.main(["sweep", "--scenario", "cut_out", "--range", "low", "--out", str(out)]) == 2
