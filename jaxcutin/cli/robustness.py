"""``jaxcutin robustness``: crash %, unneeded braking and braking under noise or latency levels."""

from __future__ import annotations

import argparse
import time

from .. import api, io
from .common import UsageError, _devices, _err, _flagged, _integer, _model_params, _params_flags


def add_parser(sub, common) -> None:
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


def run(a: argparse.Namespace) -> int:
    from .. import robustness as rob

    try:
        levels = [x.strip() for x in a.levels.split(",") if x.strip()]
        try:
            levels = [float(x) for x in levels]
        except ValueError:
            raise ValueError(f"--levels must be comma-separated numbers; got {a.levels!r}") \
                from None
        draws = _integer(a, "draws", 3)
        seed = _integer(a, "seed", 0)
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
