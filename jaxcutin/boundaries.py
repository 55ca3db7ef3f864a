"""Crash boundaries: every interval of initial gap in which a cut-in case crashes.

For each (model, protocol, ego speed, cut-in speed, lateral speed) line, the crash
outcome is a function of the initial gap ``long_dist``. :func:`boundary` finds every
interval of gap in which it is a crash, each end to within ``tol`` metres:

1. a coarse scan: every line at gaps ``COARSE_STEP_M`` (0.25 m) apart, all lines of a
   model in one batched sweep;
2. bisection of every sign change between neighbouring coarse gaps, all of them at
   once: one batched sweep per halving (about 5 for 1 cm), the same batch size every
   time, so one compiled program;
3. the crash type at each interval's middle (one more batch).

An interval's reported ends are crash cases within ``tol`` of the last no-crash
case (or the range's end, where the crash reaches it). An interval narrower than the
coarse step, or a gap in one, could fall between two coarse gaps and be missed: the
coarse step is not a proof. The tests compare every end with a sweep every 1 cm on
lines of every model (no difference outside ``tol`` of an end), and ``coarse_step``
can be made finer.

Nothing here changes a number: every outcome is the engine's, as :func:`jaxcutin.sweep`
gives it.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable, Sequence

import numpy as np
import pandas as pd

from . import api
from .scenarios import cut_in

COARSE_STEP_M = 0.25
COLUMNS = ("model", "protocol", "ego_kmh", "cut_in_kmh", "lat_vel", "crash_from_m",
           "crash_to_m", "crash_from_ttc_s", "crash_to_ttc_s", "crash_type", "narrow")


def grid_pairs() -> list[tuple[float, float]]:
    """The grids' 28 (ego, cut-in) pairs, in km/h, low grid first."""
    frame = api.case_frame("all")
    pairs = frame[["ego_kmh", "cut_in_kmh"]].drop_duplicates()
    return [(float(e), float(c)) for e, c in pairs.itertuples(index=False)]


TOL_MIN_M = 1e-6  # below this, halving a gap near 100 m stops at float64's spacing
MAX_LAT_VELS = 2_000
MAX_COARSE_CASES = 20_000_000  # lines x coarse gaps of one batched sweep (memory)


def check_args(pairs, lat_vels, gap, tol, coarse_step=COARSE_STEP_M) -> None:
    """Raise ``ValueError`` naming the argument and its allowed range."""
    if not len(pairs):
        raise ValueError("pairs must hold at least one (ego_kmh, cut_in_kmh) pair")
    lo_e, hi_e = cut_in.RANGES["ego_kmh"][:2]
    for ego, cut in pairs:
        if not (np.isfinite(ego) and lo_e <= ego <= hi_e):
            raise ValueError(f"pair ego speed must be in [{lo_e:g}, {hi_e:g}] km/h; got {ego:g}")
        if not (np.isfinite(cut) and 0 <= cut < ego):
            raise ValueError("pair cut-in speed must be in [0, ego speed) km/h (the cut-in "
                             f"car is the slower one); got {ego:g}/{cut:g}")
    lat = np.asarray(lat_vels, dtype=np.float64)
    lo_l, hi_l = cut_in.RANGES["lat_vel"][:2]
    if lat.size == 0:
        raise ValueError("lat_vel must hold at least one lateral speed")
    if lat.size > MAX_LAT_VELS:
        raise ValueError(f"lat_vel must hold at most {MAX_LAT_VELS:,} lateral speeds; got "
                         f"{lat.size:,} (a larger step)")
    if not (np.isfinite(lat).all() and (lat >= lo_l).all() and (lat <= hi_l).all()):
        bad = lat[~(np.isfinite(lat) & (lat >= lo_l) & (lat <= hi_l))][0]
        raise ValueError(f"lat_vel must be in [{lo_l:g}, {hi_l:g}] m/s; got {bad:g}")
    g0, g1 = (float(x) for x in gap)
    lo_g, hi_g = cut_in.RANGES["long_dist"][:2]
    if not (np.isfinite(g0) and np.isfinite(g1) and lo_g <= g0 < g1 <= hi_g):
        raise ValueError(f"gap must be a range start < stop within [{lo_g:g}, {hi_g:g}] m; "
                         f"got {g0:g}:{g1:g}")
    if not (np.isfinite(tol) and tol >= TOL_MIN_M):
        raise ValueError(f"tol must be >= {TOL_MIN_M:g} m; got {tol!r}")
    if not (np.isfinite(coarse_step) and coarse_step > 0):
        raise ValueError(f"gap step (the coarse scan's) must be > 0 m; got {coarse_step!r}")
    n = len(set(map(tuple, pairs))) * np.unique(lat).size * ((g1 - g0) / coarse_step + 1)
    if n > MAX_COARSE_CASES:
        raise ValueError(f"gap step {coarse_step:g} m gives {n:,.0f} cases a model in the "
                         f"coarse scan, more than {MAX_COARSE_CASES:,}: a larger gap step, "
                         "fewer lateral speeds or pairs")


def parse_range(text: str, flag: str, default_step: float | None = None):
    """``start:stop[:step]`` (stop included), or one number: ``(start, stop, step)`` with
    ``default_step`` where no step is given; errors name ``flag``."""
    parts = text.split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{flag} must be start:stop[:step] in numbers; got {text!r}") from None
    if len(values) == 1 and default_step is not None:
        values = [values[0], values[0]]
    if len(values) not in (2, 3):
        raise ValueError(f"{flag} must be start:stop[:step]; got {text!r}")
    start, stop = values[:2]
    if not (np.isfinite(start) and np.isfinite(stop)) or stop < start:
        raise ValueError(f"{flag}: the range {text!r} is inverted or not finite (start must "
                         "be <= stop)")
    step = values[2] if len(values) == 3 else default_step
    if step is not None and not (np.isfinite(step) and step > 0):
        raise ValueError(f"{flag}: the step must be > 0; got {text!r}")
    return start, stop, step


def values(start: float, stop: float, step: float) -> np.ndarray:
    """``start, start + step, ...`` up to ``stop`` included (rounded to 10 decimals)."""
    n = int(np.floor((stop - start) / step + 1e-9)) + 1
    return np.round(start + step * np.arange(n), 10)


def _outcomes(model: str, frame: pd.DataFrame, params, protocol: str, dtype: str,
              size: int = 0) -> dict:
    """Crash and type of each case; run padded to ``size`` cases, so that batches of
    different sizes share one compiled program."""
    execute, _ = api.prepare("cut_in", model, frame, params, dtype, protocol, min_cases=size,
                             measures=False)  # reads the crash and its type only
    out = execute()
    return {"crash": np.asarray(out["crash"]), "crash_type": np.asarray(out["crash_type"])}


def _batch(n: int) -> int:
    """The padded size of a refinement batch: a multiple of 1,024 cases."""
    return max(1024, -(-n // 1024) * 1024)


def line_cases(lines: pd.DataFrame, idx: np.ndarray, gaps: np.ndarray) -> pd.DataFrame:
    """The cut-in cases of lines ``idx`` (rows of ``lines``: ego and cut-in speed, lateral
    speed) at gaps ``gaps``."""
    sel = lines.iloc[idx]
    return pd.DataFrame({"ego_kmh": sel["ego_kmh"].to_numpy(),
                         "cut_in_kmh": sel["cut_in_kmh"].to_numpy(),
                         "long_dist": np.asarray(gaps, dtype=np.float64),
                         "lat_vel": sel["lat_vel"].to_numpy()})


def bisect_changes(crash_of: Callable, line: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                   lo_crash: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Bisect every bracket ``(lo, hi)`` of gap whose ends differ in crash (``lo_crash``:
    the outcome at ``lo``), all at once, until each is at most ``tol`` wide (or float64's
    spacing leaves nothing to halve): ``crash_of(line, gaps)`` runs one batch, ``line``
    naming each bracket's line. Returns the final ``(lo, hi)``; ``lo`` keeps the outcome
    ``lo_crash``, ``hi`` the other."""
    lo, hi = lo.copy(), hi.copy()
    while line.size and (hi - lo).max() > tol:
        mid = (lo + hi) / 2
        if ((mid == lo) | (mid == hi)).all():  # float64's spacing: nothing to halve
            break
        same = crash_of(line, mid) == lo_crash
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    return lo, hi


def boundary(pairs: Sequence[tuple[float, float]] | str = "grid",
             lat_vels: Iterable[float] = np.round(np.arange(0.1, 2.0001, 0.1), 10),
             gap: tuple[float, float] = (1.0, 130.0), tol: float = 0.01,
             models: Iterable[str] | str | None = None, protocol: str = "jrc",
             params=None, dtype: str = "float64",
             progress: Callable[[str], None] | None = None,
             coarse_step: float = COARSE_STEP_M) -> pd.DataFrame:
    """Every crash interval of initial gap per (model, protocol, pair, lateral speed).

    ``pairs``: (ego, cut-in) speeds in km/h, or ``"grid"`` for the grids' 28 pairs;
    ``lat_vels`` in m/s; ``gap`` the range scanned (m, both ends included); ``tol``
    the largest error of an end (m); ``protocol`` ``"jrc"``, ``"full"`` or ``"both"``.
    One row per interval (columns :data:`COLUMNS`), a line without a crash once with
    empty ends; TTC ends are the gap over the speed difference. ``df.attrs`` holds the
    coarse step, the number of sweeps and cases run, and the seconds taken.
    """
    pairs = grid_pairs() if isinstance(pairs, str) and pairs == "grid" else list(pairs)
    lat = np.asarray(list(lat_vels), dtype=np.float64)
    check_args(pairs, lat, gap, tol, coarse_step)
    pairs = list(dict.fromkeys((float(e), float(c)) for e, c in pairs))  # each line once
    lat = np.unique(lat)
    names = api.scenario_models("cut_in", models)
    protocols = list(api.PROTOCOLS) if protocol == "both" else [api.check_protocol(protocol)]
    api.check_dtype(dtype)
    all_params = api.check_params(names, params)
    g0, g1 = (float(x) for x in gap)
    n_coarse = int(np.ceil((g1 - g0) / coarse_step - 1e-9)) + 1
    gaps = np.linspace(g0, g1, n_coarse)  # both ends included, step <= coarse_step
    lines = pd.DataFrame([(e, c, v) for (e, c), v in itertools.product(pairs, lat)],
                         columns=["ego_kmh", "cut_in_kmh", "lat_vel"])
    n_lines = len(lines)
    t0 = time.perf_counter()
    rows, sweeps, cases_run = [], 0, 0
    for name, proto in itertools.product(names, protocols):
        if proto != protocols[0] and not api.reads_protocol(name):
            # the same crashes under every protocol: the first protocol's rows, relabelled
            rows += [dict(r, protocol=proto) for r in rows
                     if r["model"] == name and r["protocol"] == protocols[0]]
            if progress:
                progress(f"{name}, {proto}: the intervals of {protocols[0]} ({name} never "
                         "ends a case early)")
            continue
        p = all_params[name]
        li = np.repeat(np.arange(n_lines), n_coarse)
        coarse = _outcomes(name, line_cases(lines, li, np.tile(gaps, n_lines)), p, proto, dtype)
        crash = coarse["crash"].reshape(n_lines, n_coarse)
        sweeps, cases_run = sweeps + 1, cases_run + li.size
        # every sign change between neighbouring coarse gaps, bisected together
        line, i = np.nonzero(crash[:, 1:] != crash[:, :-1])
        lo, hi = gaps[i].copy(), gaps[i + 1].copy()
        lo_crash = crash[line, i]
        size = _batch(max(line.size, int(crash.any(axis=1).sum() + line.size)))

        def crash_of(idx, mid, name=name, p=p, proto=proto, size=size):
            nonlocal sweeps, cases_run
            sweeps, cases_run = sweeps + 1, cases_run + idx.size
            return _outcomes(name, line_cases(lines, idx, mid), p, proto, dtype, size)["crash"]

        lo, hi = bisect_changes(crash_of, line, lo, hi, lo_crash, tol)
        # the crash side of each change: its first crash gap (no crash -> crash) or last
        end = np.where(lo_crash, lo, hi)
        ivals = _intervals(crash, gaps, line, i, lo_crash, end)
        mids = np.array([(a + b) / 2 for _, a, b in ivals])
        kinds = (_outcomes(name, line_cases(lines, np.array([k for k, _, _ in ivals]), mids),
                           p, proto, dtype, size)["crash_type"] if ivals else np.array([]))
        if ivals:
            sweeps, cases_run = sweeps + 1, cases_run + len(ivals)
        found = set()
        for (k, a, b), kind in zip(ivals, kinds, strict=True):
            found.add(k)
            rows.append(_row(name, proto, lines.iloc[k], a, b, int(kind)))
        for k in sorted(set(range(n_lines)) - found):
            rows.append(_row(name, proto, lines.iloc[k], np.nan, np.nan, 0))
        if progress:
            progress(f"{name}, {proto}: {n_lines} lines, {len(ivals)} crash intervals "
                     f"({time.perf_counter() - t0:.1f} s)")
    df = pd.DataFrame(rows, columns=list(COLUMNS))
    step = float(gaps[1] - gaps[0]) if n_coarse > 1 else 0.0
    df["narrow"] = narrow(df, step, (g0, g1))
    df = df.sort_values(["model", "protocol", "ego_kmh", "cut_in_kmh", "lat_vel",
                         "crash_from_m"], kind="stable", key=_model_order(names))
    df = df.reset_index(drop=True)
    df.attrs.update(coarse_step_m=step,
                    tol_m=float(tol), sweeps=sweeps, cases_run=int(cases_run),
                    seconds=time.perf_counter() - t0, gap=(g0, g1), lines=n_lines)
    for line in narrow_notes(df):
        if progress:
            progress(line)
    return df


def narrow(df: pd.DataFrame, step: float, gap: tuple[float, float]) -> np.ndarray:
    """Which intervals are **narrow**: found ends less than the coarse ``step`` apart
    (zero width included: one coarse gap that crashed between two that did not, with no
    bisection midpoint inside), away from the scanned range's ends. Only an interval at
    least ``step`` wide always holds a coarse gap; a narrower one is found or missed by
    where the scan's gaps fall (its phase: the range's start), so narrow intervals are
    flagged, and left out of :func:`avoidable_ttc`. Reg157's are crash windows a few
    millimetres wide that recur every closing distance per step (the speed difference
    over 10 Hz) past its main intervals: the ego touches the cut-in car at one sample."""
    a, b = df["crash_from_m"].to_numpy(float), df["crash_to_m"].to_numpy(float)
    with np.errstate(invalid="ignore"):
        thin = (b - a) < step - 1e-9
        at_end = (a <= gap[0] + 1e-9) | (b >= gap[1] - 1e-9)
    return np.isfinite(a) & thin & ~at_end


def narrow_notes(df: pd.DataFrame) -> list[str]:
    """One line per model and protocol with narrow intervals: how many, on how many lines,
    how many of zero width, and whether they recur every closing distance per step."""
    out = []
    if "narrow" not in df or not df["narrow"].any():
        return out
    step = df.attrs.get("coarse_step_m", COARSE_STEP_M)
    for (model, proto), g in df[df["narrow"]].groupby(["model", "protocol"], sort=False):
        zero = int((g["crash_to_m"] <= g["crash_from_m"]).sum())
        lines = g.groupby(["ego_kmh", "cut_in_kmh", "lat_vel"]).ngroups
        every = ""
        dv = (g["ego_kmh"] - g["cut_in_kmh"]).to_numpy() / 3.6 / 10.0  # closing m per step
        pos = g["crash_from_m"].to_numpy()
        recur = 0
        for _, h in g.assign(_p=pos, _d=dv).groupby(["ego_kmh", "cut_in_kmh", "lat_vel"]):
            if len(h) > 1:
                gaps_ = np.diff(np.sort(h["_p"].to_numpy())) / h["_d"].iloc[0]
                recur += int((np.abs(gaps_ - np.round(gaps_)) < 0.05).all())
        if recur:
            every = (f"; on {recur} of those lines they lie whole multiples of the closing "
                     "distance per step (speed difference / 10 Hz) apart: crash windows a few "
                     "mm wide that recur along the line, which a scan finds or misses by the "
                     "phase of its gaps")
        out.append(f"{model}, {proto}: {len(g)} narrow crash intervals (under the coarse "
                   f"step of {step:.3g} m; {zero} of zero width) on {lines} lines{every}; "
                   "flagged in boundary.csv (narrow) and left out of the avoidable TTC; a "
                   "finer --gap step finds more of them")
    return out


def avoidable_ttc(df: pd.DataFrame) -> pd.DataFrame:
    """Per (model, protocol, pair, lateral speed): the TTC at the cut-in's start above
    which no gap crashes, from the intervals that are not :func:`narrow` (independent of
    the scan's phase: an interval at least a coarse step wide is always found, its ends to
    ``tol``), 0 where there is none; ``narrow_above``: whether narrow intervals lie above it
    (Reg157's windows), and ``reaches_end``: the crash reaches the scanned range's end."""
    keys = ["model", "protocol", "ego_kmh", "cut_in_kmh", "lat_vel"]
    wide = df.assign(_ttc=df["crash_to_ttc_s"].where(~df["narrow"]),
                     _to=df["crash_to_m"].where(~df["narrow"]))
    by = wide.groupby(keys, sort=False)
    res = by["_ttc"].max().fillna(0.0).rename("avoidable_ttc_s").to_frame()
    res["reaches_end"] = by["_to"].max().to_numpy() >= df.attrs.get("gap", (0, np.inf))[1] - 1e-9
    top = df[df["narrow"]].groupby(keys, sort=False)["crash_to_ttc_s"].max()
    res["narrow_above"] = top.reindex(res.index).fillna(-np.inf).to_numpy() > \
        res["avoidable_ttc_s"].to_numpy()
    return res.reset_index()


def _model_order(names):
    order = {n: i for i, n in enumerate(names)}

    def key(col):
        return col.map(order) if col.name == "model" else col
    return key


def _intervals(crash, gaps, line, i, lo_crash, end):
    """``[(line, from, to)]``: each line's runs of coarse crash points, with refined ends."""
    refined = {(int(k), int(j)): float(e) for k, j, e in zip(line, i, end, strict=True)}
    out = []
    for k in np.unique(np.nonzero(crash)[0]):
        row = crash[k]
        j = 0
        while j < row.size:
            if not row[j]:
                j += 1
                continue
            start = j
            while j < row.size and row[j]:
                j += 1
            a = gaps[0] if start == 0 else refined[(int(k), start - 1)]
            b = gaps[-1] if j == row.size else refined[(int(k), j - 1)]
            out.append((int(k), a, b))
    return out


def _row(model, protocol, line, a, b, kind) -> dict:
    dv = (line["ego_kmh"] - line["cut_in_kmh"]) / 3.6
    return {"model": model, "protocol": protocol, "ego_kmh": line["ego_kmh"],
            "cut_in_kmh": line["cut_in_kmh"], "lat_vel": line["lat_vel"],
            "crash_from_m": a, "crash_to_m": b, "crash_from_ttc_s": a / dv,
            "crash_to_ttc_s": b / dv, "crash_type": kind, "narrow": False}


def inside(df: pd.DataFrame, model: str, protocol: str, ego, cut, lat, gaps) -> np.ndarray:
    """Whether each gap lies in one of the line's crash intervals (ends included)."""
    g = df[(df["model"] == model) & (df["protocol"] == protocol) & (df["ego_kmh"] == ego)
           & (df["cut_in_kmh"] == cut) & (df["lat_vel"] == lat)].dropna(subset=["crash_from_m"])
    gaps = np.asarray(gaps, dtype=np.float64)
    hit = np.zeros(gaps.shape, dtype=bool)
    for a, b in zip(g["crash_from_m"], g["crash_to_m"], strict=True):
        hit |= (gaps >= a) & (gaps <= b)
    return hit


def _measure(ivals: list[tuple[float, float]]) -> float:
    return sum(b - a for a, b in ivals)


def _intersect(x, y):
    out = []
    for a, b in x:
        for c, d in y:
            lo, hi = max(a, c), min(b, d)
            if hi > lo:
                out.append((lo, hi))
    return out


def lat_widths(lats: np.ndarray) -> np.ndarray:
    """Each lateral speed's share of the range: half the spacing to each neighbour (the
    ends half a spacing; one speed alone: 1, so an area is then a length of gap)."""
    if lats.size < 2:
        return np.ones(lats.size)
    mids = (lats[1:] + lats[:-1]) / 2
    return np.diff(np.concatenate([[lats[0]], mids, [lats[-1]]]))


def disagreement(df: pd.DataFrame) -> pd.DataFrame:
    """For each pair of models, protocol and (ego, cut-in) pair: the area of (lateral
    speed, gap) where one crashes and the other does not (m x m/s), each lateral speed
    standing for its share of the lateral-speed range (:func:`lat_widths`)."""
    rows = []
    models = list(dict.fromkeys(df["model"]))
    for (proto, ego, cut), g in df.groupby(["protocol", "ego_kmh", "cut_in_kmh"], sort=False):
        lats = np.sort(g["lat_vel"].unique())
        width = lat_widths(lats)
        ivals = {(m, v): [(a, b) for a, b in zip(s["crash_from_m"], s["crash_to_m"],
                                                 strict=True) if np.isfinite(a)]
                 for (m, v), s in g.groupby(["model", "lat_vel"])}
        for a, b in itertools.combinations(models, 2):
            a_only = b_only = 0.0
            for v, w in zip(lats, width, strict=True):
                x, y = ivals.get((a, v), []), ivals.get((b, v), [])
                both = _measure(_intersect(x, y))
                a_only += w * (_measure(x) - both)
                b_only += w * (_measure(y) - both)
            rows.append({"model_a": a, "model_b": b, "protocol": proto, "ego_kmh": ego,
                         "cut_in_kmh": cut, "a_only_area": a_only, "b_only_area": b_only,
                         "disagreement_area": a_only + b_only})
    return pd.DataFrame(rows)


# ---- pictures -----------------------------------------------------------------------------

def plot_pair(df: pd.DataFrame, path, ego: float, cut: float, protocol: str = "jrc",
              grid: pd.DataFrame | None = None):
    """Each model's crash region over (lateral speed, gap) as a filled outline, all models
    in one panel; ``grid`` (sweep rows of the grid's cases of this pair): their crash cases
    as faint points, to show what the grid saw."""
    from .figures import _plt, _save, style

    plt = _plt()
    g = df[(df["ego_kmh"] == ego) & (df["cut_in_kmh"] == cut) & (df["protocol"] == protocol)]
    lats = np.sort(g["lat_vel"].unique())
    half = (np.min(np.diff(lats)) / 2) if lats.size > 1 else 0.05
    fig, ax = plt.subplots(figsize=(10, 6.5), constrained_layout=True)
    from matplotlib.patches import Patch

    handles = []
    for model in dict.fromkeys(g["model"]):
        colour, marker = style(model)
        m = g[(g["model"] == model)].dropna(subset=["crash_from_m"])
        for _, r in m.iterrows():
            ax.fill_between([r["lat_vel"] - half, r["lat_vel"] + half], r["crash_from_m"],
                            r["crash_to_m"], color=colour, alpha=0.12, lw=0)
        # the outline: each interval's ends, joined across lateral speeds
        for _, part in m.groupby(m.groupby("lat_vel").cumcount()):
            for col in ("crash_from_m", "crash_to_m"):
                ax.step(part["lat_vel"], part[col], where="mid", color=colour, lw=1.6,
                        alpha=0.9)
        width = dict(zip(lats, lat_widths(lats), strict=True))
        area = sum((r["crash_to_m"] - r["crash_from_m"]) * width[r["lat_vel"]]
                   for _, r in m.iterrows())
        handles.append(Patch(facecolor=colour, alpha=0.35, edgecolor=colour,
                             label=f"{model} (crash area {area:.1f} m·m/s)"))
        if grid is not None:
            pts = grid[(grid["model"] == model) & grid["crash"]]
            ax.scatter(pts["lat_vel"], pts["long_dist"], s=6, color=colour, alpha=0.25,
                       marker=marker, linewidths=0.5)
    if grid is not None:
        handles.append(plt.Line2D([], [], ls="", marker=".", color="grey", alpha=0.5,
                                  label="the grid's crash cases (faint)"))
    ax.legend(handles=handles, loc="upper right", fontsize=9)
    ax.set_xlabel("lateral speed (m/s)")
    ax.set_ylabel("initial gap (m)")
    ax.set_ylim(*df.attrs.get("gap", (None, None)))
    ax.grid(alpha=0.3)
    ax.set_title(f"Crash regions at ego {ego:g} km/h, cut-in {cut:g} km/h (protocol "
                 f"{protocol}; ends to {df.attrs.get('tol_m', 0) * 100:g} cm)")
    return _save(fig, path)


def plot_avoidable_ttc(df: pd.DataFrame, path, protocol: str = "jrc"):
    """R157-style: per ego speed (its slowest cut-in), the TTC at the start of the cut-in
    above which every gap is collision-free, against the lateral speed, per model
    (:func:`avoidable_ttc`: narrow intervals left out, so the figure does not depend on
    where the scan's gaps fall; crosses mark lines with narrow crash windows above it)."""
    import textwrap

    from .figures import _plt, _save, style

    plt = _plt()
    if "narrow" not in df:
        df = df.assign(narrow=False)
    g = df[df["protocol"] == protocol]
    pairs = (g[["ego_kmh", "cut_in_kmh"]].drop_duplicates().sort_values(["ego_kmh",
                                                                         "cut_in_kmh"]))
    pairs = pairs.groupby("ego_kmh").first().reset_index()
    av = avoidable_ttc(df)
    av = av[av["protocol"] == protocol]
    n = len(pairs)
    ncol = min(n, 4)
    nrow = -(-n // ncol)
    width = max(4.2 * ncol, 7.0)  # one panel too leaves its title room
    fig, axes = plt.subplots(nrow, ncol, figsize=(width, 3.8 * nrow + 0.6), squeeze=False,
                             sharey=True, constrained_layout=True)
    any_narrow = False
    for ax, (_, pr) in zip(axes.flat, pairs.iterrows(), strict=False):
        line = av[(av["ego_kmh"] == pr["ego_kmh"]) & (av["cut_in_kmh"] == pr["cut_in_kmh"])]
        for model in dict.fromkeys(line["model"]):
            m = line[line["model"] == model].sort_values("lat_vel")
            colour, marker = style(model)
            x, y = m["lat_vel"].to_numpy(), m["avoidable_ttc_s"].to_numpy()
            ax.plot(x, y, color=colour, marker=marker, ms=3, lw=1.4, label=model)
            cut_off = m["reaches_end"].to_numpy()  # the crash reaches the range's end
            ax.scatter(x[cut_off], y[cut_off], s=60, facecolors="none", edgecolors=colour,
                       zorder=4)
            thin = m["narrow_above"].to_numpy()
            any_narrow |= bool(thin.any())
            ax.scatter(x[thin], y[thin], s=40, marker="x", color=colour, zorder=5,
                       linewidths=1)
        ax.set_title(f"ego {pr['ego_kmh']:g}, cut-in {pr['cut_in_kmh']:g} km/h", fontsize=10)
        ax.set_xlabel("lateral speed (m/s)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_axis_off()
    for ax in axes[:, 0]:
        ax.set_ylabel("TTC at the cut-in's start\nabove which no crash (s)")
    axes.flat[0].legend(fontsize=8)
    title = (f"Avoidable TTC against lateral speed (protocol {protocol}; 0: no crash at any "
             "gap; circled: the crash reaches the end of the gaps scanned, so at least this"
             + ("; x: narrow crash windows, under the coarse step, lie above it: left out, "
                "see boundary.csv" if any_narrow else "") + ")")
    fig.suptitle("\n".join(textwrap.wrap(title, int(width * 12))), fontsize=10)
    return _save(fig, path)
