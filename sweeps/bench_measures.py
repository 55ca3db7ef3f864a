"""What the crash-severity and criticality measures cost the scan: each model's steady state
on both grids in this checkout and in a baseline checkout without them, in turns.

    git worktree add --detach /work/base 46376de     # main before the measures
    python sweeps/bench_measures.py --baseline /work/base [--rounds 2] [--runs 5]
    python sweeps/bench_measures.py --crash-only          # this checkout: with, without

``--crash-only`` compares this checkout's scans with the measures and without them
(``CutIn.crash_only``, what rare events and crash boundaries run) instead of two checkouts.
Each round runs ``sweeps/bench.py``'s ``bench_models`` (the compiled scan, compile apart,
median of ``--runs``; no unshared DBN) in a fresh process per checkout, alternating, and
prints the median over rounds of each model's run time and the ratio to the baseline's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
CHILD = """
import json, sys
sys.path.insert(0, {sweeps!r})
import bench
from jaxcutin.scenarios import cut_in
df = bench.bench_models({models!r}, "float64", {runs}, unshared=False, scen={scen})
print("JSON" + df[["model", "run_s", "ns_per_case_step"]].to_json(orient="records"))
"""


def run_once(checkout: Path, models: list[str], runs: int, scen: str = "'cut_in'"
             ) -> pd.DataFrame:
    env = {**os.environ, "PYTHONPATH": str(checkout), "JAX_ENABLE_COMPILATION_CACHE": "false"}
    code = CHILD.format(sweeps=str(checkout / "sweeps"), models=models, runs=runs, scen=scen)
    r = subprocess.run([sys.executable, "-c", code], cwd=checkout, env=env,
                       capture_output=True, text=True, check=True)
    line = next(x for x in r.stdout.splitlines() if x.startswith("JSON"))
    return pd.DataFrame(json.loads(line[4:]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, help="the checkout to compare with")
    ap.add_argument("--crash-only", action="store_true",
                    help="this checkout with the measures and without (no --baseline)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--models", default="FSM,RSS,CC_human_driver,Reg157,DBN")
    a = ap.parse_args(argv)
    models = a.models.split(",")
    if a.crash_only == (a.baseline is not None):
        ap.error("give either --baseline DIR or --crash-only")
    turns = ((("baseline", a.baseline, "'cut_in'"), ("this", ROOT, "'cut_in'")) if a.baseline
             else (("baseline", ROOT, "'cut_in'"), ("this", ROOT, "cut_in.CRASH_ONLY")))
    print(f"baseline: {turns[0][1]} with the measures; this: {turns[1][1]}"
          + (" crash only" if a.crash_only else ""), flush=True)
    frames = []
    for k in range(a.rounds):
        for label, path, scen in turns:
            df = run_once(path.resolve(), models, a.runs, scen).assign(checkout=label, round=k)
            frames.append(df)
            print(f"round {k} {label}: " + ", ".join(
                f"{m} {s:.3f} s" for m, s in zip(df["model"], df["run_s"], strict=True)),
                flush=True)
    df = pd.concat(frames)
    table = df.pivot_table(index="model", columns="checkout", values="run_s",
                           aggfunc="median").reindex(models)
    table["ratio"] = table["this"] / table["baseline"]
    print(table.round(3).to_string())
    print(f"load average: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
