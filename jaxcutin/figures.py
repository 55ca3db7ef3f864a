"""The paper's figures (matplotlib, PNG), drawn from the frames of :mod:`jaxcutin.reproduce`.

Each figure has a ``*_data`` function that returns exactly what is drawn, so the
tests can check the data behind every figure (for example that the crash crosses
are the crash cases), and a drawing function that writes the PNG atomically.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from . import models as model_registry
from . import paper
from .api import models_of, pair
from .io import replace_atomic
from .models import dbn

# colours for models that declare none (plugins), in turn
SPARE_COLOURS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def style(model: str) -> tuple[str, str]:
    """``(colour, marker)`` of a model in every figure: its own, or a spare colour."""
    m = model_registry.get(model)
    if m.colour:
        return m.colour, m.marker
    spare = [n for n in model_registry.names() if not model_registry.get(n).colour]
    return SPARE_COLOURS[spare.index(model) % len(SPARE_COLOURS)], m.marker




def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    replace_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    _plt().close(fig)
    return path


# ---- minTTC maps with crash crosses -------------------------------------------------------

ENDED_COLOUR = "#9e9e9e"  # cases a model ended early (protocol jrc), in every map


def ttc_map_data(results: pd.DataFrame, ego: float, cut: float) -> dict:
    """Per model: ``(minTTC matrix lat_vel x long_dist, crash cases, ended-early cases)``.

    The matrix is NaN at the crashes and at the cases without a crash that the model
    ended early (``ended_early``: their minTTC reads the ego's never-driven plan), which
    the map shows as their own categories."""
    out = {}
    for model in models_of(results):
        g = pair(results, ego, cut, model)
        ended = g["ended_early"] & ~g["crash"]
        ttc = g.assign(ttc=g["min_ttc"].where(~g["crash"] & ~ended)).pivot_table(
            index="lat_vel", columns="long_dist", values="ttc", dropna=False)
        keys = ["long_dist", "lat_vel"]
        out[model] = (ttc, g.loc[g["crash"], keys].reset_index(drop=True),
                      g.loc[ended, keys].reset_index(drop=True))
    return out


def ttc_maps(results: pd.DataFrame, path: Path, ego: float, cut: float) -> Path:
    plt = _plt()
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    data = ttc_map_data(results, ego, cut)
    ncol = 3
    nrow = -(-(len(data) + 1) // ncol)  # one panel more: the legend
    fig, axes = plt.subplots(nrow, ncol, figsize=(15, 4.2 * nrow), squeeze=False,
                             constrained_layout=True)
    image = None
    grey = ListedColormap([ENDED_COLOUR])
    for ax, (model, (ttc, crashes, ended)) in zip(axes.flat, data.items(), strict=False):
        x, y = ttc.columns.to_numpy(), ttc.index.to_numpy()
        image = ax.pcolormesh(x, y, ttc.to_numpy(), cmap="RdYlGn", vmin=0, vmax=4,
                              shading="nearest")
        if len(ended):
            mask = ended.assign(v=1.0).pivot_table(index="lat_vel", columns="long_dist",
                                                   values="v").reindex(index=y, columns=x)
            ax.pcolormesh(x, y, mask.to_numpy(), cmap=grey, vmin=0, vmax=1,
                          shading="nearest")
        ax.scatter(crashes["long_dist"], crashes["lat_vel"], marker="x", s=40, c="black",
                   linewidths=1.5)
        ax.set_title(f"{model}: {len(crashes)} crashes, {len(ended)} ended early",
                     fontsize=11)
        ax.set_xlabel("initial distance (m)")
        ax.set_ylabel("lateral speed (m/s)")
    spare = list(axes.flat)[len(data):]
    for ax in spare:
        ax.set_axis_off()
    handles = [Line2D([], [], marker="x", ls="", color="black", markersize=8, mew=1.5,
                      label="crash"),
               Patch(color=ENDED_COLOUR, label="no crash, case ended early (jrc): its minTTC\n"
                     "reads the ego's never-driven plan, mostly 0 s")]
    spare[0].legend(handles=handles, loc="center", fontsize=11, frameon=False,
                    title="other cells: minTTC (colour bar)")
    bar = fig.colorbar(image, ax=axes, shrink=0.7, extend="max", ticks=range(5),
                       label="minTTC (s), capped at 4 s")
    bar.ax.set_yticklabels(["0", "1", "2", "3", "≥ 4"])
    fig.suptitle(f"minTTC and crashes at ego {ego:g} km/h, cut-in {cut:g} km/h "
                 "(protocol jrc)", fontsize=13)
    return _save(fig, path)


# ---- all models' crashes ---------------------------------------------------------------

def crash_points_data(results: pd.DataFrame, ego: float, cut: float) -> dict:
    """Per model: its crash cases ``(long_dist, lat_vel)``."""
    return {m: pair(results, ego, cut, m).loc[
        lambda g: g["crash"], ["long_dist", "lat_vel"]].reset_index(drop=True)
        for m in models_of(results)}


def crash_points(results: pd.DataFrame, path: Path, ego: float, cut: float) -> Path:
    """One row per model (shared axes: the same cell is at the same place in every row)
    and, at the top, how many models crash in each cell."""
    plt = _plt()
    data = crash_points_data(results, ego, cut)
    g = pair(results, ego, cut)
    cells = g.groupby(["lat_vel", "long_dist"])["crash"].sum().unstack()
    n = len(data)
    fig, axes = plt.subplots(n + 1, 1, figsize=(13, 1.55 * (n + 1) + 1.2), sharex=True,
                             sharey=True, constrained_layout=True)
    cmap = plt.get_cmap("magma_r", n + 1)
    image = axes[0].pcolormesh(cells.columns, cells.index, cells.to_numpy(), cmap=cmap,
                               vmin=-0.5, vmax=n + 0.5, shading="nearest")
    fig.colorbar(image, ax=axes[0], ticks=range(n + 1), label="models crashing", pad=0.01)
    axes[0].set_title("how many models crash in each case", fontsize=10, loc="left")
    for ax, (model, pts) in zip(axes[1:], data.items(), strict=True):
        colour, _ = style(model)
        ax.scatter(pts["long_dist"], pts["lat_vel"], marker="s", s=14, c=colour,
                   linewidths=0)
        ax.set_title(f"{model}: {len(pts)} crashes", fontsize=10, loc="left", color=colour)
        ax.grid(alpha=0.3)
    for ax in axes:
        ax.set_ylabel("lat. speed\n(m/s)")
    axes[-1].set_xlabel("initial distance (m)")
    fig.suptitle(f"Crashes of every model at ego {ego:g} km/h, cut-in {cut:g} km/h "
                 "(protocol jrc)")
    return _save(fig, path)


# ---- DBN against CC_human_driver ----------------------------------------------------------

CATEGORIES = ("neither", "both crash", "avoided by the DBN", "added by the DBN")


def dbn_vs_cc_data(results: pd.DataFrame, ego: float, cut: float) -> pd.DataFrame:
    """Per case: ``long_dist, lat_vel, category`` (index into :data:`CATEGORIES`)."""
    keys = ["long_dist", "lat_vel"]
    cc = pair(results, ego, cut, "CC_human_driver").set_index(keys)
    dbn_crash = pair(results, ego, cut, "DBN").set_index(keys)["crash"]
    cc = cc["crash"].reindex(dbn_crash.index)
    cat = np.select([cc & dbn_crash, cc & ~dbn_crash, ~cc & dbn_crash], [1, 2, 3], 0)
    return pd.DataFrame({"category": cat}, index=dbn_crash.index).reset_index()


def dbn_vs_cc(results: dict, path: Path, ego: float, cut: float) -> tuple[Path, dict]:
    """One panel per protocol; returns the path and the ``jrc`` counts."""
    plt = _plt()
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["#d9e6f2", "#5a5a5a", "#2ca02c", "#d62728"])
    fig, axes = plt.subplots(1, len(results), figsize=(16, 5), sharey=True,
                             constrained_layout=True)
    counts_jrc = None
    for ax, (protocol, res) in zip(np.atleast_1d(axes), results.items(), strict=True):
        d = dbn_vs_cc_data(res, ego, cut)
        m = d.pivot_table(index="lat_vel", columns="long_dist", values="category")
        counts = {c: int((d["category"] == i).sum()) for i, c in enumerate(CATEGORIES)}
        counts_jrc = counts_jrc or counts
        ax.pcolormesh(m.columns, m.index, m.to_numpy(), cmap=cmap, vmin=-0.5, vmax=3.5,
                      shading="nearest")
        handles = [plt.Rectangle((0, 0), 1, 1, facecolor=cmap(i), edgecolor="black", lw=0.6)
                   for i in range(4)]
        ax.legend(handles, [f"{c} ({counts[c]})" for c in CATEGORIES], loc="upper right",
                  fontsize=9, framealpha=0.9)
        ax.set_xlabel("initial distance (m)")
        ax.set_title(f"protocol {protocol}")
    np.atleast_1d(axes)[0].set_ylabel("lateral speed (m/s)")
    fig.suptitle(f"DBN against CC_human_driver at ego {ego:g} km/h, cut-in {cut:g} km/h")
    return _save(fig, path), {"added": counts_jrc["added by the DBN"],
                              "avoided": counts_jrc["avoided by the DBN"]}


# ---- profiles -----------------------------------------------------------------------------

def _events(g: pd.DataFrame) -> dict:
    """A run's events from its active steps: crash, first unsafe step, early end."""
    crash = g.loc[g["crash_after"], "time_s"]
    unsafe = g.loc[~g["safe"], "time_s"]
    last = g.iloc[-1]
    return {"crash_s": crash.iloc[0] if len(crash) else None,
            "unsafe_s": unsafe.iloc[0] if len(unsafe) else None,
            "end_s": last["time_s"], "end_v": last["ego_v_mps"] * 3.6}


def speed_profiles(steps: pd.DataFrame, case: dict, path: Path) -> Path:
    """Ego speed of CC_human_driver and the DBN, one panel per protocol, with each
    run's first unsafe step (dotted), crash (x) and early end (filled circle)."""
    plt = _plt()
    protocols = [p for p in ("jrc", "full") if (steps["protocol"] == p).any()]
    fig, axes = plt.subplots(1, len(protocols), figsize=(14, 4.8), sharey=True,
                             constrained_layout=True, squeeze=False)
    t_max = 2.0
    for ax, protocol in zip(axes[0], protocols, strict=True):
        for model in ("CC_human_driver", "DBN"):
            run = steps[(steps["model"] == model) & (steps["protocol"] == protocol)]
            g = run[run["active"]]
            colour = style(model)[0]
            ev = _events(g)
            ended = (~run["active"]).sum() > 1  # inactive samples before the last one
            if ev["crash_s"] is not None:
                what = f"crash at t = {ev['crash_s']:.1f} s"
            elif ended:
                what = f"no crash counted: the case ends at t = {ev['end_s']:.1f} s"
            else:
                what = "no crash"
            lw = 2.6 if model == "CC_human_driver" else 1.6
            ax.plot(g["time_s"], g["ego_v_mps"] * 3.6, color=colour, lw=lw,
                    label=f"{model}: {what}")
            if ev["unsafe_s"] is not None:
                ax.axvline(ev["unsafe_s"], color=colour, ls=":", lw=1.2)
            if ev["crash_s"] is not None:
                v = g.loc[g["time_s"] == ev["crash_s"], "ego_v_mps"].iloc[0] * 3.6
                ax.scatter([ev["crash_s"]], [v], marker="X", s=120, color=colour,
                           edgecolor="white", zorder=5)
                t_max = max(t_max, ev["crash_s"])
            if ended:
                ax.scatter([ev["end_s"]], [ev["end_v"]], marker="o", s=70, color=colour,
                           edgecolor="white", zorder=5)
                ax.annotate("case ends", (ev["end_s"], ev["end_v"]), xytext=(8, 8),
                            textcoords="offset points", color=colour, fontsize=9)
                t_max = max(t_max, ev["end_s"])
            if ev["unsafe_s"] is not None:
                t_max = max(t_max, ev["unsafe_s"])
        ax.axhline(case["cut_in_kmh"], color="tab:orange", ls="-.", lw=1,
                   label="cut-in car's speed")
        ax.set_title(f"protocol {protocol}")
        ax.set_xlabel("time (s); dotted: first unsafe step; x: crash; dot: case ends")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9, loc="lower left")
    for ax in axes[0]:
        ax.set_xlim(0, min(t_max + 2.0, 20.0))
    axes[0][0].set_ylabel("ego speed (km/h)")
    fig.suptitle(f"ego {case['ego_kmh']:g} km/h, cut-in {case['cut_in_kmh']:g} km/h, gap "
                 f"{case['long_dist']:g} m, lateral {case['lat_vel']:g} m/s")
    return _save(fig, path)


def profiles(steps: pd.DataFrame, path: Path, case: dict, t_max: float = 8.0) -> Path:
    """Speed, deceleration and jerk of every model over time (first ``t_max`` seconds),
    with the cut-in car's speed and each model's crash instant (x)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(10, 9.5), sharex=True, constrained_layout=True)
    cols = [("ego_v_mps", 3.6, "speed (km/h)"), ("decel_mps2", 1.0, "deceleration (m/s²)"),
            ("jerk_mps3", 1.0, "jerk (m/s³)")]
    for model in models_of(steps):
        g = steps[(steps["model"] == model) & steps["active"] & (steps["time_s"] <= t_max)]
        ev = _events(g)
        crash = f" (crash at {ev['crash_s']:.1f} s)" if ev["crash_s"] is not None else ""
        colour = style(model)[0]
        for ax, (col, scale, _) in zip(axes, cols, strict=True):
            ax.plot(g["time_s"], g[col] * scale, color=colour, lw=1.3, label=model + crash)
            if ev["crash_s"] is not None:
                y = g.loc[g["time_s"] == ev["crash_s"], col].iloc[0] * scale
                ax.scatter([ev["crash_s"]], [y], marker="X", s=90, color=colour,
                           edgecolor="white", zorder=5)
    axes[0].axhline(case["cut_in_kmh"], color="tab:orange", ls="-.", lw=1.2,
                    label="cut-in car")
    for ax, (_, _, label) in zip(axes, cols, strict=True):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=9, ncol=2)
    axes[-1].set_xlabel("time (s); x: crash")
    fig.suptitle(f"ego {case['ego_kmh']:g} km/h, cut-in {case['cut_in_kmh']:g} km/h, "
                 f"lateral {case['lat_vel']:g} m/s, gap {case['long_dist']:g} m")
    return _save(fig, path)


def p_le(steps: pd.DataFrame, path: Path, case: dict, t_max: float = 8.0) -> Path:
    plt = _plt()
    threshold = dbn.DBNParams().threshold
    g = steps[(steps["model"] == "DBN") & (steps["time_s"] <= t_max)]
    fig, ax = plt.subplots(figsize=(10, 4.4), constrained_layout=True)
    ax.plot(g["time_s"], g["p_le"], color="black", marker=".", ms=3,
            label="P(LE | evidence so far)")
    ax.axhline(threshold, color="tab:orange", ls="--", label=f"threshold {threshold:g}")
    for model in ("DBN", "CC_human_driver"):
        run = steps[(steps["model"] == model) & steps["active"]]
        ev = _events(run)
        if ev["unsafe_s"] is not None:
            ax.axvline(ev["unsafe_s"], color=style(model)[0], ls=":",
                       label=f"{model}: first unsafe step ({ev['unsafe_s']:.1f} s)")
        if ev["crash_s"] is not None and ev["crash_s"] <= t_max:
            ax.axvline(ev["crash_s"], color=style(model)[0], ls="-", lw=2, alpha=0.6,
                       label=f"{model}: crash ({ev['crash_s']:.1f} s)")
    ax.set_yscale("log")
    low = g.loc[g["p_le"] > 0, "p_le"].min()
    low = 1e-5 if not np.isfinite(low) else min(low / 3, 1e-5)
    ax.set_ylim(max(low, 1e-300), 1.5)  # nothing clipped
    ax.set_xlim(0, t_max)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("P(LE)")
    ax.set_title(f"The DBN's lateral evidence: ego {case['ego_kmh']:g} km/h, cut-in "
                 f"{case['cut_in_kmh']:g} km/h, lateral {case['lat_vel']:g} m/s, "
                 f"gap {case['long_dist']:g} m")
    ax.legend(fontsize=9, loc="lower right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


# ---- crash % by ego speed -----------------------------------------------------------------

def crash_by_speed_data(results: dict) -> pd.DataFrame:
    """Crash % per (protocol, model, ego speed) over all that speed's cases."""
    rows = [res.groupby(["model", "ego_kmh"], sort=False)["crash"].mean().mul(100)
            .rename("crash_pct").reset_index().assign(protocol=pr)
            for pr, res in results.items()]
    return pd.concat(rows, ignore_index=True)


def crash_by_speed(results: dict, path: Path) -> Path:
    plt = _plt()
    d = crash_by_speed_data(results)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharey=True, constrained_layout=True)
    dashes = ["-", "--", "-.", ":", (0, (5, 1, 1, 1))]
    for ax, protocol in zip(axes, results, strict=True):
        for k, model in enumerate(models_of(d)):
            g = d[(d["protocol"] == protocol) & (d["model"] == model)].sort_values("ego_kmh")
            colour, marker = style(model)
            for rng, part in g.groupby(g["ego_kmh"] >= 70):  # the two grids, not joined
                # each model its own dash and marker size: equal curves stay visible
                ax.plot(part["ego_kmh"], part["crash_pct"], marker=marker,
                        ms=max(3.0, 9 - 1.2 * k), mfc="none" if k % 2 else colour, mew=1.4,
                        ls=dashes[k % len(dashes)], lw=1.6, color=colour,
                        label=model if not rng else None)
        ax.axvline(65, color="grey", lw=0.8, ls=":")
        ax.text(0.98, 0.02, "low grid | high grid (not joined: other cut-in speeds)",
                transform=ax.transAxes, ha="right", fontsize=8, color="grey")
        ax.set_title(f"protocol {protocol}")
        ax.set_xlabel("ego speed (km/h)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("crash % (all cases of that ego speed)")
    axes[0].legend(fontsize=9)
    fig.suptitle("Crash % against ego speed, every model, both protocols (both grids)")
    return _save(fig, path)


# ---- crash severity: the impact-speed distribution -------------------------------------

def crash_severity_data(results: pd.DataFrame) -> dict:
    """``{(grid, model): impact speeds (km/h) of that model's crashes}`` (one protocol)."""
    hit = results[results["crash"]]
    return {(rng, model): hit.loc[(hit["speed_range"] == rng) & (hit["model"] == model),
                                  "impact_speed_kmh"].to_numpy()
            for rng in ("low", "high") for model in models_of(results)}


def crash_severity(results: pd.DataFrame, path: Path, protocol: str = "jrc") -> Path:
    plt = _plt()
    d = crash_severity_data(results)
    models = models_of(results)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), constrained_layout=True)
    for ax, rng in zip(axes, ("low", "high"), strict=True):
        data = [d[(rng, m)] for m in models]
        pos = np.arange(1, len(models) + 1)
        shown = [k for k, v in enumerate(data) if len(v)]
        box = ax.boxplot([data[k] for k in shown], positions=pos[shown], widths=0.6,
                         patch_artist=True, showfliers=True, medianprops={"color": "black"},
                         flierprops={"markersize": 2, "alpha": 0.4})
        for patch, k in zip(box["boxes"], shown, strict=True):
            patch.set_facecolor(style(models[k])[0])
            patch.set_alpha(0.55)
        means = [v.mean() if len(v) else np.nan for v in data]
        ax.plot(pos, means, "D", color="black", ms=5)
        ax.set_xticks(pos, [f"{m}\n{len(v):,} crashes" for m, v in zip(models, data,
                                                                         strict=True)],
                      fontsize=8)
        ax.set_title(f"{rng} grid")
        ax.set_ylabel("impact speed (km/h): relative speed at the first overlap")
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"Crash severity by model: impact-speed distribution of the crashes "
                 f"(protocol {protocol}; box: quartiles, whiskers 1.5 IQR, diamond: mean)")
    return _save(fig, path)


def warm_up() -> None:
    """Import what drawing needs (a figure worker, while the sweeps run)."""
    _plt()


def start_worker():
    """A second process for :func:`draw_all` (spawned: never a fork of a process running
    JAX), started early so that its imports overlap the sweeps; None on one core."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if (cores or 1) < 2:
        return None
    main = getattr(sys.modules.get("__main__"), "__file__", None)
    if main is not None and not os.path.exists(main):  # `python - < script`: spawn cannot
        return None
    import concurrent.futures
    import multiprocessing

    pool = concurrent.futures.ProcessPoolExecutor(
        1, mp_context=multiprocessing.get_context("spawn"))
    pool.submit(warm_up)
    return pool


def _rc() -> dict:
    """This process's matplotlib settings for a worker: none where it has not imported
    matplotlib (both then draw with the defaults), so that it need not import it first."""
    mpl = sys.modules.get("matplotlib")
    return {} if mpl is None else dict(_plt().rcParams)


def _with_rc(rc: dict, fn, *args):
    import matplotlib

    with matplotlib.rc_context(rc):
        return fn(*args)


WORKER_TIMEOUT_S = 600  # a job the second process has not finished by then is run here


def submit(jobs: dict, worker) -> dict:
    """Send ``jobs`` (``{name: (fn, *args)}``) to ``worker``: ``{name: future}`` of those
    it took (none without a worker, or from a broken pool); :func:`collect` gathers them."""
    there = {}
    for n, job in jobs.items() if worker is not None else ():
        try:
            there[n] = worker.submit(*job)
        except Exception:  # a broken pool: run here
            break
    return there


def collect(jobs: dict, there: dict) -> dict:
    """``{name: fn(*args)}`` for ``jobs``: those not in ``there`` run here (first), the
    others are the worker's results; a job that failed there is run here."""
    done = {name: job[0](*job[1:]) for name, job in jobs.items() if name not in there}
    for name, future in there.items():
        try:
            done[name] = future.result(timeout=WORKER_TIMEOUT_S)
        except Exception as e:  # run here instead: the same result
            warnings.warn(f"figure {name!r} is drawn here, the second process failed: "
                          f"{type(e).__name__}: {e}", RuntimeWarning, stacklevel=2)
            done[name] = jobs[name][0](*jobs[name][1:])
    return {name: done[name] for name in jobs}


def run_jobs(jobs: dict, worker, remote) -> dict:
    """``{name: fn(*args)}`` for ``jobs = {name: (fn, *args)}``, those named in ``remote``
    on ``worker`` (None: all here) while this process runs the rest; a job that fails
    there is run here."""
    return collect(jobs, submit({n: jobs[n] for n in remote}, worker))


# the report's figures in its order (sweep_jobs' and trace_jobs' names)
ORDER = ("ttc_maps", "all_crashes", "speed_profiles", "profiles", "p_le", "crash_by_speed",
         "crash_severity", "dbn_vs_cc")


def sweep_jobs(results: dict, out: Path, worker=None) -> dict:
    """The jobs of the figures that read the sweeps alone (``results``: protocol -> frame);
    with a worker, each runs with this process's matplotlib settings."""
    jrc = results["jrc"]
    jobs = {
        "ttc_maps": (ttc_maps, jrc, out / "fig_ttc_maps_110_10.png", *paper.TTC_MAP_PAIR),
        "all_crashes": (crash_points, jrc, out / "fig_crashes_90_10.png",
                        *paper.ALL_CRASHES_PAIR),
        "crash_by_speed": (crash_by_speed, results, out / "fig_crash_by_ego_speed.png"),
        "crash_severity": (crash_severity, jrc, out / "fig_crash_severity.png"),
        "dbn_vs_cc": (dbn_vs_cc, results, out / "fig_dbn_vs_cc_70_10.png",
                      *paper.DBN_VS_CC_PAIR),
    }
    if worker is not None:  # the worker draws with this process's matplotlib settings
        jobs = {n: (_with_rc, _rc(), *job) for n, job in jobs.items()}
    return jobs


def trace_jobs(runs, out: Path) -> dict:
    """The jobs of the figures that read the traces."""
    return {
        "speed_profiles": (speed_profiles, runs.speed_profiles, runs.speed_case,
                           out / "fig_speed_dbn_vs_cc_70_10.png"),
        "profiles": (profiles, runs.profiles, out / "fig_profiles_90_10.png",
                     paper.PROFILE_CASE),
        "p_le": (p_le, runs.profiles, out / "fig_p_le_90_10.png", paper.PROFILE_CASE),
    }


def start_sweep_figures(results: dict, out: Path, worker) -> dict:
    """Send the sweeps' figures to ``worker`` as soon as the sweeps are done, so that it
    draws them while this process runs the traces: :func:`draw_all`'s ``sent``."""
    return submit(sweep_jobs(results, out, worker), worker)


def draw_all(runs, out: Path, worker=None, sent: dict | None = None) -> dict:
    """Every figure of the report; returns ``{name: path}`` (and the 70/10 counts).

    With ``worker`` (:func:`start_worker`) the figures of the sweeps alone are drawn there
    (``sent``: those :func:`start_sweep_figures` sent while the traces ran; else the two
    most costly are sent now), while this process draws the rest (matplotlib is
    single-threaded). The PNGs are the same either way; a figure the worker cannot draw
    (a model registered in this process only) is drawn here."""
    jobs = {**sweep_jobs(runs.results, out, worker), **trace_jobs(runs, out)}
    if sent is None:
        sent = submit({n: jobs[n] for n in ("ttc_maps", "all_crashes")}, worker)
    drawn = collect({n: jobs[n] for n in ORDER}, sent)
    figs = {name: drawn[name] for name in ORDER}
    figs["dbn_vs_cc"], figs["dbn_vs_cc_counts"] = drawn["dbn_vs_cc"]
    return figs
