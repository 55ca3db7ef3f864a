"""Model parameters from users (``--params MODEL=FILE.json``): read, checked, written.

Every model's parameters are a frozen dataclass (a pytree). Its class may declare

* ``RANGES``: ``{field: (low, high, low inclusive, high inclusive)}`` (default: any
  finite number); a nested parameters dataclass (the DBN's ``cc``) has its own;
* ``REQUIRED``: fields a file must give (default: none; the others keep their
  literature defaults).

Integer fields (a default of type ``int``) must be whole numbers. Unknown keys,
non-numbers, booleans and non-finite values are errors naming the model and field.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

ANY = (-np.inf, np.inf, False, False)


def _range_text(lo, hi, lo_in, hi_in) -> str:
    def end(x):
        return "inf" if np.isinf(x) else f"{x:g}"

    return f"{'[' if lo_in else '('}{end(lo)}, {end(hi)}{']' if hi_in else ')'}"


def _nested(f: dataclasses.Field) -> bool:
    default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    return dataclasses.is_dataclass(default)


def _integer(f: dataclasses.Field) -> bool:
    return isinstance(f.default, int) and not isinstance(f.default, bool)


def checked(where: str, key: str, value, bounds=ANY, integer: bool = False):
    """``value`` as a float (or int), or ValueError naming ``where`` and ``key``."""
    lo, hi, lo_in, hi_in = bounds
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}{key} must be a number, got {type(value).__name__} {value!r}")
    if integer and float(value) != int(value):
        raise ValueError(f"{where}{key} must be a whole number, got {value!r}")
    v = float(value)
    ok = np.isfinite(v) and (v >= lo if lo_in else v > lo) and (v <= hi if hi_in else v < hi)
    if not ok:
        raise ValueError(f"{where}{key} must be finite and in {_range_text(*bounds)}, "
                         f"got {value!r}")
    return int(value) if integer else v


def validate(p, where: str = "", prefix: str = ""):
    """``p`` if every field is a finite number in its class's range; else ValueError."""
    ranges = getattr(type(p), "RANGES", {})
    for f in dataclasses.fields(p):
        value = getattr(p, f.name)
        if dataclasses.is_dataclass(value):
            validate(value, where, f"{prefix}{f.name}.")
        else:
            checked(where, prefix + f.name, value, ranges.get(f.name, ANY), _integer(f))
    return p


def from_dict(cls, d, where: str = ""):
    """``cls`` from a mapping (a parameters file): unknown keys are errors, nested
    dataclass fields are objects of their own fields, missing fields keep their
    defaults except those in ``cls.REQUIRED``."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}the parameters must be a JSON object, got "
                         f"{type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    missing = [k for k in getattr(cls, "REQUIRED", ()) if k not in d]
    if missing:
        raise ValueError(f"{where}file is missing {', '.join(missing)} "
                         f"(required: {', '.join(cls.REQUIRED)})")
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"{where}file has unknown keys {', '.join(unknown)}; "
                         f"allowed: {', '.join(fields)}")
    ranges = getattr(cls, "RANGES", {})
    values = {}
    for key, value in d.items():
        f = fields[key]
        if _nested(f):
            sub = type(f.default_factory() if f.default_factory is not dataclasses.MISSING
                       else f.default)
            if not isinstance(value, dict):
                raise ValueError(f"{where}{key} must be an object of "
                                 f"{', '.join(x.name for x in dataclasses.fields(sub))}")
            values[key] = from_dict(sub, value, f"{where}{key}.")
        else:
            values[key] = checked(where, key, value, ranges.get(key, ANY), _integer(f))
    return validate(cls(**values), where)


def to_dict(p) -> dict:
    """The mapping :func:`from_dict` reads (for JSON files)."""
    return jax.tree.map(lambda v: v.item() if hasattr(v, "item") else v, dataclasses.asdict(p))


def load(model, path, flag: str = "--params") -> object:
    """Read ``model``'s parameters from a JSON file; errors name ``flag``, the model and
    the field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{flag}: cannot read {path}: {e.strerror}") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{flag}: {path} is not valid JSON: {e}") from None
    p = from_dict(model.params_cls, d, where=f"{flag} {model.name} ({path}): ")
    return model.validate(p) if model.validate else p

