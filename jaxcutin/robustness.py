"""Robustness curves: crash rates, unneeded braking and braking strength under imperfect
perception, by noise or latency level, with intervals (``jaxcutin robustness``).

At each level of one kind (``pos``: position noise sigma, m; ``speed``: speed noise
sigma, m/s; ``latency``: seconds) every model runs every case of the grids ``draws``
times (:mod:`jaxcutin.perception`; paired: in a case and draw all models perceive the
same trajectory, and levels of one kind share their normal draws). Per model and level:

* ``crash_pct`` with its 95 % Wilson interval (``ci_low``, ``ci_high``), the draws of a
  case one cluster (:func:`jaxcutin.stats.wilson_clustered`): the crash probability of
  a grid case drawn at random, under this perception;
* ``unneeded_braking_pct``: of the cases that the same model's noiseless run finishes
  without an unsafe step, the share of case-draws in which the noisy run has one (braking
  at a shadow: noise can lower a crash rate this way, so the two are read together);
* ``mean_peak_decel_mps2``: the mean of the cases' peak deceleration;
* the DBN's filter restarts per case-draw (``le_restarts``).

``robustness_vs_cc.csv``: each model's crash rate minus CC_human_driver's at the same
level, with a paired interval: a t interval (cases - 1 degrees of freedom) on the
per-case-draw differences, its standard error clustered by case
(:func:`jaxcutin.stats.paired_difference`), and
beside it the half-width two independent samples of the same rates would give.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from . import api, checks, engine, io, stats
from . import models as model_registry
from . import perception as percep
from .perception import LATENCY_MODES, MAX_LATENCY_S, MAX_SIGMA, Perception
from .progress import progress_bar

KINDS = {"pos": ("pos_sigma_m", "position noise sigma, m", MAX_SIGMA),
         "speed": ("speed_sigma_mps", "speed noise sigma, m/s", MAX_SIGMA),
         "latency": ("latency_s", "latency, s", MAX_LATENCY_S)}
REFERENCE = "CC_human_driver"  # the baseline of the paired differences
KEYS = ["speed_range", "ego_kmh", "cut_in_kmh", "long_dist", "lat_vel"]
COLUMNS = ["model", "protocol", "speed_range", "kind", "level", "draws", "cases", "crashes",
           "crash_pct", "ci_low", "ci_high", "unneeded_braking_pct", "mean_peak_decel_mps2",
           "le_restarts"]


def check_args(kind: str, levels: Sequence[float], draws: int, latency_mode: str,
               flags: Mapping | None = None) -> list[float]:
    """The levels, sorted, or ``ValueError`` naming the argument (or the user's flag)."""
    flags = flags or {}

    def name(x):
        return flags.get(x, x)

    if kind not in KINDS:
        raise ValueError(f"{name('kind')} must be one of {', '.join(KINDS)}; got {kind!r}")
    hi = KINDS[kind][2]
    try:
        values = [float(v) for v in levels]
    except (TypeError, ValueError):
        raise ValueError(f"{name('levels')} must be numbers in [0, {hi:g}]; got "
                         f"{levels!r}") from None
    if not values:
        raise ValueError(f"{name('levels')} must give at least one level")
    bad = [v for v in values if not 0 <= v <= hi]
    if bad:
        raise ValueError(f"{name('levels')} must be in [0, {hi:g}] ({KINDS[kind][1]}); got "
                         f"{bad[0]!r}")
    if len(set(values)) != len(values):
        raise ValueError(f"{name('levels')} repeats a level: {values}")
    checks.draws(draws, name("draws"))
    if latency_mode not in LATENCY_MODES:
        raise ValueError(f"{name('latency_mode')} must be one of {', '.join(LATENCY_MODES)}; "
                         f"got {latency_mode!r}")
    if kind != "latency" and latency_mode != "constant":
        raise ValueError(f"{name('latency_mode')} is for {name('kind')} latency; got "
                         f"{name('kind')} {kind}")
    return sorted(values)


def latency_notes(kind: str, levels: Sequence[float], latency_mode: str = "constant"
                  ) -> list[str]:
    """Lines on constant latency levels that are not whole steps: what each became
    (:func:`jaxcutin.perception.latency_steps`, half up) and, louder, levels that collapse
    onto the same number of steps (the same run twice under two labels)."""
    if kind != "latency" or latency_mode != "constant":
        return []
    notes = [n for v in levels if (n := percep.latency_note(perception_at(kind, v)))]
    by: dict[int, list[float]] = {}
    for v in levels:
        by.setdefault(percep.latency_steps(v), []).append(v)
    for d, same in by.items():
        if len(same) > 1:
            notes.append(f"warning: latency levels {', '.join(f'{v:g}' for v in same)} s all "
                         f"run as {d} step{'s' if d != 1 else ''} ({d / percep.FREQ_HZ:g} s) "
                         "at 10 Hz: their rows are the same run (levels a step, 0.1 s, "
                         "apart differ)")
    return notes


def perception_at(kind: str, level: float, latency_mode: str = "constant") -> Perception:
    return Perception(**{KINDS[kind][0]: float(level)}, latency_mode=latency_mode)


def robustness(kind: str, levels: Sequence[float], draws: int = 3, speed_range: str = "all",
               models=None, seed: int = 0, protocol: str = "jrc",
               latency_mode: str = "constant", params: Mapping | None = None,
               progress: Callable[[str], None] | None = None, bar: bool | None = None):
    """``(curve, versus_cc)`` frames (module docstring); ``protocol``: jrc, full or both."""
    levels = check_args(kind, levels, draws, latency_mode)
    protocols = ("jrc", "full") if protocol == "both" else (api.check_protocol(protocol),)
    names = api.scenario_models("cut_in", models)
    if REFERENCE not in names:  # the reference of the paired differences runs too
        names = [*names, REFERENCE]
    all_params = api.check_params(names, params)
    checks.seed(seed)
    say = progress or (lambda s: None)
    for note in latency_notes(kind, levels, latency_mode):
        if progress is None and note.startswith("warning"):
            import warnings

            warnings.warn(note, stacklevel=2)
        say(note)
    tq = progress_bar(len(protocols) * len(levels), "level", f"robustness {kind}", bar)
    t0 = time.perf_counter()
    made = {m: engine.PROGRAMS[m] for m in names}
    # the exact run, with a perception run's columns (the DBN's restarts included)
    # (the crash-only scenario throughout: the curves read no severity measure); a model
    # that never ends a case early runs once for both protocols (api.sweeps)
    exact = api.sweeps(models=names, speed_range=speed_range, params=all_params,
                       protocols=protocols, perception=Perception(), measures=False)
    calm = {proto: exact[proto].set_index(["model", *KEYS])["first_unsafe_s"].isna()
            for proto in protocols}
    curve, versus = {proto: [] for proto in protocols}, {proto: [] for proto in protocols}
    for level in levels:
        p = perception_at(kind, level, latency_mode)
        k = draws if p.random() else 1  # level 0, constant latency: no draw differs
        runs = exact if not p.active else api.sweeps(
            models=names, speed_range=speed_range, params=all_params, protocols=protocols,
            perception=p, draws=k, seed=seed, measures=False)
        for proto in protocols:
            res = runs[proto]
            curve[proto].append(_curve(res, calm[proto], proto, kind, level, k).assign(
                speed_range=speed_range))
            versus[proto].append(_versus(res, proto, kind, level))
            if tq is not None:
                tq.update(1)
            say(f"{proto} {kind} {level:g}: {k} draw(s) of {len(res) // len(names) // k:,} "
                f"cases x {len(names)} models ({time.perf_counter() - t0:.0f} s so far)")
    if tq is not None:
        tq.close()
    # the exact run's program and the noisy draws' (the protocol is a per-case value, so
    # both share them; the levels of a kind share theirs)
    say("programs made (compiled, or read from the cache): " + ", ".join(
        f"{m} {engine.PROGRAMS[m] - k}" for m, k in made.items()))
    return (pd.concat([c for proto in protocols for c in curve[proto]],
                      ignore_index=True)[COLUMNS],
            pd.concat([v for proto in protocols for v in versus[proto]], ignore_index=True))


def _curve(res, calm, proto, kind, level, draws) -> pd.DataFrame:
    rows = []
    table = stats.wilson_table(res, "model", cluster=KEYS)  # the draws of a case: a cluster
    for (model, g), t in zip(res.groupby("model", sort=False), table.itertuples(), strict=True):
        n, crashes, lo, hi = t.cases, t.crashes, t.ci_low, t.ci_high
        was_calm = calm.loc[model].reindex(pd.MultiIndex.from_frame(g[KEYS])).to_numpy()
        braked = g["first_unsafe_s"].notna().to_numpy()
        unneeded = 100 * braked[was_calm].mean() if was_calm.any() else np.nan
        rows.append({"model": model, "protocol": proto, "kind": kind, "level": level,
                     "draws": draws, "cases": n, "crashes": crashes,
                     "crash_pct": 100 * crashes / n, "ci_low": 100 * lo, "ci_high": 100 * hi,
                     "unneeded_braking_pct": unneeded,
                     "mean_peak_decel_mps2": float(g["peak_decel_mps2"].mean()),
                     "le_restarts": (float(g["le_restarts"].mean())
                                     if "le_restarts" in g and g["le_restarts"].notna().any()
                                     else np.nan)})
    return pd.DataFrame(rows)


def _versus(res, proto, kind, level) -> pd.DataFrame:
    keyed = res.set_index(["model", "draw", *KEYS])["crash"].astype(float)
    if REFERENCE not in res["model"].unique():
        return pd.DataFrame()
    ref = keyed.loc[REFERENCE]
    cluster = ref.index.to_frame(index=False).groupby(KEYS, sort=False).ngroup().to_numpy()
    rows = []
    for model in res["model"].unique():
        if model == REFERENCE:
            continue
        mine = keyed.loc[model].reindex(ref.index).to_numpy()
        m, lo, hi, alone = stats.paired_difference(mine, ref.to_numpy(), cluster)
        rows.append({"model": model, "protocol": proto, "kind": kind, "level": level,
                     "versus": REFERENCE, "diff_pct": 100 * m, "diff_low": 100 * lo,
                     "diff_high": 100 * hi, "unpaired_half_width_pct": 100 * alone})
    return pd.DataFrame(rows)


def plot(curve: pd.DataFrame, versus: pd.DataFrame, path: Path) -> Path:
    """Crash %, unneeded braking %, mean peak deceleration and the crash-rate difference to
    CC_human_driver against the level, one line per model (both protocols: dashed full)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kind = curve["kind"].iloc[0]
    fig, grid_axes = plt.subplots(2, 2, figsize=(13, 9.5), constrained_layout=True)
    axes = grid_axes.ravel()
    panels = [("crash_pct", "crash %", "ci_low", "ci_high"),
              ("unneeded_braking_pct", "unneeded braking %", None, None),
              ("mean_peak_decel_mps2", "mean peak deceleration, m/s²", None, None)]
    styles = {"jrc": "-", "full": "--"}
    for model, g in curve.groupby("model", sort=False):
        m = model_registry.get(model)
        for proto, h in g.groupby("protocol", sort=False):
            label = model if curve["protocol"].nunique() == 1 else f"{model} ({proto})"
            for ax, (col, _, lo, hi) in zip(axes, panels, strict=False):
                err = None if lo is None else [h[col] - h[lo], h[hi] - h[col]]
                ax.errorbar(h["level"], h[col], yerr=err, color=m.colour, marker=m.marker,
                            ls=styles[proto], capsize=3, label=label)
    for ax, (_, ylabel, _, _) in zip(axes, panels, strict=False):
        ax.set_xlabel(KINDS[kind][1])
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    ax = axes[3]
    if not versus.empty:
        for model, g in versus.groupby("model", sort=False):
            m = model_registry.get(model)
            for proto, h in g.groupby("protocol", sort=False):
                ax.errorbar(h["level"], h["diff_pct"],
                            yerr=[h["diff_pct"] - h["diff_low"], h["diff_high"] - h["diff_pct"]],
                            color=m.colour, marker=m.marker, ls=styles[proto], capsize=3)
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel(KINDS[kind][1])
    ax.set_ylabel(f"crash % minus {REFERENCE}'s (paired 95 %)")
    ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 5),
               fontsize=9)
    draws = int(curve["draws"].max())
    grid = {"all": "both grids'", "low": "the low grid's", "high": "the high grid's"}
    fig.suptitle(f"Robustness to {KINDS[kind][1]}: "
                 f"{grid.get(curve['speed_range'].iloc[0], 'the')} cases x "
                 f"{draws} draw{'s' if draws > 1 else ''} per level, 95 % intervals\n(level 0"
                 f"{' and every level of a constant latency' if draws == 1 else ''}: one "
                 "draw, as no draw differs)"
                 + ("; dashed: protocol full" if curve["protocol"].nunique() > 1 else ""))
    path = Path(path)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def write(curve: pd.DataFrame, versus: pd.DataFrame, out: Path) -> list[Path]:
    out = Path(out)
    return [io.write_csv_atomic(curve, out / "robustness.csv"),
            io.write_csv_atomic(versus, out / "robustness_vs_cc.csv"),
            plot(curve, versus, out / "robustness.png")]
