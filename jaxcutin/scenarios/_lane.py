"""What JRC-FSM's two lane scenarios (cut-out, car-following) share.

Both follow JRC-FSM (``utility/comparison_cut_out.py``,
``utility/comparison_car_following.py``), with FSM, CC_human_driver and RSS, each
starting at its own initial gap (the model's ``initial_gap_m``: FSM's and RSS's safe
distances, CC_human_driver's 2 s). Both cars drive at the same speed; the ego is
4.3 m long and 1.9 m wide, 10 Hz, 349 loop steps; a case ends after a step at
which the ego's speed is 0 (car-following: or at its first crash).

Reg157 and the DBN are not run there: JRC-FSM defines no initial gap for Reg157 and
its in-lane Reg157 check is a stub that is always unsafe, so there is no reference
behaviour to reproduce; the DBN reads lateral evidence of a cut-in.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pandas as pd

from .. import models as model_registry
from ..models.base import Obs
from . import cut_in
from .base import Scenario

LOOP_STEPS = cut_in.HORIZON_SAMPLES - 1  # JRC-FSM: for i in range(iterations - 1)
JRC_NAMES = {"crash": "Crash", "crash_front": "Crash_front", "pfs": "PFS", "cfs": "CFS"}
UNITS = {"velocity": "km/h", "front_distance": "m", "lateral_velocities": "m/s",
         "max_deceleration": "g"}


def initial_gaps(model, params, v_mps: np.ndarray) -> np.ndarray:
    """The model's own initial gap at each speed (host, numpy)."""
    return np.asarray(model.initial_gap_m(params, v_mps), dtype=np.float64)


def common_leaves(n: int, dtype) -> dict:
    """The per-case constants both lane scenarios' cases hold."""
    def full(x):
        return np.full(n, x, dtype=dtype)

    return dict(freq_hz=full(cut_in.FREQ_HZ), length_m=full(cut_in.LENGTH_M),
                width_m=full(cut_in.WIDTH_M), follow_accel_mps2=full(cut_in.FOLLOW_ACCEL_MPS2),
                one=full(1.0), stop_ok=np.ones(n, dtype=bool))


def obs(c, carry, x, y, vx, vy, length, width) -> Obs:
    """What the ego sees of the vehicle at ``(x, y)`` moving at ``(vx, vy)``."""
    return Obs(
        ego_x_m=carry.ego_x_m, ego_y_m=jnp.zeros_like(x), ego_v_mps=carry.ego_v_mps,
        ego_v_prev_mps=carry.ego_v_prev_mps, cut_x_m=x, cut_y_m=y, cut_vx_mps=vx,
        cut_vy_mps=vy, length_m=c.length_m, width_m=c.width_m, freq_hz=c.freq_hz,
        cut_length_m=length, cut_width_m=width,
    )


class LaneScenario(Scenario):
    """A lane scenario: one grid, the model's own initial gap, JRC-FSM's per-model file."""

    units = UNITS
    horizon_steps = LOOP_STEPS
    jrc_columns: tuple[str, ...] = ()  # JRC-FSM's header (PFS, CFS only for FSM)

    def supports(self, model) -> str | None:
        if self.name not in model.checks or model.initial_gap_m is None:
            lane = [n for n, m in model_registry.REGISTRY.items()
                    if self.name in m.checks and m.initial_gap_m is not None]
            return (f"{model.name} has no {self.name} check (JRC-FSM compares "
                    f"{', '.join(lane)} there)")
        return super().supports(model)

    def start(self, c, static):
        return c.ego_v_mps / c.freq_hz, self.start_world(c), 0, None

    def n_steps(self, static) -> int:
        return LOOP_STEPS

    def result_frame(self, model, frame, extra, out, protocol) -> pd.DataFrame:
        res = frame.copy()
        res.insert(0, "model", model.name)
        res["crash"] = np.asarray(out["crash"])
        for k in ("crash_front", "speed_difference"):
            if k in out:
                res[k] = np.asarray(out[k], dtype=bool if k == "crash_front" else np.float64)
        res["initial_distance"] = extra["initial_distance"]
        nan = np.full(len(frame), np.nan)
        for k in ("pfs", "cfs"):
            res[k] = np.asarray(out[k], dtype=np.float64) if model.writes_fuzzy else nan
        return res[list(self.result_columns)]

    def summary(self, results: pd.DataFrame) -> pd.DataFrame:
        """Per (model, velocity): cases, crashes, crash % (and the car ahead's own
        crashes in cut-out)."""
        agg = {"cases": ("crash", "size"), "crashes": ("crash", "sum")}
        if "crash_front" in results.columns:
            agg["front_crashes"] = ("crash_front", "sum")
        out = results.groupby(["model", "velocity"], sort=False).agg(**agg).reset_index()
        out["crash_pct"] = 100.0 * out["crashes"] / out["cases"]
        return out

    def jrc_parts(self, results: pd.DataFrame):
        """``{scenario}/{model}_{scenario}.csv`` per model, with JRC-FSM's columns."""
        source = {JRC_NAMES.get(c, c): c for c in results.columns}
        for model, rows in results.groupby("model", sort=False).indices.items():
            fuzzy = model_registry.get(model).writes_fuzzy
            cols = [c for c in self.jrc_columns if fuzzy or c not in ("PFS", "CFS")]
            yield (Path(self.name) / f"{model}_{self.name}.csv", rows,
                   {c: source[c] for c in cols})

    def describe(self, model, outcome) -> list[str]:
        lines = [f"initial gap (the model's own): {outcome['initial_distance']:.2f} m",
                 f"crash: {'yes' if outcome['crash'] else 'no'}"]
        if model.writes_fuzzy:
            lines.append(f"PFS {outcome['pfs']:.3f}, CFS {outcome['cfs']:.3f}")
        return lines
