"""The user-facing API: sweep grids or arbitrary cases, trace chosen cases.

Scenarios: ``cut_in`` (:mod:`jaxcutin.scenario`, :mod:`jaxcutin.simulate`) and the
lane scenarios ``cut_out`` and ``car_following`` (:mod:`jaxcutin.lane`).

Numerics live in :mod:`jaxcutin.simulate`; this module turns frames into
per-case leaves, calls one compiled scan per model, and turns the outcome
arrays back into a :class:`pandas.DataFrame`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping

import numpy as np
import pandas as pd

from . import lane, simulate
from . import models as model_registry
from . import scenario as sc

SCENARIOS = ("cut_in", *lane.SCENARIOS)
BASELINES = ("FSM", "RSS", "CC_human_driver", "Reg157")
DTYPES = {"float64": np.float64, "float32": np.float32}

RESULT_COLUMNS = [
    "model", "protocol", "speed_range", "ego_kmh", "cut_in_kmh", "long_dist", "lat_vel",
    "crash", "crash_type", "min_ttc", "pfs", "cfs",
    "peak_decel_mps2", "peak_jerk_mps3", "first_unsafe_s",
]
LANE_RESULT_COLUMNS = {
    "cut_out": ["model", "velocity", "front_distance", "lateral_velocities", "crash",
                "crash_front", "initial_distance", "pfs", "cfs"],
    "car_following": ["model", "max_deceleration", "velocity", "crash", "initial_distance",
                      "speed_difference", "cfs", "pfs"],
}


def check_scenario(scenario: str) -> None:
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {list(SCENARIOS)}; got {scenario!r}")


def scenario_models(scenario: str, models) -> list[str]:
    """Model names for a scenario; ``None`` gives its defaults, ``'all'`` every model it has."""
    check_scenario(scenario)
    if scenario == "cut_in":
        return model_registry.resolve("all" if models is None else models)
    if models is None or models == "all" or models == ["all"]:
        return [n for n, m in model_registry.REGISTRY.items() if m.lane_check is not None]
    return lane.models_for(model_registry.resolve(models))


def check_dtype(dtype) -> type:
    key = np.dtype(dtype).name if not isinstance(dtype, str) else dtype
    if key not in DTYPES:
        raise ValueError(f"dtype must be one of {list(DTYPES)}; got {dtype!r}")
    return DTYPES[key]


def _check_params(names: list[str], params: Mapping | None) -> dict:
    params = dict(params or {})
    for name, p in params.items():
        model = model_registry.get(name)
        if not isinstance(p, model.params_cls):
            raise TypeError(
                f"params[{name!r}] must be a {model.params_cls.__name__}, got {type(p).__name__}"
            )
        if model.validate is not None:
            model.validate(p)
    return {n: params.get(n, model_registry.get(n).params_cls()) for n in names}


def case_frame(speed_range: str = "all", cases: pd.DataFrame | None = None) -> pd.DataFrame:
    """The cases of a sweep: the reference grids (low first), or validated user cases."""
    if cases is not None:
        frame = sc.validate_cases(cases).reset_index(drop=True)
        frame.insert(0, "speed_range", "custom")
        return frame
    return pd.concat([sc.grid_frame(r) for r in sc.speed_ranges(speed_range)], ignore_index=True)


def _outcome_frame(model: str, frame: pd.DataFrame, out: simulate.Outcome,
                   protocol: str = "jrc") -> pd.DataFrame:
    writes_fuzzy = model_registry.get(model).writes_fuzzy
    res = frame.copy()
    res.insert(0, "model", model)
    res.insert(1, "protocol", protocol)
    res["crash"] = np.asarray(out.crash)
    res["crash_type"] = np.asarray(out.crash_type).astype(np.int64)
    res["min_ttc"] = np.asarray(out.min_ttc_s, dtype=np.float64)
    nan = np.full(len(frame), np.nan)
    res["pfs"] = np.asarray(out.pfs, dtype=np.float64) if writes_fuzzy else nan
    res["cfs"] = np.asarray(out.cfs, dtype=np.float64) if writes_fuzzy else nan
    res["peak_decel_mps2"] = np.asarray(out.peak_decel_mps2, dtype=np.float64)
    res["peak_jerk_mps3"] = np.asarray(out.peak_jerk_mps3, dtype=np.float64)
    res["first_unsafe_s"] = np.asarray(out.first_unsafe_s, dtype=np.float64)
    return res[RESULT_COLUMNS]


def sweep(
    scenario: str = "cut_in",
    speed_range: str = "all",
    models: Iterable[str] | str | None = None,
    cases: pd.DataFrame | None = None,
    params: Mapping | None = None,
    dtype: str = "float64",
    progress: Callable[[str], None] | None = None,
    protocol: str = "jrc",
) -> pd.DataFrame:
    """Run every case with every model; one row per (model, case).

    Parameters
    ----------
    scenario: ``"cut_in"``, ``"cut_out"`` or ``"car_following"``.
    speed_range: cut-in only: ``"low"``, ``"high"`` or ``"all"`` (both grids, 29,970 cases).
    models: names from :data:`jaxcutin.models.REGISTRY`, a comma-separated string, or
        ``"all"``; default: all five for cut-in, FSM, CC_human_driver and RSS
        for the lane scenarios (the models JRC-FSM compares there).
    cases: instead of a grid, a frame of cases: for cut-in columns ``ego_kmh, cut_in_kmh,
        long_dist, lat_vel`` (any values in :data:`jaxcutin.scenario.RANGES`;
        ``speed_range`` is then "custom"); for the lane scenarios the columns of
        :data:`jaxcutin.lane.CASE_COLUMNS` in :data:`jaxcutin.lane.RANGES`.
    params: ``{model name: its params dataclass}`` to replace the literature defaults.
    dtype: ``"float64"`` (default, equal to the reference) or ``"float32"``.
    progress: called with one line per model (for example ``print``).
    protocol: cut-in only: ``"jrc"`` (default) ends cases as JRC-FSM does, CC_human_driver's
        early stop included; ``"full"`` ends no case before its horizon.

    Returns a frame with :data:`RESULT_COLUMNS` (cut-in) or
    :data:`LANE_RESULT_COLUMNS` (lane scenarios); ``df.attrs["timing"]`` holds each
    model's compile and run seconds.
    """
    names = scenario_models(scenario, models)
    np_dtype = check_dtype(dtype)
    simulate.check_protocol(protocol)
    if scenario != "cut_in" and protocol != "jrc":
        raise ValueError(f"protocol 'full' is for cut_in only; {scenario} cases end as "
                         "JRC-FSM ends them (at standstill or a crash)")
    all_params = _check_params(names, params)
    if scenario == "cut_in":
        frame = case_frame(speed_range, cases)
        leaves = sc.make_cases(frame, dtype=np_dtype)
    else:
        frame = (lane.grid_frame(scenario) if cases is None
                 else lane.validate_cases(scenario, cases).reset_index(drop=True))

    parts, timing = [], {}
    for name in names:
        t0 = time.perf_counter()
        if scenario == "cut_in":
            execute = simulate.prepare(name, leaves, all_params[name], protocol=protocol)
        else:
            gaps = lane.initial_gaps(name, all_params[name], frame["velocity"].to_numpy() / 3.6)
            execute = lane.prepare(scenario, name, lane.make_cases(scenario, frame, gaps,
                                                                   np_dtype), all_params[name])
        t1 = time.perf_counter()
        out = execute()
        out.crash.block_until_ready()
        t2 = time.perf_counter()
        timing[name] = {"compile_s": t1 - t0, "run_s": t2 - t1}
        if progress:
            progress(
                f"{name}: compiled in {t1 - t0:.2f} s, ran {len(frame):,} cases in {t2 - t1:.2f} s"
            )
        if scenario == "cut_in":
            parts.append(_outcome_frame(name, frame, out, protocol))
        else:
            parts.append(_lane_frame(scenario, name, frame, gaps, out))
    result = pd.concat(parts, ignore_index=True)
    result.attrs["timing"] = timing
    result.attrs["scenario"] = scenario
    return result


def _lane_frame(scenario: str, model: str, frame: pd.DataFrame, gaps: np.ndarray,
                out: lane.LaneOutcome) -> pd.DataFrame:
    res = frame.copy()
    res.insert(0, "model", model)
    res["crash"] = np.asarray(out.crash)
    res["crash_front"] = np.asarray(out.crash_front)
    res["initial_distance"] = gaps
    res["speed_difference"] = np.asarray(out.speed_difference, dtype=np.float64)
    fuzzy = model_registry.get(model).writes_fuzzy
    nan = np.full(len(frame), np.nan)
    res["pfs"] = np.asarray(out.pfs, dtype=np.float64) if fuzzy else nan
    res["cfs"] = np.asarray(out.cfs, dtype=np.float64) if fuzzy else nan
    return res[LANE_RESULT_COLUMNS[scenario]]


def traces(model: str, cases: pd.DataFrame, params=None, dtype: str = "float64",
           protocol: str = "jrc") -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per-step traces of chosen cases (one batched scan) and their outcomes.

    Returns ``(steps, outcomes)``: ``steps`` has one row per case and sample, with a
    ``case`` column (the row of ``cases``); ``outcomes`` is what :func:`sweep` gives
    for the same cases. Memory grows with cases x steps, so keep ``cases`` small.
    """
    model_registry.get(model)
    params = _check_params([model], {model: params} if params is not None else None)[model]
    np_dtype = check_dtype(dtype)
    frame = sc.validate_cases(cases).reset_index(drop=True)
    leaves = sc.make_cases(frame, dtype=np_dtype)
    out, rows = simulate.run(model, leaves, params, trace=True, protocol=protocol)
    rows = rows._asdict()
    explained = rows.pop("model")
    rows = {k: np.asarray(v) for k, v in {**rows, **explained}.items()}
    n, n_steps = rows["valid"].shape
    steps = np.tile(np.arange(n_steps), n)
    df = pd.DataFrame({
        "case": np.repeat(np.arange(n), n_steps), "step": steps,
        "time_s": steps / sc.FREQ_HZ, **{k: v.reshape(-1) for k, v in rows.items()},
    })
    df = df[df.pop("valid")].reset_index(drop=True)
    decel = df["decel_mps2"].where(df["active"], 0.0)
    jerk = decel.groupby(df["case"]).diff().fillna(decel) * sc.FREQ_HZ
    df["jerk_mps3"] = jerk.where(df["active"])
    df["decel_mps2"] = df["decel_mps2"].where(df["active"])
    return df, _outcome_frame(model, frame.assign(speed_range="custom")[
        ["speed_range", *sc.CASE_COLUMNS]], out, protocol)


def trace(
    model: str,
    ego_kmh: float,
    cut_in_kmh: float,
    long_dist: float,
    lat_vel: float,
    params=None,
    dtype: str = "float64",
    protocol: str = "jrc",
) -> tuple[pd.DataFrame, dict]:
    """Per-step trace of one case and its outcome (the same numbers a sweep gives)."""
    case = pd.DataFrame({"ego_kmh": [ego_kmh], "cut_in_kmh": [cut_in_kmh],
                         "long_dist": [long_dist], "lat_vel": [lat_vel]})
    df, outcomes = traces(model, case, params, dtype, protocol)
    return df.drop(columns="case"), outcomes.iloc[0].to_dict()


def lane_trace(scenario: str, model: str, params=None, dtype: str = "float64",
               **case: float) -> tuple[pd.DataFrame, dict]:
    """Per-step trace of one lane-scenario case and its outcome.

    ``case`` holds the scenario's columns (:data:`jaxcutin.lane.CASE_COLUMNS`), e.g.
    ``lane_trace("cut_out", "FSM", velocity=60, front_distance=30, lateral_velocities=-1)``.
    """
    names = scenario_models(scenario, [model])
    np_dtype = check_dtype(dtype)
    params = _check_params(names, None if params is None else {model: params})[model]
    frame = lane.validate_cases(scenario, pd.DataFrame({k: [v] for k, v in case.items()}))
    gaps = lane.initial_gaps(model, params, frame["velocity"].to_numpy() / 3.6)
    out, rows = lane.run(scenario, model, lane.make_cases(scenario, frame, gaps, np_dtype),
                         params, trace=True)
    rows = {k: np.asarray(v)[0] for k, v in rows._asdict().items()}
    steps = np.arange(len(rows["active"]))
    df = pd.DataFrame({"step": steps, "time_s": steps / sc.FREQ_HZ, **rows})
    df = df[df["active"]].reset_index(drop=True)
    outcome = _lane_frame(scenario, model, frame, gaps, out).iloc[0].to_dict()
    return df, outcome


def crash_table(results: pd.DataFrame) -> pd.DataFrame:
    """Crash % by model (rows) and speed range (columns), as the paper's first table.

    With several protocols in ``results``, the rows are (model, protocol).
    """
    rows = ["model"] + (["protocol"] if results["protocol"].nunique() > 1 else [])
    g = results.groupby([*rows, "speed_range"], sort=False)["crash"].mean().mul(100)
    return g.unstack("speed_range")


def summary(results: pd.DataFrame) -> pd.DataFrame:
    """Per (model, range, ego, cut-in): cases, crashes, crash %, mean minTTC of non-crashes.

    For the lane scenarios: per (model, velocity): cases, crashes, crash % (and the car
    ahead's own crashes in cut-out).
    """
    if "speed_range" not in results.columns:
        keys = ["model", "velocity"]
        agg = {"cases": ("crash", "size"), "crashes": ("crash", "sum")}
        if "crash_front" in results.columns:
            agg["front_crashes"] = ("crash_front", "sum")
        out = results.groupby(keys, sort=False).agg(**agg).reset_index()
        out["crash_pct"] = 100.0 * out["crashes"] / out["cases"]
        return out
    keys = ["model", "protocol", "speed_range", "ego_kmh", "cut_in_kmh"]
    g = results.groupby(keys, sort=False)
    out = g.agg(cases=("crash", "size"), crashes=("crash", "sum")).reset_index()
    out["crash_pct"] = 100.0 * out["crashes"] / out["cases"]
    safe = results[~results["crash"]].groupby(keys, sort=False)["min_ttc"].mean()
    out = out.merge(safe.rename("avg_min_ttc").reset_index(), on=keys, how="left")
    return out
