"""`jaxcutin reproduce`: its tables equal what sweep gives, its figures show the sweep's data."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import cli, figures, paper, reproduce

KEYS = ["model", "ego_kmh", "cut_in_kmh", "long_dist", "lat_vel"]


@pytest.fixture(scope="module")
def swept() -> dict:
    """Both protocols from sweep itself (compiled programs are shared within the session)."""
    return {pr: jaxcutin.sweep(models="all", protocol=pr) for pr in ("jrc", "full")}


def test_crash_percentage_table_equals_sweep(reproduced, swept, grid_results, dbn_grid):
    table = pd.read_csv(reproduced / "crash_percentage.csv")
    assert len(table) == 2 * 5 * 2
    for pr, res in swept.items():
        ours = jaxcutin.crash_table(res)
        for row in table[table["protocol"] == pr].itertuples():
            assert row.crash_pct == round(float(ours.loc[row.model, row.speed_range]), 2)
            if pr == "jrc":
                assert row.difference == pytest.approx(row.crash_pct - row.paper_crash_pct,
                                                       abs=0.006)
            else:  # the paper's numbers are jrc numbers: never beside a full row
                assert np.isnan(row.paper_crash_pct) and np.isnan(row.difference)
    # the jrc rows also equal the session's own sweeps of the grids
    jrc = pd.concat([grid_results, dbn_grid])
    direct = jrc.groupby(["model", "speed_range"])["crash"].mean() * 100
    for row in table[table["protocol"] == "jrc"].itertuples():
        assert row.crash_pct == round(float(direct[(row.model, row.speed_range)]), 2)


def test_critical_and_avoidance_tables_equal_sweep(reproduced, swept):
    crit = pd.read_csv(reproduced / "critical_scenarios.csv")
    avoid = pd.read_csv(reproduced / "crash_avoidance.csv")
    for pr, res in swept.items():
        summ = jaxcutin.summary(res).set_index(["model", "ego_kmh", "cut_in_kmh"])
        rows = crit[crit["protocol"] == pr]
        assert len(rows) == 4 * 5
        for row in rows.itertuples():
            s = summ.loc[(row.model, row.ego_kmh, row.cut_in_kmh)]
            assert row.crashes == s["crashes"]
            assert row.crash_pct == round(float(s["crash_pct"]), 2)
            assert row.avg_ttc_s == round(float(s["avg_min_ttc"]), 2)
            if row.model != "DBN":
                dbn_ttc = summ.loc[("DBN", row.ego_kmh, row.cut_in_kmh), "avg_min_ttc"]
                assert row.ttc_improvement_by_dbn_s == round(dbn_ttc - s["avg_min_ttc"], 2)
        for row in avoid[avoid["protocol"] == pr].itertuples():
            for model, col in (("CC_human_driver", "cc"), ("DBN", "dbn")):
                g = res[(res["model"] == model) & (res["ego_kmh"] == row.ego_kmh)]
                assert getattr(row, f"{col}_avoidance_pct") == round(
                    100 * (1 - g["crash"].mean()), 2)
                assert getattr(row, f"{col}_min_ttc_s") == round(
                    g.loc[~g["crash"], "min_ttc"].mean(), 2)


def test_report_shows_every_table_and_figure(reproduced):
    report = (reproduced / "report.md").read_text()
    pngs = sorted(p.name for p in reproduced.glob("*.png"))
    assert len(pngs) == 8
    for name in pngs:
        assert f"]({name})" in report
        image = mpimg.imread(reproduced / name)
        assert image.shape[0] > 300 and image.shape[1] > 600
        assert image[..., :3].std() > 0.05  # not blank
    for name in reproduce.TABLES:
        md = (reproduced / f"{name}.md").read_text()
        tables = [b for b in md.split("\n\n") if b.startswith("| ")]
        assert len(tables) >= 2  # jrc and full apart
        for t in tables:
            assert t in report  # the report shows the same tables
            head = t.splitlines()[0]
            assert head.count("|") - 1 <= 8  # at most 8 columns
            assert "_" not in head.replace("CC_human_driver", "")  # readable headers
        full = md[md.index("(protocol full)"):]
        assert "paper" not in full  # the paper's numbers only beside jrc


def test_figure_data_is_the_sweep_data(swept):
    jrc = swept["jrc"]
    for model, (ttc, crashes, ended) in figures.ttc_map_data(jrc, 110, 10).items():
        g = jrc[(jrc["model"] == model) & (jrc["ego_kmh"] == 110) & (jrc["cut_in_kmh"] == 10)]
        want = g.loc[g["crash"], ["long_dist", "lat_vel"]].reset_index(drop=True)
        pd.testing.assert_frame_equal(crashes, want)  # the crosses are exactly the crashes
        assert np.isnan(ttc.to_numpy()).sum() == len(want) + len(ended)  # no colour there
        want_ended = g.loc[g["ended_early"] & ~g["crash"], ["long_dist", "lat_vel"]]
        pd.testing.assert_frame_equal(ended, want_ended.reset_index(drop=True))
        ok = g[~g["crash"] & ~g["ended_early"]].iloc[0]
        assert ttc.loc[ok["lat_vel"], ok["long_dist"]] == ok["min_ttc"]
    points = figures.crash_points_data(jrc, 90, 10)
    assert {m: len(p) for m, p in points.items()} == {
        m: int(jrc[(jrc["model"] == m) & (jrc["ego_kmh"] == 90)
                   & (jrc["cut_in_kmh"] == 10)]["crash"].sum()) for m in paper.MODELS}
    cat = figures.dbn_vs_cc_data(jrc, 70, 10)
    assert len(cat) == 1080
    assert (cat["category"] == 3).sum() == 0  # no crash added at 70/10
    by_speed = figures.crash_by_speed_data(swept)
    row = by_speed[(by_speed["protocol"] == "full") & (by_speed["model"] == "DBN")
                   & (by_speed["ego_kmh"] == 90)]["crash_pct"].iloc[0]
    full = swept["full"]
    assert row == full[(full["model"] == "DBN") & (full["ego_kmh"] == 90)]["crash"].mean() * 100


def test_speed_case_is_one_cc_crashes_and_dbn_does_not(swept):
    case = reproduce.pick_speed_case(swept["jrc"])
    jrc = swept["jrc"].set_index(KEYS)["crash"]
    key = (case["ego_kmh"], case["cut_in_kmh"], case["long_dist"], case["lat_vel"])
    assert jrc[("CC_human_driver", *key)] and not jrc[("DBN", *key)]


def test_reproduce_refuses_a_non_empty_out(tmp_path, capsys):
    (tmp_path / "old.txt").write_text("keep me")
    assert cli.main(["reproduce", "--out", str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.txt"]
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["reproduce", "--out", str(blocker / "sub")]) == 2
    assert "cannot be written" in capsys.readouterr().err


SHARED_TABLES = Path(__file__).resolve().parents[2] / "shared" / "paper" / "paper_tables.csv"


@pytest.mark.skipif(not SHARED_TABLES.exists(), reason="no shared/ beside the checkout")
def test_packaged_paper_tables_are_the_shared_ones():
    pd.testing.assert_frame_equal(paper.tables(), pd.read_csv(SHARED_TABLES))


def test_crash_severity_table_and_figure_are_the_sweep(reproduced, swept):
    table = pd.read_csv(reproduced / "crash_severity.csv")
    assert len(table) == 2 * 5 * 2
    for row in table.itertuples():
        res = swept[row.protocol]
        g = res[(res["model"] == row.model) & (res["speed_range"] == row.speed_range)
                & res["crash"]]
        assert row.crashes == len(g) > 0
        assert row.mean_impact_kmh == round(float(g["impact_speed_kmh"].mean()), 2)
        shares = row.rear_end_pct + row.side_pct + row.corner_pct
        assert abs(shares - 100) < 0.02  # every crash has one of the three kinds
    data = figures.crash_severity_data(swept["jrc"])
    jrc = swept["jrc"]
    for (rng, model), v in data.items():
        want = jrc[(jrc["model"] == model) & (jrc["speed_range"] == rng) & jrc["crash"]]
        np.testing.assert_array_equal(v, want["impact_speed_kmh"].to_numpy())
    # the docs page's table is this run's (regenerate: see docs/severity.md)
    md = reproduce.markdown(reproduce.readable("crash_severity", table, "jrc")[0][1])
    page = Path(__file__).resolve().parents[1] / "docs" / "severity" / "severity_jrc.md"
    assert page.read_text() == md


def test_figure_jobs_fall_back_to_this_process():
    """A figure the worker cannot draw (say, a plugin model registered in this process
    only) is drawn here; the others come back from the worker."""
    from concurrent.futures import Future

    class Worker:
        def submit(self, fn, *args):
            f = Future()
            if args[0] == "fails":
                f.set_exception(KeyError("model not registered there"))
            else:
                f.set_result(("there", fn(*args)))
            return f

    jobs = {"a": (str.upper, "fails"), "b": (str.upper, "ok"), "c": (str.lower, "HERE")}
    with pytest.warns(RuntimeWarning, match="'a' is drawn here.*not registered there"):
        assert figures.run_jobs(jobs, Worker(), ("a", "b")) == {
            "a": "FAILS", "b": ("there", "OK"), "c": "here"}
    assert figures.run_jobs(jobs, None, ("a", "b")) == {"a": "FAILS", "b": "OK", "c": "here"}


def test_worker_draws_the_same_png(swept, tmp_path):
    """reproduce draws the minTTC maps in a second process: byte for byte the PNG this
    process draws from the same sweep."""
    worker = figures.start_worker()
    try:
        rc = dict(figures._plt().rcParams)  # as draw_all submits it
        there = worker.submit(figures._with_rc, rc, figures.ttc_maps, swept["jrc"],
                              tmp_path / "there.png", *paper.TTC_MAP_PAIR).result()
    finally:
        worker.shutdown()
    here = figures.ttc_maps(swept["jrc"], tmp_path / "here.png", *paper.TTC_MAP_PAIR)
    assert there.read_bytes() == here.read_bytes()
