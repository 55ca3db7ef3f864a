"""The scenario's host-side integers, its grids, and input checks."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin.scenarios import cut_in as scenario


def test_lead_in_length_is_numpy_arange_length():
    rng = np.random.default_rng(0)
    values = np.concatenate([np.arange(0.0, 1.8, 0.1), rng.uniform(0, 10, 2000),
                             np.arange(0, 10.01, 0.15), [0.0, 0.15, 0.3, 0.45]])
    expected = [len(np.arange(0, -v, -1.5 / 10)) for v in values]
    np.testing.assert_array_equal(scenario.lead_in_length(values), expected)


def test_lateral_steps_are_the_reference_formula():
    values = np.concatenate([np.arange(0.1, 1.8, 0.1), np.linspace(0.01, 10, 500)])
    expected = [int(np.abs(10 * np.float64(3.5)) // np.abs(-v) + 1) for v in values]
    np.testing.assert_array_equal(scenario.lateral_steps(values), expected)
    assert scenario.lateral_steps(np.array([0.1]))[0] == 350  # 35 // 0.1 is 349 in floats
    assert scenario.lateral_steps(np.array([0.0]))[0] == 0


def test_grids():
    low, high = scenario.grid_frame("low"), scenario.grid_frame("high")
    assert len(low) == 15 * 59 * 18 == 15_930
    assert len(high) == 13 * 60 * 18 == 14_040
    assert low["lat_vel"].iloc[3] == 0.30000000000000004
    assert list(low.iloc[18][["ego_kmh", "cut_in_kmh", "long_dist"]]) == [20, 10, 2]
    assert sorted(set(zip(high.ego_kmh, high.cut_in_kmh, strict=True)))[:3] == [
        (70, 10), (70, 40), (90, 10)]
    with pytest.raises(ValueError, match="speed_range"):
        scenario.grid_frame("medium")
    with pytest.raises(ValueError, match="low, high, all"):
        scenario.SCENARIO.grid_names("fast")


GOOD = {"ego_kmh": 60.0, "cut_in_kmh": 10.0, "long_dist": 20.0, "lat_vel": 1.0}


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("ego_kmh", -5.0, r"ego_kmh must be finite and in \[2, 250\] km/h"),
        ("ego_kmh", float("nan"), "ego_kmh must be finite"),
        ("cut_in_kmh", -1.0, r"cut_in_kmh must be finite and in \[0, 250\) km/h"),
        ("cut_in_kmh", 60.0, "cut_in_kmh must be below ego_kmh"),
        ("long_dist", -0.5, r"long_dist must be finite and in \[0, 1000\] m"),
        ("long_dist", float("inf"), "long_dist must be finite"),
        ("lat_vel", -0.1, r"lat_vel must be finite and in \[0, 10\] m/s"),
        ("lat_vel", "fast", "lat_vel must be a number"),
    ],
)
def test_bad_cases_are_named(field, value, message):
    df = pd.DataFrame([{**GOOD, field: value}])
    with pytest.raises(ValueError, match=message):
        scenario.validate_cases(df)


def test_missing_columns_and_empty():
    with pytest.raises(ValueError, match=r"missing column\(s\) \['lat_vel'\]"):
        scenario.validate_cases(pd.DataFrame([{k: v for k, v in GOOD.items() if k != "lat_vel"}]))
    with pytest.raises(ValueError, match="empty"):
        scenario.validate_cases(pd.DataFrame(columns=list(GOOD)))


def test_ended_early_only_where_a_model_ends_the_case(grid_results, dbn_grid):
    """``ended_early``: the model's early stop ended the case (protocol jrc) - only the
    models that stop early ever do. The no-crash cases with minTTC 0 that did not end
    early are cases where the cut-in car's side is exactly at the ego's (lateral gap
    0.0 m: lateral speeds 0.5 and 1.0 m/s, whose sums reach 1.6 m exactly) while the
    cars are alongside: touching, which JRC-FSM's overlap test does not count."""
    jrc = pd.concat([grid_results, dbn_grid])
    for name, g in jrc.groupby("model"):
        assert g["ended_early"].any() == jaxcutin.models.get(name).stops_early, name
        zero = g[~g["crash"] & (g["min_ttc"] == 0) & ~g["ended_early"]]
        assert zero["lat_vel"].isin([0.5, 1.0]).all(), name
    sample = jrc[jrc["model"] == "DBN"].iloc[::97][["ego_kmh", "cut_in_kmh", "long_dist",
                                                      "lat_vel"]]
    full = jaxcutin.sweep(models="all", cases=sample, protocol="full")
    assert not full["ended_early"].any()
    assert jaxcutin.sweep(models=["CC_human_driver"], cases=sample)["ended_early"].any()


def test_sweeps_runs_a_model_that_never_ends_a_case_early_once():
    """``sweeps``: each protocol's frame is what ``sweep(protocol=...)`` gives, row for
    row and bit for bit; FSM, RSS and Reg157 run once (their rows relabelled, no time
    spent), CC_human_driver and the DBN under each protocol (their rows differ)."""
    columns = ["ego_kmh", "cut_in_kmh", "long_dist", "lat_vel"]
    sample = jaxcutin.api.case_frame("all").iloc[::97][columns]  # the cases of the test above
    lines = []
    got = jaxcutin.sweeps(models="all", cases=sample, protocols=("jrc", "full"),
                          progress=lines.append)
    assert list(got) == ["jrc", "full"]
    for protocol, frame in got.items():
        alone = jaxcutin.sweep(models="all", cases=sample, protocol=protocol)
        pd.testing.assert_frame_equal(frame, alone, check_exact=True)
    names = jaxcutin.api.scenario_models("cut_in", "all")
    once = {n for n in names if not jaxcutin.api.reads_protocol(n)}
    assert once == {"FSM", "RSS", "Reg157"}
    for name in names:
        assert (got["full"].attrs["timing"][name]["run_s"] > 0) == (name not in once), name
        said = f"{name}: protocol full is protocol jrc's run ({name} never ends a case early)"
        assert (said in lines) == (name in once), name
    for name in ("CC_human_driver", "DBN"):  # they stop early: the protocols' rows differ
        jrc, full = (got[p][got[p]["model"] == name].drop(columns="protocol")
                     .reset_index(drop=True) for p in ("jrc", "full"))
        assert not jrc.equals(full), name
    assert list(jaxcutin.sweeps(models=["FSM"], cases=sample.iloc[:3], protocols="full")) \
        == ["full"]


def test_sweeps_protocols_are_checked():
    check = jaxcutin.api.check_protocols
    assert check(None) == ["jrc", "full"] and check(None, "cut_out") == ["jrc"]
    assert check("full") == ["full"] and check(["full", "jrc", "full"]) == ["full", "jrc"]
    with pytest.raises(ValueError, match="at least one"):
        check([])
    with pytest.raises(ValueError, match="protocol 'full' is not for cut_out"):
        check(["jrc", "full"], "cut_out")
    with pytest.raises(ValueError, match=r"protocol must be one of jrc, full; got \['jrc'\]"):
        jaxcutin.sweep(protocol=["jrc"])
