"""The DBN against the paper and against CC_human_driver, on both cut-in grids.

    python sweeps/dbn_eval.py [--slices 15] [--dbn-params FILE.json]

Prints: the threshold fit on the calibration scenario (outside the grids), every
model's crash % under both protocols, the DBN's four critical rows beside the
paper's, crashes the DBN adds relative to CC_human_driver, and the recognition
lead (how much earlier the DBN's first unsafe step comes than CC_human_driver's
on the cases where both react). The README quotes this script's output.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pandas as pd

import jaxcutin
from jaxcutin import api
from jaxcutin import calibration as calibrate
from jaxcutin.models import dbn

PAPER = jaxcutin.paper.tables()
CRITICAL = [(90, 10), (130, 10), (30, 10), (60, 10)]


def paper(table: str, model: str, **where) -> pd.Series:
    rows = PAPER[(PAPER["table"] == table) & (PAPER["model"] == model)]
    for k, v in where.items():
        rows = rows[rows[k] == v]
    return rows.iloc[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slices", type=int, default=0, help="0: all evidence; 15: the paper's")
    ap.add_argument("--dbn-params", help="JSON file of DBN parameters")
    a = ap.parse_args()
    p = (jaxcutin.models.params.load(dbn.MODEL, a.dbn_params, "--dbn-params") if a.dbn_params
         else dbn.DBNParams())
    p = dataclasses.replace(p, slices=a.slices) if a.slices else p

    threshold, bal = calibrate.fit_threshold()
    print(f"calibration (100/60 km/h, lateral speeds 0.05..2.0 m/s, label: crosses the lane "
          f"boundary within {calibrate.HORIZON_S:g} s): best balanced accuracy {bal:.3f} at "
          f"threshold {threshold:.4f}; the DBN runs with {p.threshold:g}")

    runs = {pr: jaxcutin.sweep(models="all", params={"DBN": p}, protocol=pr)
            for pr in api.PROTOCOLS}
    table = pd.concat({pr: jaxcutin.crash_table(r) for pr, r in runs.items()}, axis=1)
    table[("paper", "low")] = [paper("crash_percentage", m, speed_range="low")["crash_pct"]
                               for m in table.index]
    table[("paper", "high")] = [paper("crash_percentage", m, speed_range="high")["crash_pct"]
                                for m in table.index]
    print("\ncrash % by model, range and protocol:")
    print(table.round(2).to_string())

    for pr, res in runs.items():
        ours = res[res["model"] == "DBN"].reset_index(drop=True)
        cc = res[res["model"] == "CC_human_driver"].reset_index(drop=True)
        added = ours["crash"].to_numpy() & ~cc["crash"].to_numpy()
        t_dbn, t_cc = ours["first_unsafe_s"].to_numpy(), cc["first_unsafe_s"].to_numpy()
        both = ~np.isnan(t_dbn) & ~np.isnan(t_cc)
        lead = t_cc[both] - t_dbn[both]
        print(f"\nprotocol {pr}: DBN crashes where CC_human_driver has none: {added.sum()}; "
              f"recognition lead over CC_human_driver: median {np.median(lead):.2f} s, "
              f"quartiles {np.percentile(lead, 25):.2f} / {np.percentile(lead, 75):.2f} s "
              f"over {both.sum():,} cases where both react")
        for ego, cut in CRITICAL:
            g = ours[(ours["ego_kmh"] == ego) & (ours["cut_in_kmh"] == cut)]
            ref = paper("critical_scenarios", "DBN", ego_kmh=ego, cut_in_kmh=cut)
            n = int(g["crash"].sum())
            avg = g.loc[~g["crash"], "min_ttc"].mean()
            line = f"  {ego}/{cut}: {n} crashes ({100 * n / len(g):.2f} %), avg TTC {avg:.2f} s"
            if pr == "jrc":  # the paper's figures are jrc-protocol figures
                off = 100 * (n - ref["crashes"]) / ref["crashes"]
                line += (f"; paper {int(ref['crashes'])} ({ref['crash_pct']} %), "
                         f"{ref['avg_ttc_s']} s; {off:+.0f} %")
            print(line)


if __name__ == "__main__":
    main()
