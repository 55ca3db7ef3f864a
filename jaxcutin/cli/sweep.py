"""``jaxcutin sweep``: the reference grids (or a file of cases) for models."""

from __future__ import annotations

import argparse
import time

import pandas as pd

from .. import api, io, scenarios
from .. import models as model_registry
from .common import (
    UsageError,
    _devices,
    _err,
    _flagged,
    _model_params,
    _params_flags,
    _perception,
    _perception_flags,
    _read_cases,
)


def add_parser(sub, common) -> None:
    s = sub.add_parser("sweep", parents=[common],
                       help="run the reference grids (or a file of cases) for models")
    s.add_argument("--scenario", default="cut_in",
                   help=f"{', '.join(scenarios.REGISTRY)} (default cut_in)")
    s.add_argument("--range", dest="speed_range", default="all",
                   help="cut_in grid: low (15,930 cases), high (14,040) or all (default)")
    s.add_argument("--models", default=None,
                   help="comma-separated model names, or 'all' "
                        f"({', '.join(model_registry.names())}); default: every model the "
                        "scenario supports")
    _params_flags(s)
    s.add_argument("--cases", help="CSV of cases instead of a grid; writes "
                                   "OUT/cases_results.csv. Columns: cut_in: ego_kmh, cut_in_kmh,"
                                   " long_dist, lat_vel; cut_out: velocity, front_distance, "
                                   "lateral_velocities; car_following: max_deceleration, "
                                   "velocity; or an OpenSCENARIO variation file FILE.xosc "
                                   "(its template's parameters: alks_cut_in)")
    s.add_argument("--only-supported", action="store_true",
                   help="--cases FILE.xosc: keep the combinations the scenario can represent "
                        "(its unknown parameters at their template values) instead of refusing")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--dtype", default="float64", help="float64 (default) or float32")
    s.add_argument("--protocol", default="jrc",
                   help="cut_in: jrc (default; cases end as JRC-FSM ends them) or full (no case "
                        "ends before its horizon; files go to OUT/full/)")
    s.add_argument("--plot", action="store_true",
                   help="also draw OUT/{scenario}_crash_map.png (grids only)")
    s.add_argument("--no-measures", dest="measures", action="store_false",
                   help="cut_in: leave out the crash severity and criticality measures "
                        "(impact speed and type, THW, headway, ALongReq, TET, TIT: not in "
                        "the results) for a faster sweep; every other column is the same")
    _perception_flags(s)


def _print_table(results: pd.DataFrame) -> None:
    if "speed_range" not in results.columns:
        g = results.groupby("model", sort=False)
        table = pd.DataFrame({"cases": g.size(), "crash %": g["crash"].mean() * 100})
        if "crash_front" in results.columns:
            table["front crash %"] = g["crash_front"].mean() * 100
        print(f"Crash % by model ({results.attrs.get('scenario', '')}):")
        print(table.round(2).to_string())
        return
    table = api.crash_table(results).round(2)
    table.columns.name = None
    print("Crash % by model and speed range:")
    print(table.to_string())


def run(a: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    try:
        from .. import openscenario  # --cases FILE.xosc: a variation file (sets a.scenario)

        variation = openscenario.for_sweep(a)
        scn = api.check_scenario(a.scenario)
        if len(scn.grids) == 1 and a.speed_range != "all":
            raise ValueError(f"--range is for cut_in only; {a.scenario} has one grid")
        ranges = scn.grid_names(a.speed_range)
        names = api.scenario_models(a.scenario, a.models)
        api.check_dtype(a.dtype)
        api.check_protocol(a.protocol)
        if a.protocol not in scn.protocols:
            raise ValueError(f"--protocol {a.protocol} is for cut_in only; {a.scenario} cases "
                             "end as JRC-FSM ends them")
        cases = (scn.validate(variation.cases) if variation is not None
                 else scn.validate(_read_cases(a.cases)) if a.cases else None)
        params = _model_params(a, names)
        perception, draws, seed = _perception(a)
        api.check_measures(scn, a.measures)
        out = io.check_out_dir(a.out)
    except (ValueError, TypeError) as e:
        raise UsageError(_flagged(str(e), cases=a.cases,
                                  flags={"measures": "--no-measures"})) from None

    what = (f"{len(cases):,} cases from {a.cases}" if cases is not None
            else "+".join(ranges) if len(scn.grids) > 1 else "the reference grid")
    seen = "" if a.measures else ", without the measures"
    if perception is not None:
        seen += f", perception {perception.label()}, {draws} draw(s) of seed {seed}"
    _err(f"jaxcutin sweep: {a.scenario}, {what}, models {', '.join(names)}, {a.dtype}{seen}, "
         f"{_devices()}")
    if perception is not None:
        from .. import perception as percep

        note = percep.latency_note(perception)
        if note:
            _err(note)
    for line in variation.report() if variation is not None else ():
        _err(line)
    results = api.sweep(
        scenario=a.scenario, speed_range=a.speed_range, models=names, cases=cases,
        dtype=a.dtype, progress=_err, protocol=a.protocol, params=params,
        perception=perception, draws=draws, seed=seed, measures=a.measures,
    )
    timing = results.attrs["timing"]
    if cases is not None:
        path = io.write_csv_atomic(results, out / "cases_results.csv")
        _err(f"wrote {path}")
        if perception is not None:
            _err(f"wrote {io.write_summary(api.summary(results), out, a.scenario)}")
    else:
        if a.protocol != "jrc":
            out = out / a.protocol
        n = 0
        if "draw" in results.columns and draws > 1:  # JRC-FSM's files, one folder a draw
            for d, g in results.groupby("draw"):
                n += io.write_jrc_layout(g, out / f"draw_{d}", a.scenario)
        else:
            n = io.write_jrc_layout(results, out, a.scenario)
        io.write_summary(api.summary(results), out, a.scenario)
        io.write_csv_atomic(results, out / f"{a.scenario}_results.csv")
        where = " (draw_D/ a draw)" if draws > 1 else ""
        _err(f"wrote {n} JRC-layout files{where}, summary.csv and {a.scenario}_results.csv "
             f"under {out}")
        if a.plot:
            from ..plots import crash_maps

            _err(f"wrote {crash_maps(results, a.scenario, out / f'{a.scenario}_crash_map.png')}")
    from .. import r157

    r157.after_sweep(results, out, a.protocol, _err)  # r157.csv (protocol full)
    _print_table(results)
    compile_s = sum(t["compile_s"] for t in timing.values())
    run_s = sum(t["run_s"] for t in timing.values())
    print(
        f"compile {compile_s:.2f} s, run {run_s:.2f} s "
        f"({len(results):,} model-cases), total {time.perf_counter() - t_start:.2f} s"
    )
    return 0
