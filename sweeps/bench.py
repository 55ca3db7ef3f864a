"""Benchmark: compile time and steady-state run time of each model on the reference grids.

    python sweeps/bench.py                 # both grids, all five models, float64, 7 runs
    python sweeps/bench.py --dtype float32 --runs 5
    python sweeps/bench.py --cli           # also the whole CLI command, cold and warm cache
    python sweeps/bench.py --agreement     # float32 against float64, case by case
    python sweeps/bench.py --scenario cut_out       # or car_following: its grid, its models
    python sweeps/bench.py --models DBN --dbn-params p.json   # e.g. {"slices": 15, ...}
    python sweeps/bench.py --reproduce 3   # the whole `jaxcutin reproduce`, cold and warm

Steady state is the median of ``--runs`` executions of the compiled scan (compile
excluded). Case-steps count the scan's steps: every case runs the batch's full
horizon (366 steps for the grids) whether or not its reference loop stopped early.
This is a benchmark, not a test: the machine is shared and noisy, so compare ratios
within one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np
import pandas as pd

import jaxcutin
from jaxcutin import api, engine


def bench_models(models, dtype: str, runs: int, speed_range: str,
                 scen: str = "cut_in", params: dict | None = None) -> pd.DataFrame:
    scn = jaxcutin.scenarios.get(scen)
    frame = scn.case_frame(speed_range)
    n = len(frame)
    rows = []
    for name in models:
        engine._COMPILED.clear()
        t0 = time.perf_counter()
        execute, _ = api.prepare(scen, name, frame, (params or {}).get(name), dtype)
        compile_s = time.perf_counter() - t0
        # scan steps: every case runs the batch's full horizon
        m = jaxcutin.models.get(name)
        cases, _ = scn.make_cases(frame, m, m.params_cls(), api.check_dtype(dtype))
        steps = scn.n_steps(scn.static(cases))
        execute()["crash"].block_until_ready()  # warm-up
        times = []
        for _ in range(runs):
            t = time.perf_counter()
            execute()["crash"].block_until_ready()
            times.append(time.perf_counter() - t)
        med = float(np.median(times))
        rows.append({"model": name, "cases": n, "steps": steps, "compile_s": compile_s,
                     "run_s_median": med, "run_s_min": min(times),
                     "cases_per_s": n / med, "case_steps_per_s": n * steps / med,
                     "ns_per_case_step": 1e9 * med / (n * steps)})
    df = pd.DataFrame(rows)
    steps = int(df["steps"].iloc[0])
    total = {"model": "ALL", "cases": int(df["cases"].sum()), "steps": steps,
             "compile_s": df["compile_s"].sum(), "run_s_median": df["run_s_median"].sum(),
             "run_s_min": df["run_s_min"].sum()}
    total["cases_per_s"] = total["cases"] / total["run_s_median"]
    total["case_steps_per_s"] = total["cases"] * steps / total["run_s_median"]
    total["ns_per_case_step"] = 1e9 / total["case_steps_per_s"]
    return pd.concat([df, pd.DataFrame([total])], ignore_index=True)


def _timed(args: list[str], env: dict) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "jaxcutin", *args], check=True, capture_output=True,
                   env=env)
    return time.perf_counter() - t


def bench_command(args: list[str], repeats: int) -> pd.DataFrame:
    """Wall time of a whole ``jaxcutin`` command, cold (an empty compilation cache) then
    warm (the same command again with the cache the cold run filled), ``repeats`` times;
    peak memory (the largest child's). ``args`` may hold ``{out}`` for a fresh folder."""
    rows = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "JAXCUTIN_CACHE_DIR": f"{tmp}/cache"}
            env.pop("JAXCUTIN_NO_CACHE", None)
            row = {}
            for run in ("cold", "warm"):
                row[f"{run}_s"] = _timed([a.format(out=f"{tmp}/{run}") for a in args], env)
            row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            rows.append(row)
    return pd.DataFrame(rows)


def _command_line(name: str, r: pd.DataFrame) -> str:
    return (f"{name} x{len(r)}: cold (empty compilation cache) median {r['cold_s'].median():.1f}"
            f" s, warm median {r['warm_s'].median():.1f} s (min {r['warm_s'].min():.1f}), "
            f"peak RSS {r['peak_rss_mb'].max():.0f} MB")


def agreement(models) -> pd.DataFrame:
    a = jaxcutin.sweep(models=models, dtype="float64")
    b = jaxcutin.sweep(models=models, dtype="float32")
    rows = []
    for name in models:
        x, y = a[a["model"] == name], b[b["model"] == name]
        ttc = np.abs(x["min_ttc"].to_numpy() - y["min_ttc"].to_numpy())
        rows.append({
            "model": name, "cases": len(x),
            "crash_differs": int((x["crash"].to_numpy() != y["crash"].to_numpy()).sum()),
            "crash_type_differs": int((x["crash_type"].to_numpy()
                                       != y["crash_type"].to_numpy()).sum()),
            "min_ttc_max_abs_diff": float(np.nanmax(ttc)),
            "min_ttc_over_1e-3": int((ttc > 1e-3).sum()),
            "crash_pct_f64": 100 * x["crash"].mean(), "crash_pct_f32": 100 * y["crash"].mean(),
        })
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="cut_in", help="cut_in, cut_out or car_following")
    ap.add_argument("--models", default=None, help="default: the scenario's models")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--range", dest="speed_range", default="all")
    ap.add_argument("--cli", action="store_true", help="also time the whole CLI command")
    ap.add_argument("--cli-repeats", type=int, default=3)
    ap.add_argument("--agreement", action="store_true", help="float32 against float64")
    ap.add_argument("--dbn-params", help="JSON file of DBN parameters (e.g. slices 15)")
    ap.add_argument("--reproduce", type=int, default=0, metavar="N",
                    help="only time `jaxcutin reproduce` end to end, N times")
    a = ap.parse_args()
    if a.reproduce:
        r = bench_command(["reproduce", "--out", "{out}"], a.reproduce)
        print(_command_line("`jaxcutin reproduce`", r))
        return
    if a.runs < 1:
        ap.error("--runs must be >= 1")
    models = api.scenario_models(a.scenario, a.models)
    a.models = ",".join(models)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}, jax {__import__('jax').__version__}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    pd.set_option("display.width", 160)
    params = ({"DBN": jaxcutin.models.params.load(jaxcutin.models.get("DBN"), a.dbn_params,
                                                  "--dbn-params")} if a.dbn_params else {})
    df = bench_models(models, a.dtype, a.runs, a.speed_range, a.scenario, params)
    what = f"range {a.speed_range}" if a.scenario == "cut_in" else "its grid"
    print(f"\n{a.scenario}, per model, {what}, {a.dtype}, median of {a.runs} runs:")
    print(df.to_string(index=False, float_format=lambda v: f"{v:,.3f}" if v < 1e4 else f"{v:,.0f}"))
    if a.cli:
        r = bench_command(["sweep", "--scenario", a.scenario, "--models", a.models, "--out",
                           "{out}"], a.cli_repeats)
        print("\n" + _command_line(f"`jaxcutin sweep --scenario {a.scenario} --models "
                                   f"{a.models}`", r))
    if a.agreement and a.scenario == "cut_in":
        print("\nfloat32 against float64, both grids:")
        print(agreement(models).to_string(index=False))


if __name__ == "__main__":
    main()
