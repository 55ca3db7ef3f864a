"""Case-for-case agreement with JRC-FSM's own outputs (tests/data)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import jaxcutin

from conftest import BASELINES, DATA, KEYS

TOL = 1e-9


@pytest.fixture(scope="module")
def merged(reference, grid_results):
    ours = grid_results.copy()
    ref = reference.copy()
    for d in (ours, ref):
        d["lat_vel"] = d["lat_vel"].round(9)
    m = ref.merge(ours, on=KEYS + ["speed_range"], how="left", suffixes=("_ref", "_our"),
                  indicator=True)
    assert (m["_merge"] == "both").all(), "a reference case is missing from the sweep"
    return m


def test_grid_sizes(grid_results):
    counts = grid_results.groupby(["model", "speed_range"]).size()
    for model in BASELINES:
        assert counts[(model, "low")] == 15_930
        assert counts[(model, "high")] == 14_040


@pytest.mark.parametrize("model", BASELINES)
def test_crash_and_type_equal_on_every_case(merged, model):
    g = merged[merged["model"] == model]
    assert len(g) == 15_930 + 1_080
    assert (g["crash_ref"] == g["crash_our"]).all()
    assert (g["crash_type_ref"] == g["crash_type_our"]).all()


@pytest.mark.parametrize("model", BASELINES)
def test_min_ttc_within_tolerance(merged, model):
    g = merged[merged["model"] == model]
    a, b = g["min_ttc_ref"].to_numpy(), g["min_ttc_our"].to_numpy()
    same = (np.abs(a - b) <= TOL) | (np.isnan(a) & np.isnan(b))
    assert same.all(), g.loc[~same, KEYS + ["min_ttc_ref", "min_ttc_our"]].head()


def test_fsm_surrogates_within_tolerance(merged):
    g = merged[merged["model"] == "FSM"]
    for f in ("pfs", "cfs"):
        assert np.abs(g[f + "_ref"] - g[f + "_our"]).max() <= TOL


def test_trace_matches_reference_step_by_step(reference_traces):
    cols = {
        "ego_x": "ego_x_m", "ego_v": "ego_v_mps", "cut_x": "cut_x_m", "cut_y": "cut_y_m",
        "cut_vy": "cut_vy_mps", "ego_v_next": "ego_v_next_mps",
        "deceleration": "model_decel_mps2", "cfs": "cfs", "pfs": "pfs",
    }
    groups = reference_traces.groupby(KEYS, sort=False)
    assert len(groups) == 28
    for (model, ego, cut, dist, lv), ref in groups:
        ours, _ = jaxcutin.trace(model, ego, cut, dist, lv)
        ours = ours[ours["active"]].reset_index(drop=True)
        assert len(ours) == len(ref), (model, ego, cut, dist, lv)
        ref = ref.reset_index(drop=True)
        for rc, oc in cols.items():
            np.testing.assert_allclose(ours[oc], ref[rc], rtol=0, atol=TOL, err_msg=rc)
        assert (ours["safe_after"] == ref["ego_safe_after"]).all()
        assert (ours["crash_after"] == ref["crash_after"]).all()


def test_jrc_layout_files_read_like_the_reference(grid_results, tmp_path):
    from jaxcutin import io

    io.write_jrc_layout(grid_results[grid_results["ego_kmh"] == 90], tmp_path)
    f = tmp_path / "cut_in_high_speed" / "FSM_90_10.csv"
    header = f.read_text().splitlines()[0]
    assert header == "long_dist,lat_vel,Crash,Crash type,minTTC,PFS,CFS"
    rss = (tmp_path / "cut_in_high_speed" / "RSS_90_10.csv").read_text().splitlines()
    assert rss[0] == "long_dist,lat_vel,Crash,Crash type,minTTC"
    assert rss[4].startswith("1,0.30000000000000004,")
    back = pd.read_csv(f)
    assert len(back) == 1080 and back["Crash"].dtype == bool
    from test_io import assert_layout_is_pandas

    assert_layout_is_pandas(grid_results, "cut_in", tmp_path / "all")


@pytest.mark.parametrize("model", BASELINES)
def test_off_grid_cases_equal_reference(model):
    """Cases JRC-FSM ran off its grids: odd speeds and gaps, lat_vel 0 to 10 m/s."""
    ref = pd.read_csv(DATA / "cut_in_offgrid_jrc.csv.gz")
    ref = ref[ref["model"] == model].reset_index(drop=True)
    assert len(ref) == 600
    ours = jaxcutin.sweep(models=[model], cases=ref[["ego_kmh", "cut_in_kmh", "long_dist",
                                                      "lat_vel"]])
    assert (ours["crash"].to_numpy() == ref["crash"].to_numpy()).all()
    assert (ours["crash_type"].to_numpy() == ref["crash_type"].to_numpy()).all()
    fields = ["min_ttc"] + (["pfs", "cfs"] if model == "FSM" else [])
    for f in fields:
        a, b = ref[f].to_numpy(), ours[f].to_numpy()
        assert ((np.abs(a - b) <= TOL) | (np.isnan(a) & np.isnan(b))).all(), f
