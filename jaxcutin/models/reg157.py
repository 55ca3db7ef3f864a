"""Reg157: the ALKS regulation's own cut-in criterion.

Source: UN Regulation No. 157, paragraph 5.2.5.2; implemented as in JRC-FSM
``utility/models.py`` (``Reg157_check_safety_cut_in``, ``Reg157_react``).

check, cut-in: safe when the ego is ahead, or the lateral clearance exceeds
``lat_safe_dist``, or the time gap ``|gap_long / (v_ego - v_cut)|`` exceeds
``(v_ego - v_cut) / (2 * max_decel) + reaction_time + ttc_margin``.

react: ``reaction_time`` without braking, then a flat ``max_decel`` (the
deceleration state is not updated, as in the reference).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from .. import ops
from .base import (
    BrakeState,
    Check,
    Obs,
    SafetyModel,
    brake_init,
    count_down,
    ego_ahead,
    lat_gap_m,
    lon_gap_m,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reg157Params:
    reaction_time_s: float = 0.35
    max_decel_mps2: float = 6.0
    lat_safe_dist_m: float = 0.5
    ttc_margin_s: float = 0.1

    RANGES: ClassVar[dict] = {
        "reaction_time_s": (0.0, 10.0, True, True),
        "max_decel_mps2": (0.0, 20.0, False, True),
        "lat_safe_dist_m": (0.0, 10.0, True, True),
        "ttc_margin_s": (0.0, 10.0, True, True),
    }


def init(p: Reg157Params) -> BrakeState:
    return brake_init(p.reaction_time_s)


def check(p: Reg157Params, state: BrakeState, o: Obs) -> tuple[Check, BrakeState]:
    op = ops.current()
    dv = o.ego_v_mps - o.cut_vx_mps
    limit = dv / (2 * p.max_decel_mps2) + p.reaction_time_s + p.ttc_margin_s
    # |gap / dv| > limit, the time gap (written |(|gap| / dv)|: the same value)
    large_ttc = op.ratio_gt(lon_gap_m(o), dv, limit)
    safe = op.or_(op.or_(ego_ahead(o), lat_gap_m(o) > p.lat_safe_dist_m), large_ttc)
    zero = jnp.zeros_like(o.ego_v_mps)
    return Check(safe=safe, stop=jnp.zeros_like(safe), cfs=zero, pfs=zero), state


def react(p: Reg157Params, state: BrakeState, o: Obs, c: Check) -> tuple[jax.Array, BrakeState]:
    op = ops.current()
    running, counted = count_down(state, o)
    v_brake = op.py_max(o.ego_v_mps - p.max_decel_mps2 / o.freq_hz, 0.0)
    return op.where(running, o.ego_v_mps, v_brake), counted


MODEL = SafetyModel(
    "Reg157", Reg157Params, init, {"cut_in": check}, react, smooth=True, colour="tab:purple",
    marker="D",
    source="UN Regulation No. 157, paragraph 5.2.5.2 (JRC-FSM utility/models.py)",
)
