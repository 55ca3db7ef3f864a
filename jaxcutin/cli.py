"""``jaxcutin`` command line: ``sweep``, ``one-case``, ``reproduce``, ``tune``, ``boundary``,
``montecarlo``, ``robustness``, ``rare``, ``falsify``.

Arguments are checked (names, ranges, a writable ``--out``) before anything is
compiled; errors print one line naming the parameter and exit with status 2.
"""

from __future__ import annotations

import argparse
import re
import sys
import time

import pandas as pd

from . import api, io, scenarios
from . import models as model_registry
from .models import params as model_params


class UsageError(ValueError):
    pass


# what the API calls a value -> the flag a user typed for it (errors name the flag)
FLAGS = {"scenario": "--scenario", "speed_range": "--range", "dtype": "--dtype",
         "protocol": "--protocol", "objective": "--objective", "steps": "--steps",
         "learning rate": "--lr"}


def _flagged(msg: str, models_flag: str = "--models", cases: str | None = None,
             flags: dict | None = None) -> str:
    """An API error as the user's command line says it: the flag's name, and for a
    ``--cases`` file the line (the header is line 1) instead of the frame's row.
    ``flags``: a command's own ``{argument: flag}``, for messages that start with the
    argument's name (then a space or a colon)."""
    own = next((n for n in (flags or {}) if msg.startswith((n + " ", n + ":"))), None)
    if own is not None:
        msg = flags[own] + msg[len(own):]
    for name, flag in FLAGS.items():
        if own is None and msg.startswith(f"{name} must be"):
            msg = flag + msg[len(name):]
            break
    if msg.startswith("unknown model"):
        msg = f"{models_flag}: {msg}"
    if cases is not None:
        msg = re.sub(r"\brow (\d+)\b", lambda m: f"line {int(m.group(1)) + 2} of {cases}", msg)
    return msg


def _err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _devices() -> str:
    """``on 2 CPU devices``: what a batched command's cases are split over (this process's
    JAX devices; with several processes, theirs and the run's total)."""
    import jax

    local = jax.local_devices()
    kinds = "/".join(sorted({d.platform.upper() for d in local}))
    n = len(local)
    text = f"on {n} {kinds} device{'s' if n != 1 else ''}"
    if jax.process_count() > 1:
        text += (f" (process {jax.process_index()} of {jax.process_count()}, "
                 f"{jax.device_count()} devices in all)")
    return text


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxcutin",
        description="JRC-FSM cut-in scenarios and safety models as one batched JAX scan.",
    )
    p.add_argument("--version", action=_Version, nargs=0,
                   help="print the version and the compilation cache's folder, and exit")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--no-cache", action="store_true",
                        help="compile afresh, without the persistent compilation cache "
                             "(also JAXCUTIN_NO_CACHE=1; jaxcutin --version shows its folder)")
    sub = p.add_subparsers(dest="command", required=True)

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
    _perception_flags(s)

    from . import export  # jaxcutin export: concrete OpenSCENARIO files

    export.add_parser(sub, common)

    r = sub.add_parser("reproduce", parents=[common],
                       help="every table and figure of the paper, and a report")
    r.add_argument("--out", required=True, help="output folder (new or empty, or use --force)")
    r.add_argument("--force", action="store_true",
                   help="write into a non-empty --out, replacing the files reproduce writes")

    t = sub.add_parser("tune", parents=[common],
                       help="fit the DBN's LE sigmoid with jax.grad (optax Adam)")
    t.add_argument("--objective", default="labels",
                   help="labels (default): lane-change labels of the paper's calibration "
                        "scenario; crashes: soft crashes and braking comfort through the "
                        "relaxed simulator on a training grid")
    t.add_argument("--out", required=True, help="the --dbn-params JSON file to write")
    t.add_argument("--steps", type=int, default=300, help="optimiser steps (default 300)")
    t.add_argument("--lr", type=float, default=0.05, help="Adam's learning rate (default 0.05)")
    t.add_argument("--seed", type=int, default=0,
                   help="0: start at the paper's constants; other: a perturbed start")

    b = sub.add_parser("boundary", parents=[common],
                       help="crash boundaries: every crash interval of initial gap, to tol")
    b.add_argument("--pair", action="append", metavar="EGO/CUT_IN",
                   help="ego/cut-in speeds in km/h, e.g. 60/10 (repeatable), or 'grid' for "
                        "the grids' 28 pairs (default: grid)")
    b.add_argument("--lat-vel", default="0.1:2.0:0.1",
                   help="lateral speeds start:stop[:step] in m/s, stop included (step "
                        "default 0.1), or one speed (default 0.1:2.0:0.1)")
    b.add_argument("--gap", default="1:130",
                   help="initial gaps scanned, start:stop[:step] in m; step: the coarse "
                        "scan's (default 1:130:0.25)")
    b.add_argument("--tol", type=float, default=0.01,
                   help="largest error of an interval's end, m, >= 1e-6 (default 0.01)")
    b.add_argument("--models", default=None,
                   help="comma-separated model names, or 'all' (default: every cut-in model)")
    b.add_argument("--protocol", default="jrc", help="jrc (default), full or both")
    b.add_argument("--out", required=True, help="output folder")
    _params_flags(b)

    m = sub.add_parser("montecarlo", parents=[common],
                       help="sampled cut-in cases in chunks: crash probabilities with intervals")
    m.add_argument("--cases", type=int, required=True, help="number of cases to sample (>= 1)")
    m.add_argument("--scenario", default="cut_in",
                   help=f"{', '.join(scenarios.REGISTRY)} (default cut_in)")
    m.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    m.add_argument("--models", default=None,
                   help="comma-separated model names, or 'all' (default: every cut-in model)")
    m.add_argument("--out", required=True,
                   help="output folder: new or empty, or a run's own to resume it")
    m.add_argument("--chunk", type=int, default=100_000,
                   help="cases per chunk (default 100,000; memory grows with it, not --cases)")
    m.add_argument("--distribution", default="uniform",
                   help="uniform (default: each column uniform in --ranges), grid (the "
                        "grids' own cases, uniformly) or FILE.json (a distribution of "
                        "traffic's cut-ins: see the README's format; log_f in the chunks)")
    m.add_argument("--ranges", default=None,
                   help="COLUMN=LOW:HIGH,... over the defaults; cut_in: ego_kmh=5:150, "
                        "cut_in_kmh=0:150 (below the ego's), long_dist=0.5:130, lat_vel=0:2.5; "
                        "a lane scenario: its columns' valid ranges")
    m.add_argument("--protocol", default="jrc", help="jrc (default) or full")
    m.add_argument("--coordinator", metavar="HOST:PORT",
                   help="several processes or hosts: jax.distributed's coordinator (process "
                        "0's address); with --num-processes and --process-id")
    m.add_argument("--num-processes", type=int, default=1,
                   help="processes in the run (default 1)")
    m.add_argument("--process-id", type=int, default=0, help="this process, 0 .. N - 1")
    _params_flags(m)

    rr = sub.add_parser("rare", parents=[common],
                        help="rare crash probabilities under a scenario distribution "
                             "(cross-entropy importance sampling, line sampling, plain)")
    rr.add_argument("--distribution", required=True, metavar="FILE.json",
                    help="the cut-in cases' distribution (see the README's format)")
    rr.add_argument("--models", default=None,
                    help="comma-separated model names, or 'all' (default: every cut-in model)")
    rr.add_argument("--method", default="ce",
                    help="ce (cross-entropy importance sampling, default), line (line "
                         "sampling along the gap) or crude (plain sampling)")
    rr.add_argument("--budget", default="200000", metavar="N",
                    help="most simulated cases per model, every stage counted (default 200000)")
    rr.add_argument("--target-rel-err", default="0.1", metavar="R",
                    help="stop at this relative error (95 %% half-width / 1.96 / p), in (0, 1) "
                         "(default 0.1)")
    rr.add_argument("--seed", default="0", metavar="S", help="random seed (default 0)")
    rr.add_argument("--protocol", default="jrc", help="jrc (default) or full")
    rr.add_argument("--out", required=True,
                    help="output folder: new or empty, or a run's own to resume it")
    rr.add_argument("--level-size", default="2048", metavar="N",
                    help="cases per cross-entropy level and per batch (default 2048)")
    rr.add_argument("--rho", default="0.1", help="the levels' elite share, in (0, 0.5) "
                                                 "(default 0.1)")
    rr.add_argument("--components", default="1",
                    help="Gaussian components of the proposal (default 1; more for crash "
                         "regions apart from each other)")
    rr.add_argument("--defensive", default="0.1",
                    help="the distribution's share in the final proposal, in (0, 1) (default "
                         "0.1: every weight at most 10)")
    rr.add_argument("--gap-step", default="1.0", metavar="M",
                    help="line: the scan's step along the gap (default 1 m)")
    rr.add_argument("--tol", default="0.01", metavar="M",
                    help="line: each crash interval's ends to this (default 0.01 m)")
    rr.add_argument("--line-proposal", default="ce",
                    help="line: draw the other columns from the cross-entropy proposal (ce, "
                         "default) or from the distribution (nominal)")
    _params_flags(rr)

    fz = sub.add_parser("falsify", parents=[common],
                        help="each model's most likely crash under a scenario distribution "
                             "(gradient search, cross-entropy or random)")
    fz.add_argument("--distribution", required=True, metavar="FILE.json",
                    help="the cut-in cases' distribution (see the README's format)")
    fz.add_argument("--models", default=None,
                    help="comma-separated model names, or 'all' (default: every cut-in model)")
    fz.add_argument("--method", default="gradient",
                    help="gradient (default: through the relaxed simulator), ce or random")
    fz.add_argument("--budget", default="20000", metavar="N",
                    help="simulations a model (a relaxed value-and-gradient counts as its "
                         "measured cost in simulations; default 20000)")
    fz.add_argument("--seed", default="0", metavar="S", help="random seed (default 0)")
    fz.add_argument("--protocol", default="jrc", help="jrc (default) or full")
    fz.add_argument("--out", required=True, help="output folder")
    _params_flags(fz)

    rb = sub.add_parser("robustness", parents=[common],
                        help="crash %%, unneeded braking and braking under noise or latency "
                             "levels, with intervals")
    rb.add_argument("--kind", required=True,
                    help="pos (position noise sigma, m), speed (speed noise sigma, m/s) or "
                         "latency (s)")
    rb.add_argument("--levels", default="0,0.05,0.1,0.2,0.5",
                    help="comma-separated levels of --kind (default 0,0.05,0.1,0.2,0.5)")
    rb.add_argument("--draws", default="3", metavar="K",
                    help="draws per case and level, an integer >= 1 (default 3)")
    rb.add_argument("--range", dest="speed_range", default="all",
                    help="low, high or all (default: both grids)")
    rb.add_argument("--models", default=None,
                    help="comma-separated model names, or 'all' (default: every cut-in model)")
    rb.add_argument("--latency-mode", default="constant",
                    help="with --kind latency: constant (default; one draw per level, as no "
                         "draw differs), fixed_poisson or poisson")
    rb.add_argument("--protocol", default="jrc", help="jrc (default), full or both")
    rb.add_argument("--seed", default="0", metavar="S",
                    help="the noise's seed, an integer in [0, 2**63) (default 0)")
    rb.add_argument("--out", required=True, help="output folder")
    _params_flags(rb)

    o = sub.add_parser("one-case", parents=[common],
                       help="one case, with a per-step trace")
    o.add_argument("--scenario", default="cut_in",
                   help=f"{', '.join(scenarios.REGISTRY)} (default cut_in)")
    o.add_argument("--model", required=True,
                   help=f"one of {', '.join(model_registry.names())}")
    o.add_argument("--ego-speed", type=float, required=True,
                   help="ego speed, km/h (cut_out, car_following: both cars' speed)")
    o.add_argument("--cut-in-speed", type=float, help="cut_in: cut-in speed, km/h")
    o.add_argument("--lateral-speed", type=float,
                   help="cut_in: lateral speed towards the ego lane, m/s (>= 0); cut_out: "
                        "lateral speed of the car moving out, m/s (> 0)")
    o.add_argument("--front-distance", type=float,
                   help="cut_in: initial gap between the bumpers, m; cut_out: gap from the car "
                        "moving out to the stopped car, m")
    o.add_argument("--max-deceleration", type=float,
                   help="car_following: the leader's deceleration, g")
    o.add_argument("--protocol", default="jrc", help="cut_in: jrc (default) or full")
    _params_flags(o)
    o.add_argument("--out", help="write the per-step trace to this CSV file")
    o.add_argument("--dtype", default="float64", help="float64 (default) or float32")
    _perception_flags(o, draws=False)
    o.add_argument("--draw", default=None, metavar="D",
                   help="with perception: which draw of --seed, an integer >= 0 (default 0)")
    return p


def _params_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", action="append", default=[], metavar="MODEL=FILE.json",
                   help="a model's parameters from a JSON object of its params fields "
                        "(repeatable; fields not given keep the literature defaults)")
    p.add_argument("--dbn-params", metavar="FILE.json",
                   help="the same as --params DBN=FILE.json (required keys threshold, s_v, "
                        "m_v, s_o, m_o; optional: the other DBNParams fields, cc)")


PERCEPTION_FLAGS = {"pos_sigma_m": "--noise-pos", "lat_pos_sigma_m": "--noise-pos-lat",
                    "speed_sigma_mps": "--noise-speed", "lat_speed_sigma_mps": "--noise-speed-lat",
                    "latency_s": "--latency", "latency_mode": "--latency-mode",
                    "draws": "--draws", "seed": "--seed", "draw": "--draw"}


def _perception_flags(p: argparse.ArgumentParser, draws: bool = True) -> None:
    g = p.add_argument_group("imperfect perception (what the model sees of the other car)")
    g.add_argument("--noise-pos", dest="pos_sigma_m", metavar="SIGMA_M",
                   help="Gaussian noise on its perceived position, m (both axes; default 0)")
    g.add_argument("--noise-pos-lat", dest="lat_pos_sigma_m", metavar="SIGMA_M",
                   help="the lateral position's own sigma, m (default: --noise-pos)")
    g.add_argument("--noise-speed", dest="speed_sigma_mps", metavar="SIGMA_MPS",
                   help="Gaussian noise on its perceived speed, m/s (both axes; default 0)")
    g.add_argument("--noise-speed-lat", dest="lat_speed_sigma_mps", metavar="SIGMA_MPS",
                   help="the lateral speed's own sigma, m/s (default: --noise-speed)")
    g.add_argument("--latency", dest="latency_s", metavar="SECONDS",
                   help="sensing latency: the model sees the state this long ago (default 0)")
    g.add_argument("--latency-mode", default=None,
                   help="constant (default: latency x 10 Hz steps, rounded half up), "
                        "fixed_poisson "
                        "(one Poisson draw per case) or poisson (a draw every step)")
    if draws:
        g.add_argument("--draws", default=None, metavar="K",
                       help="run every case K times with fresh noise (default 1)")
    g.add_argument("--seed", default=None, metavar="S",
                   help="the noise's seed, an integer in [0, 2**63) (default 0)")


def _number(a: argparse.Namespace, dest: str, lo: float, hi: float, unit: str):
    raw = getattr(a, dest)
    if raw is None:
        return None
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not lo <= v <= hi:  # NaN included
        raise ValueError(f"{PERCEPTION_FLAGS[dest]} must be a number in [{lo:g}, {hi:g}] "
                         f"{unit}; got {raw!r}")
    return v


def _integer(a: argparse.Namespace, dest: str, lo: int, hi: int, default: int) -> int:
    raw = getattr(a, dest, None)
    if raw is None:
        return default
    try:
        v = int(raw)
    except ValueError:
        raise ValueError(f"{PERCEPTION_FLAGS[dest]} must be an integer in [{lo}, {hi}]; "
                         f"got {raw!r}") from None
    if not lo <= v <= hi:
        raise ValueError(f"{PERCEPTION_FLAGS[dest]} must be an integer in [{lo}, {hi}]; "
                         f"got {raw!r}")
    return v


def _perception(a: argparse.Namespace):
    """``(Perception or None, draws, seed)`` from the perception flags (checked)."""
    from . import perception as percep

    hi = percep.MAX_SIGMA
    vals = {"pos_sigma_m": _number(a, "pos_sigma_m", 0, hi, "m"),
            "lat_pos_sigma_m": _number(a, "lat_pos_sigma_m", 0, hi, "m"),
            "speed_sigma_mps": _number(a, "speed_sigma_mps", 0, hi, "m/s"),
            "lat_speed_sigma_mps": _number(a, "lat_speed_sigma_mps", 0, hi, "m/s"),
            "latency_s": _number(a, "latency_s", 0, percep.MAX_LATENCY_S, "s")}
    mode = a.latency_mode
    if mode is not None and mode not in percep.LATENCY_MODES:
        raise ValueError(f"--latency-mode must be one of {', '.join(percep.LATENCY_MODES)}; "
                         f"got {mode!r}")
    draws = _integer(a, "draws", 1, 100_000, 1)
    seed = _integer(a, "seed", 0, 2**63 - 1, 0)
    p = None
    if any(v is not None for v in vals.values()) or mode is not None:
        given = {k: v for k, v in vals.items() if v is not None}
        p = percep.check(percep.Perception(**given, **({"latency_mode": mode} if mode else {})),
                         PERCEPTION_FLAGS)
    if draws > 1 and (p is None or not p.random()):
        raise ValueError("--draws > 1 needs --noise-pos, --noise-speed or a Poisson "
                         "--latency: with these settings every draw is the same")
    return p, draws, seed


def _read_cases(path: str) -> pd.DataFrame:
    try:
        return pd.read_csv(path)
    except FileNotFoundError:
        raise UsageError(f"--cases {path!r}: no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise UsageError(f"--cases {path!r} is not a readable CSV: {e}") from None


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


def _model_params(a: argparse.Namespace, names: list[str]) -> dict:
    """``{model: params}`` from ``--params MODEL=FILE`` and ``--dbn-params`` (checked)."""
    given = [(item, "--params") for item in a.params]
    if a.dbn_params is not None:
        given.append((f"DBN={a.dbn_params}", "--dbn-params"))
    out = {}
    for item, flag in given:
        name, sep, path = item.partition("=")
        if flag == "--params" and (not sep or not name or not path):
            raise ValueError(f"--params takes MODEL=FILE.json, got {item!r}")
        model = model_registry.get(name)
        if name not in names:
            what = "--dbn-params is for the DBN, which is" if flag == "--dbn-params" else \
                f"--params {name}=...: {name} is"
            raise ValueError(f"{what} not among the models ({', '.join(names)})")
        if name in out:
            raise ValueError(f"{flag}: parameters for {name} given twice")
        out[name] = model_params.load(model, path, flag)
    return out


def cmd_sweep(a: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    try:
        from . import openscenario  # --cases FILE.xosc: a variation file (sets a.scenario)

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
        out = io.check_out_dir(a.out)
    except (ValueError, TypeError) as e:
        raise UsageError(_flagged(str(e), cases=a.cases)) from None

    what = (f"{len(cases):,} cases from {a.cases}" if cases is not None
            else "+".join(ranges) if len(scn.grids) > 1 else "the reference grid")
    seen = ""
    if perception is not None:
        seen = f", perception {perception.label()}, {draws} draw(s) of seed {seed}"
    _err(f"jaxcutin sweep: {a.scenario}, {what}, models {', '.join(names)}, {a.dtype}{seen}, "
         f"{_devices()}")
    if perception is not None:
        from . import perception as percep

        note = percep.latency_note(perception)
        if note:
            _err(note)
    for line in variation.report() if variation is not None else ():
        _err(line)
    results = api.sweep(
        scenario=a.scenario, speed_range=a.speed_range, models=names, cases=cases,
        dtype=a.dtype, progress=_err, protocol=a.protocol, params=params,
        perception=perception, draws=draws, seed=seed,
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
            from .plots import crash_maps

            _err(f"wrote {crash_maps(results, a.scenario, out / f'{a.scenario}_crash_map.png')}")
    from . import r157

    r157.after_sweep(results, out, a.protocol, _err)  # r157.csv (protocol full)
    _print_table(results)
    compile_s = sum(t["compile_s"] for t in timing.values())
    run_s = sum(t["run_s"] for t in timing.values())
    print(
        f"compile {compile_s:.2f} s, run {run_s:.2f} s "
        f"({len(results):,} model-cases), total {time.perf_counter() - t_start:.2f} s"
    )
    return 0


def _pairs(values: list[str] | None) -> list | str:
    if not values or values == ["grid"]:
        return "grid"
    pairs = []
    for v in values:
        if v == "grid":
            raise ValueError("--pair grid cannot be combined with other --pair values")
        try:
            ego, cut = (float(x) for x in v.split("/"))
        except ValueError:
            raise ValueError(f"--pair must be EGO/CUT_IN in km/h (e.g. 60/10) or grid; got "
                             f"{v!r}") from None
        pairs.append((ego, cut))
    return pairs


BOUNDARY_FLAGS = {"pairs": "--pair", "pair": "--pair", "lat_vel": "--lat-vel",
                  "gap step": "--gap step", "gap": "--gap", "tol": "--tol",
                  "protocol": "--protocol"}


def cmd_boundary(a: argparse.Namespace) -> int:
    from . import boundaries as bd

    t0 = time.perf_counter()
    try:
        pairs = _pairs(a.pair)
        lat = bd.values(*bd.parse_range(a.lat_vel, "--lat-vel", default_step=0.1))
        g0, g1, coarse = bd.parse_range(a.gap, "--gap", default_step=bd.COARSE_STEP_M)
        gap = (g0, g1)
        if a.protocol not in ("jrc", "full", "both"):
            raise ValueError(f"--protocol must be one of jrc, full, both; got {a.protocol!r}")
        bd.check_args(bd.grid_pairs() if pairs == "grid" else pairs, lat, gap, a.tol, coarse)
        names = api.scenario_models("cut_in", a.models)
        params = _model_params(a, names)
        out = io.check_out_dir(a.out)
    except (ValueError, TypeError) as e:
        raise UsageError(_flagged(str(e), flags=BOUNDARY_FLAGS)) from None
    n_pairs = 28 if pairs == "grid" else len(pairs)
    _err(f"jaxcutin boundary: {n_pairs} pairs x {len(lat)} lateral speeds, gaps "
         f"{gap[0]:g} to {gap[1]:g} m to {a.tol:g} m, models {', '.join(names)}, "
         f"{_devices()}")
    df = bd.boundary(pairs, lat, gap, a.tol, names, a.protocol, params, progress=_err,
                     coarse_step=coarse)
    io.write_csv_atomic(df, out / "boundary.csv")
    dis = bd.disagreement(df)
    io.write_csv_atomic(dis, out / "disagreement.csv")
    grid = api.case_frame("all")
    for (ego, cut), _ in df.groupby(["ego_kmh", "cut_in_kmh"], sort=False):
        in_grid = grid[(grid["ego_kmh"] == ego) & (grid["cut_in_kmh"] == cut)]
        seen = None
        proto = "jrc" if a.protocol == "both" else a.protocol
        if len(in_grid):
            seen = api.sweep(models=names, cases=in_grid[["ego_kmh", "cut_in_kmh", "long_dist",
                                                           "lat_vel"]], params=params,
                             protocol=proto)
        bd.plot_pair(df, out / f"boundary_{ego:g}_{cut:g}.png", ego, cut, proto, seen)
    bd.plot_avoidable_ttc(df, out / "avoidable_ttc.png",
                          "jrc" if a.protocol == "both" else a.protocol)
    at = df.attrs
    thin = int(df["narrow"].sum())
    if thin:
        print(f"{thin:,} of the crash intervals are narrow (under the coarse step: found or "
              "missed by where the scan's gaps fall; flagged in boundary.csv's narrow column "
              "and left out of avoidable_ttc.png)")
    print(f"{len(df):,} rows ({int(df['crash_from_m'].notna().sum()):,} crash intervals) in "
          f"{out / 'boundary.csv'}; {at['sweeps']} batched sweeps, {at['cases_run']:,} cases, "
          f"coarse step {at['coarse_step_m']:.3f} m, {at['seconds']:.1f} s; total "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


MONTECARLO_FLAGS = {"cases": "--cases", "chunk": "--chunk", "distribution": "--distribution",
                    "ranges": "--ranges", "protocol": "--protocol"}


def cmd_montecarlo(a: argparse.Namespace) -> int:
    from . import montecarlo as mc

    t0 = time.perf_counter()
    try:
        api.check_scenario(a.scenario)
        ranges = mc.parse_ranges(a.ranges, a.scenario)
        names = api.scenario_models(a.scenario, a.models)
        params = _model_params(a, names)
        run_settings = dict(scenario=a.scenario, seed=a.seed, models=names, chunk=a.chunk,
                            distribution=a.distribution, ranges=ranges, protocol=a.protocol,
                            params=params)
        if a.ranges and str(a.distribution).endswith(".json"):
            raise ValueError("--ranges applies to --distribution uniform; a distribution file "
                             "bounds its columns itself")
        run = mc.Run(a.cases, **run_settings)
        mc.check_out(a.out, run)
        if a.num_processes < 1 or not 0 <= a.process_id < a.num_processes:
            raise ValueError(f"--process-id must be in [0, --num-processes - 1] with "
                             f"--num-processes >= 1; got {a.process_id} of {a.num_processes}")
        if a.num_processes > 1 and not a.coordinator:
            raise ValueError("--coordinator HOST:PORT is needed with --num-processes > 1")
        io.check_unlocked(a.out, "Monte Carlo", a.process_id, a.num_processes)
    except (ValueError, TypeError) as e:
        raise UsageError(_flagged(str(e), flags=MONTECARLO_FLAGS)) from None
    if a.num_processes > 1:  # before JAX's backend starts (the device count below)
        mc.start_distributed(a.coordinator, a.num_processes, a.process_id)
    _err(f"jaxcutin montecarlo: {a.cases:,} cases ({a.distribution}) in {run.n_chunks} "
         f"chunks of {a.chunk:,}, models {', '.join(names)}, seed {a.seed}, {_devices()}")
    try:
        est = mc.montecarlo(a.cases, a.out, progress=_err, **run_settings)
    except io.OutInUse as e:  # started meanwhile
        raise UsageError(str(e)) from None
    if est is None:
        return 0
    with pd.option_context("display.width", 120, "display.float_format", "{:.5f}".format):
        print(est.to_string(index=False))
    print(f"wrote {a.out}/estimate.csv (Wilson 95 % intervals), chunks/ and manifest.json "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


RARE_FLAGS = {"method": "--method", "budget": "--budget", "target_rel_err": "--target-rel-err",
              "seed": "--seed", "protocol": "--protocol", "level_size": "--level-size",
              "rho": "--rho", "components": "--components", "defensive": "--defensive",
              "gap_step": "--gap-step", "tol": "--tol", "line_proposal": "--line-proposal"}
RARE_NUMBERS = {"budget": int, "target_rel_err": float, "seed": int, "level_size": int,
                "rho": float, "components": int, "defensive": float, "gap_step": float,
                "tol": float}


def cmd_rare(a: argparse.Namespace) -> int:
    from . import rare

    t0 = time.perf_counter()
    try:
        values = {}
        for dest, kind in RARE_NUMBERS.items():
            raw = getattr(a, dest)
            try:
                values[dest] = kind(raw)
            except ValueError:
                raise ValueError(f"{dest} must be a {'whole ' if kind is int else ''}number; "
                                 f"got {raw!r}") from None
        try:
            from . import openscenario  # FILE.json, or a Stochastic FILE.xosc

            dist = openscenario.load_distribution(a.distribution)
        except (ValueError, OSError) as e:
            raise ValueError(f"--distribution {a.distribution}: {e}") from None
        names = api.scenario_models("cut_in", a.models)
        params = _model_params(a, names)
        run_settings = dict(models=names, method=a.method, protocol=a.protocol,
                            params=params, line_proposal=a.line_proposal, **values)
        run = rare.Run(dist, **run_settings)
        rare.check_out(a.out, run)
        io.check_unlocked(a.out, "rare-event")
    except (ValueError, TypeError) as e:
        raise UsageError(_flagged(str(e), flags=RARE_FLAGS)) from None
    _err(f"jaxcutin rare: method {run.method}, models {', '.join(names)}, budget "
         f"{run.budget:,} simulations a model, target relative error {run.target:g}, seed "
         f"{run.seed}, {_devices()}")
    try:
        est = rare.rare(dist, a.out, progress=_err, **run_settings)
    except io.OutInUse as e:  # started meanwhile
        raise UsageError(str(e)) from None
    with pd.option_context("display.width", 140, "display.float_format", "{:.4g}".format):
        print(est.to_string(index=False))
    for row in est.itertuples(index=False):
        if row.p == 0:
            print(f"{row.model}: no crash was found; p is 0 with a one-sided 95 % upper "
                  f"bound of {row.ci_high:.3g}")
        elif row.p != row.p:  # NaN
            print(f"{row.model}: the budget ended before the estimate's stage: no estimate "
                  "(a larger --budget or a smaller --level-size)")
    where = "lines/" if run.method == "line" else "samples/"
    print(f"wrote {a.out}/estimate.csv, {where}, manifest.json and rare.png "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_falsify(a: argparse.Namespace) -> int:
    from . import falsify as fz

    t0 = time.perf_counter()
    try:
        values = {}
        for dest in ("budget", "seed"):
            try:
                values[dest] = int(getattr(a, dest))
            except ValueError:
                raise ValueError(f"{dest} must be a whole number; got "
                                 f"{getattr(a, dest)!r}") from None
        fz.check_args(a.method, values["budget"], values["seed"])
        try:
            from . import openscenario  # FILE.json, or a Stochastic FILE.xosc

            dist = openscenario.load_distribution(a.distribution)
        except (ValueError, OSError) as e:
            raise ValueError(f"--distribution {a.distribution}: {e}") from None
        names = api.scenario_models("cut_in", a.models)
        api.check_protocol(a.protocol)
        params = _model_params(a, names)
        out = io.check_out_dir(a.out)
    except (ValueError, TypeError) as e:
        raise UsageError(_flagged(str(e), flags={"method": "--method", "budget": "--budget",
                                                 "seed": "--seed"})) from None
    _err(f"jaxcutin falsify: method {a.method}, models {', '.join(names)}, budget "
         f"{values['budget']:,} simulations a model, seed {values['seed']}, {_devices()}")
    df = fz.falsify(dist, out, names, a.method, values["budget"], values["seed"], a.protocol,
                    params, progress=_err)
    cols = ["model", "found", "simulations_to_first_crash", "simulations", "best_log_density",
            "ego_kmh", "cut_in_kmh", "long_dist", "lat_vel", "crash_type"]
    with pd.option_context("display.width", 140, "display.float_format", "{:.4g}".format):
        print(df[cols].to_string(index=False))
    print(f"wrote {out}/failures.csv, cases.csv, traces/ and failures.png "
          f"({time.perf_counter() - t0:.1f} s); run the failures with: jaxcutin sweep "
          f"--cases {out}/cases.csv --models ...")
    return 0


def cmd_robustness(a: argparse.Namespace) -> int:
    from . import robustness as rob

    try:
        levels = [x.strip() for x in a.levels.split(",") if x.strip()]
        try:
            levels = [float(x) for x in levels]
        except ValueError:
            raise ValueError(f"--levels must be comma-separated numbers; got {a.levels!r}") \
                from None
        draws = _integer(a, "draws", 1, 100_000, 3)
        seed = _integer(a, "seed", 0, 2**63 - 1, 0)
        flags = {"kind": "--kind", "levels": "--levels", "draws": "--draws",
                 "latency_mode": "--latency-mode"}
        levels = rob.check_args(a.kind, levels, draws, a.latency_mode, flags)
        if a.protocol not in ("jrc", "full", "both"):
            raise ValueError(f"--protocol must be jrc, full or both; got {a.protocol!r}")
        api.check_scenario("cut_in").grid_names(a.speed_range)
        names = api.scenario_models("cut_in", a.models)
        params = _model_params(a, names)
        out = io.check_out_dir(a.out)
    except (ValueError, TypeError) as e:
        raise UsageError(_flagged(str(e))) from None
    _err(f"jaxcutin robustness: {a.kind} at {', '.join(f'{v:g}' for v in levels)}, {draws} "
         f"draw(s), {a.speed_range} grid(s), models {', '.join(names)}, protocol {a.protocol}, "
         f"{_devices()}")
    t0 = time.perf_counter()
    curve, versus = rob.robustness(a.kind, levels, draws, a.speed_range, names, seed,
                                   a.protocol, a.latency_mode, params, progress=_err)
    for path in rob.write(curve, versus, out):
        _err(f"wrote {path}")
    cols = ["model", "protocol", "level", "crash_pct", "ci_low", "ci_high",
            "unneeded_braking_pct", "mean_peak_decel_mps2"]
    print(curve[cols].round(2).to_string(index=False))
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_reproduce(a: argparse.Namespace) -> int:
    from . import reproduce as rp

    t0 = time.perf_counter()
    try:
        rp.check_out(a.out, a.force)
    except ValueError as e:
        raise UsageError(str(e)) from None

    def progress(msg: str) -> None:
        _err(f"[{time.perf_counter() - t0:5.1f} s] {msg}")

    _err(f"jaxcutin reproduce: every table and figure of the paper into {a.out}, "
         f"{_devices()}")
    path = rp.reproduce(a.out, force=True, progress=progress)
    print(f"wrote {path} with its tables and figures ({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_tune(a: argparse.Namespace) -> int:
    from . import tuning as tune

    try:
        tune.check_args(a.objective, a.steps, a.lr)
        out = io.check_out_file(a.out)
    except ValueError as e:
        raise UsageError(_flagged(str(e))) from None
    every = max(1, a.steps // 20)

    def progress(step: int, loss: float) -> None:
        if step % every == 0 or step == a.steps:
            _err(f"step {step:5d}  loss {loss:.6f}")

    try:
        r = tune.tune(a.objective, a.steps, a.lr, a.seed, progress=progress)
    except tune.TuneError as e:
        raise UsageError(str(e)) from None
    tune.write_params(r.params, out)
    paper = r.start if a.seed == 0 else None
    print(f"loss {r.losses[0]:.4f} -> {r.losses[-1]:.4f} in {a.steps} steps")
    for name in tune.NAMES:
        ref = f" (start {getattr(paper, name):.4g})" if paper is not None else ""
        print(f"{name} = {getattr(r.params, name):.6g}{ref}")
    how = (f"balanced accuracy {r.balanced_accuracy:.3f}" if a.objective == "labels"
           else "fitted with the constants")
    print(f"threshold = {r.params.threshold:.4g} ({how})")
    print(f"wrote {out}; use it with jaxcutin sweep --models DBN --dbn-params {out}")
    return 0


FLAG_VALUES = ("ego_speed", "cut_in_speed", "front_distance", "lateral_speed",
               "max_deceleration")


def _one_case_values(a: argparse.Namespace, scn) -> dict:
    given = {f"--{k.replace('_', '-')}": getattr(a, k) for k in FLAG_VALUES}
    wanted = scn.one_case_flags
    missing = [flag for flag in wanted.values() if given[flag] is None]
    if missing:
        raise ValueError(f"{a.scenario} needs {', '.join(missing)}")
    extra = [f for f, v in given.items() if v is not None and f not in wanted.values()]
    if extra:
        raise ValueError(f"{', '.join(extra)} do(es) not apply to {a.scenario}")
    return scn.from_flags({col: given[flag] for col, flag in wanted.items()})


def _flag_message(msg: str, scn) -> str:
    for name, flag in scn.one_case_flags.items():
        msg = msg.replace(name, f"{flag} ({name})")
    return msg.replace("; row 0 has", "; got")


def cmd_one_case(a: argparse.Namespace) -> int:
    try:
        scn = api.check_scenario(a.scenario)
    except ValueError as e:
        raise UsageError(_flagged(str(e))) from None
    try:
        model_registry.get(a.model)  # one model ('all' is for sweep)
        api.scenario_models(a.scenario, [a.model])
        api.check_dtype(a.dtype)
        api.check_protocol(a.protocol)
        if a.protocol not in scn.protocols:
            raise ValueError(f"--protocol {a.protocol} is for cut_in only, not {a.scenario}")
        values = _one_case_values(a, scn)
        scn.validate(pd.DataFrame({k: [v] for k, v in values.items()}))
        perception, _, seed = _perception(a)
        draw = _integer(a, "draw", 0, 99_999, 0)
        if perception is None and (a.draw is not None or a.seed is not None):
            flag = "--draw" if a.draw is not None else "--seed"
            raise ValueError(f"{flag} needs --noise-pos, --noise-speed or --latency")
        out = io.check_out_file(a.out) if a.out else None
    except ValueError as e:
        raise UsageError(_flagged(_flag_message(str(e), scn), "--model")) from None
    try:
        params = _model_params(a, [a.model]).get(a.model)
    except ValueError as e:
        raise UsageError(str(e)) from None

    model = model_registry.get(a.model)
    df, outcomes = api.traces(a.model, pd.DataFrame({k: [v] for k, v in values.items()}),
                             params=params, dtype=a.dtype, protocol=a.protocol,
                             scenario=a.scenario, perception=perception, seed=seed, draw=draw)
    df, outcome = df.drop(columns="case"), outcomes.iloc[0].to_dict()
    print(scn.case_line(a.model, values))
    for line in scn.describe(model, outcome):
        print(line)
    if model.describe_trace is not None:
        for line in model.describe_trace(df, params or model.params_cls()):
            print(line)
    print(f"steps run: {int(df['active'].sum())} of {scn.steps_of(df)}")
    if perception is not None:
        from . import perception as percep

        note = percep.latency_note(perception)
        if note:
            print(note)
        run = df[df["active"]]
        err = {c: (run[f"perceived_{c}"] - run[c]).std() for c in ("cut_y_m", "cut_vy_mps")
               if c in run}
        print(f"perception {perception.label()}, seed {seed}, draw {draw}: perceived minus "
              "true, standard deviation: "
              + ", ".join(f"{c} {v:.3f}" for c, v in err.items())
              + f"; latency {run['latency_steps'].mean():.2f} steps on average"
              + ("; the DBN's filter restarted "
                 f"{int(outcome['le_restarts'])} times" if "le_restarts" in outcome else ""))
    return _write_trace(df, out)


def _write_trace(df: pd.DataFrame, out) -> int:
    if out is not None:
        io.write_csv_atomic(df, out)
        print(f"wrote {len(df)} rows (one per sample) to {out}")
    return 0


class _Version(argparse.Action):
    """``--version``, printed as it is (argparse's own action wraps long paths)."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(_version_text())
        parser.exit()


def _version_text() -> str:
    from . import __version__, _config

    folder = _config.cache_dir()
    where = f"compilation cache: {folder}" if folder else "compilation cache: off"
    return f"jaxcutin {__version__}; {where}"


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.no_cache:
        from . import _config

        _config.configure_cache(enabled=False)
    try:
        if args.command == "sweep":
            return cmd_sweep(args)
        if args.command == "reproduce":
            return cmd_reproduce(args)
        if args.command == "tune":
            return cmd_tune(args)
        if args.command == "boundary":
            return cmd_boundary(args)
        if args.command == "montecarlo":
            return cmd_montecarlo(args)
        if args.command == "robustness":
            return cmd_robustness(args)
        if args.command == "rare":
            return cmd_rare(args)
        if args.command == "falsify":
            return cmd_falsify(args)
        if args.command == "export":
            from . import export

            return export.cmd(args, UsageError)
        return cmd_one_case(args)
    except UsageError as e:
        _err(f"jaxcutin {args.command}: error: {e}")
        return 2
    except KeyboardInterrupt:
        _err("interrupted; no partial file was left behind")
        return 130
    except BrokenPipeError:  # e.g. piped into `head`: stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

