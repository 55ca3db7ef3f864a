"""The rare-event methods against plain sampling: agreement, unbiasedness, efficiency.

    python sweeps/bench_rare.py --out bench_rare [--phases reference,ce,seeds,line,mild,dbn]
        [--reference-cases 10000000]

Writes ``docs/rare/bench.csv`` (one row per estimate) and ``docs/rare/bench.md`` (the
README's tables), from the runs kept under ``--out`` (every run is resumable: a phase
that was run is read back, not run again).

1. ``reference``: plain sampling of ``sweeps/distributions/traffic_1e4.json`` (FSM's p
   about 5e-4) with ``jaxcutin montecarlo`` (1e7 cases, FSM and RSS);
2. ``ce``: cross-entropy importance sampling to 10 % relative error, FSM and RSS, against
   the reference (difference in combined standard errors) and its cost against plain
   sampling's ``(1 - p) / (p 0.01)`` cases for the same error;
3. ``seeds``: 20 seeds of ``ce`` (the mean's distance to the reference in its standard
   errors: unbiasedness);
4. ``line``: line sampling (cross-entropy proposal) against the reference;
5. ``mild``: ``traffic_1e6.json`` (p about 1e-6): ``ce`` and ``line`` for FSM and RSS;
6. ``dbn``: ``ce`` for CC_human_driver, Reg157 and the DBN on the same distribution.

Variance reduction per simulation: ``p (1 - p) / (se^2 n)`` (plain sampling's variance
per case over the method's per simulation); per second: the same with the seconds, plain
sampling's rate measured in ``reference``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from jaxcutin import montecarlo as mc
from jaxcutin import rare

HERE = Path(__file__).resolve().parent
DISTS = HERE / "distributions"
DOCS = HERE.parent / "docs" / "rare"


def load_avg() -> str:
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


def reference(out: Path, n: int) -> pd.DataFrame:
    t0 = time.perf_counter()
    try:
        est = mc.montecarlo(n, out / "reference", progress=print, bar=False,
                            models=["FSM", "RSS"], chunk=100_000,
                            distribution=str(DISTS / "traffic_1e4.json"), seed=11)
    except ValueError as e:  # a reference run by other code: its estimate, said so
        if "version" not in str(e) or not (out / "reference" / "estimate.csv").exists():
            raise
        print(f"the reference was run by other code; its estimate is read back ({e})")
        est = pd.read_csv(out / "reference" / "estimate.csv")
    seconds = time.perf_counter() - t0
    info = out / "reference" / "timing.json"
    if not info.exists():  # the first (complete) run's time: plain sampling's rate
        info.write_text(json.dumps({"seconds": seconds, "cases": n, "models": 2}))
    t = json.loads(info.read_text())
    rate = t["cases"] * t["models"] / t["seconds"]
    rows = []
    for r in est.itertuples(index=False):
        p = r.crash_prob
        se = math.sqrt(p * (1 - p) / r.cases)
        rows.append({"distribution": "traffic_1e4", "model": r.model, "method": "crude",
                     "p": p, "ci_low": r.ci_low, "ci_high": r.ci_high, "se": se,
                     "rel_err": se / p, "simulations": r.cases,
                     "seconds": t["seconds"] / t["models"], "rate": rate})
    return pd.DataFrame(rows)


def run_rare(out: Path, name: str, dist: str, models, **kw) -> pd.DataFrame:
    est = rare.rare(str(DISTS / f"{dist}.json"), out / name, models=models, progress=print,
                    **kw)
    est = est.assign(distribution=dist, se=est["rel_err"] * est["p"])
    return est


def compare(row, ref) -> dict:
    d = (row["p"] - ref["p"]) / math.sqrt(row["se"] ** 2 + ref["se"] ** 2)
    plain_n = (1 - row["p"]) / (row["p"] * 0.01)  # plain sampling's cases for 10 %
    vr_sim = row["p"] * (1 - row["p"]) / (row["se"] ** 2 * row["simulations"])
    vr_sec = row["p"] * (1 - row["p"]) / (row["se"] ** 2 * row["seconds"] * ref["rate"])
    return {"diff_in_se": d, "plain_cases_for_10pct": plain_n,
            "fraction_of_plain": row["simulations"] / plain_n,
            "vr_per_simulation": vr_sim, "vr_per_second": vr_sec}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="bench_rare")
    ap.add_argument("--phases", default="reference,ce,seeds,line,mild,dbn")
    ap.add_argument("--reference-cases", type=int, default=10_000_000)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--tables-only", action="store_true",
                    help="rewrite docs/rare/bench.md from docs/rare/bench.csv, run nothing")
    a = ap.parse_args()
    if a.tables_only:
        (DOCS / "bench.md").write_text(markdown(pd.read_csv(DOCS / "bench.csv")))
        return
    out = Path(a.out)
    phases = a.phases.split(",")
    rows = []
    print(f"load average at the start: {load_avg()}")
    ref = reference(out, a.reference_cases)
    rows += ref.to_dict("records")
    refs = {r["model"]: r for r in rows}
    level = {"level_size": 1024}  # at p ~ 5e-4: four levels of 1,024 reach the crashes
    if "ce" in phases:
        est = run_rare(out, "ce", "traffic_1e4", ["FSM", "RSS"], seed=1, **level)
        rows += [{**r, **compare(r, refs[r["model"]])} for r in est.to_dict("records")]
    if "seeds" in phases:
        for model in ("FSM", "RSS"):
            ests = [run_rare(out, f"seeds/{model}-{s}", "traffic_1e4", [model], seed=100 + s,
                             **level).iloc[0] for s in range(a.seeds)]
            p = np.array([e["p"] for e in ests])
            se_mean = p.std(ddof=1) / math.sqrt(len(p))
            covered = sum(e["ci_low"] <= refs[model]["p"] <= e["ci_high"] for e in ests)
            rows.append({"distribution": "traffic_1e4", "model": model,
                         "method": f"ce, mean of {len(p)} seeds", "p": p.mean(),
                         "se": se_mean, "rel_err": se_mean / p.mean(),
                         "simulations": float(np.mean([e["simulations"] for e in ests])),
                         "seconds": float(np.mean([e["seconds"] for e in ests])),
                         "diff_in_se": (p.mean() - refs[model]["p"])
                         / math.sqrt(se_mean ** 2 + refs[model]["se"] ** 2),
                         "intervals_covering_reference": f"{covered} of {len(p)}"})
    if "line" in phases:
        est = run_rare(out, "line", "traffic_1e4", ["FSM", "RSS"], method="line", seed=2,
                       **level)
        rows += [{**r, **compare(r, refs[r["model"]])} for r in est.to_dict("records")]
    if "mild" in phases:
        ce = run_rare(out, "mild_ce", "traffic_1e6", ["FSM", "RSS"], seed=3)
        ln = run_rare(out, "mild_line", "traffic_1e6", ["FSM", "RSS"], method="line", seed=4)
        for c, ln_row in zip(ce.to_dict("records"), ln.to_dict("records"), strict=True):
            d = (ln_row["p"] - c["p"]) / math.sqrt(ln_row["se"] ** 2 + c["se"] ** 2)
            rows.append({**c, "plain_cases_for_10pct": (1 - c["p"]) / (c["p"] * 0.01),
                         "fraction_of_plain": c["simulations"] / ((1 - c["p"]) / (c["p"] * 0.01))})
            rows.append({**ln_row, "diff_in_se": d, "against": "ce"})
    if "dbn" in phases:
        est = run_rare(out, "mild_others", "traffic_1e6", ["CC_human_driver", "Reg157", "DBN"],
                       seed=5)
        rows += est.to_dict("records")
    DOCS.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(rows)
    df.to_csv(DOCS / "bench.csv", index=False)
    (DOCS / "bench.md").write_text(markdown(df))
    print(markdown(df))
    print(f"load average at the end: {load_avg()}")


def markdown(df: pd.DataFrame) -> str:
    """The README's table: one row per estimate, at most 9 columns."""
    def g(v, spec=".3g"):
        return "" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)

    lines = ["| distribution, model | method | p (95 % interval) | rel. error | simulations "
             "(seconds) | vs reference (SE) | share of plain's cost | variance reduction "
             "per simulation / per second | ESS, largest weight's share |",
             "|" + " --- |" * 9]
    for _, r in df.iterrows():
        ci = (f" [{g(r.get('ci_low'))}, {g(r.get('ci_high'))}]"
              if not pd.isna(r.get("ci_low", float("nan"))) else "")
        vr = (f"{g(r.get('vr_per_simulation'))} / {g(r.get('vr_per_second'))}"
              if not pd.isna(r.get("vr_per_simulation", float("nan"))) else "")
        ess = (f"{g(r.get('ess'), '.0f')}, {g(r.get('max_weight_share'), '.2g')}"
               if not pd.isna(r.get("ess", float("nan"))) else "")
        vs = g(r.get("diff_in_se"), "+.2f")
        if vs and r.get("against") == "ce":
            vs += " (vs ce)"
        lines.append(f"| {r['distribution']}, {r['model']} | {r['method']} | "
                     f"{g(r['p'])}{ci} | {g(r['rel_err'], '.3f')} | "
                     f"{r['simulations']:,.0f} ({r['seconds']:.1f} s) | {vs} | "
                     f"{g(r.get('fraction_of_plain'), '.2g')} | {vr} | {ess} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
