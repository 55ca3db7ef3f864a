"""``jaxcutin reproduce``: the paper's tables and figures from one run of every sweep.

The numbers come from :func:`jaxcutin.sweep` (both grids, all five models, both
protocols) and :func:`jaxcutin.traces`; this module turns them into the paper's
tables (each beside the paper's figures, with the difference) and the data behind
each figure; :mod:`jaxcutin.figures` draws them and :func:`write_report` writes
``report.md``. Nothing here changes a number.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from . import api, io, paper
from .api import models_of, pair
from .models import dbn


def _r(x: float) -> float:
    """Rounded to the paper's two decimals (and no ``-0.0``)."""
    return round(float(x), 2) + 0.0


class Runs(NamedTuple):
    results: dict  # protocol -> sweep frame (both grids, all five models)
    profiles: pd.DataFrame  # per-step traces: PROFILE_CASE for every model (jrc)
    speed_case: dict  # the 70/10 case where CC_human_driver crashes and the DBN does not
    speed_profiles: pd.DataFrame  # its traces, CC_human_driver and DBN, both protocols


def run_all(progress: Callable[[str], None] = lambda s: None) -> Runs:
    """Every sweep and trace the tables and figures need, each run once."""
    results = sweep_all(progress)
    return trace_all(results, progress)


def report_models() -> list[str]:
    """The paper's five in its order, then any other cut-in model (installed plugins)."""
    return [*paper.MODELS, *(m for m in api.scenario_models("cut_in", None)
                             if m not in paper.MODELS)]


def sweep_all(progress: Callable[[str], None] = lambda s: None) -> dict:
    """Both grids, every model, both protocols: ``{protocol: frame}``."""
    models = report_models()
    progress(f"sweep: both grids, {len(models)} models, protocols "
             f"{' and '.join(api.PROTOCOLS)}")
    # a model that never ends a case early runs once: its rows are the same under both
    return api.sweeps(models=models, protocols=api.PROTOCOLS, progress=progress)


def trace_all(results: dict, progress: Callable[[str], None] = lambda s: None) -> Runs:
    """The traces the figures need, for the sweeps' ``results``: the :class:`Runs`."""
    models = models_of(results["jrc"])
    case = pick_speed_case(results["jrc"])

    def text(c: dict) -> str:
        return (f"{c['ego_kmh']:g}/{c['cut_in_kmh']:g} km/h, {c['long_dist']:g} m, "
                f"{c['lat_vel']:g} m/s")

    progress(f"traces: {text(paper.PROFILE_CASE)} for every model; {text(case)} for "
             "CC_human_driver and DBN")
    cases = pd.DataFrame([paper.PROFILE_CASE, case])
    jobs = [(model, "jrc") for model in models]
    jobs += [(model, "full") for model in ("CC_human_driver", "DBN") if model in models]

    def one(job):  # traced side by side: each its own small program
        model, protocol = job
        steps, _ = api.traces(model, cases if protocol == "jrc" else cases.iloc[[1]],
                              protocol=protocol)
        return steps.assign(model=model, protocol=protocol)

    traced = dict(zip(jobs, api.in_threads(one, jobs), strict=True))
    profiles, speed = [], []
    for model in models:
        steps = traced[model, "jrc"]
        profiles.append(steps[steps["case"] == 0])
        if (model, "full") in traced:
            speed += [steps[steps["case"] == 1], traced[model, "full"]]
    return Runs(results, pd.concat(profiles, ignore_index=True), case,
                pd.concat(speed, ignore_index=True))


def pick_speed_case(results: pd.DataFrame) -> dict:
    """The 70/10 case for the speed-profile figure, of those where CC_human_driver crashes
    and the DBN does not (``jrc``): the one where the DBN reacts earliest before
    CC_human_driver; where the DBN reacts in none of them (its case ended before it
    braked), the one with the lateral speed nearest 1 m/s and the smallest gap."""
    ego, cut = paper.DBN_VS_CC_PAIR
    cc = pair(results, ego, cut, "CC_human_driver").set_index(["long_dist", "lat_vel"])
    dbn_rows = pair(results, ego, cut, "DBN").set_index(["long_dist", "lat_vel"])
    avoided = cc["crash"] & ~dbn_rows["crash"]
    if not avoided.any():
        raise RuntimeError("no 70/10 case where CC_human_driver crashes and the DBN does not")
    d = pd.DataFrame({"lead": (cc["first_unsafe_s"] - dbn_rows["first_unsafe_s"])[avoided]})
    d = d.reset_index().assign(off=lambda x: (x["lat_vel"] - 1.0).abs())
    if d["lead"].notna().any():
        best = d.dropna().sort_values(["lead", "long_dist", "lat_vel"],
                                      ascending=[False, True, True]).iloc[0]
    else:
        best = d.sort_values(["off", "long_dist"]).iloc[0]
    return {"ego_kmh": float(ego), "cut_in_kmh": float(cut),
            "long_dist": float(best["long_dist"]), "lat_vel": float(best["lat_vel"])}


def avoided_without_braking(results: pd.DataFrame, ego=None, cut=None) -> tuple[int, int]:
    """``(crashes of CC_human_driver the DBN avoids, of which the DBN never braked)``."""
    if ego is not None:
        results = pair(results, ego, cut)
    cc = results[results["model"] == "CC_human_driver"].reset_index(drop=True)
    dbn_rows = results[results["model"] == "DBN"].reset_index(drop=True)
    avoided = cc["crash"] & ~dbn_rows["crash"]
    return int(avoided.sum()), int((avoided & dbn_rows["first_unsafe_s"].isna()).sum())


# ---- tables ------------------------------------------------------------------------------

def crash_percentage(results: dict, printed: pd.DataFrame) -> pd.DataFrame:
    """Table "Crash Percentage by Models": model x speed range x protocol (the paper's
    numbers empty for models it does not have)."""
    rows = []
    ref = printed[printed["table"] == "crash_percentage"].set_index(["model", "speed_range"])
    for protocol, res in results.items():
        table = api.crash_table(res)
        for model in models_of(next(iter(results.values()))):
            for rng in ("low", "high"):
                pct = float(table.loc[model, rng])
                theirs = (float(ref.loc[(model, rng), "crash_pct"])
                          if (model, rng) in ref.index and protocol == "jrc" else np.nan)
                rows.append({"protocol": protocol, "model": model, "speed_range": rng,
                             "crash_pct": _r(pct), "paper_crash_pct": theirs,
                             "difference": _r(pct - theirs)})
    return pd.DataFrame(rows)


def _pair_stats(res: pd.DataFrame, model: str, ego: float, cut: float) -> tuple:
    g = pair(res, ego, cut, model)
    n = int(g["crash"].sum())
    return n, 100 * n / len(g), float(g.loc[~g["crash"], "min_ttc"].mean())


def critical_scenarios(results: dict, printed: pd.DataFrame) -> pd.DataFrame:
    """Table "Model Performance Statistics Across Some of the Critical Scenarios": crashes,
    crash %, average TTC (mean minTTC of the non-crash cases) and the TTC improvement by
    the DBN (the DBN's average TTC minus the model's), ours and the paper's."""
    ref = printed[printed["table"] == "critical_scenarios"].set_index(
        ["model", "ego_kmh", "cut_in_kmh"])
    missing = pd.Series({"crashes": np.nan, "crash_pct": np.nan, "avg_ttc_s": np.nan})
    rows = []
    for protocol, res in results.items():
        for rng, ego, cut in paper.CRITICAL:
            both = pair(res, ego, cut)  # the pair's rows once, then each model's among them
            dbn_ttc = _pair_stats(both, "DBN", ego, cut)[2]
            for model in models_of(next(iter(results.values()))):
                n, pct, ttc = _pair_stats(both, model, ego, cut)
                # the paper's numbers are jrc numbers: only beside the jrc rows
                known = (model, ego, cut) in ref.index and protocol == "jrc"
                p = ref.loc[(model, ego, cut)] if known else missing
                gain = None if model == "DBN" else _r(dbn_ttc - ttc)
                paper_gain = paper.TTC_IMPROVEMENT.get((model, ego)) if known else None
                rows.append({
                    "protocol": protocol, "speed_range": rng, "model": model, "ego_kmh": ego,
                    "cut_in_kmh": cut, "crashes": n, "crash_pct": _r(pct),
                    "avg_ttc_s": _r(ttc), "ttc_improvement_by_dbn_s": gain,
                    "paper_crashes": int(p["crashes"]) if known else None,
                    "paper_crash_pct": p["crash_pct"],
                    "paper_avg_ttc_s": p["avg_ttc_s"], "paper_ttc_improvement_s": paper_gain,
                    "crashes_difference": n - int(p["crashes"]) if known else None,
                    "crash_pct_difference": _r(pct - p["crash_pct"]),
                    "avg_ttc_difference_s": _r(ttc - p["avg_ttc_s"]),
                })
    return pd.DataFrame(rows)


def avoidance(results: dict) -> pd.DataFrame:
    """Table "Crash Avoidance Rate and Average Minimum TTC at different Ego Speeds": per
    high-grid ego speed (all its cut-in speeds), CC_human_driver and the DBN: avoidance
    rate (100 - crash %) and the mean minTTC of the non-crash cases; the paper's beside."""
    rows = []
    for protocol, res in results.items():
        for ego in paper.AVOIDANCE_EGO_KMH:
            g = res[res["ego_kmh"] == ego]
            stat = {}
            for model in ("CC_human_driver", "DBN"):
                m = g[g["model"] == model]
                stat[model] = (100 * (1 - m["crash"].mean()),
                               float(m.loc[~m["crash"], "min_ttc"].mean()))
            (cc_a, cc_t), (d_a, d_t) = stat["CC_human_driver"], stat["DBN"]
            p = paper.AVOIDANCE[ego] if protocol == "jrc" else (np.nan,) * 4
            rows.append({
                "protocol": protocol, "ego_kmh": ego,
                "cc_avoidance_pct": _r(cc_a), "dbn_avoidance_pct": _r(d_a),
                "improved_pct": _r(d_a - cc_a),
                "cc_min_ttc_s": _r(cc_t), "dbn_min_ttc_s": _r(d_t),
                "improved_s": _r(d_t - cc_t),
                "paper_cc_avoidance_pct": p[0], "paper_dbn_avoidance_pct": p[1],
                "paper_improved_pct": round(p[1] - p[0], 1) if protocol == "jrc" else np.nan,
                "paper_cc_min_ttc_s": p[2], "paper_dbn_min_ttc_s": p[3],
                "paper_improved_s": _r(p[2] - p[3]) if protocol == "jrc" else np.nan,
            })
    return pd.DataFrame(rows)


IMPACT_KINDS = ("rear-end", "side", "corner")


def severity(results: dict) -> pd.DataFrame:
    """Crash severity (not in the paper): per protocol, model and grid, the crashes'
    impact speed (the longitudinal relative speed at the first overlap, km/h: mean, median,
    90th percentile, max) and how the boxes first met (rear-end: the gap along the lane
    closed; side: the cut-in car moved into the ego's side; corner: both at once)."""
    rows = []
    for protocol, res in results.items():
        for (model, rng), g in res.groupby(["model", "speed_range"], sort=False):
            hit = g[g["crash"]]
            v = hit["impact_speed_kmh"]
            row = {"protocol": protocol, "model": model, "speed_range": rng,
                   "crashes": len(hit), "mean_impact_kmh": _r(v.mean()) if len(hit) else np.nan,
                   "median_impact_kmh": _r(v.median()) if len(hit) else np.nan,
                   "p90_impact_kmh": _r(v.quantile(0.9)) if len(hit) else np.nan,
                   "max_impact_kmh": _r(v.max()) if len(hit) else np.nan}
            for kind in IMPACT_KINDS:
                row[f"{kind.replace('-', '_')}_pct"] = (
                    _r(100 * (hit["impact_type"] == kind).mean()) if len(hit) else np.nan)
            rows.append(row)
    return pd.DataFrame(rows)


def markdown(df: pd.DataFrame) -> str:
    """A frame as a Markdown table (empty cells for missing values)."""
    def cell(v):
        if v is None or (isinstance(v, float) and np.isnan(v)):
            return ""
        return f"{v:.2f}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(df.columns) + " |", "| " + " | ".join("---" for _ in df.columns)
             + " |"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |"
              for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def _pick(df: pd.DataFrame, columns: dict) -> pd.DataFrame:
    """``df``'s columns renamed for readers (``{column: header}``, in that order)."""
    return df[list(columns)].rename(columns=columns)


def readable(name: str, df: pd.DataFrame, protocol: str) -> list[tuple[str, pd.DataFrame]]:
    """A table's ``protocol`` rows as titled tables for people: readable headers, at most
    8 columns (wide tables split), the paper's numbers only beside ``jrc``, where the
    paper measured them."""
    df = df[df["protocol"] == protocol]
    jrc = protocol == "jrc"
    if name == "crash_percentage":
        wide = df.pivot(index="model", columns="speed_range").reindex(models_of(df))
        out = pd.DataFrame({"model": wide.index})
        for rng in ("low", "high"):
            out[f"{rng} grid %"] = wide[("crash_pct", rng)].to_numpy()
            if jrc:
                out[f"paper, {rng} %"] = wide[("paper_crash_pct", rng)].to_numpy()
                out[f"{rng}: difference"] = wide[("difference", rng)].to_numpy()
        return [("Crash % by model and grid", out)]
    if name == "critical_scenarios":
        df = df.assign(pair=df["ego_kmh"].map("{:g}".format) + "/"
                       + df["cut_in_kmh"].map("{:g}".format))
        crashes = {"pair": "ego/cut-in (km/h)", "model": "model", "crashes": "crashes"}
        ttc = {"pair": "ego/cut-in (km/h)", "model": "model", "avg_ttc_s": "average TTC (s)"}
        if jrc:
            crashes |= {"paper_crashes": "paper crashes", "crashes_difference": "difference",
                        "crash_pct": "crash %", "paper_crash_pct": "paper crash %",
                        "crash_pct_difference": "difference (points)"}
            ttc |= {"paper_avg_ttc_s": "paper average TTC (s)",
                    "avg_ttc_difference_s": "difference (s)",
                    "ttc_improvement_by_dbn_s": "TTC improvement by the DBN (s)",
                    "paper_ttc_improvement_s": "paper's improvement (s)"}
        else:
            crashes |= {"crash_pct": "crash %"}
            ttc |= {"ttc_improvement_by_dbn_s": "TTC improvement by the DBN (s)"}
        return [("Crashes in the critical scenarios", _pick(df, crashes)),
                ("Average TTC in the critical scenarios", _pick(df, ttc))]
    if name == "crash_severity":
        cols = {"model": "model", "speed_range": "grid", "crashes": "crashes",
                "mean_impact_kmh": "mean impact (km/h)", "median_impact_kmh": "median (km/h)",
                "p90_impact_kmh": "90th pct (km/h)", "rear_end_pct": "rear-end %",
                "side_pct": "side %"}
        return [("Crash severity: impact speed of the crashes", _pick(df, cols))]
    # crash_avoidance
    ego = {"ego_kmh": "ego (km/h)"}
    avoid = {"cc_avoidance_pct": "CC_human_driver avoids %", "dbn_avoidance_pct":
             "DBN avoids %", "improved_pct": "improved (points)"}
    ttc = {"cc_min_ttc_s": "CC_human_driver minTTC (s)", "dbn_min_ttc_s": "DBN minTTC (s)",
           "improved_s": "improved (s)"}
    if not jrc:
        return [("Crash avoidance and average minTTC by ego speed",
                 _pick(df, ego | avoid | ttc))]
    avoid |= {"paper_cc_avoidance_pct": "paper CC_human_driver %",
              "paper_dbn_avoidance_pct": "paper DBN %", "paper_improved_pct": "paper improved"}
    ttc |= {"paper_cc_min_ttc_s": "paper CC_human_driver (s)",
            "paper_dbn_min_ttc_s": "paper DBN (s)", "paper_improved_s": "paper improved (s)"}
    return [("Crash avoidance by ego speed", _pick(df, ego | avoid)),
            ("Average minTTC of the cases without a crash, by ego speed",
             _pick(df, ego | ttc))]


def readable_markdown(name: str, df: pd.DataFrame, protocol: str, level: str = "###") -> str:
    return "\n".join(f"{level} {title} (protocol {protocol})\n\n{markdown(t)}"
                      for title, t in readable(name, df, protocol))


TABLES = {
    "crash_percentage": "Crash Percentage by Models",
    "critical_scenarios": "Model Performance Statistics Across Some of the Critical Scenarios",
    "crash_avoidance": "Crash Avoidance Rate and Average Minimum TTC at different Ego Speeds",
    "crash_severity": "Crash severity: impact speed by model (not in the paper)",
}


def tables(runs: Runs, printed: pd.DataFrame | None = None) -> dict[str, pd.DataFrame]:
    printed = paper.tables() if printed is None else printed
    return {"crash_percentage": crash_percentage(runs.results, printed),
            "critical_scenarios": critical_scenarios(runs.results, printed),
            "crash_avoidance": avoidance(runs.results),
            "crash_severity": severity(runs.results)}


# ---- the whole command -------------------------------------------------------------------

def check_out(out, force: bool) -> Path:
    """The output folder, checked before any sweep: a non-empty folder needs ``force``."""
    out = Path(out)
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ValueError(f"--out {str(out)!r} exists and is not empty; pass --force to "
                         "replace the files reproduce writes there, or choose a new folder")
    return io.check_out_dir(out)


def reproduce(out, force: bool = False, progress: Callable[[str], None] = lambda s: None,
              figure_worker: bool = False):
    """Run every sweep once and write the tables (CSV and Markdown), the figures (PNG)
    and ``report.md`` under ``out``. Returns the report's path. ``figure_worker``: draw
    the five figures that read the sweeps alone in a second, spawned process while the
    traces run (the command line does; from a script, that process imports the script's
    ``__main__`` again, so its top level must be guarded by ``if __name__ ==
    "__main__":``). Should the traces or the tables fail, the figures already sent may
    still be written (each whole) beside what the folder held."""
    from . import figures

    out = check_out(out, force)
    t0 = time.perf_counter()
    worker = figures.start_worker() if figure_worker else None
    try:
        return _reproduce(out, t0, worker, progress)
    finally:
        if worker is not None:
            worker.shutdown(cancel_futures=True)


def _reproduce(out: Path, t0: float, worker, progress) -> Path:
    from . import figures

    results = sweep_all(progress)
    # the worker draws the sweeps' figures while this process runs the traces
    sent = figures.start_sweep_figures(results, out, worker)
    runs = trace_all(results, progress)
    progress(f"sweeps and traces done in {time.perf_counter() - t0:.1f} s; writing tables")
    tabs = tables(runs)
    for name, df in tabs.items():
        io.write_csv_atomic(df, out / f"{name}.csv")
        text = f"# {TABLES[name]}\n\n" + "\n".join(
            readable_markdown(name, df, pr, "##") for pr in runs.results)
        io.replace_atomic(out / f"{name}.md", lambda f, t=text: f.write(t), mode="w")
    for protocol, res in runs.results.items():
        io.write_csv_atomic(api.summary(res), out / f"summary_{protocol}.csv")
    progress("drawing figures")
    figs = figures.draw_all(runs, out, worker, sent)
    path = write_report(out, runs, tabs, figs)
    progress(f"wrote {path} ({time.perf_counter() - t0:.1f} s)")
    return path


def ended_early_ttc(results: pd.DataFrame, model: str, speed_range: str = "high") -> dict:
    """How ``model``'s cases ended early weigh on its average minTTC (no-crash cases)."""
    g = results[(results["model"] == model) & (results["speed_range"] == speed_range)
                & ~results["crash"]]
    ended = g["ended_early"]
    return {"cases": len(g), "ended": int(ended.sum()),
            "ended_zero": int((ended & (g["min_ttc"] == 0)).sum()),
            "with": float(g["min_ttc"].mean()), "without": float(g.loc[~ended, "min_ttc"].mean())}


def same_as_cc(results: pd.DataFrame) -> list[dict]:
    """Critical pairs where the DBN's crashes and minTTCs equal CC_human_driver's, case for
    case, with how often it reacted earlier there and whether both crash in those cases."""
    rows = []
    for _, ego, cut in paper.CRITICAL:
        cc = pair(results, ego, cut, "CC_human_driver").reset_index(drop=True)
        d = pair(results, ego, cut, "DBN").reset_index(drop=True)
        if (cc["crash"] == d["crash"]).all() and (cc["min_ttc"] == d["min_ttc"]).all():
            earlier = d["first_unsafe_s"].fillna(np.inf) < cc["first_unsafe_s"].fillna(np.inf)
            rows.append({"pair": f"{ego:g}/{cut:g}", "earlier": int(earlier.sum()),
                         "earlier_crash": int((earlier & cc["crash"]).sum())})
    return rows


def write_report(out: Path, runs: Runs, tabs: dict, figs: dict) -> Path:
    """``report.md``: the tables and figures in the paper's order, one or two sentences each."""
    def table(name: str, protocol: str) -> str:
        return readable_markdown(name, tabs[name], protocol)

    case = runs.speed_case
    p = dbn.DBNParams()
    sp = runs.speed_profiles
    ended = {pr: sp[(sp["model"] == "DBN") & (sp["protocol"] == pr) & sp["active"]]
             for pr in ("jrc", "full")}
    dbn_end_s = ended["jrc"]["time_s"].iloc[-1]
    dbn_full_crash = "crashes" if ended["full"]["crash_after"].any() else "does not crash"
    dbn_full_unsafe = ended["full"].loc[~ended["full"]["safe"], "time_s"]
    dbn_full_brake = (f"its first unsafe step is at t = {dbn_full_unsafe.iloc[0]:.1f} s"
                      if not dbn_full_unsafe.empty else "it never brakes")
    av70, nobrake70 = avoided_without_braking(runs.results["jrc"], *paper.DBN_VS_CC_PAIR)
    av_all, nobrake_all = avoided_without_braking(runs.results["jrc"])
    av_full, nobrake_full = avoided_without_braking(runs.results["full"])
    prof = runs.profiles
    models = models_of(runs.results["jrc"])
    prof_crash = [m for m in models if prof.loc[prof["model"] == m, "crash_after"].any()]
    pct = tabs["crash_percentage"]
    jrc = pct[pct["protocol"] == "jrc"].set_index(["model", "speed_range"])["crash_pct"]
    cc_end = ended_early_ttc(runs.results["jrc"], "CC_human_driver")
    dbn_end = ended_early_ttc(runs.results["jrc"], "DBN")
    same = same_as_cc(runs.results["full"])
    sev = tabs["crash_severity"]
    sev = sev[sev["protocol"] == "jrc"]
    worst = sev.loc[sev["mean_impact_kmh"].idxmax()]
    mildest = sev.loc[sev["mean_impact_kmh"].idxmin()]
    sev_text = (f"under `jrc` the hardest crashes on average are {worst['model']}'s on the "
                f"{worst['speed_range']} grid ({worst['mean_impact_kmh']:.1f} km/h), the "
                f"mildest {mildest['model']}'s on the {mildest['speed_range']} grid "
                f"({mildest['mean_impact_kmh']:.1f} km/h). A model with fewer crashes can "
                "still have the harder ones.")
    same_text = "; ".join(f"at {r['pair']} it reacts earlier in {r['earlier']} cases, "
                          f"{r['earlier_crash']} of which both models crash anyway"
                          for r in same)
    text = f"""# jaxcutin: the paper's tables and figures

Made by `jaxcutin reproduce`: both cut-in grids (29,970 cases) with the models
{", ".join(models)}, under both protocols: `jrc` (cases end as
JRC-FSM ends them: CC_human_driver's early stop, and the DBN's own rule) and `full`
(no case ends before its horizon). The paper's figures are `jrc` figures. Every
number below is what `jaxcutin sweep` gives; the tables are also in the CSV and
Markdown files beside this report. The DBN runs with threshold {p.threshold:g} (fitted
outside the grids) and the paper's sigmoid constants; see the README's "The DBN".

## 1. Crash avoidance rate and average minimum TTC by ego speed

Per high-speed ego speed, over all its cut-in speeds and cases: the avoidance rate is
100 - crash %, the TTC is the mean minTTC of the cases without a crash.

{table("crash_avoidance", "jrc")}
The average minTTC includes the cases a model ended early (protocol `jrc`), as the
paper's averages do: after its early end a case's later samples are the ego's
original constant-speed plan, never driven, so its minTTC is mostly 0 s. On the high
grid {cc_end["ended"]:,} of CC_human_driver's {cc_end["cases"]:,} cases without a crash ended
early ({cc_end["ended_zero"]:,} with minTTC 0): its average minTTC is
{cc_end["with"]:.2f} s with them and {cc_end["without"]:.2f} s without. The DBN ends more
cases early ({dbn_end["ended"]:,} of {dbn_end["cases"]:,}; {dbn_end["with"]:.2f} s with them,
{dbn_end["without"]:.2f} s without), which is most of why its "improvement" in minTTC
is negative under `jrc`: it measures how many cases each model ended, not how close
the cars came. Under `full` no case ends early and the improvement is still slightly
negative: the crashes the DBN avoids are close calls, and their small minTTCs enter its
average of the cases without a crash, so the two averages are not over the same cases.
The ended cases explain much of the gap to the paper's CC_human_driver minTTC too.

The paper's figures for this table cannot be reproduced: from the reference,
CC_human_driver's avoidance rates at 70/90/110/130 km/h are the ones above, not the
paper's 80.0/79.5/78.0/77.0; and the paper's DBN column cannot hold together with its
own critical-scenario table: 26.30 % DBN crashes at 130/10 km/h alone, one of the four
cut-in speeds at 130 km/h, are 6.6 % of all 130 km/h cases, so the DBN cannot avoid
96.0 % of them. The paper's minTTC columns also run the wrong way for an improvement
(its DBN TTC is the smaller one, and "improved" is CC_human_driver's minus the DBN's);
ours are the DBN's minus CC_human_driver's. Under `full`:

{table("crash_avoidance", "full")}
## 2. The DBN against CC_human_driver: speed profiles of one case

![speed profiles]({figs["speed_profiles"].name})

The case: ego {case["ego_kmh"]:g} km/h, cut-in {case["cut_in_kmh"]:g} km/h, gap
{case["long_dist"]:g} m, lateral speed {case["lat_vel"]:g} m/s, one of the {av70} 70/10
cases where CC_human_driver crashes and the DBN does not (`jrc`; chosen as
`reproduce.pick_speed_case` says). Unlike the paper's figure, the DBN does not brake
here: in {nobrake70} of those {av70} cases its `jrc` case ends before it ever reacts (at
t = {dbn_end_s:.1f} s here: lateral danger with the TTC still above 2 s), so no crash is
counted. Run on (`full`, right panel), {dbn_full_brake} and it {dbn_full_crash}. Look
at where each line ends (a dot: the case ends; an x: the crash). Over both
grids, {nobrake_all} of the {av_all} crashes of CC_human_driver that the DBN avoids under
`jrc` are cases it ends without braking; under `full` it avoids {av_full}, of which it
ends {nobrake_full} without braking.

## 3. The DBN against CC_human_driver at 70/10 km/h

![DBN against CC_human_driver]({figs["dbn_vs_cc"].name})

Every 70/10 case by initial distance and lateral speed: crashes of both models,
crashes the DBN avoids, and crashes it adds, under each protocol (the paper claims no
added crash; here there are {int(figs["dbn_vs_cc_counts"]["added"])} at 70/10 under `jrc`).
Compare the green region of the two panels: under `jrc` most of what the DBN avoids
are cases it ended before braking (section 2).

## 4. minTTC maps at 110/10 km/h

![minTTC maps]({figs["ttc_maps"].name})

Each model's minTTC over initial distance and lateral speed (red 0 s to green 4 s or
more), black crosses where it crashes, grey where it ended the case early without a
crash (those cases' minTTC reads the never-driven plan; see section 1). Look at the
grey: CC_human_driver and the DBN end most long-gap cases at higher lateral speeds,
which the other three models run to their end.

## 5. All models' crashes at 90/10 km/h

![all crashes at 90/10]({figs["all_crashes"].name})

Each model's crash cases in its own row on the same axes, and at the top how many
models crash in each case: the dark cells are crashes no model avoids (short gaps at
high lateral speed), the lighter ones separate the models.

## 6. Crash percentage by model

{table("crash_percentage", "jrc")}
Our baselines equal the paper to every printed digit (one cell of the critical-scenario
table differs: FSM's average TTC at 60/10); the DBN is the paper's model
rebuilt from its text ({jrc[("DBN", "low")]:.2f} / {jrc[("DBN", "high")]:.2f} % against
{paper.crash_pct("DBN", "low"):.2f} / {paper.crash_pct("DBN", "high"):.2f} %; the README says
what the paper leaves open). Under `full` (the paper has no such figures):

{table("crash_percentage", "full")}
![crash % by ego speed]({figs["crash_by_speed"].name})

Crash % at each ego speed over all its cut-in speeds and cases: under `jrc` the
DBN and CC_human_driver look better than they are at high speed, where under `full`
their curves rise far above FSM's and RSS's (the cases they ended early).

## 7. Model performance statistics across the critical scenarios

Crashes, crash % and average TTC (mean minTTC of the non-crash cases) of each
model, and the TTC improvement by the DBN (its average TTC minus the model's), with
the paper's figures and the differences.

{table("critical_scenarios", "jrc")}
Under `full`:

{table("critical_scenarios", "full")}
Under `full` the DBN's crashes and minTTCs equal CC_human_driver's, case for case, in
{", ".join(r["pair"] for r in same) or "no pair"}: {same_text or "-"}. With closing speeds
of 80 km/h and more, braking once the TTC is 2 s (CC_human_driver's reaction, which the
DBN uses) comes too late however early the lateral evidence is.
## 8. Speed, deceleration and jerk of the five models at 90/10 km/h, 1.7 m/s, 41 m

![profiles]({figs["profiles"].name})

Models that crash in this case: {", ".join(prof_crash) or "none"} (the paper shows the
DBN avoiding it; x marks each crash). The DBN starts releasing the pedal when P(LE)
passes its threshold, before CC_human_driver, and then brakes with CC_human_driver's
jerk-limited reaction; look at how far each model's speed is from the cut-in car's
(dash-dotted) when it crashes.

## 9. P(LE) over time in that case

![P(LE)]({figs["p_le"].name})

The DBN's filtered probability of a lane change against its threshold (log scale),
with the first unsafe steps and the crashes of the DBN and of CC_human_driver. Look at
where P(LE) crosses the threshold against the DBN's first unsafe step (its lateral
danger, once the TTC is no longer above 2 s) and CC_human_driver's, which waits for
the cars to overlap laterally.

## 10. Crash severity (not in the paper)

A crash at 2 km/h and one at 60 km/h count the same in every table above. Here each
crash is weighed by its impact speed: the longitudinal relative speed of the two cars at
the sample where their boxes first overlap (`impact_speed_kmh` in the results), and how
they met (`impact_type`: rear-end where the gap along the lane closed, side where the
cut-in car moved into the ego's side, corner where both closed in the same step).

{table("crash_severity", "jrc")}
Under `full`:

{table("crash_severity", "full")}
![crash severity]({figs["crash_severity"].name})

Look at the boxes' heights, not only their counts: {sev_text}
"""
    return io.replace_atomic(out / "report.md", lambda f: f.write(text), mode="w")
