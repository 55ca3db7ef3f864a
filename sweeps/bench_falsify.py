"""Falsification searches against each other at equal budgets (10 seeds each).

    python sweeps/bench_falsify.py [--models FSM,RSS] [--seeds 10]

On ``sweeps/distributions/traffic_falsify.json`` (FSM's p about 5e-5, RSS's 3e-5):
``random`` with a budget of 200,000 simulations (its first crash: about 1 / p), then
``gradient`` and ``ce`` with the same, smaller budget (``--budget``, default 20,000). Writes
``docs/rare/falsify.csv`` (every run) and ``docs/rare/falsify.md`` (medians per model and
method: simulations to the first crash, best log-density, seconds, the gradient's cost
factor).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import pandas as pd

from jaxcutin import falsify

HERE = Path(__file__).resolve().parent
DIST = HERE / "distributions" / "traffic_falsify.json"
DOCS = HERE.parent / "docs" / "rare"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="FSM,RSS")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--budget", type=int, default=20_000)
    ap.add_argument("--random-budget", type=int, default=200_000)
    ap.add_argument("--methods", default="random,gradient,ce",
                    help="the searches to run; the others' rows are kept from falsify.csv")
    a = ap.parse_args()
    models = a.models.split(",")
    methods = a.methods.split(",")
    print("load average at the start:", " / ".join(f"{x:.2f}" for x in os.getloadavg()))
    runs = []
    if (DOCS / "falsify.csv").exists() and len(methods) < 3:
        kept = pd.read_csv(DOCS / "falsify.csv")
        runs.append(kept[~kept["method"].isin(methods)])
    for method, budget in (("random", a.random_budget), ("gradient", a.budget),
                           ("ce", a.budget)):
        if method not in methods:
            continue
        for seed in range(a.seeds):
            df = falsify.falsify(str(DIST), models=models, method=method, budget=budget,
                                 seed=seed, progress=print)
            runs.append(df.assign(budget=budget))
    df = pd.concat(runs, ignore_index=True)
    order = {"random": 0, "gradient": 1, "ce": 2}
    df = df.sort_values(["method", "seed"], key=lambda c: c.map(order) if c.name == "method"
                        else c, kind="stable").reset_index(drop=True)
    DOCS.mkdir(parents=True, exist_ok=True)
    df.to_csv(DOCS / "falsify.csv", index=False)
    g = df.groupby(["model", "method"], sort=False)
    table = g.agg(budget=("budget", "first"), found=("found", "sum"),
                  first_crash_median=("simulations_to_first_crash", "median"),
                  best_log_f_median=("best_log_density", "median"),
                  best_log_f_max=("best_log_density", "max"),
                  seconds_median=("seconds", "median"),
                  gradient_factor=("gradient_factor", "median")).reset_index()
    lines = ["| model | method | budget | runs with a crash | simulations to the first crash "
             "(median) | best log f (median) | best log f (best run) | seconds (median) | "
             "relaxed value-and-gradient in simulations |", "|" + " --- |" * 9]
    for r in table.itertuples(index=False):
        lines.append(f"| {r.model} | {r.method} | {r.budget:,} | {r.found} of {a.seeds} | "
                     f"{r.first_crash_median:,.0f} | {r.best_log_f_median:.2f} | "
                     f"{r.best_log_f_max:.2f} | {r.seconds_median:.1f} | "
                     + ("" if pd.isna(r.gradient_factor) else f"{r.gradient_factor:.1f}")
                     + " |")
    text = "\n".join(lines) + "\n"
    (DOCS / "falsify.md").write_text(text)
    print(text)
    print("load average at the end:", " / ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
