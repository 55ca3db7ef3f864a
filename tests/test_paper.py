"""The paper's baseline numbers (``jaxcutin.paper.tables()``) come out of ``sweep``."""

from __future__ import annotations

import pytest

import jaxcutin

from conftest import BASELINES


def _printed(value: float, like: float) -> str:
    """``value`` as the paper prints its percentages and TTCs: two decimals (the CSV
    drops trailing zeros, 2.1 for the printed 2.10, so they are not read from it)."""
    return f"{value:.2f}"


# The one printed cell JRC-FSM's own outputs do not give (paper.DIFFERS_FROM_REFERENCE):
# FSM's average TTC at 60/10 is 2.1063 s from the reference's fixture
# (tests/data/cut_in_low.csv.gz) and from sweep, 2.11 printed; the paper prints 2.10.
PAPER_DIFFERS = jaxcutin.paper.DIFFERS_FROM_REFERENCE


def test_crash_percentage_table(grid_results, paper_tables):
    table = jaxcutin.crash_table(grid_results)
    rows = paper_tables[(paper_tables["table"] == "crash_percentage")
                        & paper_tables["model"].isin(BASELINES)]
    assert len(rows) == 8
    for r in rows.itertuples():
        ours = table.loc[r.model, r.speed_range]
        assert _printed(ours, r.crash_pct) == _printed(r.crash_pct, r.crash_pct), r


@pytest.mark.parametrize("pair", [(90, 10), (130, 10), (30, 10), (60, 10)])
def test_critical_scenarios(grid_results, paper_tables, pair):
    ego, cut = pair
    summ = jaxcutin.summary(grid_results).set_index(["model", "ego_kmh", "cut_in_kmh"])
    rows = paper_tables[(paper_tables["table"] == "critical_scenarios")
                        & paper_tables["model"].isin(BASELINES)
                        & (paper_tables["ego_kmh"] == ego) & (paper_tables["cut_in_kmh"] == cut)]
    assert len(rows) == 4
    for r in rows.itertuples():
        s = summ.loc[(r.model, ego, cut)]
        assert int(s["crashes"]) == int(r.crashes), r
        assert _printed(s["crash_pct"], r.crash_pct) == _printed(r.crash_pct, r.crash_pct), r
        want = PAPER_DIFFERS.get((r.model, ego, cut, "avg_ttc_s"),
                                 _printed(r.avg_ttc_s, r.avg_ttc_s))
        assert _printed(s["avg_min_ttc"], r.avg_ttc_s) == want, r
