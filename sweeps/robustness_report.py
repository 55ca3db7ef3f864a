"""The README's robustness curves: every model on both grids under position noise, speed
noise and latency, both protocols, and the DBN with its filter's sigmas matched to the
noise (about 15 minutes on 2 cores).

    python sweeps/robustness_report.py            # writes docs/robustness/
    python sweeps/robustness_report.py --draws 5  # more draws per level

Each kind is what ``jaxcutin robustness --kind KIND --levels ... --draws K --protocol both
--out docs/robustness/KIND`` writes; ``docs/robustness/dbn_matched.csv`` compares the DBN
with its default filter sigmas (0.025) and with sigmas equal to the noise, on the same
draws.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import pandas as pd

import jaxcutin
from jaxcutin import io, stats
from jaxcutin import robustness as rob
from jaxcutin.models import dbn

ROOT = Path(__file__).resolve().parents[1]
LEVELS = {"pos": [0, 0.05, 0.1, 0.2, 0.5], "speed": [0, 0.05, 0.1, 0.2, 0.5],
          "latency": [0, 0.1, 0.2, 0.3, 0.5]}


def matched(draws: int, seed: int) -> pd.DataFrame:
    """The DBN at each position-noise level with its default filter sigmas and with
    ``dy0_sigma_m`` equal to the noise (the lateral speed's sigma too, for speed noise)."""
    rows = []
    for kind, field in (("pos", "dy0_sigma_m"), ("speed", "v_sigma_mps")):
        for level in (0.1, 0.2, 0.5):
            p = rob.perception_at(kind, level)
            for label, params in (("default 0.025", dbn.DBNParams()),
                                  (f"{field} = {level:g}",
                                   dataclasses.replace(dbn.DBNParams(), **{field: level}))):
                t = time.perf_counter()
                res = jaxcutin.sweep(models="DBN", perception=p, draws=draws, seed=seed,
                                     params={"DBN": params})
                n, k = len(res), int(res["crash"].sum())
                lo, hi = stats.wilson_clustered(
                    res["crash"].to_numpy(), res.groupby(rob.KEYS, sort=False).ngroup())
                rows.append({"kind": kind, "level": level, "filter_sigmas": label,
                             "cases": n, "crash_pct": 100 * k / n, "ci_low": 100 * lo,
                             "ci_high": 100 * hi,
                             "braking_cases_pct": 100 * res["first_unsafe_s"].notna().mean(),
                             "le_restarts": res["le_restarts"].mean(),
                             "seconds_per_draw": (time.perf_counter() - t) / draws})
                print(rows[-1], flush=True)
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "docs" / "robustness"))
    ap.add_argument("--matched-only", action="store_true",
                    help="only docs/robustness/dbn_matched.csv")
    a = ap.parse_args()
    out = Path(a.out)
    for kind, levels in ({} if a.matched_only else LEVELS).items():
        t = time.perf_counter()
        curve, versus = rob.robustness(kind, levels, a.draws, "all", None, a.seed, "both",
                                       progress=print, bar=False)
        (out / kind).mkdir(parents=True, exist_ok=True)
        for path in rob.write(curve, versus, out / kind):
            print("wrote", path, flush=True)
        print(f"{kind}: {time.perf_counter() - t:.0f} s", flush=True)
    io.write_csv_atomic(matched(a.draws, a.seed), out / "dbn_matched.csv")


if __name__ == "__main__":
    main()
