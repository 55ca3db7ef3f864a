"""``jaxcutin boundary``: crash boundaries: every crash interval of initial gap, to tol."""

from __future__ import annotations

import argparse
import time

from .. import api, io
from .common import UsageError, _devices, _err, _flagged, _model_params, _params_flags


def add_parser(sub, common) -> None:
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


def run(a: argparse.Namespace) -> int:
    from .. import boundaries as bd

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
