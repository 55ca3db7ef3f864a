"""FSM: the Fuzzy Safety Model with its surrogates PFS and CFS.

Source: K. Mattas et al., "Fuzzy Surrogate Safety Metrics for real-time
assessment of rear-end collision risk. A study based on empirical
observations", Accident Analysis & Prevention 148 (2020) 105794; implemented
as in JRC-FSM ``utility/models.py`` (``FSM_check_safety``, ``FSM_react``) and
``utility/fuzzy_functs.py`` (``PFS``, ``CFS``).

check: safe when the ego is ahead; safe when the cars are laterally clear and
either the cut-in car is not moving towards the ego lane or its lateral
headway exceeds the gross longitudinal headway by ``lat_headway_margin``.
Otherwise PFS (proactive) and CFS (critical) fuzzy surrogates are computed
from the gap, both speeds and the ego's acceleration ``(v[i] - v[i-1]) freq``;
unsafe when ``PFS + CFS != 0``.

react: ``reaction_time`` without braking, then the deceleration ramps by
``jerk`` (CC_human_driver's) up to ``min(max_decel, target)`` with target
``CFS (br_max - br_min) + br_min`` when CFS > 0, else ``PFS br_min``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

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
    py_max,
    py_min,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FSMParams:
    reaction_time_s: float = 0.75
    br_min_mps2: float = 4.0  # comfortable braking of the ego
    br_max_mps2: float = 6.0  # maximum braking of the ego
    bl_mps2: float = 7.0  # maximum braking of the leader
    margin_dist_m: float = 2.0
    margin_safe_dist_m: float = 2.0
    lat_headway_margin_s: float = 0.1
    jerk_mps3: float = 12.65
    max_decel_mps2: float = 0.774 * 9.81

    RANGES: ClassVar[dict] = {
        "reaction_time_s": (0.0, 10.0, True, True),
        "br_min_mps2": (0.0, 20.0, False, True),
        "br_max_mps2": (0.0, 20.0, False, True),
        "bl_mps2": (0.0, 20.0, False, True),
        "margin_dist_m": (0.0, 100.0, True, True),
        "margin_safe_dist_m": (0.0, 100.0, True, True),
        "lat_headway_margin_s": (0.0, 10.0, True, True),
        "jerk_mps3": (0.0, np.inf, False, False),
        "max_decel_mps2": (0.0, 20.0, False, True),
    }


def pfs(dist, ur, ul, rt, br_min, br_max, bl, margin_dist, margin_safe_dist):
    """Proactive fuzzy safety: 0 beyond the safe distance, 1 inside the unsafe one."""
    dist = dist - margin_dist
    dsafe = ur * rt + ur**2 / (2 * br_min) - ul**2 / (2 * bl) + margin_safe_dist
    dunsafe = ur * rt + ur**2 / (2 * br_max) - ul**2 / (2 * bl)
    ramp = (dist - dsafe) / (dunsafe - dsafe)
    return jnp.where(dist > dsafe, 0.0, jnp.where(dist < dunsafe, 1.0, ramp))


def cfs(dist, ur, ul, rt, br_min, br_max, bl, ar):
    """Critical fuzzy safety, with the rear (ego) vehicle's acceleration ``ar``."""
    ar_f = py_max(ar, -br_min)  # very hard decelerations are not taken into account
    u_new = ur + rt * ar_f
    # the follower would fall below the leader's speed within the reaction time
    d_stop = (ur - ul) ** 2 / jnp.abs(ar * 2)
    value_stop = jnp.where(dist < d_stop, 1.0, 0.0)
    dsafe = (ur + ar_f * rt / 2 - ul) * rt + (ur + ar_f * rt - ul) ** 2 / (br_min * 2)
    dunsafe = (ur + ar_f * rt / 2 - ul) * rt + (ur + ar_f * rt - ul) ** 2 / (br_max * 2)
    ramp = (dist - dsafe) / (dunsafe - dsafe)
    value = jnp.where(dist > dsafe, 0.0, jnp.where(dist < dunsafe, 1.0, ramp))
    return jnp.where(ur <= ul, 0.0, jnp.where(u_new < ul, value_stop, value))


def init(p: FSMParams) -> BrakeState:
    return brake_init(p.reaction_time_s)


def check(p: FSMParams, state: BrakeState, o: Obs) -> tuple[Check, BrakeState]:
    gap_lat = lat_gap_m(o)
    closing_lat = -o.cut_vy_mps
    headway_lat = gap_lat / closing_lat
    headway_lon_gross = (
        jnp.abs(o.ego_x_m - o.cut_x_m) + o.length_m / 2 + o.cut_length_m / 2
    ) / (o.ego_v_mps - o.cut_vx_mps)
    lat_clear = (gap_lat > 0) & (
        (closing_lat <= 0) | (headway_lat > headway_lon_gross + p.lat_headway_margin_s)
    )
    ar = (o.ego_v_mps - o.ego_v_prev_mps) * o.freq_hz
    dist = lon_gap_m(o)
    rt = p.reaction_time_s
    c = cfs(dist, o.ego_v_mps, o.cut_vx_mps, rt, p.br_min_mps2, p.br_max_mps2, p.bl_mps2, ar)
    f = pfs(
        dist, o.ego_v_mps, o.cut_vx_mps, rt, p.br_min_mps2, p.br_max_mps2, p.bl_mps2,
        p.margin_dist_m, p.margin_safe_dist_m,
    )
    early = ego_ahead(o) | lat_clear
    zero = jnp.zeros_like(o.ego_v_mps)
    c, f = jnp.where(early, zero, c), jnp.where(early, zero, f)
    return Check(safe=early | (c + f == 0), stop=jnp.zeros_like(early), cfs=c, pfs=f), state


def react(p: FSMParams, state: BrakeState, o: Obs, c: Check) -> tuple[jax.Array, BrakeState]:
    running, counted = count_down(state, o)
    target = jnp.where(
        c.cfs > 0, c.cfs * (p.br_max_mps2 - p.br_min_mps2) + p.br_min_mps2, c.pfs * p.br_min_mps2
    )
    decel = py_min(py_min(state.decel_mps2 + p.jerk_mps3 / o.freq_hz, p.max_decel_mps2), target)
    v_brake = py_max(o.ego_v_mps - decel / o.freq_hz, 0.0)
    new = BrakeState(jnp.where(running, state.decel_mps2, decel), counted.rt_left_s)
    return jnp.where(running, o.ego_v_mps, v_brake), new


def initial_gap_m(p: FSMParams, v_mps):
    """FSM's own initial gap in the lane scenarios (JRC-FSM ``FSM_distance``), on the host."""
    v = np.asarray(v_mps, dtype=np.float64)
    rt, br_min, bl = (np.asarray(x, np.float64) for x in (p.reaction_time_s, p.br_min_mps2,
                                                          p.bl_mps2))
    return (v * rt + v**2 / (2 * br_min) - v**2 / (2 * bl) + p.margin_safe_dist_m
            + p.margin_dist_m)


MODEL = SafetyModel(
    "FSM", FSMParams, init, {"cut_in": check, "cut_out": check, "car_following": check}, react,
    writes_fuzzy=True, reads_prev_speed=True, initial_gap_m=initial_gap_m, colour="tab:blue",
    marker="o",
    source="Mattas et al., Accident Analysis & Prevention 148 (2020) 105794 (JRC-FSM "
           "utility/models.py, fuzzy_functs.py)",
)
