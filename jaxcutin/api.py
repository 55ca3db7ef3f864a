"""The user-facing API: sweep grids or arbitrary cases, trace chosen cases.

Scenarios come from :mod:`jaxcutin.scenarios` (``cut_in``, ``cut_out``,
``car_following``), models from :mod:`jaxcutin.models`; the numerics live in
:mod:`jaxcutin.engine`. This module turns frames into per-case leaves, calls one
compiled scan per model, and turns the outcome arrays back into a
:class:`pandas.DataFrame`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np
import pandas as pd

from . import checks, engine, scenarios, stats
from . import models as model_registry
from . import perception as percep
from .models import params as model_params
from .scenarios import cut_in

DTYPES = {"float64": np.float64, "float32": np.float32}
PROTOCOLS = ("jrc", "full")


def check_scenario(scenario) -> scenarios.Scenario:
    """The scenario of a name (a :class:`~jaxcutin.scenarios.Scenario` is returned as it is)."""
    return scenario if isinstance(scenario, scenarios.Scenario) else scenarios.get(scenario)


def _model(model) -> model_registry.SafetyModel:
    """The model of a name (a :class:`~jaxcutin.models.SafetyModel` is returned as it is)."""
    return model if isinstance(model, model_registry.SafetyModel) else model_registry.get(model)


def check_protocol(protocol: str, scenario="cut_in") -> str:
    """``scenario``: a name or the :class:`~jaxcutin.scenarios.Scenario` itself."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}; got {protocol!r}")
    scn = check_scenario(scenario)
    if protocol not in scn.protocols:
        raise ValueError(f"protocol {protocol!r} is not for {scn.name}; {scn.name} cases end "
                         "as JRC-FSM ends them (at standstill or a crash)")
    return protocol


def check_protocols(protocols, scenario="cut_in") -> list[str]:
    """:func:`sweeps`' ``protocols`` checked: None gives every protocol of the scenario,
    a string one protocol; each once, in the order given."""
    scn = check_scenario(scenario)
    protocols = (list(scn.protocols) if protocols is None
                 else [protocols] if isinstance(protocols, str) else list(protocols))
    if not protocols:
        raise ValueError("protocols must name at least one protocol")
    return list(dict.fromkeys(check_protocol(p, scn) for p in protocols))


def scenario_models(scenario, models) -> list[str]:
    """Model names for a scenario (a name or the scenario itself); ``None`` or ``'all'``
    gives every model it supports."""
    return list(resolve_models(scenario, models))


def resolve_models(scenario, models) -> dict[str, model_registry.SafetyModel]:
    """:func:`scenario_models` as ``{name: model}``, each looked up once."""
    scn = check_scenario(scenario)
    if models is None or models == "all" or models == ["all"]:
        every = {n: model_registry.get(n) for n in model_registry.names()}
        return {n: m for n, m in every.items() if scn.supports(m) is None}
    chosen = {n: model_registry.get(n) for n in model_registry.resolve(models)}
    for m in chosen.values():
        reason = scn.supports(m)
        if reason:
            raise ValueError(reason)
    return chosen


def check_dtype(dtype) -> type:
    key = np.dtype(dtype).name if not isinstance(dtype, str) else dtype
    if key not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}; got {dtype!r}")
    return DTYPES[key]


def check_params(names, params: Mapping | None) -> dict:
    """Every model's parameters (its defaults where not given), type- and range-checked.
    ``names``: model names, or ``{name: model}`` (:func:`resolve_models`)."""
    params = dict(params or {})
    known = names if isinstance(names, Mapping) else {}
    for name, p in params.items():
        model = known[name] if name in known else model_registry.get(name)
        if not isinstance(p, model.params_cls):
            raise TypeError(
                f"params[{name!r}] must be a {model.params_cls.__name__}, got {type(p).__name__}"
            )
        model_params.validate(p, where=f"{name} parameter ")
        if model.validate is not None:
            model.validate(p)
    return {n: params.get(n, (known[n] if n in known else model_registry.get(n)).params_cls())
            for n in names}


def case_frame(speed_range: str = "all", cases: pd.DataFrame | None = None,
               scenario: str = "cut_in") -> pd.DataFrame:
    """The cases of a sweep: the reference grids (cut-in: low first), or validated user cases."""
    return scenarios.get(scenario).case_frame(speed_range, cases)


def _with_protocol(cases, protocol: str):
    # the protocol is a per-case leaf, not part of the program: jrc and full share one
    # compiled program per model (only models that end cases early read it)
    return dataclasses.replace(cases, stop_ok=np.full(engine.n_cases(cases), protocol == "jrc"))


def in_threads(fn: Callable, items: Iterable, workers: int | None = None):
    """``fn(item)`` for every item, on up to ``workers`` threads (default: one a core),
    yielded in the items' order as each is ready: compiling several programs side by
    side, each its own thread (XLA compiles without holding Python's lock)."""
    items = list(items)
    workers = min(len(items), workers or _cores())
    if workers <= 1:
        yield from map(fn, items)
        return
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="jaxcutin-compile")
    try:
        for future in [pool.submit(fn, item) for item in items]:
            yield future.result()
    except BaseException:  # a job failed, the caller stopped or Ctrl-C: start no more jobs
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)


def _cores() -> int:
    """The cores this process may run on (its affinity, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def prepare(scenario, model, frame: pd.DataFrame, params=None, dtype="float64",
            protocol: str = "jrc", trace: bool = False, min_cases: int = 0,
            perception: percep.Perception | None = None, seed: int = 0, draw: int = 0,
            share: bool | str = True, measures: bool = True):
    """``(execute, extra)``: the compiled scan of ``model`` over ``frame``'s cases (call
    ``execute()`` for the outcome dict, and rows with ``trace``) and the scenario's extra
    result columns. ``min_cases``: see :func:`jaxcutin.engine.prepare`. ``perception``:
    the model reads the other vehicle through it, in draw ``draw`` of ``seed``
    (:mod:`jaxcutin.perception`; None or all zero: the exact state). ``share=False``: a
    pre-pass runs per case, shared by neither tracks nor readings; ``"readings"``: by
    readings only (:func:`jaxcutin.engine.prepare`).
    ``measures=False``: the scenario without its crash severity and criticality measures
    (:meth:`~jaxcutin.scenarios.base.Scenario.crash_only`: the crash, its type, the danger
    score and the minTTC unchanged, the scan faster), for callers that read nothing else.
    ``scenario``, ``model``: names, or the objects themselves (looked up once by the caller)."""
    scn = check_scenario(scenario)
    if not measures:
        scn = scn.crash_only()
    m = _model(model)
    params = m.params_cls() if params is None else params
    cases, extra = scn.make_cases(frame, m, params, check_dtype(dtype))
    m = scn.model_for(m)  # the model as the engine runs it in this scenario
    seen = None
    if perception is not None and (perception.active or trace):  # traces: its columns
        values = frame[list(scn.case_columns)].to_numpy(np.float64)
        # the models of a draw share its sample where their cases agree (cut-in: always;
        # the lane scenarios start each model at its own gap)
        leaves = hashlib.sha1(b"".join(np.ascontiguousarray(x).tobytes()
                                       for x in jax.tree.leaves(cases))).hexdigest()
        # made for the padded batch the models run, so no model copies it to pad it
        n_out = engine.padded_size(engine.n_cases(cases), min_cases)
        seen = percep.sample_cached(
            lambda: engine.perceive(scn, cases, perception, seed, draw, values, n_out),
            perception, values, seed, draw, scn.name, leaves, n_out)
    execute = engine.prepare(scn, m, _with_protocol(cases, protocol), params, trace,
                             share=share, min_cases=min_cases, perception=seen)
    return execute, extra


def check_measures(scn, measures) -> bool:
    """``measures`` checked: a bool, and False only for a scenario with measures to leave
    out (:meth:`~jaxcutin.scenarios.base.Scenario.crash_only`)."""
    if not isinstance(measures, bool):
        raise ValueError(f"measures must be True or False; got {measures!r}")
    if not measures and scn.crash_only() is scn:
        raise ValueError(f"measures: scenario {scn.name} folds no crash severity or "
                         "criticality measures to leave out")
    return measures


def check_perception(perception, draws: int = 1, seed: int = 0, flags: dict | None = None):
    """``(Perception or None, draws, seed)`` checked; a mapping of Perception's fields is
    accepted for ``perception``. ``flags`` names the user's flags in errors."""
    flags = flags or {}
    draws = checks.draws(draws, flags.get("draws", "draws"))
    seed = checks.seed(seed, flags.get("seed", "seed"))
    if isinstance(perception, Mapping):
        fields = [f.name for f in dataclasses.fields(percep.Perception)]
        unknown = sorted(set(perception) - set(fields))
        if unknown:
            raise ValueError(f"perception has unknown field(s) {unknown}; its fields: "
                             f"{', '.join(fields)}")
        perception = percep.Perception(**perception)
    if perception is not None:
        percep.check(perception, flags)
    if draws > 1 and (perception is None or not perception.random()):
        raise ValueError(f"{flags.get('draws', 'draws')} > 1 needs perception noise or a "
                         "Poisson latency: without them every draw is the same")
    return perception, draws, seed


def sweep(
    scenario: str = "cut_in",
    speed_range: str = "all",
    models: Iterable[str] | str | None = None,
    cases: pd.DataFrame | None = None,
    params: Mapping | None = None,
    dtype: str = "float64",
    progress: Callable[[str], None] | None = None,
    protocol: str = "jrc",
    perception: percep.Perception | Mapping | None = None,
    draws: int = 1,
    seed: int = 0,
    measures: bool = True,
) -> pd.DataFrame:
    """Run every case with every model; one row per (model, case) (and draw).

    Parameters
    ----------
    scenario: a name from :data:`jaxcutin.scenarios.REGISTRY` (``"cut_in"``, ``"cut_out"``,
        ``"car_following"``).
    speed_range: cut-in only: ``"low"``, ``"high"`` or ``"all"`` (both grids, 29,970 cases).
    models: names from :data:`jaxcutin.models.REGISTRY`, a comma-separated string, or
        ``"all"``; default: every model the scenario supports (all five for cut-in;
        FSM, CC_human_driver and RSS for the lane scenarios).
    cases: instead of a grid, a frame of the scenario's case columns
        (``Scenario.case_columns``, in ``Scenario.ranges``); cut-in: ``ego_kmh,
        cut_in_kmh, long_dist, lat_vel`` (``speed_range`` is then "custom").
    params: ``{model name: its params dataclass}`` to replace the literature defaults.
    dtype: ``"float64"`` (default, equal to the reference) or ``"float32"``.
    progress: called with one line per model (for example ``print``).
    protocol: cut-in only: ``"jrc"`` (default) ends cases as JRC-FSM does, CC_human_driver's
        early stop included; ``"full"`` ends no case before its horizon.
    perception: :class:`jaxcutin.perception.Perception` (or a mapping of its fields): every
        model reads the other vehicle noised and delayed; results gain ``draw``, the
        settings' columns and the models' own outcome columns (the DBN's ``le_restarts``).
        All zero: the exact state, today's results.
    draws: with ``perception``, run every case this many times (paired: draw ``d`` of a
        case is the same perceived trajectory for every model).
    seed: the perception noise's seed (an integer in [0, 2**63)).
    measures: False runs the scenario without its crash severity and criticality measures
        (:meth:`~jaxcutin.scenarios.base.Scenario.crash_only`, cut-in): the measures'
        columns (``Scenario.measure_columns``) are left out, every other column is the
        same, and the scans are faster (what ``robustness`` runs).

    Returns a frame with the scenario's ``result_columns``; ``df.attrs["timing"]`` holds
    each model's compile and run seconds (summed over draws).
    """
    return sweeps(scenario, speed_range, models, cases, params, dtype, progress, (protocol,),
                  perception, draws, seed, measures)[protocol]


def reads_protocol(model) -> bool:
    """Whether the protocol can change ``model``'s results: it is the per-case leaf
    ``stop_ok``, which only a model that ends cases early reads (CC_human_driver, the
    DBN); FSM, RSS and Reg157 give the same rows under every protocol."""
    return bool(_model(model).stops_early)


def sweeps(
    scenario: str = "cut_in",
    speed_range: str = "all",
    models: Iterable[str] | str | None = None,
    cases: pd.DataFrame | None = None,
    params: Mapping | None = None,
    dtype: str = "float64",
    progress: Callable[[str], None] | None = None,
    protocols: Iterable[str] | str | None = None,
    perception: percep.Perception | Mapping | None = None,
    draws: int = 1,
    seed: int = 0,
    measures: bool = True,
) -> dict[str, pd.DataFrame]:
    """:func:`sweep` under each of ``protocols`` (default: every protocol of the
    scenario; cut-in: ``jrc`` and ``full``): ``{protocol: frame}``, each frame what
    ``sweep(protocol=...)`` gives, row for row and bit for bit. A model that never ends
    a case early (:func:`reads_protocol`) runs once, under the first protocol; its rows
    under the others are made from that run's outcomes (the scenario's ``result_frame``
    under each protocol), and its timing there is zero."""
    scn = check_scenario(scenario)  # the scenario and the models, looked up once
    chosen = resolve_models(scn, models)
    names = list(chosen)
    check_dtype(dtype)
    protocols = check_protocols(protocols, scn)
    all_params = check_params(chosen, params)
    perception, draws, seed = check_perception(perception, draws, seed)
    check_measures(scn, measures)
    frame = scn.case_frame(speed_range, cases)
    first = protocols[0]

    parts = {p: [] for p in protocols}
    timing = {p: {n: {"compile_s": 0.0, "run_s": 0.0} for n in names} for p in protocols}
    for draw in range(draws):
        def one(name, draw=draw, protocol=first):
            t0 = time.perf_counter()
            made = prepare(scn, chosen[name], frame, all_params[name], dtype, protocol,
                           perception=perception, seed=seed, draw=draw, measures=measures)
            return made, time.perf_counter() - t0

        # exact runs compile their programs side by side (XLA's compiler releases the GIL);
        # perception's draws share a sample between models, so they prepare in turn
        prepared = in_threads(one, names) if perception is None else map(one, names)
        for name, made in zip(names, prepared, strict=True):
            model = chosen[name]
            at = f" (draw {draw + 1} of {draws})" if draws > 1 else ""
            for protocol in protocols:
                if protocol == first or reads_protocol(model):
                    (execute, extra), compile_s = made if protocol == first else one(
                        name, protocol=protocol)
                    t1 = time.perf_counter()
                    out = execute()  # host arrays: the run has finished
                    t2 = time.perf_counter()
                    timing[protocol][name]["compile_s"] += compile_s
                    timing[protocol][name]["run_s"] += t2 - t1
                    if progress:
                        under = f" (protocol {protocol})" if len(protocols) > 1 else ""
                        progress(f"{name}{at}{under}: compiled in {compile_s:.2f} s, ran "
                                 f"{len(frame):,} cases in {t2 - t1:.2f} s")
                elif progress:  # the first protocol's outcomes: the same under this one
                    progress(f"{name}{at}: protocol {protocol} is protocol {first}'s run "
                             f"({name} never ends a case early)")
                res = scn.result_frame(model, frame, extra, out, protocol)
                if not measures:  # never folded: left out, not NaN that reads as a result
                    res = res.drop(columns=list(scn.measure_columns), errors="ignore")
                if perception is not None:
                    res = with_perception_columns(res, model, out, perception, seed, draw)
                parts[protocol].append(res)
    release_samples()
    results = {}
    for protocol in protocols:
        result = pd.concat(parts[protocol], ignore_index=True)
        result.attrs["timing"] = timing[protocol]
        result.attrs["scenario"] = scn.name
        results[protocol] = result
    return results


def release_samples() -> None:
    """Drop the perception samples kept for the models of a draw (hundreds of MB for the
    grids)."""
    percep._LAST.clear()
    engine._TRUE.clear()


def with_perception_columns(res: pd.DataFrame, model, out: Mapping, perception, seed: int,
                            draw: int) -> pd.DataFrame:
    """A perception run's result columns: the model's own outcomes (the DBN's
    ``le_restarts``), then ``draw``, ``seed`` and the settings."""
    res = res.copy()
    if model.outcome is not None:
        for k in model.outcome(model.init(model.params_cls())):
            res[k] = np.asarray(out[k])
    res["draw"] = draw
    res["seed"] = seed
    for k, v in perception.columns().items():
        res[k] = v
    return res


def traces(model: str, cases: pd.DataFrame, params=None, dtype: str = "float64",
           protocol: str = "jrc", scenario: str = "cut_in",
           perception: percep.Perception | Mapping | None = None, seed: int = 0,
           draw: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per-step traces of chosen cases (one batched scan) and their outcomes.

    Returns ``(steps, outcomes)``: ``steps`` has one row per case and loop step, with a
    ``case`` column (the row of ``cases``); ``outcomes`` is what :func:`sweep` gives
    for the same cases. Memory grows with cases x steps, so keep ``cases`` small.
    With ``perception`` (draw ``draw`` of ``seed``) the steps gain the perceived
    ``perceived_cut_x_m, perceived_cut_y_m, perceived_cut_vx_mps, perceived_cut_vy_mps``
    and ``latency_steps`` beside the true columns.
    """
    scn = check_scenario(scenario)  # the scenario and the model, looked up once
    chosen = resolve_models(scn, [model])
    m = chosen[model]
    check_protocol(protocol, scn)
    params = check_params(chosen, {model: params} if params is not None else None)[model]
    perception, _, seed = check_perception(perception, 1, seed)
    draw = checks.draw(draw)
    frame = scn.case_frame(cases=cases)
    execute, extra = prepare(scn, m, frame, params, dtype, protocol, trace=True,
                             perception=perception, seed=seed, draw=draw)
    out, rows = execute()
    rows = {k: np.asarray(v) for k, v in rows.items()}
    n, n_steps = rows["active"].shape
    steps = np.tile(np.arange(n_steps), n)
    df = pd.DataFrame({
        "case": np.repeat(np.arange(n), n_steps), "step": steps,
        "time_s": steps / cut_in.FREQ_HZ, **{k: v.reshape(-1) for k, v in rows.items()},
    })
    release_samples()
    outcomes = scn.result_frame(m, frame, extra, out, protocol)
    steps = scn.trace_frame(df)
    if perception is not None:
        outcomes = with_perception_columns(outcomes, m, out, perception, seed, draw)
    return steps, outcomes


def trace(
    model: str,
    ego_kmh: float,
    cut_in_kmh: float,
    long_dist: float,
    lat_vel: float,
    params=None,
    dtype: str = "float64",
    protocol: str = "jrc",
    perception: percep.Perception | Mapping | None = None,
    seed: int = 0,
    draw: int = 0,
) -> tuple[pd.DataFrame, dict]:
    """Per-step trace of one cut-in case and its outcome (the same numbers a sweep gives;
    with ``perception``, draw ``draw`` of ``seed``: see :func:`traces`)."""
    case = pd.DataFrame({"ego_kmh": [ego_kmh], "cut_in_kmh": [cut_in_kmh],
                         "long_dist": [long_dist], "lat_vel": [lat_vel]})
    df, outcomes = traces(model, case, params, dtype, protocol, perception=perception,
                          seed=seed, draw=draw)
    return df.drop(columns="case"), outcomes.iloc[0].to_dict()


def lane_trace(scenario: str, model: str, params=None, dtype: str = "float64",
               perception: percep.Perception | Mapping | None = None, seed: int = 0,
               draw: int = 0, **case: float) -> tuple[pd.DataFrame, dict]:
    """Per-step trace of one lane-scenario case and its outcome.

    ``case`` holds the scenario's columns (``Scenario.case_columns``), e.g.
    ``lane_trace("cut_out", "FSM", velocity=60, front_distance=30, lateral_velocities=-1)``;
    ``perception``, ``seed``, ``draw``: see :func:`traces`.
    """
    frame = pd.DataFrame({k: [v] for k, v in case.items()})
    df, outcomes = traces(model, frame, params, dtype, scenario=scenario,
                          perception=perception, seed=seed, draw=draw)
    return df.drop(columns="case"), outcomes.iloc[0].to_dict()


def crash_table(results: pd.DataFrame) -> pd.DataFrame:
    """Crash % by model (rows) and speed range (columns), as the paper's first table.

    With several protocols in ``results``, the rows are (model, protocol).
    """
    rows = ["model"] + (["protocol"] if results["protocol"].nunique() > 1 else [])
    g = results.groupby([*rows, "speed_range"], sort=False)["crash"].mean().mul(100)
    return g.unstack("speed_range")


def summary(results: pd.DataFrame, scenario: str | None = None) -> pd.DataFrame:
    """The scenario's summary of a sweep (cut-in: per model, protocol, range, ego and
    cut-in speed: cases, crashes, crash %, mean minTTC of the non-crashes; lane
    scenarios: per model and velocity). ``scenario`` defaults to the sweep's own.

    A perception run's draws are pooled (``cases`` counts case-draws) and each crash %
    gains its 95 % Wilson score interval, ``crash_pct_low`` and ``crash_pct_high``, with
    the draws of a case counted as one cluster (:func:`jaxcutin.stats.wilson_clustered`:
    the interval of the crash probability of a case drawn at random from the group),
    and ``draws``."""
    scn = scenarios.get(scenario or results.attrs.get("scenario", "cut_in"))
    out = scn.summary(results)
    if "draw" in results.columns:
        keys = list(out.columns[:list(out.columns).index("cases")])
        case = [c for c in ("speed_range", *scn.case_columns) if c in results.columns]
        cluster = results.groupby(case, sort=False).ngroup()
        table = stats.wilson_table(results, keys, cluster)
        ci = {tuple(r[:-2]): tuple(r[-2:])
              for r in table[[*keys, "ci_low", "ci_high"]].itertuples(index=False)}
        rows = [ci[tuple(r)] for r in out[keys].itertuples(index=False)]
        out["crash_pct_low"] = [100 * lo for lo, _ in rows]
        out["crash_pct_high"] = [100 * hi for _, hi in rows]
        out["draws"] = results["draw"].nunique()
    return out


def models_of(results: pd.DataFrame) -> list[str]:
    """The models of a result frame, in its order."""
    return list(results["model"].unique())


def pair(results: pd.DataFrame, ego: float, cut: float, model: str | None = None):
    """The cut-in rows of one (ego, cut-in) speed pair, of one model if given."""
    rows = (results["ego_kmh"] == ego) & (results["cut_in_kmh"] == cut)
    return results[rows if model is None else rows & (results["model"] == model)]
