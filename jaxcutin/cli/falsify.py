"""``jaxcutin falsify``: each model's most likely crash under a scenario distribution."""

from __future__ import annotations

import argparse
import time

import pandas as pd

from .. import api, checks, io
from .common import UsageError, _devices, _err, _flagged, _model_params, _params_flags


def add_parser(sub, common) -> None:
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


def run(a: argparse.Namespace) -> int:
    from .. import falsify as fz

    t0 = time.perf_counter()
    try:
        values = {dest: checks.parse(getattr(a, dest), dest) for dest in ("budget", "seed")}
        fz.check_args(a.method, values["budget"], values["seed"])
        try:
            from .. import openscenario  # FILE.json, or a Stochastic FILE.xosc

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
