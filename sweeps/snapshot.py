"""Pin every noiseless output bit for bit: write a snapshot, or compare with one.

    python sweeps/snapshot.py write SNAP.json     # on main, before a change
    python sweeps/snapshot.py check SNAP.json     # after it: exit 1 on any difference

The snapshot holds a SHA-256 of every result column of: both cut-in grids x every model
x both protocols, the lane scenarios' grids with their models, 400 off-grid cut-in cases
(every model, both protocols, float64 and float32), and the per-step traces of a few
cases of every model. A refactor that changes no number leaves every hash as it was.
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np
import pandas as pd

import jaxcutin
from jaxcutin import api, scenarios


def _digest(frame: pd.DataFrame) -> dict:
    out = {}
    for col in frame.columns:
        values = frame[col].to_numpy()
        data = (values.astype("U").tobytes() if values.dtype == object
                else np.ascontiguousarray(values).tobytes())
        out[col] = hashlib.sha256(data).hexdigest()[:20]
    return out


def offgrid(n: int = 400, seed: int = 7) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    ego = rng.uniform(5, 150, n)
    return pd.DataFrame({"ego_kmh": ego, "cut_in_kmh": ego * rng.uniform(0, 0.99, n),
                         "long_dist": rng.uniform(0.5, 130, n), "lat_vel": rng.uniform(0, 2.5, n)})


def snapshot() -> dict:
    snap = {}
    for protocol in ("jrc", "full"):
        res = api.sweep(models="all", protocol=protocol)
        for model, g in res.groupby("model", sort=False):
            snap[f"cut_in/grids/{protocol}/{model}"] = _digest(g)
        for dtype in ("float64", "float32"):
            res = api.sweep(models="all", cases=offgrid(), protocol=protocol, dtype=dtype)
            for model, g in res.groupby("model", sort=False):
                snap[f"cut_in/offgrid/{protocol}/{dtype}/{model}"] = _digest(g)
    for name in scenarios.REGISTRY:
        if name == "cut_in":
            continue
        res = api.sweep(scenario=name)
        for model, g in res.groupby("model", sort=False):
            snap[f"{name}/grid/{model}"] = _digest(g)
    cases = offgrid(6, seed=3)
    for model in api.scenario_models("cut_in", "all"):
        steps, outcomes = api.traces(model, cases)
        snap[f"cut_in/traces/{model}"] = _digest(steps)
        snap[f"cut_in/traces/{model}/outcomes"] = _digest(outcomes)
    return snap


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("write", "check"):
        print(__doc__)
        return 2
    snap = snapshot()
    snap["_version"] = jaxcutin.__version__
    if argv[0] == "write":
        with open(argv[1], "w") as f:
            json.dump(snap, f, indent=1, sort_keys=True)
        print(f"wrote {len(snap) - 1} outputs to {argv[1]}")
        return 0
    with open(argv[1]) as f:
        have = json.load(f)
    bad = []
    for key, cols in have.items():
        if key.startswith("_"):
            continue
        now = snap.get(key)
        if now is None:
            bad.append(f"{key}: missing now")
            continue
        bad += [f"{key}.{c}: differs" for c, h in cols.items() if now.get(c) != h]
    print("\n".join(bad) if bad else f"all {len(have) - 1} outputs equal, bit for bit")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
