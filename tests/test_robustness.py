"""Perception on the command line, and the robustness curves: files, figures, intervals,
errors before anything compiles."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.special

import jaxcutin
from jaxcutin import cli, engine, stats
from jaxcutin import robustness as rob


def test_paired_interval_by_hand_and_narrower_than_unpaired():
    a = np.array([1, 1, 0, 0, 1, 0, 1, 1], float)
    b = np.array([1, 0, 0, 0, 1, 0, 1, 0], float)
    m, lo, hi, alone = stats.paired_difference(a, b)
    d = a - b
    se = d.std(ddof=1) / np.sqrt(len(d))
    # a t interval on n - 1 degrees of freedom (few pairs: the normal one under-covers)
    assert m == pytest.approx(0.25) and hi - m == pytest.approx(
        scipy.special.stdtrit(7, 0.975) * se)
    assert hi - m < alone  # the two agree more often than chance: pairing helps
    # clustered: two identical clusters of 4 give the cluster-robust standard error
    se_c = stats.clustered_se(d, [0, 0, 0, 0, 1, 1, 1, 1])
    sums = np.array([d[:4].sum(), d[4:].sum()]) - 4 * d.mean()
    assert se_c == pytest.approx(np.sqrt((sums ** 2).sum() * 2) / 8)


def test_clustered_wilson_counts_identical_draws_once():
    rng = np.random.default_rng(0)
    one = (rng.uniform(size=400) < 0.2).astype(float)
    cases = np.arange(400)
    lo1, hi1 = stats.wilson_clustered(one, cases)
    assert (lo1, hi1) == pytest.approx(stats.wilson(one.sum(), 400))
    same = np.concatenate([one, one, one])  # three identical draws
    lo3, hi3 = stats.wilson_clustered(same, np.concatenate([cases] * 3))
    assert (lo3, hi3) == pytest.approx((lo1, hi1), rel=1e-3)
    fresh = np.concatenate([one, (rng.uniform(size=800) < 0.2).astype(float)])
    lo, hi = stats.wilson_clustered(fresh, np.concatenate([cases] * 3))
    assert hi - lo < hi1 - lo1  # independent draws do narrow it


@pytest.mark.parametrize("argv, message", [
    (["sweep", "--range", "low", "--noise-pos", "-0.1"], "--noise-pos must be a number in [0"),
    (["sweep", "--range", "low", "--noise-speed", "fast"], "--noise-speed must be a number"),
    (["sweep", "--range", "low", "--latency", "-1"], "--latency must be a number in [0, 10]"),
    (["sweep", "--range", "low", "--latency", "0.1", "--latency-mode", "x"],
     "--latency-mode must be one of constant, fixed_poisson, poisson"),
    (["sweep", "--range", "low", "--noise-pos", "0.1", "--draws", "0"],
     "--draws must be an integer in [1, 100000]"),
    (["sweep", "--range", "low", "--noise-pos", "0.1", "--seed", "1.5"],
     "--seed must be an integer in [0"),
    (["sweep", "--range", "low", "--draws", "2"], "--draws > 1 needs --noise-pos"),
    (["one-case", "--model", "FSM", "--ego-speed", "60", "--cut-in-speed", "10",
      "--front-distance", "20", "--lateral-speed", "1", "--draw", "2"], "--draw needs"),
    (["one-case", "--model", "FSM", "--ego-speed", "60", "--cut-in-speed", "10",
      "--front-distance", "20", "--lateral-speed", "1", "--noise-pos", "0.1", "--draw", "-1"],
     "--draw must be an integer in [0, 99999]"),
    (["robustness", "--kind", "noise"], "--kind must be one of pos, speed, latency"),
    (["robustness", "--kind", "pos", "--levels", "0,-0.1"], "--levels must be in [0, 100]"),
    (["robustness", "--kind", "pos", "--levels", "a,b"], "--levels must be comma-separated"),
    (["robustness", "--kind", "pos", "--draws", "0"], "--draws must be an integer in [1"),
    (["robustness", "--kind", "latency", "--latency-mode", "x"], "--latency-mode must be one"),
    (["robustness", "--kind", "pos", "--protocol", "x"], "--protocol must be jrc, full or both"),
    (["robustness", "--kind", "pos", "--seed", "x"], "--seed must be an integer"),
    (["robustness", "--kind", "pos", "--latency-mode", "poisson"],
     "--latency-mode is for --kind latency"),
    (["one-case", "--model", "FSM", "--ego-speed", "60", "--cut-in-speed", "10",
      "--front-distance", "20", "--lateral-speed", "1", "--seed", "3"], "--seed needs"),
    (["sweep", "--range", "low", "--latency", "0.3", "--draws", "2"],
     "--draws > 1 needs --noise-pos, --noise-speed or a Poisson --latency"),
])
def test_bad_perception_input_names_the_flag_before_compiling(argv, message, tmp_path, capsys,
                                                              monkeypatch):
    def no_compile(*a, **k):
        raise AssertionError("compiled before the arguments were checked")

    monkeypatch.setattr(jaxcutin.api, "prepare", no_compile)
    out = tmp_path / "out"
    flag = ["--out", str(out / "t.csv")] if argv[0] == "one-case" else ["--out", str(out)]
    assert cli.main([*argv, *flag]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists()


def test_sweep_with_draws_writes_draws_and_intervals(tmp_path, capsys):
    cases = tmp_path / "cases.csv"
    pd.DataFrame({"ego_kmh": [60, 90], "cut_in_kmh": [10, 10], "long_dist": [20, 41],
                  "lat_vel": [1.0, 0.7]}).to_csv(cases, index=False)
    out = tmp_path / "out"
    argv = ["sweep", "--cases", str(cases), "--models", "FSM,DBN", "--noise-pos", "0.2",
            "--latency", "0.2", "--draws", "3", "--seed", "7", "--out", str(out)]
    assert cli.main(argv) == 0
    res = pd.read_csv(out / "cases_results.csv")
    assert len(res) == 2 * 2 * 3 and sorted(res["draw"].unique()) == [0, 1, 2]
    assert (res["noise_pos_m"] == 0.2).all() and (res["latency_s"] == 0.2).all()
    assert res.loc[res["model"] == "DBN", "le_restarts"].notna().all()
    summ = pd.read_csv(out / "summary.csv")
    assert {"crash_pct_low", "crash_pct_high", "draws"} <= set(summ.columns)
    assert (summ["crash_pct_low"] <= summ["crash_pct"]).all()
    assert (summ["crash_pct"] <= summ["crash_pct_high"]).all()
    assert (summ["cases"] == 3).all()


def test_one_case_writes_the_perceived_columns(tmp_path, capsys):
    out = tmp_path / "t.csv"
    argv = ["one-case", "--model", "DBN", "--ego-speed", "90", "--cut-in-speed", "10",
            "--front-distance", "30", "--lateral-speed", "0.5", "--noise-pos", "0.1",
            "--latency", "0.2", "--seed", "2", "--draw", "1", "--out", str(out)]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "perception noise_p0.1_s0_lat0.2constant, seed 2, draw 1" in text
    df = pd.read_csv(out)
    for c in ("cut_x_m", "cut_y_m", "cut_vx_mps", "cut_vy_mps"):
        assert c in df and f"perceived_{c}" in df
    assert (df["latency_steps"] == df["step"].clip(upper=2)).all()


@pytest.mark.slow
def test_robustness_files_and_curves(tmp_path, capsys):
    out = tmp_path / "rob"
    argv = ["robustness", "--kind", "pos", "--levels", "0,0.3,0.5", "--draws", "2",
            "--range", "low", "--models", "FSM,CC_human_driver", "--out", str(out)]
    engine._COMPILED.clear()  # every program made in this run (compiled or read back)
    assert cli.main(argv) == 0
    # the exact run's program and one for the noisy levels, per model
    assert ("programs made (compiled, or read from the cache): FSM 2, CC_human_driver 2"
            in capsys.readouterr().err)
    curve = pd.read_csv(out / "robustness.csv")
    assert list(curve.columns) == rob.COLUMNS
    assert len(curve) == 6 and (curve["ci_low"] <= curve["crash_pct"]).all()
    zero = curve[curve["level"] == 0]
    assert (zero["unneeded_braking_pct"] == 0).all() and (zero["draws"] == 1).all()
    base = jaxcutin.sweep(models="FSM,CC_human_driver", speed_range="low")
    for m, g in base.groupby("model"):
        assert zero.set_index("model").loc[m, "crash_pct"] == pytest.approx(g["crash"].mean()
                                                                             * 100)
    noisy = curve[curve["level"] == 0.3].set_index("model")
    assert noisy.loc["FSM", "unneeded_braking_pct"] > 1  # FSM brakes at shadows
    vs = pd.read_csv(out / "robustness_vs_cc.csv")
    assert set(vs["model"]) == {"FSM"}
    half = (vs["diff_high"] - vs["diff_low"]) / 2
    assert (half < vs["unpaired_half_width_pct"]).all()  # paired: tighter
    assert (out / "robustness.png").stat().st_size > 10_000
