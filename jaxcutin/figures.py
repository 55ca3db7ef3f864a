"""The paper's figures (matplotlib, PNG), drawn from the frames of :mod:`jaxcutin.reproduce`.

Each figure has a ``*_data`` function that returns exactly what is drawn, so the
tests can check the data behind every figure (for example that the crash crosses
are the crash cases), and a drawing function that writes the PNG atomically.
"""

from __future__ import annotations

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

def ttc_map_data(results: pd.DataFrame, ego: float, cut: float) -> dict:
    """Per model: ``(minTTC matrix lat_vel x long_dist with NaN at crashes, crash cases)``."""
    out = {}
    for model in models_of(results):
        g = pair(results, ego, cut, model)
        ttc = g.assign(ttc=g["min_ttc"].where(~g["crash"])).pivot_table(
            index="lat_vel", columns="long_dist", values="ttc", dropna=False)
        out[model] = (ttc, g.loc[g["crash"], ["long_dist", "lat_vel"]].reset_index(drop=True))
    return out


def ttc_maps(results: pd.DataFrame, path: Path, ego: float, cut: float) -> Path:
    plt = _plt()
    data = ttc_map_data(results, ego, cut)
    nrow = -(-len(data) // 3)
    fig, axes = plt.subplots(nrow, 3, figsize=(15, 4.1 * nrow), squeeze=False,
                             constrained_layout=True)
    image = None
    for ax, (model, (ttc, crashes)) in zip(axes.flat, data.items(), strict=False):
        x, y = ttc.columns.to_numpy(), ttc.index.to_numpy()
        image = ax.pcolormesh(x, y, ttc.to_numpy(), cmap="RdYlGn", vmin=0, vmax=4,
                              shading="nearest")
        ax.scatter(crashes["long_dist"], crashes["lat_vel"], marker="x", s=14, c="black",
                   linewidths=0.9)
        ax.set_title(f"{model}: {len(crashes)} crashes", fontsize=11)
        ax.set_xlabel("initial distance (m)")
        ax.set_ylabel("lateral speed (m/s)")
    for ax in list(axes.flat)[len(data):]:
        ax.set_visible(False)
    fig.colorbar(image, ax=axes, shrink=0.7, label="minTTC (s); x: crash")
    fig.suptitle(f"minTTC and crashes (x) at ego {ego:g} km/h, cut-in {cut:g} km/h "
                 "(protocol jrc)", fontsize=13)
    return _save(fig, path)


# ---- all models' crashes in one plot ------------------------------------------------------

def crash_points_data(results: pd.DataFrame, ego: float, cut: float) -> dict:
    """Per model: its crash cases ``(long_dist, lat_vel)``."""
    return {m: pair(results, ego, cut, m).loc[
        lambda g: g["crash"], ["long_dist", "lat_vel"]].reset_index(drop=True)
        for m in models_of(results)}


def crash_points(results: pd.DataFrame, path: Path, ego: float, cut: float) -> Path:
    plt = _plt()
    data = crash_points_data(results, ego, cut)
    fig, ax = plt.subplots(figsize=(13, 6.5), constrained_layout=True)
    step_x = np.diff(np.unique(results["long_dist"]))[0]
    for k, (model, pts) in enumerate(data.items()):
        dx = (k - (len(data) - 1) / 2) * step_x / (len(data) + 1)  # side by side in a cell
        colour, marker = style(model)
        ax.scatter(pts["long_dist"] + dx, pts["lat_vel"], marker=marker, s=16,
                   c=colour, label=f"{model} ({len(pts)} crashes)",
                   linewidths=0.8 if marker == "x" else 0)
    ax.set_xlabel("initial distance (m)")
    ax.set_ylabel("lateral speed (m/s)")
    ax.set_title(f"Crashes of every model at ego {ego:g} km/h, cut-in {cut:g} km/h "
                 "(protocol jrc)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=9)
    ax.grid(alpha=0.3)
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

    cmap = ListedColormap(["#f2f2f2", "#7f7f7f", "#2ca02c", "#d62728"])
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
        handles = [plt.Rectangle((0, 0), 1, 1, color=cmap(i)) for i in range(4)]
        ax.legend(handles, [f"{c} ({counts[c]})" for c in CATEGORIES], loc="upper right",
                  fontsize=9, framealpha=0.9)
        ax.set_xlabel("initial distance (m)")
        ax.set_title(f"protocol {protocol}")
    np.atleast_1d(axes)[0].set_ylabel("lateral speed (m/s)")
    fig.suptitle(f"DBN against CC_human_driver at ego {ego:g} km/h, cut-in {cut:g} km/h")
    return _save(fig, path), {"added": counts_jrc["added by the DBN"],
                              "avoided": counts_jrc["avoided by the DBN"]}


# ---- profiles -----------------------------------------------------------------------------

def speed_profiles(steps: pd.DataFrame, case: dict, path: Path) -> Path:
    """Ego speed of CC_human_driver and the DBN: ``jrc`` solid (where the case ends, the
    line ends), ``full`` dashed."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4.8), constrained_layout=True)
    for protocol, ls in (("full", "--"), ("jrc", "-")):
        for model in ("CC_human_driver", "DBN"):
            g = steps[(steps["model"] == model) & (steps["protocol"] == protocol)
                      & steps["active"]]
            crash = "crash" if g["crash_after"].any() else "no crash"
            ax.plot(g["time_s"], g["ego_v_mps"] * 3.6, color=style(model)[0], ls=ls,
                    lw=2 if protocol == "jrc" else 1.2,
                    label=f"{model}, {protocol}: {crash}, {g['time_s'].iloc[-1]:.1f} s run")
            unsafe = g[~g["safe"]]
            if not unsafe.empty and protocol == "full":
                ax.axvline(unsafe["time_s"].iloc[0], color=style(model)[0], ls=":", lw=1)
    ax.axhline(case["cut_in_kmh"], color="tab:orange", ls="-.", lw=1, label="cut-in speed")
    ax.set_xlim(0, 10)
    ax.set_xlabel("time (s); dotted: first unsafe step (full)")
    ax.set_ylabel("ego speed (km/h)")
    ax.set_title(f"ego {case['ego_kmh']:g} km/h, cut-in {case['cut_in_kmh']:g} km/h, gap "
                 f"{case['long_dist']:g} m, lateral {case['lat_vel']:g} m/s")
    ax.legend(fontsize=9, loc="center right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def profiles(steps: pd.DataFrame, path: Path, case: dict, t_max: float = 8.0) -> Path:
    """Speed, deceleration and jerk of every model over time (first ``t_max`` seconds)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True, constrained_layout=True)
    cols = [("ego_v_mps", 3.6, "speed (km/h)"), ("decel_mps2", 1.0, "deceleration (m/s²)"),
            ("jerk_mps3", 1.0, "jerk (m/s³)")]
    for model in models_of(steps):
        g = steps[(steps["model"] == model) & steps["active"] & (steps["time_s"] <= t_max)]
        crash = " (crash)" if g["crash_after"].any() else ""
        for ax, (col, scale, _) in zip(axes, cols, strict=True):
            ax.plot(g["time_s"], g[col] * scale, color=style(model)[0], lw=1.2,
                    label=model + crash)
    for ax, (_, _, label) in zip(axes, cols, strict=True):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=9, ncol=3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"ego {case['ego_kmh']:g} km/h, cut-in {case['cut_in_kmh']:g} km/h, "
                 f"lateral {case['lat_vel']:g} m/s, gap {case['long_dist']:g} m")
    return _save(fig, path)


def p_le(steps: pd.DataFrame, path: Path, case: dict, t_max: float = 8.0) -> Path:
    plt = _plt()
    threshold = dbn.DBNParams().threshold
    g = steps[(steps["model"] == "DBN") & (steps["time_s"] <= t_max)]
    fig, ax = plt.subplots(figsize=(10, 4.2), constrained_layout=True)
    ax.plot(g["time_s"], g["p_le"], color="black", label="P(LE | evidence so far)")
    ax.axhline(threshold, color="tab:orange", ls="--", label=f"threshold {threshold:g}")
    for model in ("DBN", "CC_human_driver"):
        m = steps[(steps["model"] == model) & steps["active"] & ~steps["safe"]]
        if not m.empty:
            ax.axvline(m["time_s"].iloc[0], color=style(model)[0], ls=":",
                       label=f"{model}: first unsafe step")
    ax.set_yscale("log")
    ax.set_ylim(1e-5, 1.5)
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
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), sharey=True, constrained_layout=True)
    for ax, protocol in zip(axes, results, strict=True):
        for model in models_of(d):
            g = d[(d["protocol"] == protocol) & (d["model"] == model)].sort_values("ego_kmh")
            colour, marker = style(model)
            for rng, part in g.groupby(g["ego_kmh"] >= 70):  # the two grids, not joined
                ax.plot(part["ego_kmh"], part["crash_pct"], marker=marker,
                        color=colour, label=model if not rng else None)
        ax.axvline(65, color="grey", lw=0.8, ls=":")
        ax.text(0.98, 0.02, "low grid | high grid (not joined: other cut-in speeds)",
                transform=ax.transAxes, ha="right", fontsize=8, color="grey")
        ax.set_title(f"protocol {protocol}")
        ax.set_xlabel("ego speed (km/h)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("crash % (all cases of that ego speed)")
    axes[0].legend(fontsize=9)
    return _save(fig, path)


def draw_all(runs, out: Path) -> dict:
    """Every figure of the report; returns ``{name: path}`` (and the 70/10 counts)."""
    jrc = runs.results["jrc"]
    figs = {
        "ttc_maps": ttc_maps(jrc, out / "fig_ttc_maps_110_10.png", *paper.TTC_MAP_PAIR),
        "all_crashes": crash_points(jrc, out / "fig_crashes_90_10.png", *paper.ALL_CRASHES_PAIR),
        "speed_profiles": speed_profiles(runs.speed_profiles, runs.speed_case,
                                         out / "fig_speed_dbn_vs_cc_70_10.png"),
        "profiles": profiles(runs.profiles, out / "fig_profiles_90_10.png", paper.PROFILE_CASE),
        "p_le": p_le(runs.profiles, out / "fig_p_le_90_10.png", paper.PROFILE_CASE),
        "crash_by_speed": crash_by_speed(runs.results, out / "fig_crash_by_ego_speed.png"),
    }
    figs["dbn_vs_cc"], figs["dbn_vs_cc_counts"] = dbn_vs_cc(
        runs.results, out / "fig_dbn_vs_cc_70_10.png", *paper.DBN_VS_CC_PAIR)
    return figs
