"""Crash severity and the criticality measures, against a trace's own columns (fast tier;
tests/test_crime.py checks the measures against CommonRoad-CriMe itself)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin.scenarios import cut_in

CASES = pd.DataFrame({  # CC_human_driver's crashes: rear-end x2, side x2, corner x2; two
    # near misses with a headway below the TTC threshold; a car that never crosses
    "ego_kmh": [20.0, 90.0, 20.0, 60.0, 20.0, 60.0, 20.0, 60.0, 30.0],
    "cut_in_kmh": [10.0, 10.0, 10.0, 10.0, 10.0, 50.0, 10.0, 40.0, 20.0],
    "long_dist": [3.0, 29.0, 1.0, 40.0, 3.0, 11.0, 6.0, 49.0, 15.0],
    "lat_vel": [1.7, 1.4, 0.5, 0.5, 1.5, 0.4, 1.5, 0.1, 0.0],
})
KINDS = ["rear-end", "rear-end", "side", "side", "corner", "corner", "", "", ""]


@pytest.fixture(scope="module")
def traced():
    return jaxcutin.traces("CC_human_driver", CASES)


def test_impact_speed_and_type_at_the_first_overlap(traced):
    steps, out = traced
    assert out["impact_type"].tolist() == KINDS
    for ci, tr in steps.groupby("case"):
        o = out.iloc[ci]
        if not o["crash"]:
            assert math.isnan(o["impact_speed_kmh"]) and o["impact_type"] == ""
            continue
        k = int(np.flatnonzero(tr["crash_after"].to_numpy())[0])  # the first overlap's row
        row, prev = tr.iloc[k], tr.iloc[k - 1]
        assert row["gap_lat_m"] < 0 and row["gap_long_m"] < 0
        cut_v = CASES["cut_in_kmh"][ci] / 3.6
        assert o["impact_speed_kmh"] == pytest.approx(abs(row["ego_v_mps"] - cut_v) * 3.6,
                                                      rel=1e-12)
        want = ("rear-end" if prev["gap_lat_m"] < 0 else
                "side" if prev["gap_long_m"] < 0 else "corner")
        assert o["impact_type"] == want


def test_case_measures_fold_the_driven_steps(traced):
    steps, out = traced
    for ci, tr in steps.groupby("case"):
        o, d = out.iloc[ci], tr[tr["active"]]
        hw = d["headway_m"].to_numpy()
        if np.isfinite(hw).any():
            assert o["min_headway_m"] == hw.min()
            assert o["min_thw_s"] == d["thw_s"].min()
        else:  # never a headway: empty, not inf
            assert math.isnan(o["min_headway_m"]) and math.isnan(o["min_thw_s"])
        assert o["max_req_decel_mps2"] == max(0.0, -d["a_long_req_mps2"].min())
        ttc = d["ttc_lane_s"].to_numpy()
        low = ttc <= cut_in.TET_TAU_S
        assert o["tet_s"] == pytest.approx(low.sum() * 0.1, abs=1e-9)
        assert o["tit_s2"] == pytest.approx(((cut_in.TET_TAU_S - ttc[low]) * 0.1).sum(),
                                            abs=1e-9)
    # the car that never crosses into the ego's lane: no headway, nothing exposed
    never = out.iloc[8]
    assert math.isnan(never["min_headway_m"]) and never["tet_s"] == 0


def test_headway_reads_the_lane_and_the_order_of_the_cars(traced):
    steps, _ = traced
    in_lane = np.abs(steps["cut_y_m"]) - cut_in.WIDTH_M / 2 <= cut_in.LANE_WIDTH_M / 2
    ahead = steps["gap_long_m"] >= 0
    hw = steps["headway_m"]
    assert np.isinf(hw[~(in_lane & ahead)]).all()
    np.testing.assert_array_equal(hw[in_lane & ahead], steps["gap_long_m"][in_lane & ahead])
    # required deceleration only while the gap closes
    closing = steps["ego_v_mps"] > steps["case"].map(CASES["cut_in_kmh"] / 3.6)
    assert (steps["a_long_req_mps2"][~closing] == 0).all()


def test_summary_has_the_mean_impact_speed(traced):
    _, out = traced
    s = jaxcutin.summary(out)
    assert "mean_impact_kmh" in s.columns
    for row in s.itertuples():
        g = out[(out["ego_kmh"] == row.ego_kmh) & (out["cut_in_kmh"] == row.cut_in_kmh)]
        crashed = g[g["crash"]]
        if len(crashed):
            assert row.mean_impact_kmh == pytest.approx(crashed["impact_speed_kmh"].mean())
        else:
            assert math.isnan(row.mean_impact_kmh)


@pytest.mark.parametrize("model", ["CC_human_driver", "DBN"])
def test_crash_only_scenario_gives_the_same_crashes_and_scores(model):
    """The callers that read only the crash and the danger score (rare events, crash
    boundaries, robustness) run the cut-in scenario without the measures: those outputs
    bit for bit the full scenario's, the measures left at their start values."""
    from jaxcutin import api

    assert cut_in.SCENARIO.crash_only() is cut_in.SCENARIO.crash_only()
    assert cut_in.SCENARIO.crash_only().measures is False and cut_in.SCENARIO.measures

    rng = np.random.default_rng(5)
    ego = rng.uniform(10, 130, 300)
    frame = pd.DataFrame({"ego_kmh": ego, "cut_in_kmh": ego * rng.uniform(0, 0.95, 300),
                          "long_dist": rng.uniform(1, 80, 300),
                          "lat_vel": rng.uniform(0, 2.5, 300)})
    full = api.prepare("cut_in", model, frame, share=False)[0]()
    lean = api.prepare("cut_in", model, frame, share=False, measures=False)[0]()
    assert 20 < int(np.sum(full["crash"])) < 280  # both outcomes present
    for k in ("crash", "crash_type", "min_sep_m", "min_ttc_s", "steps", "first_unsafe_s",
              "peak_decel_mps2", "peak_jerk_mps3"):
        np.testing.assert_array_equal(np.asarray(lean[k]), np.asarray(full[k]), err_msg=k)
    for k in cut_in.MEASURES_OUTPUTS:  # not values that could pass for "no exposure"
        assert np.isnan(np.asarray(lean[k])).all(), k
    assert np.isfinite(np.asarray(full["tet_s"])).all()
    assert np.isfinite(np.asarray(full["impact_speed_kmh"])).sum() == np.sum(full["crash"])
    if model != "CC_human_driver":  # the traces' lane TTC is the scenario's, not the model's
        return
    # a trace without the measures: the lane TTC (it reads the carried speed) is NaN
    _, rows = api.prepare("cut_in", model, frame.iloc[:3], trace=True, measures=False)[0]()
    assert np.isnan(np.asarray(rows["ttc_lane_s"])).all()
    _, rows = api.prepare("cut_in", model, frame.iloc[:3], trace=True)[0]()
    assert np.isfinite(np.asarray(rows["ttc_lane_s"])).any()
