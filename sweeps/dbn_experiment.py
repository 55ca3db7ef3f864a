"""Experiment: the work-in-progress DBN (jaxcutin.models.dbn) on both cut-in grids.

    python sweeps/dbn_experiment.py [--threshold 0.02]

Registers the unfinished DBN for this run only and prints its crash % under both
protocols, the paper's four critical rows, crashes added relative to
CC_human_driver, the median recognition lead over CC_human_driver, and run time.
The threshold is NOT fitted here (the DBN issue asks for a fit outside the grids).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import jaxcutin
from jaxcutin import models, simulate
from jaxcutin.models import dbn

PAPER = {"low": 6.81, "high": 9.22, (90, 10): 124, (130, 10): 284, (30, 10): 72, (60, 10): 126}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threshold", type=float, default=dbn.DBNParams().threshold)
    a = ap.parse_args()
    if "DBN" not in models.REGISTRY:
        models.register(dbn.MODEL)
    params = {"DBN": dataclasses.replace(dbn.DBNParams(), threshold=a.threshold)}
    cc = jaxcutin.sweep(models=["CC_human_driver"])
    for protocol in simulate.PROTOCOLS:
        t = time.perf_counter()
        res = jaxcutin.sweep(models=["DBN"], params=params, protocol=protocol)
        timing = res.attrs["timing"]["DBN"]
        pct = res.groupby("speed_range", sort=False)["crash"].mean() * 100
        print(f"DBN threshold {a.threshold}, protocol {protocol}: crash % low {pct['low']:.2f} "
              f"(paper {PAPER['low']}), high {pct['high']:.2f} (paper {PAPER['high']}); "
              f"compile {timing['compile_s']:.1f} s, run {timing['run_s']:.2f} s, "
              f"total {time.perf_counter() - t:.1f} s")
        for pair in [(90, 10), (130, 10), (30, 10), (60, 10)]:
            g = res[(res["ego_kmh"] == pair[0]) & (res["cut_in_kmh"] == pair[1])]
            print(f"  {pair[0]}/{pair[1]}: {int(g['crash'].sum())} crashes (paper {PAPER[pair]})")
        if protocol == "jrc":
            ours, base = res["crash"].to_numpy(), cc["crash"].to_numpy()
            print(f"  crashes where CC_human_driver has none: {int((ours & ~base).sum())}")
            t_dbn, t_cc = res["first_unsafe_s"].to_numpy(), cc["first_unsafe_s"].to_numpy()
            both = ~np.isnan(t_dbn) & ~np.isnan(t_cc)
            print(f"  median recognition lead over CC_human_driver: "
                  f"{np.median(t_cc[both] - t_dbn[both]):.2f} s over {both.sum():,} cases")


if __name__ == "__main__":
    main()
