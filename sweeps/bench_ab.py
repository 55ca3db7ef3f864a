"""A/B benchmark: this checkout against a baseline git ref, side by side in one run.

    python sweeps/bench_ab.py --baseline main~3            # both grids, all five models
    python sweeps/bench_ab.py --baseline v0.1 --models FSM,RSS --runs 7 --rounds 3

The baseline is checked out into a temporary git worktree. Each round runs every
model once in a fresh interpreter per side (baseline, then this checkout, then
the other order in the next round, so drift on a shared machine hits both): the
first sweep compiles, then ``--runs`` sweeps reuse the compiled scan and the
median of their run times (``sweep(...).attrs["timing"]``: the compiled scan
alone, no frame building) is that round's figure. The table gives each side's
median over rounds and the ratio. Only the public ``jaxcutin.sweep`` is used, so
any two versions compare.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
SNIPPET = """
import json, sys, numpy as np
import jaxcutin
models, runs, rng = sys.argv[1].split(","), int(sys.argv[2]), sys.argv[3]
out = {}
for m in models:
    t = [jaxcutin.sweep(models=[m], speed_range=rng).attrs["timing"][m]
         for _ in range(runs + 1)]
    out[m] = {"compile_s": t[0]["compile_s"],
              "run_s": float(np.median([x["run_s"] for x in t[1:]]))}
print(json.dumps({"file": jaxcutin.__file__, "models": out}))
"""


def run_side(checkout: Path, models: str, runs: int, speed_range: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    r = subprocess.run([sys.executable, "-c", SNIPPET, models, str(runs), speed_range],
                       env=env, cwd=checkout, capture_output=True, text=True, check=True)
    got = json.loads(r.stdout.strip().splitlines()[-1])
    if not Path(got["file"]).resolve().is_relative_to(checkout.resolve()):
        raise RuntimeError(f"{checkout}: imported jaxcutin from {got['file']} instead")
    return got["models"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="git ref to compare against")
    ap.add_argument("--models", default="FSM,RSS,CC_human_driver,Reg157,DBN")
    ap.add_argument("--runs", type=int, default=7, help="steady-state runs per round")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--range", dest="speed_range", default="all")
    a = ap.parse_args()
    if a.runs < 1 or a.rounds < 1:
        ap.error("--runs and --rounds must be >= 1")
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base),
                        a.baseline], check=True, capture_output=True)
        try:
            rows = []
            for k in range(a.rounds):
                sides = [("baseline", base), ("this", ROOT)]
                for side, path in sides if k % 2 == 0 else sides[::-1]:
                    for model, v in run_side(path, a.models, a.runs, a.speed_range).items():
                        rows.append({"round": k, "side": side, "model": model, **v})
                        print(f"round {k} {side:8s} {model:16s} run {v['run_s']:.3f} s "
                              f"(compile {v['compile_s']:.1f} s)", file=sys.stderr)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                           check=False, capture_output=True)
    df = pd.DataFrame(rows)
    t = df.pivot_table(index="model", columns="side", values="run_s", aggfunc="median",
                       sort=False)
    t["this / baseline"] = t["this"] / t["baseline"]
    t.loc["sum"] = [t["baseline"].sum(), t["this"].sum(), t["this"].sum() / t["baseline"].sum()]
    load = os.getloadavg()
    print(f"steady-state run time (s), median of {a.runs} runs per round, median of "
          f"{a.rounds} rounds; range {a.speed_range}; baseline {a.baseline}; load before "
          f"end {load[0]:.2f}")
    print(t[["baseline", "this", "this / baseline"]].to_string(float_format=lambda v: f"{v:.3f}"))
    spread = df.groupby(["side", "model"])["run_s"].agg(lambda s: s.max() / s.min()).max()
    print(f"largest max/min over rounds of one side and model: {spread:.2f}")


if __name__ == "__main__":
    main()
