"""Both fits of the DBN's sigmoid, evaluated with the hard simulator on both grids.

    python sweeps/tune_eval.py [--label-steps 300] [--crash-steps 60] [--out DIR]

Fits to lane-change labels and end to end against crashes (jaxcutin.tune), writes
the parameter files (DIR/params_labels.json, DIR/params_crashes.json) and prints,
for the paper's constants and each fit, the crash % on both evaluation grids under
both protocols, crashes added relative to CC_human_driver, the mean peak
deceleration and peak jerk, and the relaxed-to-hard agreement on the training grid
at three temperatures. The README quotes this script's output.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

import jaxcutin
from jaxcutin import api, relaxed
from jaxcutin import tuning as tune
from jaxcutin.models import dbn


def evaluate(name: str, p: dbn.DBNParams, cc: dict) -> list[dict]:
    rows = []
    for protocol in api.PROTOCOLS:
        res = jaxcutin.sweep(models=["DBN"], params={"DBN": p}, protocol=protocol)
        base = cc[protocol]
        added = int((res["crash"].to_numpy() & ~base["crash"].to_numpy()).sum())
        pct = res.groupby("speed_range")["crash"].mean() * 100
        rows.append({"params": name, "protocol": protocol, "crash_pct_low": round(pct["low"], 2),
                     "crash_pct_high": round(pct["high"], 2), "added_vs_cc": added,
                     "mean_peak_decel_mps2": round(res["peak_decel_mps2"].mean(), 3),
                     "mean_peak_jerk_mps3": round(res["peak_jerk_mps3"].mean(), 2)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--label-steps", type=int, default=300)
    ap.add_argument("--crash-steps", type=int, default=60)
    ap.add_argument("--out", default="tuned")
    ap.add_argument("--agreement-only", action="store_true",
                    help="only the relaxed-to-hard agreement tables")
    a = ap.parse_args()
    if a.agreement_only:
        return agreement()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fits = {"paper": dbn.DBNParams()}
    for objective, steps in (("labels", a.label_steps), ("crashes", a.crash_steps)):
        t = time.perf_counter()
        r = jaxcutin.tune(objective, steps=steps)
        tune.write_params(r.params, out / f"params_{objective}.json")
        print(f"{objective}: loss {r.losses[0]:.5f} -> {r.losses[-1]:.5f} in {steps} steps, "
              f"{time.perf_counter() - t:.0f} s; " + ", ".join(
                  f"{k} {getattr(r.params, k):.4g}" for k in (*tune.NAMES, "threshold")))
        fits[objective] = r.params
    cc = {pr: jaxcutin.sweep(models=["CC_human_driver"], protocol=pr)
          for pr in api.PROTOCOLS}
    rows = [row for name, p in fits.items() for row in evaluate(name, p, cc)]
    pd.set_option("display.width", 160)
    print("\nhard simulator, both evaluation grids:")
    print(pd.DataFrame(rows).to_string(index=False))
    agreement()


def agreement() -> None:
    columns = list(jaxcutin.scenarios.get("cut_in").case_columns)
    grids = {"training grid": tune.training_grid(),
             "evaluation grids": jaxcutin.api.case_frame("all")[columns]}
    for name, cases in grids.items():
        for protocol in api.PROTOCOLS:
            table = relaxed.agreement_on(cases, dbn.DBNParams(), [0.1, 0.03, 0.01], protocol)
            print(f"\nrelaxed against hard crash outcomes, {name} ({len(cases):,} cases), "
                  f"protocol {protocol}, the paper's constants:")
            print(table.to_string(index=False))


if __name__ == "__main__":
    main()
