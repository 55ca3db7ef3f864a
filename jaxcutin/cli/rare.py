"""``jaxcutin rare``: rare crash probabilities under a scenario distribution."""

from __future__ import annotations

import argparse
import time

import pandas as pd

from .. import api, checks, io
from .common import UsageError, _devices, _err, _flagged, _model_params, _params_flags


def add_parser(sub, common) -> None:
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


RARE_FLAGS = {"method": "--method", "budget": "--budget", "target_rel_err": "--target-rel-err",
              "seed": "--seed", "protocol": "--protocol", "level_size": "--level-size",
              "rho": "--rho", "components": "--components", "defensive": "--defensive",
              "gap_step": "--gap-step", "tol": "--tol", "line_proposal": "--line-proposal"}
RARE_NUMBERS = {"budget": int, "target_rel_err": float, "seed": int, "level_size": int,
                "rho": float, "components": int, "defensive": float, "gap_step": float,
                "tol": float}


def run(a: argparse.Namespace) -> int:
    from .. import rare

    t0 = time.perf_counter()
    try:
        values = {dest: checks.parse(getattr(a, dest), dest, kind)
                  for dest, kind in RARE_NUMBERS.items()}
        try:
            from .. import openscenario  # FILE.json, or a Stochastic FILE.xosc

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
