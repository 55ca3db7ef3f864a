"""``jaxcutin one-case``: one case, with a per-step trace."""

from __future__ import annotations

import argparse

import pandas as pd

from .. import api, io, scenarios
from .. import models as model_registry
from .common import (
    UsageError,
    _flagged,
    _integer,
    _model_params,
    _params_flags,
    _perception,
    _perception_flags,
)


def add_parser(sub, common) -> None:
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


def run(a: argparse.Namespace) -> int:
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
        draw = _integer(a, "draw", 0)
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
        from .. import perception as percep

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
