"""RSS: Responsibility-Sensitive Safety.

Source: S. Shalev-Shwartz, S. Shammah, A. Shashua, "On a formal model of safe
and scalable self-driving cars", arXiv:1708.06374 (2017); implemented as in
JRC-FSM ``utility/models.py`` (``RSS_check_safety``, ``RSS_react``).

check: safe when the ego is ahead; unsafe when both the longitudinal gap is
below RSS's safe distance::

    d_lon = v rt + a_max rt^2 / 2 + (v + rt a_max)^2 / (2 d_max) - v_cut^2 / (2 d_max_cut)

and the lateral clearance is below::

    d_lat = mu + |(2 |v_lat| + a_lat rt) rt / 2| + (|v_lat| + a_lat rt)^2 / (2 a_lat)

with the cut-in car's lateral speed ``v_lat`` and maximum lateral acceleration ``a_lat``.

react: ``reaction_time`` without braking, then the deceleration ramps by
``jerk`` to ``max_decel``.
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
    lon_gap_m,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RSSParams:
    reaction_time_s: float = 0.75
    max_accel_mps2: float = 3.0  # ego's a_max during the reaction time
    max_brake_mps2: float = 6.0  # ego's d_max in the safe distance
    cut_max_brake_mps2: float = 6.0  # cut-in car's d_max
    cut_max_lat_accel_mps2: float = 1.0
    mu_m: float = 0.3
    jerk_mps3: float = 12.65
    max_decel_mps2: float = 0.774 * 9.81

    RANGES: ClassVar[dict] = {
        "reaction_time_s": (0.0, 10.0, True, True),
        "max_accel_mps2": (0.0, 20.0, True, True),
        "max_brake_mps2": (0.0, 20.0, False, True),
        "cut_max_brake_mps2": (0.0, 20.0, False, True),
        "cut_max_lat_accel_mps2": (0.0, 20.0, False, True),
        "mu_m": (0.0, 10.0, True, True),
        "jerk_mps3": (0.0, np.inf, False, False),
        "max_decel_mps2": (0.0, 20.0, False, True),
    }


def init(p: RSSParams) -> BrakeState:
    return brake_init(p.reaction_time_s)


def check(p: RSSParams, state: BrakeState, o: Obs) -> tuple[Check, BrakeState]:
    v, rt = o.ego_v_mps, p.reaction_time_s
    d_lon = (
        v * rt
        + p.max_accel_mps2 * (rt * rt) / 2
        + (v + rt * p.max_accel_mps2) ** 2 / (2 * p.max_brake_mps2)
        + -(o.cut_vx_mps**2) / (2 * p.cut_max_brake_mps2)
    )
    v_lat, a_lat = jnp.abs(o.cut_vy_mps), p.cut_max_lat_accel_mps2
    d_lat = (
        p.mu_m
        + jnp.abs((2 * v_lat + a_lat * rt) * rt / 2)
        + (v_lat + a_lat * rt) ** 2 / (2 * a_lat)
    )
    op = ops.current()
    unsafe = op.and_(op.and_(op.not_(ego_ahead(o)), op.lt(lon_gap_m(o), d_lon)),
                     lat_gap_m(o) < d_lat)
    zero = jnp.zeros_like(o.ego_v_mps)
    return Check(safe=op.not_(unsafe), stop=jnp.zeros_like(unsafe), cfs=zero, pfs=zero), state


def react(p: RSSParams, state: BrakeState, o: Obs, c: Check) -> tuple[jax.Array, BrakeState]:
    op = ops.current()
    running, counted = count_down(state, o)
    decel, v_brake = jerk_limited_brake(state, o, p.jerk_mps3, p.max_decel_mps2)
    new = BrakeState(op.where(running, state.decel_mps2, decel), counted.rt_left_s)
    return op.where(running, o.ego_v_mps, v_brake), new


def initial_gap_m(p: RSSParams, v_mps):
    """RSS's own initial gap in the lane scenarios (JRC-FSM ``RSS_distance``), on the host.

    The safe distance to a leader that brakes at ``max_brake`` for the reaction time.
    """
    v = np.asarray(v_mps, dtype=np.float64)
    rt, a, d = (np.asarray(x, np.float64) for x in (p.reaction_time_s, p.max_accel_mps2,
                                                    p.max_brake_mps2))
    lead = np.where(v - rt * d > 0, v - rt * d, 0.0)
    return (v * rt + a * rt**2 / 2 + (v + rt * a) ** 2 / (2 * d) + -(lead**2) / (2 * d)
            + 1 / 2 * d * rt**2)


MODEL = SafetyModel(
    "RSS", RSSParams, init, {"cut_in": check, "cut_out": check, "car_following": check}, react,
    smooth=True, initial_gap_m=initial_gap_m, colour="tab:green", marker="s",
    source="Shalev-Shwartz, Shammah, Shashua, arXiv:1708.06374 (2017) (JRC-FSM "
           "utility/models.py)",
)
