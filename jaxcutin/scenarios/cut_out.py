"""JRC-FSM's cut-out scenario: the car ahead moves out and uncovers a stopped car.

A car ahead in the ego's lane (its y starts at 0) moves out at
``lateral_velocities`` (m/s, negative) and uncovers a stopped car (5 m long,
JRC-FSM's default vehicle) ``front_distance`` m beyond it. Each step: if the car
moving out overlaps the stopped car, it crashes (``Crash_front``) and stays where
it is; the ego then watches it. Otherwise, once it is past the wandering zone
(y < -0.375 m) the ego watches the stopped car; before that the ego just follows
its plan. The case ends after a step at which the ego's speed is 0. FSM's PFS/CFS
are those of the first step the ego watches the stopped car (0 if the car ahead
crashed). What the lane scenarios share: :mod:`jaxcutin.scenarios._lane`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..engine import Scene
from ..models.base import Obs, lon_gap_m
from . import _lane, cut_in

WANDERING_ZONE_M = -0.375
Y0_M = 4.0  # the profile is built at y = 4 and shifted by -4 (exactly as JRC-FSM)
STOPPED_LENGTH_M = 5.0  # JRC-FSM's default vehicle: the stopped car is never resized
STOPPED_WIDTH_M = 1.9


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CutOutCases:
    """Per-case leaves (arrays ``(n,)``)."""

    ego_v_mps: jax.Array  # both cars' speed (the ego's plan)
    lead_x0_m: jax.Array  # the car ahead: initial gap + length
    stopped_x_m: jax.Array  # the stopped car
    lat_vel_mps: jax.Array  # signed, negative
    lat_steps: jax.Array  # samples with lateral speed
    freq_hz: jax.Array
    length_m: jax.Array
    width_m: jax.Array
    stopped_length_m: jax.Array
    stopped_width_m: jax.Array
    y0_m: jax.Array
    wandering_m: jax.Array
    follow_accel_mps2: jax.Array
    one: jax.Array
    stop_ok: jax.Array


class World(NamedTuple):
    plan_sum: jax.Array  # cumsum of the planned speed (the ego and the car moving out)
    lead_sum_y: jax.Array  # cumsum of the lateral speeds
    frozen_x_m: jax.Array  # where the car moving out crashed
    frozen_y_m: jax.Array
    crash_front: jax.Array
    watched: jax.Array  # the ego has watched the stopped car


class Seen(NamedTuple):
    x_m: jax.Array  # the car moving out
    y_m: jax.Array
    v_mps: jax.Array
    crash_front: jax.Array
    first_watch: jax.Array
    front_gap_m: jax.Array  # to the car moving out
    front: Obs  # what the ego would see of either car (imperfect perception delays each
    stopped: Obs  # along its own track: Scenario.watched)


class CutOut(_lane.LaneScenario):
    name = "cut_out"
    case_columns = ("velocity", "front_distance", "lateral_velocities")
    ranges = {
        "velocity": (1.0, 250.0, True, True),
        "front_distance": (0.0, 1000.0, True, True),
        # below -0.011 m/s the car leaves the wandering zone within the 349 steps
        "lateral_velocities": (-10.0, -0.05, True, True),
    }
    result_columns = ("model", "velocity", "front_distance", "lateral_velocities", "crash",
                      "crash_front", "initial_distance", "pfs", "cfs")
    jrc_columns = ("velocity", "front_distance", "lateral_velocities", "Crash", "Crash_front",
                   "initial_distance", "PFS", "CFS")
    one_case_flags = {"velocity": "--ego-speed", "front_distance": "--front-distance",
                      "lateral_velocities": "--lateral-speed"}
    map_axes = ("front_distance", "velocity")
    map_label = "crash % over the lateral velocities"

    def grid_frame(self, grid: str = "grid") -> pd.DataFrame:
        self.grid_names(grid)
        v, d, lv = np.meshgrid(np.arange(10, 132, 10), np.arange(2, 152, 5),
                               -np.arange(0.1, 3.1, 0.2), indexing="ij")
        return pd.DataFrame({"velocity": v.ravel(), "front_distance": d.ravel(),
                             "lateral_velocities": lv.ravel()})

    def make_cases(self, frame, model, params, dtype):
        n = len(frame)
        v = np.asarray(frame["velocity"], np.float64) / 3.6
        gap_m = _lane.initial_gaps(model, params, v)
        lead_x0 = gap_m + cut_in.LENGTH_M
        lat = np.asarray(frame["lateral_velocities"], np.float64)
        stopped = lead_x0 + np.asarray(frame["front_distance"], np.float64) + cut_in.LENGTH_M
        steps = np.floor_divide(np.abs(cut_in.FREQ_HZ * Y0_M), np.abs(lat)) + 1
        steps = np.minimum(steps, cut_in.HORIZON_SAMPLES)

        def full(x):
            return np.full(n, x, dtype=dtype)

        cases = CutOutCases(
            ego_v_mps=v.astype(dtype), lead_x0_m=lead_x0.astype(dtype),
            stopped_x_m=stopped.astype(dtype), lat_vel_mps=lat.astype(dtype),
            lat_steps=steps.astype(np.int32), stopped_length_m=full(STOPPED_LENGTH_M),
            stopped_width_m=full(STOPPED_WIDTH_M), y0_m=full(Y0_M),
            wandering_m=full(WANDERING_ZONE_M), **_lane.common_leaves(n, dtype),
        )
        return cases, {"initial_distance": gap_m}

    def start_world(self, c: CutOutCases) -> World:
        zero = jnp.zeros_like(c.ego_v_mps)
        false = jnp.array(False)
        return World(plan_sum=c.ego_v_mps,
                     lead_sum_y=jnp.where(c.lat_steps > 0, c.lat_vel_mps, zero),
                     frozen_x_m=zero, frozen_y_m=zero, crash_front=false, watched=false)

    def observe(self, c: CutOutCases, carry, k, lead):
        w = carry.world
        active = ~carry.done
        zero = jnp.zeros_like(c.ego_v_mps)
        x_plan = w.plan_sum / c.freq_hz + c.lead_x0_m
        y_plan = (w.lead_sum_y / c.freq_hz + c.y0_m) - c.y0_m
        x = jnp.where(w.crash_front, w.frozen_x_m, x_plan)
        y = jnp.where(w.crash_front, w.frozen_y_m, y_plan)
        front_hit = (
            (jnp.abs(zero - y) - c.stopped_width_m / 2 - c.width_m / 2 < 0)
            & (jnp.abs(c.stopped_x_m - x) - c.stopped_length_m / 2 - c.length_m / 2 < 0)
        )
        crash_front = w.crash_front | (active & front_hit)
        vy_plan = jnp.where(k < c.lat_steps, c.lat_vel_mps, zero)
        o_front = _lane.obs(c, carry, x, y, jnp.where(crash_front, zero, c.ego_v_mps),
                            jnp.where(crash_front, zero, vy_plan), c.length_m, c.width_m)
        o_stopped = _lane.obs(c, carry, c.stopped_x_m, zero, zero, zero, c.stopped_length_m,
                              c.stopped_width_m)
        watch_stopped = ~crash_front & (y < c.wandering_m)
        o = jax.tree.map(lambda a, b: jnp.where(crash_front, a, b), o_front, o_stopped)
        ctl = active & (crash_front | watch_stopped)
        seen = Seen(x_m=x, y_m=y, v_mps=o_front.cut_vx_mps, crash_front=crash_front,
                    first_watch=ctl & watch_stopped & ~w.watched,
                    front_gap_m=lon_gap_m(o_front), front=o_front, stopped=o_stopped)
        return Scene(obs=o, active=active, controlled=ctl, valid=active,
                     ends=carry.ego_v_mps == 0, ttc_s=None, extra=seen)

    def watched(self, scene):
        # the car moving out once it has crashed into the stopped one, else the stopped car
        # (as JRC-FSM's loop picks them); perceived with latency, each along its own track
        return (scene.extra.front, scene.extra.stopped), jnp.where(
            scene.extra.crash_front, 0, 1).astype(jnp.int32)

    def advance(self, c: CutOutCases, carry, scene, hit, k, lead, model, v_next):
        w, seen = carry.world, scene.extra
        zero = jnp.zeros_like(c.ego_v_mps)
        plan_next = w.plan_sum + c.ego_v_mps
        world = World(
            plan_sum=plan_next,
            lead_sum_y=w.lead_sum_y + jnp.where(k + 1 < c.lat_steps, c.lat_vel_mps, zero),
            frozen_x_m=jnp.where(seen.crash_front, seen.x_m, w.frozen_x_m),
            frozen_y_m=jnp.where(seen.crash_front, seen.y_m, w.frozen_y_m),
            crash_front=seen.crash_front,
            watched=w.watched | seen.first_watch,
        )
        return world, (plan_next / c.freq_hz, c.ego_v_mps)

    def fold_surrogates(self, carry, scene, chk, keep):
        seen, ctl = scene.extra, scene.controlled

        def first(new, old):
            return jnp.where(ctl & seen.crash_front, jnp.zeros_like(old),
                             jnp.where(seen.first_watch, new, old))

        return first(chk.cfs, carry.cfs), first(chk.pfs, carry.pfs)

    def row(self, c, carry, new, scene, chk, base: dict) -> dict:
        seen, ctl = scene.extra, scene.controlled
        zero = jnp.zeros_like(c.ego_v_mps)
        return {
            "active": base["active"],
            "watching": jnp.where(ctl, jnp.where(seen.crash_front, 2, 1), 0),
            "ego_x_m": base["ego_x_m"], "ego_v_mps": base["ego_v_mps"],
            "ego_v_next_mps": base["ego_v_next_mps"],
            "ahead_x_m": seen.x_m, "ahead_y_m": seen.y_m, "ahead_v_mps": seen.v_mps,
            "gap_long_m": jnp.where(ctl, lon_gap_m(scene.obs), seen.front_gap_m),
            "safe": jnp.where(ctl, chk.safe, True), "crash_after": base["crash_after"],
            "crash_front_after": new.world.crash_front,
            "cfs": jnp.where(ctl, chk.cfs, zero), "pfs": jnp.where(ctl, chk.pfs, zero),
        }

    def outcome(self, world: World) -> dict:
        return {"crash_front": world.crash_front}

    def from_flags(self, values: dict) -> dict:
        # --lateral-speed is a magnitude; JRC-FSM's sign: the car moves out towards -y
        return {**values, "lateral_velocities": -values["lateral_velocities"]}

    def describe(self, model, outcome) -> list[str]:
        lines = super().describe(model, outcome)
        hit = "yes" if outcome["crash_front"] else "no"
        lines.insert(2, f"the car moving out hit the stopped car: {hit}")
        return lines


SCENARIO = CutOut()
