"""JRC-FSM's car-following scenario: the car ahead brakes.

The car ahead brakes at ``max_deceleration`` g (constant, down to 0). The case ends
after a step at which the ego's speed is 0, or at the first crash, whose
``speed_difference`` (ego minus leader, m/s) is recorded. PFS/CFS are the maxima
over the steps. What the lane scenarios share: :mod:`jaxcutin.scenarios._lane`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..engine import Scene
from ..models.base import G_MPS2, lon_gap_m, overlap, py_max
from . import _lane, cut_in


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CarFollowingCases:
    """Per-case leaves (arrays ``(n,)``)."""

    ego_v_mps: jax.Array  # both cars' initial speed (the ego's plan)
    lead_x0_m: jax.Array  # the leader: initial gap + length
    lead_decel_mps2: jax.Array
    freq_hz: jax.Array
    length_m: jax.Array
    width_m: jax.Array
    follow_accel_mps2: jax.Array
    one: jax.Array
    stop_ok: jax.Array


class World(NamedTuple):
    lead_sum_x: jax.Array  # cumsum of the braking leader's speeds
    speed_difference: jax.Array  # at the crash: ego minus leader (m/s)


def _leader_speed(c: CarFollowingCases, k):
    v = c.ego_v_mps - k.astype(c.ego_v_mps.dtype) * c.lead_decel_mps2 / c.freq_hz
    return jnp.where(v < 0, jnp.zeros_like(v), v)


class CarFollowing(_lane.LaneScenario):
    name = "car_following"
    case_columns = ("max_deceleration", "velocity")
    ranges = {
        "max_deceleration": (0.0, 1.5, False, True),
        "velocity": (1.0, 250.0, True, True),
    }
    result_columns = ("model", "max_deceleration", "velocity", "crash", "initial_distance",
                      "speed_difference", "cfs", "pfs")
    jrc_columns = ("max_deceleration", "velocity", "Crash", "initial_distance",
                   "speed_difference", "CFS", "PFS")
    one_case_flags = {"velocity": "--ego-speed", "max_deceleration": "--max-deceleration"}
    map_axes = ("max_deceleration", "velocity")
    map_label = "crash (100) or not (0)"

    def grid_frame(self, grid: str = "grid") -> pd.DataFrame:
        self.grid_names(grid)
        dec, v = np.meshgrid(np.arange(0.05, 1, 0.05), np.arange(12, 130, 2), indexing="ij")
        return pd.DataFrame({"max_deceleration": dec.ravel(), "velocity": v.ravel()})

    def make_cases(self, frame, model, params, dtype):
        n = len(frame)
        v = np.asarray(frame["velocity"], np.float64) / 3.6
        gap_m = _lane.initial_gaps(model, params, v)
        decel = G_MPS2 * np.asarray(frame["max_deceleration"], np.float64)
        cases = CarFollowingCases(
            ego_v_mps=v.astype(dtype), lead_x0_m=(gap_m + cut_in.LENGTH_M).astype(dtype),
            lead_decel_mps2=decel.astype(dtype), **_lane.common_leaves(n, dtype),
        )
        return cases, {"initial_distance": gap_m}

    def start_world(self, c: CarFollowingCases) -> World:
        return World(lead_sum_x=c.ego_v_mps, speed_difference=jnp.zeros_like(c.ego_v_mps))

    def observe(self, c: CarFollowingCases, carry, k, lead):
        active = ~carry.done
        zero = jnp.zeros_like(c.ego_v_mps)
        v_lead = _leader_speed(c, k)
        x_lead = carry.world.lead_sum_x / c.freq_hz + c.lead_x0_m
        o = _lane.obs(c, carry, x_lead, zero, v_lead, zero, c.length_m, c.width_m)
        return Scene(obs=o, active=active, controlled=active, valid=active,
                     ends=(carry.ego_v_mps == 0) | overlap(o), ttc_s=None, extra=None)

    def advance(self, c: CarFollowingCases, carry, scene, hit, k, lead, model, v_next):
        w = carry.world
        crash_end = hit & ~(carry.ego_v_mps == 0)
        world = World(
            lead_sum_x=w.lead_sum_x + _leader_speed(c, k + 1),
            speed_difference=jnp.where(crash_end, carry.ego_v_mps - scene.obs.cut_vx_mps,
                                       w.speed_difference),
        )
        return world, None

    def fold_surrogates(self, carry, scene, chk, keep):
        return (jnp.where(keep, py_max(carry.cfs, chk.cfs), carry.cfs),
                jnp.where(keep, py_max(carry.pfs, chk.pfs), carry.pfs))

    def row(self, c, carry, new, scene, chk, base: dict) -> dict:
        o = scene.obs
        return {
            "active": base["active"], "watching": jnp.where(base["active"], 2, 0),
            "ego_x_m": base["ego_x_m"], "ego_v_mps": base["ego_v_mps"],
            "ego_v_next_mps": base["ego_v_next_mps"], "ahead_x_m": o.cut_x_m,
            "ahead_y_m": o.cut_y_m, "ahead_v_mps": o.cut_vx_mps, "gap_long_m": lon_gap_m(o),
            "safe": chk.safe, "crash_after": base["crash_after"],
            "crash_front_after": jnp.zeros_like(base["crash_after"]),
            "cfs": chk.cfs, "pfs": chk.pfs,
        }

    def outcome(self, world: World) -> dict:
        return {"speed_difference": world.speed_difference}

    def describe(self, model, outcome) -> list[str]:
        lines = super().describe(model, outcome)
        if outcome["crash"]:
            lines.insert(2, f"speed difference at the crash: {outcome['speed_difference']:.2f} "
                            "m/s")
        return lines


SCENARIO = CarFollowing()
