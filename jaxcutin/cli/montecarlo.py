"""``jaxcutin montecarlo``: sampled cut-in cases in chunks: crash probabilities with intervals."""

from __future__ import annotations

import argparse
import time

import pandas as pd

from .. import api, io, scenarios
from .common import UsageError, _devices, _err, _flagged, _model_params, _params_flags


def add_parser(sub, common) -> None:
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
    m.add_argument("--no-measures", dest="measures", action="store_false",
                   help="cut_in: leave out the crash severity and criticality measures "
                        "(impact speed and type, THW, headway, ALongReq, TET, TIT: not in "
                        "the chunks) for a faster run of the crash probabilities")
    m.add_argument("--coordinator", metavar="HOST:PORT",
                   help="several processes or hosts: jax.distributed's coordinator (process "
                        "0's address); with --num-processes and --process-id")
    m.add_argument("--num-processes", type=int, default=1,
                   help="processes in the run (default 1)")
    m.add_argument("--process-id", type=int, default=0, help="this process, 0 .. N - 1")
    _params_flags(m)


MONTECARLO_FLAGS = {"cases": "--cases", "chunk": "--chunk", "distribution": "--distribution",
                    "ranges": "--ranges", "protocol": "--protocol", "seed": "--seed",
                    "measures": "--no-measures"}


def run(a: argparse.Namespace) -> int:
    from .. import montecarlo as mc

    t0 = time.perf_counter()
    try:
        api.check_scenario(a.scenario)
        ranges = mc.parse_ranges(a.ranges, a.scenario)
        names = api.scenario_models(a.scenario, a.models)
        params = _model_params(a, names)
        run_settings = dict(scenario=a.scenario, seed=a.seed, models=names, chunk=a.chunk,
                            distribution=a.distribution, ranges=ranges, protocol=a.protocol,
                            params=params, measures=a.measures)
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
         f"chunks of {a.chunk:,}, models {', '.join(names)}, seed {a.seed}, "
         f"{'' if a.measures else 'without the measures, '}{_devices()}")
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
