"""Benchmark: imperfect perception's cost, side by side with the exact sweep.

    python sweeps/bench_perception.py                  # the table (about 4 minutes on 2 cores)
    python sweeps/bench_perception.py --update-readme  # written into docs/perception.md
    python sweeps/bench_perception.py --quick          # 2 draws, no DBN, no window table

One run measures, on both grids (29,970 cases), compile apart (persistent cache off):

* the four baselines: the exact sweep's steady time (median of ``--runs``) against 10
  draws with position and speed noise, and 10 with noise and Poisson latency, each draw
  timed whole (the draw's sample, made once and shared by the models, then every model's
  compiled scan), and the sample alone; then the same noisy draws of the crash-only
  scenario (what ``robustness`` runs: no crash severity or criticality measures) against
  the exact sweep of that scenario;
* the DBN: its exact sweep (the grids share 18 lateral tracks), the same with a filter
  per case (as every noisy draw needs: its tracks are all different), and one noisy draw,
  with the filter's default sigmas and with sigmas matched to the noise;
* the filter's window against its sigmas: rows x columns of the window and the
  pre-pass's ns per case-step;
* the process's peak memory.

A benchmark, not a test: this machine is shared and noisy, so compare within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("JAXCUTIN_NO_CACHE", "1")  # in-process compile times: no cache

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxcutin import api, engine, models, scenarios  # noqa: E402
from jaxcutin.models import dbn  # noqa: E402
from jaxcutin.perception import Perception  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench import ROOT, machine, update_readme  # noqa: E402

BASELINES = ["FSM", "CC_human_driver", "RSS", "Reg157"]
NOISE = Perception(pos_sigma_m=0.1, speed_sigma_mps=0.1)
NOISE_LATENCY = Perception(pos_sigma_m=0.1, speed_sigma_mps=0.1, latency_s=0.2,
                           latency_mode="poisson")
BEGIN, END = "<!-- perception-bench:begin -->", "<!-- perception-bench:end -->"


def _cases(name: str, params=None):
    scn = scenarios.get("cut_in")
    frame = scn.case_frame("all")
    m = models.get(name)
    cases, _ = scn.make_cases(frame, m, params or m.params_cls(), np.float64)
    return scn, m, frame, api._with_protocol(cases, "jrc")


def _timed(fn) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t


def exact_steady(names, runs: int, params=None, share: bool = True) -> dict:
    out = {}
    for name in names:
        scn, m, _, cases = _cases(name, params)
        ex = engine.prepare(scn, m, cases, params, share=share)
        _timed(ex)
        out[name] = float(np.median([_timed(ex) for _ in range(runs)]))
    return out


def noisy_draws(names, p: Perception, draws: int, params=None, measures: bool = True) -> dict:
    """Every draw timed whole: its sample, then each model's scan (compiled beforehand);
    ``measures=False``: the crash-only scenario (what ``robustness`` runs). Before each
    draw the exact sweep of the same models runs once (with the measures, and of the
    crash-only scenario too with ``measures=False``), so that the ratios compare runs
    that took turns on this noisy machine: ``exact_s`` (and ``exact_lean_s``) are their
    medians."""
    scn_full, _, frame, cases = _cases(names[0])
    scn = scn_full if measures else scn_full.crash_only()
    values = frame[list(scn.case_columns)].to_numpy(np.float64)
    n_out = engine.padded_size(engine.n_cases(cases))  # as api.prepare makes it
    q = engine.perceive(scn, cases, p, 0, 0, values, n_out)
    fns = {n: engine.prepare(scn, models.get(n), cases, params, perception=q) for n in names}
    exact = {"exact_s": [engine.prepare(scn_full, models.get(n), cases, params) for n in names]}
    if not measures:
        exact["exact_lean_s"] = [engine.prepare(scn, models.get(n), cases, params)
                                 for n in names]
    jax.block_until_ready([f() for f in [*fns.values(), *sum(exact.values(), [])]])  # warm
    sample_s, model_s, whole = [], {n: [] for n in names}, []
    exact_s = {k: [] for k in exact}
    for d in range(1, draws + 1):
        for k, fs in exact.items():
            exact_s[k].append(sum(_timed(f) for f in fs))
        t0 = time.perf_counter()
        q = jax.block_until_ready(engine.perceive(scn, cases, p, 0, d, values, n_out))
        t1 = time.perf_counter()
        sample_s.append(t1 - t0)
        for n in names:
            ex = engine.prepare(scn, models.get(n), cases, params, perception=q)
            model_s[n].append(_timed(ex))
        whole.append(time.perf_counter() - t0)
    return {"sample_s": float(np.median(sample_s)), "whole_s": float(np.sum(whole)),
            "per_draw_s": float(np.median(whole)),
            **{k: float(np.median(v)) for k, v in exact_s.items()},
            **{n: float(np.median(v)) for n, v in model_s.items()}}


def window_costs(sigmas, n: int = 2048) -> list[dict]:
    scn, m, _, cases = _cases("DBN")
    take = jax.tree.map(lambda x: np.asarray(x)[:: max(1, cases.n // n)][:n], cases)
    static = scn.static(take)
    tracks = jax.vmap(lambda c: scn.lateral_track(c, static))(take)
    rows = []
    for s in sigmas:
        p = dataclasses.replace(m.params_cls(), dy0_sigma_m=s, v_sigma_mps=s)
        _, sup = dbn.network(p)
        fn = jax.jit(jax.vmap(lambda t, p=p: dbn.prepass(p, t)))
        _timed(lambda fn=fn: fn(tracks))
        t = float(np.median([_timed(lambda fn=fn: fn(tracks)) for _ in range(3)]))
        steps = tracks.y_m.shape[1]
        rows.append({"sigma": s, "rows": sup.dy0_size, "cols": sup.v_size,
                     "ns": t / (n * steps) * 1e9})
    return rows


def markdown(mach, runs, draws, base, noisy, noisy_lat, dbn_rows, windows, peak_mb,
             load_end, lean=None) -> str:
    lines = [
        f"Measured on {mach['date']} with `python sweeps/bench_perception.py "
        f"--update-readme` (one run, side by side): {mach['cpu']}, {mach['cores']} cores, "
        f"JAX {mach['jax']}; load average {mach['load']:.2f} at the start, {load_end:.2f} at "
        f"the end. Both grids (29,970 cases), float64, compile apart; a draw is timed whole "
        f"(its sample, made once for all models, then each model's scan), and the exact "
        f"sweep of the same models runs before each draw (its median here: the two took "
        f"turns).",
        "",
        f"| four baselines, both grids | exact sweep | {draws} draws | per draw | "
        "x exact per draw | the sample alone |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    rows = [("noise 0.1 m, 0.1 m/s", noisy, "exact_s"),
            ("noise + Poisson latency 0.2 s", noisy_lat, "exact_s")]
    if lean is not None:
        rows += [("crash-only (robustness's runs), noise 0.1 m, 0.1 m/s", lean, "exact_s"),
                 ("the same against the crash-only exact sweep", lean, "exact_lean_s")]
    for label, r, key in rows:
        if r is None:
            continue
        ex = r[key]
        lines.append(f"| {label} | {ex:.2f} s | {r['whole_s']:.2f} s | "
                     f"{r['per_draw_s']:.2f} s | {r['per_draw_s'] / ex:.2f} | "
                     f"{r['sample_s']:.2f} s |")
    per_model = ", ".join(f"{n} {noisy[n]:.3f} s" for n in BASELINES)
    lines += ["", f"Each model's scan in a noisy draw: {per_model} (the exact steady state, "
              f"median of {runs} before the draws: "
              + ", ".join(f"{n} {base[n]:.3f} s" for n in BASELINES) + ").",
              f"{draws} draws take {noisy['whole_s'] / noisy['exact_s']:.1f}x the exact "
              "sweep's time (the target was under 10x)."]
    if lean is not None:
        lines += [f"Crash-only, as `robustness` runs them: {draws} draws take "
                  f"{lean['whole_s'] / lean['exact_s']:.1f}x the exact sweep with the "
                  f"measures and {lean['whole_s'] / lean['exact_lean_s']:.1f}x the "
                  "crash-only exact sweep."]
    if dbn_rows:
        lines += ["", "| DBN, both grids | time | x its exact sweep |", "| --- | --- | --- |"]
        ref = dbn_rows[0][1]
        for label, t in dbn_rows:
            lines.append(f"| {label} | {t:.2f} s | {t / ref:.1f} |")
    if windows:
        lines += ["", "| DBN filter sigmas (dy0 m = V m/s) | window rows x columns | "
                  "pre-pass ns per case-step |", "| --- | --- | --- |"]
        for w in windows:
            lines.append(f"| {w['sigma']:g} | {w['rows']} x {w['cols']} | {w['ns']:,.0f} |")
    lines += ["", f"Peak memory of the benchmark's process: {peak_mb:,.0f} MB."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="exact sweep runs (median)")
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--update-readme", action="store_true")
    a = ap.parse_args()
    mach = machine()
    draws = 2 if a.quick else a.draws
    print(f"{mach['cpu']}, load {mach['load']:.2f}", flush=True)
    base = exact_steady(BASELINES, a.runs)
    print("exact", base, flush=True)
    noisy = noisy_draws(BASELINES, NOISE, draws)
    print("noise", noisy, flush=True)
    noisy_lat = noisy_draws(BASELINES, NOISE_LATENCY, draws)
    print("noise+latency", noisy_lat, flush=True)
    lean = noisy_draws(BASELINES, NOISE, draws, measures=False)
    print("noise crash-only", lean, flush=True)
    dbn_rows, windows = [], []
    if not a.quick:
        shared = exact_steady(["DBN"], 3)["DBN"]
        alone = exact_steady(["DBN"], 1, share=False)["DBN"]
        one = noisy_draws(["DBN"], NOISE, 2)["per_draw_s"]
        matched = dataclasses.replace(dbn.DBNParams(), dy0_sigma_m=0.1, v_sigma_mps=0.1)
        one_m = noisy_draws(["DBN"], NOISE, 2, matched)["per_draw_s"]
        dbn_rows = [("exact sweep (18 shared tracks)", shared),
                    ("exact sweep, a filter per case", alone),
                    ("one noisy draw (noise 0.1 m, 0.1 m/s), default sigmas 0.025", one),
                    ("one noisy draw, filter sigmas matched (0.1)", one_m)]
        print("dbn", dbn_rows, flush=True)
        windows = window_costs([0.025, 0.05, 0.1, 0.2, 0.5])
        print("windows", windows, flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    text = markdown(mach, a.runs, draws, base, noisy, noisy_lat, dbn_rows, windows, peak,
                    os.getloadavg()[0], lean)
    print(text)
    if a.update_readme:
        update_readme(text, path=ROOT / "docs" / "perception.md", begin=BEGIN, end=END)


if __name__ == "__main__":
    main()
