"""CC_human_driver: the careful and competent human driver of UNECE R157.

Source: UN Regulation No. 157 (ALKS), Annex 4, Appendix 3; implemented as in
JRC-FSM ``utility/models.py`` (``CC_check_safety_cut_in``, ``CC_react``).

check, cut-in: safe when the ego is ahead of the cut-in car, or the lateral
clearance is positive, or ``|gap_long / (v_ego - v_cut)| > critical_ttc``;
in that last case the reference also ends the case at once (its
``large_TTC`` flag), which is part of every published CC_human_driver number.

In the lane scenarios (cut-out, car-following) JRC-FSM's CC_human_driver check
is always unsafe and its initial gap is ``2 s * v`` (``CC_distance``).

react: ``reaction_time`` of releasing the pedal (``release_decel``, speed not
clamped at 0), then the deceleration ramps by ``jerk`` to ``max_decel``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .. import ops
from .base import (
    BrakeState,
    Check,
    Obs,
    SafetyModel,
    brake_init,
    count_down,
    ego_ahead,
    jerk_limited_brake,
    lat_gap_m,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CCParams:
    reaction_time_s: float = 0.75
    jerk_mps3: float = 12.65
    max_decel_mps2: float = 0.774 * 9.81
    release_decel_mps2: float = 0.4
    critical_ttc_s: float = 2.0

    RANGES: ClassVar[dict] = {
        "reaction_time_s": (0.0, 10.0, True, True),
        "jerk_mps3": (0.0, np.inf, False, False),
        "max_decel_mps2": (0.0, 20.0, False, True),
        "release_decel_mps2": (0.0, 20.0, True, True),
        "critical_ttc_s": (0.0, 60.0, False, True),
    }


def init(p: CCParams) -> BrakeState:
    return brake_init(p.reaction_time_s)


def large_ttc(p: CCParams, o: Obs):
    """``|gap_long / (v_ego - v_cut)| > critical_ttc`` (the reference's ``large_TTC``)."""
    gap = o.cut_x_m - o.ego_x_m - o.length_m / 2 - o.cut_length_m / 2
    return ops.current().ratio_gt(gap, o.ego_v_mps - o.cut_vx_mps, p.critical_ttc_s)


def check(p: CCParams, state: BrakeState, o: Obs) -> tuple[Check, BrakeState]:
    op = ops.current()
    ahead = ego_ahead(o)
    lat_clear = lat_gap_m(o) > 0
    large = large_ttc(p, o)
    stop = op.and_(op.and_(op.not_(ahead), op.not_(lat_clear)), large)
    zero = jnp.zeros_like(o.ego_v_mps)
    safe = op.or_(op.or_(ahead, lat_clear), large)
    return Check(safe=safe, stop=stop, cfs=zero, pfs=zero), state


def react(p: CCParams, state: BrakeState, o: Obs, c: Check) -> tuple[jax.Array, BrakeState]:
    op = ops.current()
    running, counted = count_down(state, o)
    decel, v_brake = jerk_limited_brake(state, o, p.jerk_mps3, p.max_decel_mps2)
    v_release = o.ego_v_mps - p.release_decel_mps2 / o.freq_hz
    new = BrakeState(
        decel_mps2=op.where(running, p.release_decel_mps2, decel),
        rt_left_s=counted.rt_left_s,
    )
    return op.where(running, v_release, v_brake), new


def lane_check(p: CCParams, state: BrakeState, o: Obs) -> tuple[Check, BrakeState]:
    """In JRC-FSM's lane scenarios CC_human_driver is never safe (``CC_check_safety``):
    the ego reacts from the first step it watches the car ahead."""
    zero = jnp.zeros_like(o.ego_v_mps)
    unsafe = jnp.zeros_like(o.ego_v_mps, dtype=bool)
    return Check(safe=unsafe, stop=unsafe, cfs=zero, pfs=zero), state


def initial_gap_m(p: CCParams, v_mps):
    """CC_human_driver's initial gap in the lane scenarios: 2 s of the ego's speed."""
    return 2 * np.asarray(v_mps, dtype=np.float64)


MODEL = SafetyModel(
    "CC_human_driver", CCParams, init,
    {"cut_in": check, "cut_out": lane_check, "car_following": lane_check}, react,
    stops_early=True, smooth=True, initial_gap_m=initial_gap_m, colour="tab:red", marker="^",
    source="UN Regulation No. 157, Annex 4, Appendix 3 (JRC-FSM utility/models.py)",
)
