"""Crash boundaries (`jaxcutin boundary`): the intervals against brute force and the grids."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import boundaries as bd
from jaxcutin import cli


def _sweep_at(line, gaps, model, protocol="jrc"):
    cases = pd.DataFrame({"ego_kmh": line[0], "cut_in_kmh": line[1], "long_dist": gaps,
                          "lat_vel": line[2]})
    return jaxcutin.sweep(models=[model], cases=cases, protocol=protocol)


def _sweep_in_grid_batches(model, cases):
    """``sweep(cases=...)`` in batches of the two grids' size, the last one filled up
    with copies of its first case (dropped after): the grids' compiled programs, which
    the suite has made (a 129,010-case batch would compile programs of its own)."""
    n = len(jaxcutin.scenarios.get("cut_in").case_frame("all"))
    parts = []
    for start in range(0, len(cases), n):
        part = cases.iloc[start:start + n]
        fill = part.iloc[[0] * (n - len(part))]
        parts.append(jaxcutin.sweep(models=[model], cases=pd.concat([part, fill]))
                     .iloc[:len(part)])
    return pd.concat(parts, ignore_index=True)


def test_ends_are_crashes_within_tol_of_no_crash():
    """Each reported end is a crash case, and tol beyond it (inside the range) is not."""
    df = jaxcutin.boundary([(60, 10)], [0.6, 1.5], gap=(1, 60), tol=0.01,
                           models=["CC_human_driver"])
    ivals = df.dropna(subset=["crash_from_m"])
    assert len(ivals) >= 2 and df.attrs["coarse_step_m"] <= bd.COARSE_STEP_M
    for r in ivals.itertuples():
        line = (60, 10, r.lat_vel)
        probe = [r.crash_from_m, r.crash_to_m, r.crash_from_m - 0.01, r.crash_to_m + 0.01]
        res = _sweep_at(line, probe, "CC_human_driver")["crash"].to_numpy()
        assert res[0] and res[1]
        assert res[2] == (r.crash_from_m - 0.01 < 1)  # outside: no crash (or out of range)
        assert not res[3] or r.crash_to_m + 0.01 > 60
        assert r.crash_type in (1, 2)
        dv = 50 / 3.6
        assert r.crash_from_ttc_s == pytest.approx(r.crash_from_m / dv)


def test_a_line_without_crash_is_listed_with_empty_ends():
    df = jaxcutin.boundary([(60, 10)], [0.0], gap=(1, 30), models=["FSM"])
    assert len(df) == 1 and df["crash_from_m"].isna().all() and df["crash_type"].iloc[0] == 0


def test_disagreement_areas_by_hand():
    rows = [("A", 0.1, 10, 20), ("B", 0.1, 15, 25), ("A", 0.2, 10, 20), ("B", 0.2, np.nan, np.nan)]
    df = pd.DataFrame([{"model": m, "protocol": "jrc", "ego_kmh": 60, "cut_in_kmh": 10,
                        "lat_vel": v, "crash_from_m": a, "crash_to_m": b}
                       for m, v, a, b in rows])
    d = bd.disagreement(df).iloc[0]
    # each lateral speed stands for half the range 0.1..0.2 (0.05 m/s): A alone 5 m (at 0.1)
    # + 10 m (at 0.2), B alone 5 m
    assert d["a_only_area"] == pytest.approx(0.75)
    assert d["b_only_area"] == pytest.approx(0.25)
    np.testing.assert_allclose(bd.lat_widths(np.array([0.1, 0.2, 0.4])), [0.05, 0.15, 0.1])


def test_duplicate_lines_are_run_once():
    df = jaxcutin.boundary([(60, 10), (60, 10)], [1.0, 1.0], gap=(1, 30), models=["FSM"])
    assert len(df) == 1 and df.attrs["lines"] == 1


@pytest.mark.parametrize("argv, message", [
    (["--pair", "60/70"], "--pair cut-in speed must be in [0, ego speed)"),
    (["--pair", "sixty/10"], "--pair must be EGO/CUT_IN"),
    (["--pair", "60/10", "--lat-vel", "2:1:0.1"], "--lat-vel: the range '2:1:0.1' is inverted"),
    (["--pair", "60/10", "--lat-vel", "0.1:2:0"], "--lat-vel: the step must be > 0"),
    (["--pair", "60/10", "--lat-vel", "0.1:12:0.1"], "--lat-vel must be in [0, 10] m/s"),
    (["--pair", "60/10", "--gap", "50:10"], "--gap: the range '50:10' is inverted"),
    (["--pair", "60/10", "--gap", "10:10"], "--gap must be a range start < stop"),
    (["--pair", "60/10", "--tol", "0"], "--tol must be >= 1e-06 m"),
    (["--pair", "60/10", "--tol", "-1"], "--tol must be >= 1e-06 m"),
    (["--pair", "60/10", "--tol", "1e-15"], "--tol must be >= 1e-06 m"),
    (["--pair", "60/10", "--gap", "1:130:0"], "--gap: the step must be > 0"),
    (["--pair", "60/10", "--gap", "1:130:0.00001"], "--gap step 1e-05 m gives"),
    (["--pair", "60/10", "--lat-vel", "0:10:0.0001"], "--lat-vel must hold at most 2,000"),
    (["--pair", "60/10", "--protocol", "some"], "--protocol must be one of jrc, full, both"),
])
def test_bad_input_names_the_flag_before_compiling(argv, message, tmp_path, capsys,
                                                   monkeypatch):
    def no_compile(*a, **k):
        raise AssertionError("compiled before the arguments were checked")

    monkeypatch.setattr(jaxcutin.api, "prepare", no_compile)
    out = tmp_path / "out"
    assert cli.main(["boundary", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists()


@pytest.mark.slow
def test_intervals_agree_with_a_sweep_every_centimetre():
    """60/10 and 110/10 km/h, five lateral speeds, every model: every case of a sweep every
    1 cm is a crash exactly when it lies in an interval, but within tol of an end."""
    lats = [0.3, 0.7, 1.0, 1.4, 1.9]
    tol = 0.01
    gaps = np.round(np.arange(1.0, 130.0 + 1e-9, 0.01), 10)
    df = jaxcutin.boundary([(60, 10), (110, 10)], lats, gap=(1, 130), tol=tol)
    models = jaxcutin.models.names()
    assert set(df["model"]) == set(models)
    for model in models:
        cases = pd.DataFrame([(e, c, g, v) for e, c in ((60, 10), (110, 10)) for v in lats
                              for g in gaps],
                             columns=["ego_kmh", "cut_in_kmh", "long_dist", "lat_vel"])
        dense = _sweep_in_grid_batches(model, cases)
        missed = []
        for (ego, cut, v), g in dense.groupby(["ego_kmh", "cut_in_kmh", "lat_vel"]):
            hit = bd.inside(df, model, "jrc", ego, cut, v, g["long_dist"])
            crash = g["crash"].to_numpy()
            ends = df[(df["model"] == model) & (df["ego_kmh"] == ego) & (df["lat_vel"] == v)]
            ends = ends[["crash_from_m", "crash_to_m"]].to_numpy().ravel()
            ends = ends[np.isfinite(ends)]
            gap = g["long_dist"].to_numpy()
            near = ((np.abs(gap[:, None] - ends[None, :]) <= tol).any(1) if ends.size
                    else np.zeros(len(g), bool))
            wrong = (hit != crash) & ~near
            assert not (wrong & hit).any(), (model, ego, v)  # never a crash reported falsely
            missed += list(np.flatnonzero(wrong))
            # what is missed are isolated crash islands, each no wider than 1 cm here
            assert not (np.diff(np.flatnonzero(wrong)) == 1).any(), (model, ego, v)
        if model == "Reg157":
            # Reg157's islands a few mm wide, one per 0.1 s of closing (Delta v / 10 Hz of
            # gap) past its main intervals: narrower than any coarse scan (README)
            assert 0 < len(missed) < 200
        else:
            assert not missed, model


@pytest.mark.slow
def test_grid_cases_fall_on_the_side_their_outcome_says(grid_results, dbn_grid):
    grid = pd.concat([grid_results, dbn_grid])
    lats = np.sort(grid["lat_vel"].unique())  # the grid's own values, float noise included
    pairs = [(60, 10), (110, 10)]
    df = jaxcutin.boundary(pairs, lats, gap=(1, 119))
    for model in jaxcutin.models.names():
        for ego, cut in pairs:
            g = grid[(grid["model"] == model) & (grid["ego_kmh"] == ego)
                     & (grid["cut_in_kmh"] == cut)]
            for v, gv in g.groupby("lat_vel"):
                hit = bd.inside(df, model, "jrc", ego, cut, v, gv["long_dist"])
                assert (hit == gv["crash"].to_numpy()).all(), (model, ego, cut, v)


def test_reg157_windows_are_flagged_and_the_avoidable_ttc_ignores_the_scans_phase(tmp_path):
    """Reg157 crashes in windows a few mm wide, one every closing distance per step (1.39 m
    at 60/10 km/h) past its main interval: a scan finds some of them by where its gaps fall,
    so the largest crash TTC moved with the range's start (1 to 130 m against 1.1 to 130 m:
    5.21 against 7.51 s at 0.3 m/s). They are flagged (narrow, zero width among them),
    said in a line, and the avoidable TTC leaves them out: the same for both starts, to tol."""
    said = {}
    av = {}
    for g0 in (1.0, 1.1):
        lines = []
        df = jaxcutin.boundary([(60, 10)], [0.3, 1.0], gap=(g0, 130), tol=0.01,
                               models=["Reg157"], progress=lines.append)
        said[g0] = lines
        thin = df[df["narrow"]]
        assert ((thin["crash_to_m"] - thin["crash_from_m"]) < df.attrs["coarse_step_m"]).all()
        assert not df[~df["narrow"]].dropna(subset=["crash_from_m"]).empty
        av[g0] = bd.avoidable_ttc(df).set_index("lat_vel")["avoidable_ttc_s"]
        if g0 == 1.1:  # this phase hits a window at 104.27 m on both lines
            assert thin["crash_from_m"].between(104.2, 104.3).all() and len(thin) == 2
            assert df["crash_to_ttc_s"].max() > av[g0].max() + 2
            assert any("2 narrow crash intervals" in s and "0 of zero width" not in s
                       for s in lines), lines
            bd.plot_avoidable_ttc(df[df["lat_vel"] == 0.3], tmp_path / "one.png")
            assert (tmp_path / "one.png").stat().st_size > 0
    dv = 50 / 3.6
    assert np.abs(av[1.0] - av[1.1]).max() <= 2 * 0.01 / dv
    assert av[1.0].loc[0.3] == pytest.approx(72.33 / dv, abs=0.01)
