"""What the commands share: the common flags, the error line, the checks of the flags
every command reads (``--params``, perception) and the devices line."""

from __future__ import annotations

import argparse
import re
import sys

import pandas as pd

from .. import checks
from .. import models as model_registry
from ..models import params as model_params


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


def common_parser() -> argparse.ArgumentParser:
    """The parent parser of every command: its common flags."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--no-cache", action="store_true",
                        help="compile afresh, without the persistent compilation cache "
                             "(also JAXCUTIN_NO_CACHE=1; jaxcutin --version shows its folder)")
    return common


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


INTEGERS = {"draws": checks.draws, "seed": checks.seed, "draw": checks.draw}


def _integer(a: argparse.Namespace, dest: str, default: int) -> int:
    """The flag ``dest`` (``draws``, ``seed`` or ``draw``: :mod:`jaxcutin.checks`) from its
    text, or ``default`` where it is not given."""
    raw = getattr(a, dest, None)
    if raw is None:
        return default
    return INTEGERS[dest](raw, PERCEPTION_FLAGS[dest], text=True)


def _perception(a: argparse.Namespace):
    """``(Perception or None, draws, seed)`` from the perception flags (checked)."""
    from .. import perception as percep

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
    draws = _integer(a, "draws", 1)
    seed = _integer(a, "seed", 0)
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
