"""Benchmark: crash boundaries of the grids' 28 pairs x 20 lateral speeds x every model.

    python sweeps/bench_boundary.py [--tol 0.01] [--runs 2]

Runs ``jaxcutin.boundary("grid", 0.1..2.0 m/s every 0.1, gaps 1..130 m, tol)`` ``--runs``
times in one process (the first compiles; later runs reuse the compiled programs),
and states the brute-force cost of the same resolution: a sweep every ``tol`` metres
of every line, estimated from the coarse scan's own rate in the same run (cases per
second). Then the disagreement areas of the paper's four critical pairs. A benchmark,
not a test.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import jaxcutin
from jaxcutin import boundaries as bd
from jaxcutin import paper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tol", type=float, default=0.01)
    ap.add_argument("--runs", type=int, default=2)
    a = ap.parse_args()
    lats = np.round(np.arange(0.1, 2.0001, 0.1), 10)
    print(f"{time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    times, df = [], None
    for k in range(a.runs):
        t = time.perf_counter()
        df = jaxcutin.boundary("grid", lats, gap=(1, 130), tol=a.tol)
        times.append(time.perf_counter() - t)
        print(f"run {k + 1}: {times[-1]:.1f} s, {df.attrs['sweeps']} batched sweeps, "
              f"{df.attrs['cases_run']:,} cases", flush=True)
    lines, models = df.attrs["lines"], df["model"].nunique()
    gaps = np.linspace(1, 130, int(np.ceil(129 / bd.COARSE_STEP_M)) + 1)
    brute_cases = lines * models * (int(round(129 / a.tol)) + 1)
    rate = df.attrs["cases_run"] / times[-1]  # the whole method's cases per second, warm
    print(f"{lines} lines x {models} models; coarse step {df.attrs['coarse_step_m']:.3f} m "
          f"({gaps.size} gaps a line); brute force at {a.tol:g} m: {brute_cases:,} cases, "
          f"about {brute_cases / rate:,.0f} s at this run's rate of {rate:,.0f} cases/s "
          f"({brute_cases / df.attrs['cases_run']:.0f} x the cases)")
    dis = bd.disagreement(df)
    crit = {(float(e), float(c)) for _, e, c in paper.CRITICAL}
    d = dis[[(e, c) in crit for e, c in zip(dis["ego_kmh"], dis["cut_in_kmh"], strict=True)]]
    for (e, c), g in d.groupby(["ego_kmh", "cut_in_kmh"], sort=False):
        g = g.sort_values("disagreement_area", ascending=False)
        top = ", ".join(f"{r.model_a}/{r.model_b} {r.disagreement_area:.1f}"
                        for r in g.head(3).itertuples())
        dbn = g[(g["model_b"] == "DBN") & (g["model_a"] == "CC_human_driver")].iloc[0]
        print(f"{e:g}/{c:g}: largest disagreements (m x m/s): {top}; CC_human_driver only "
              f"{dbn.a_only_area:.1f}, DBN only {dbn.b_only_area:.1f}")


if __name__ == "__main__":
    main()
