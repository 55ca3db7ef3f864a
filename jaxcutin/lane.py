"""JRC-FSM's two lane scenarios: cut-out and car-following, as batched scans.

Both follow JRC-FSM (``utility/comparison_cut_out.py``,
``utility/comparison_car_following.py``), with FSM, CC_human_driver and RSS,
each starting at its own initial gap (``*_distance``: FSM's and RSS's safe
distances, CC_human_driver's 2 s). Both cars drive at the same speed; the ego
is 4.3 m long and 1.9 m wide, 10 Hz, 349 loop steps.

cut-out: a car ahead in the ego's lane (its y starts at 0) moves out at
``lateral_velocities`` (m/s, negative) and uncovers a stopped car (5 m long,
JRC-FSM's default vehicle) ``front_distance`` m beyond it. Each step: if the
car moving out overlaps the stopped car, it crashes (``Crash_front``) and stays
where it is; the ego then watches it. Otherwise, once it is past the wandering
zone (y < -0.375 m) the ego watches the stopped car; before that the ego just
follows its plan. The case ends after a step at which the ego's speed is 0.
FSM's PFS/CFS are those of the first step the ego watches the stopped car (0
if the car ahead crashed).

car-following: the car ahead brakes at ``max_deceleration`` g (constant, down
to 0). The case ends after a step at which the ego's speed is 0, or at the
first crash, whose ``speed_difference`` (ego minus leader, m/s) is recorded.
PFS/CFS are the maxima over the steps.

Reg157 and DBN are not run here: JRC-FSM defines no initial gap for Reg157 and
its in-lane Reg157 check is a stub that is always unsafe, so there is no
reference behaviour to reproduce; the DBN reads lateral evidence of a cut-in.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import models as model_registry
from . import scenario as sc
from .models import base as model_base
from .models.base import Obs, py_max
from .simulate import cached_compile, compute_once, control

LOOP_STEPS = sc.HORIZON_SAMPLES - 1  # JRC-FSM: for i in range(iterations - 1)
G_MPS2 = 9.81
WANDERING_ZONE_M = -0.375
CUT_OUT_Y0_M = 4.0  # the profile is built at y = 4 and shifted by -4 (exactly as JRC-FSM)
STOPPED_LENGTH_M = 5.0  # JRC-FSM's default vehicle: the stopped car is never resized
STOPPED_WIDTH_M = 1.9

SCENARIOS = ("cut_out", "car_following")
CASE_COLUMNS = {
    "cut_out": ("velocity", "front_distance", "lateral_velocities"),
    "car_following": ("max_deceleration", "velocity"),
}
RANGES: dict[str, dict[str, tuple[float, float, bool, bool]]] = {
    "cut_out": {
        "velocity": (1.0, 250.0, True, True),
        "front_distance": (0.0, 1000.0, True, True),
        # below -0.011 m/s the car leaves the wandering zone within the 349 steps
        "lateral_velocities": (-10.0, -0.05, True, True),
    },
    "car_following": {
        "max_deceleration": (0.0, 1.5, False, True),
        "velocity": (1.0, 250.0, True, True),
    },
}
UNITS = {"velocity": "km/h", "front_distance": "m", "lateral_velocities": "m/s",
         "max_deceleration": "g"}
MODELS = ("FSM", "CC_human_driver", "RSS")


def grid_frame(scenario: str) -> pd.DataFrame:
    """The reference's grid, in its loop order."""
    if scenario == "cut_out":
        v, d, lv = np.meshgrid(np.arange(10, 132, 10), np.arange(2, 152, 5),
                               -np.arange(0.1, 3.1, 0.2), indexing="ij")
        return pd.DataFrame({"velocity": v.ravel(), "front_distance": d.ravel(),
                             "lateral_velocities": lv.ravel()})
    if scenario == "car_following":
        dec, v = np.meshgrid(np.arange(0.05, 1, 0.05), np.arange(12, 130, 2), indexing="ij")
        return pd.DataFrame({"max_deceleration": dec.ravel(), "velocity": v.ravel()})
    raise ValueError(f"scenario must be one of {list(SCENARIOS)}; got {scenario!r}")


def validate_cases(scenario: str, df: pd.DataFrame) -> pd.DataFrame:
    """Check user cases of a lane scenario (columns, numbers, ranges)."""
    ranges = RANGES[scenario]
    return sc.check_columns(df, ranges, UNITS)


def models_for(names: list[str]) -> list[str]:
    bad = [n for n in names if model_registry.get(n).lane_check is None]
    if bad:
        raise ValueError(
            f"model(s) {bad} have no lane-scenario comparison in JRC-FSM; use {list(MODELS)}"
        )
    return names


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LaneCases:
    """Per-case leaves of a lane scenario (arrays ``(n,)``; unused ones are zeros)."""

    v_mps: np.ndarray
    lead_x0_m: np.ndarray  # the car ahead: initial gap + length
    stopped_x_m: np.ndarray  # cut-out: the stopped car
    lat_vel_mps: np.ndarray  # cut-out: signed, negative
    lat_steps: np.ndarray  # cut-out: samples with lateral speed
    lead_decel_mps2: np.ndarray  # car-following
    freq_hz: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    stopped_length_m: np.ndarray
    stopped_width_m: np.ndarray
    y0_m: np.ndarray
    wandering_m: np.ndarray
    follow_accel_mps2: np.ndarray
    one: np.ndarray

    @property
    def n(self) -> int:
        return int(np.shape(self.v_mps)[0])


def initial_gaps(model: str, params, v_mps: np.ndarray) -> np.ndarray:
    return np.asarray(model_registry.get(model).initial_gap_m(params, v_mps), dtype=np.float64)


def make_cases(scenario: str, df: pd.DataFrame, gap_m: np.ndarray, dtype=np.float64) -> LaneCases:
    """Leaves from a frame of cases and the model's initial gaps (computed on the host)."""
    n = len(df)
    v = np.asarray(df["velocity"], np.float64) / 3.6
    lead_x0 = gap_m + sc.LENGTH_M
    zeros = np.zeros(n)
    if scenario == "cut_out":
        lat = np.asarray(df["lateral_velocities"], np.float64)
        stopped = lead_x0 + np.asarray(df["front_distance"], np.float64) + sc.LENGTH_M
        steps = np.floor_divide(np.abs(sc.FREQ_HZ * CUT_OUT_Y0_M), np.abs(lat)) + 1
        steps = np.minimum(steps, sc.HORIZON_SAMPLES)
        decel = zeros
    else:
        lat, stopped, steps = zeros, zeros, zeros
        decel = G_MPS2 * np.asarray(df["max_deceleration"], np.float64)

    def full(x):
        return np.full(n, x, dtype=dtype)

    return LaneCases(
        v_mps=v.astype(dtype), lead_x0_m=lead_x0.astype(dtype), stopped_x_m=stopped.astype(dtype),
        lat_vel_mps=lat.astype(dtype), lat_steps=steps.astype(np.int32),
        lead_decel_mps2=decel.astype(dtype), freq_hz=full(sc.FREQ_HZ), length_m=full(sc.LENGTH_M),
        width_m=full(sc.WIDTH_M), stopped_length_m=full(STOPPED_LENGTH_M),
        stopped_width_m=full(STOPPED_WIDTH_M), y0_m=full(CUT_OUT_Y0_M),
        wandering_m=full(WANDERING_ZONE_M), follow_accel_mps2=full(sc.FOLLOW_ACCEL_MPS2),
        one=full(1.0),
    )


class LaneCarry(NamedTuple):
    ego_x_m: Any
    ego_v_mps: Any
    ego_v_prev_mps: Any
    plan_sum: Any  # cumsum of the planned speed (ego and, in cut-out, the car moving out)
    lead_sum_x: Any  # car-following: cumsum of the braking leader's speeds
    lead_sum_y: Any  # cut-out: cumsum of the lateral speeds
    frozen_x_m: Any  # cut-out: where the car moving out crashed
    frozen_y_m: Any
    model_state: Any
    was_unsafe: Any
    done: Any
    crash: Any
    crash_front: Any
    watched: Any  # cut-out: the ego has watched the stopped car
    cfs: Any
    pfs: Any
    speed_difference: Any


class LaneRow(NamedTuple):
    """One loop step of one case (``trace=True``)."""

    active: Any  # the reference's loop runs this step
    watching: Any  # 0: nothing (following the plan), 1: the stopped car, 2: the car ahead
    ego_x_m: Any
    ego_v_mps: Any
    ego_v_next_mps: Any
    ahead_x_m: Any  # the car ahead (cut-out: the car moving out; car-following: the leader)
    ahead_y_m: Any
    ahead_v_mps: Any
    gap_long_m: Any  # to the watched car (to the car ahead when watching nothing)
    safe: Any
    crash_after: Any
    crash_front_after: Any
    cfs: Any
    pfs: Any


class LaneOutcome(NamedTuple):
    crash: Any
    crash_front: Any
    cfs: Any
    pfs: Any
    speed_difference: Any
    steps: Any


def _obs(c: LaneCases, carry: LaneCarry, x, y, vx, vy, length, width) -> Obs:
    return Obs(
        ego_x_m=carry.ego_x_m, ego_y_m=jnp.zeros_like(x), ego_v_mps=carry.ego_v_mps,
        ego_v_prev_mps=carry.ego_v_prev_mps, cut_x_m=x, cut_y_m=y, cut_vx_mps=vx,
        cut_vy_mps=vy, length_m=c.length_m, width_m=c.width_m, freq_hz=c.freq_hz,
        cut_length_m=length, cut_width_m=width,
    )


def _cut_out_step(model, params, c: LaneCases, carry: LaneCarry, k):
    active = ~carry.done
    zero = jnp.zeros_like(c.v_mps)
    x_plan = carry.plan_sum / c.freq_hz + c.lead_x0_m
    y_plan = (carry.lead_sum_y / c.freq_hz + c.y0_m) - c.y0_m
    x = jnp.where(carry.crash_front, carry.frozen_x_m, x_plan)
    y = jnp.where(carry.crash_front, carry.frozen_y_m, y_plan)
    front_hit = (
        (jnp.abs(zero - y) - c.stopped_width_m / 2 - c.width_m / 2 < 0)
        & (jnp.abs(c.stopped_x_m - x) - c.stopped_length_m / 2 - c.length_m / 2 < 0)
    )
    crash_front = carry.crash_front | (active & front_hit)
    vy_plan = jnp.where(k < c.lat_steps, c.lat_vel_mps, zero)
    o_front = _obs(c, carry, x, y, jnp.where(crash_front, zero, c.v_mps),
                   jnp.where(crash_front, zero, vy_plan), c.length_m, c.width_m)
    o_stopped = _obs(c, carry, c.stopped_x_m, zero, zero, zero, c.stopped_length_m,
                     c.stopped_width_m)
    watch_stopped = ~crash_front & (y < c.wandering_m)
    o = jax.tree.map(lambda a, b: jnp.where(crash_front, a, b), o_front, o_stopped)
    ctl = active & (crash_front | watch_stopped)
    chk, v_next, state, hit = _control(model, params, c, carry, o)
    first_watch = ctl & watch_stopped & ~carry.watched
    cfs = jnp.where(ctl & crash_front, zero, jnp.where(first_watch, chk.cfs, carry.cfs))
    pfs = jnp.where(ctl & crash_front, zero, jnp.where(first_watch, chk.pfs, carry.pfs))
    plan_next = carry.plan_sum + c.v_mps
    new = carry._replace(
        ego_x_m=jnp.where(ctl, carry.ego_x_m + v_next / c.freq_hz, plan_next / c.freq_hz),
        ego_v_mps=jnp.where(ctl, v_next, c.v_mps),
        ego_v_prev_mps=carry.ego_v_mps,
        plan_sum=plan_next,
        lead_sum_y=carry.lead_sum_y + jnp.where(k + 1 < c.lat_steps, c.lat_vel_mps, zero),
        frozen_x_m=jnp.where(crash_front, x, carry.frozen_x_m),
        frozen_y_m=jnp.where(crash_front, y, carry.frozen_y_m),
        model_state=jax.tree.map(lambda a, b: jnp.where(ctl, a, b), state, carry.model_state),
        was_unsafe=carry.was_unsafe | (ctl & ~chk.safe),
        done=carry.done | (active & (carry.ego_v_mps == 0)),
        crash=carry.crash | (ctl & hit),
        crash_front=crash_front,
        watched=carry.watched | first_watch,
        cfs=cfs, pfs=pfs,
    )
    row = LaneRow(
        active=active, watching=jnp.where(ctl, jnp.where(crash_front, 2, 1), 0),
        ego_x_m=carry.ego_x_m, ego_v_mps=carry.ego_v_mps, ego_v_next_mps=new.ego_v_mps,
        ahead_x_m=x, ahead_y_m=y, ahead_v_mps=o_front.cut_vx_mps,
        gap_long_m=jnp.where(ctl, model_base.lon_gap_m(o), model_base.lon_gap_m(o_front)),
        safe=jnp.where(ctl, chk.safe, True), crash_after=new.crash,
        crash_front_after=new.crash_front, cfs=jnp.where(ctl, chk.cfs, zero),
        pfs=jnp.where(ctl, chk.pfs, zero),
    )
    return new, row


def _car_following_step(model, params, c: LaneCases, carry: LaneCarry, k):
    active = ~carry.done
    zero = jnp.zeros_like(c.v_mps)
    v_lead = c.v_mps - k.astype(c.v_mps.dtype) * c.lead_decel_mps2 / c.freq_hz
    v_lead = jnp.where(v_lead < 0, zero, v_lead)
    x_lead = carry.lead_sum_x / c.freq_hz + c.lead_x0_m
    o = _obs(c, carry, x_lead, zero, v_lead, zero, c.length_m, c.width_m)
    chk, v_next, state, hit = _control(model, params, c, carry, o)
    v = carry.ego_v_mps
    stopped = v == 0
    crash_end = active & hit & ~stopped
    kn = (k + 1).astype(c.v_mps.dtype)
    v_lead_next = c.v_mps - kn * c.lead_decel_mps2 / c.freq_hz
    v_lead_next = jnp.where(v_lead_next < 0, zero, v_lead_next)
    new = carry._replace(
        ego_x_m=carry.ego_x_m + v_next / c.freq_hz,
        ego_v_mps=v_next,
        ego_v_prev_mps=v,
        lead_sum_x=carry.lead_sum_x + v_lead_next,
        model_state=jax.tree.map(lambda a, b: jnp.where(active, a, b), state,
                                 carry.model_state),
        was_unsafe=carry.was_unsafe | (active & ~chk.safe),
        done=carry.done | (active & (stopped | hit)),
        crash=carry.crash | (active & hit),
        cfs=jnp.where(active, py_max(carry.cfs, chk.cfs), carry.cfs),
        pfs=jnp.where(active, py_max(carry.pfs, chk.pfs), carry.pfs),
        speed_difference=jnp.where(crash_end, v - v_lead, carry.speed_difference),
    )
    row = LaneRow(
        active=active, watching=jnp.where(active, 2, 0), ego_x_m=carry.ego_x_m, ego_v_mps=v,
        ego_v_next_mps=v_next, ahead_x_m=x_lead, ahead_y_m=zero, ahead_v_mps=v_lead,
        gap_long_m=model_base.lon_gap_m(o), safe=chk.safe, crash_after=new.crash,
        crash_front_after=new.crash_front, cfs=chk.cfs, pfs=chk.pfs,
    )
    return new, row


def _control(model, params, c: LaneCases, carry: LaneCarry, o: Obs):
    chk, v_next, state = control(model, model.lane_check, params, o, carry.model_state,
                                 carry.was_unsafe, c.v_mps, c.follow_accel_mps2, c.one)
    v_next, state = compute_once((v_next, state), c.one)
    return chk, v_next, state, model_base.overlap(o)


def simulate_case(scenario: str, model_name: str, trace: bool, params, c: LaneCases):
    """One case: its :class:`LaneOutcome` (and :class:`LaneRow` per step if ``trace``)."""
    model = model_registry.get(model_name)
    step = _cut_out_step if scenario == "cut_out" else _car_following_step
    zero = jnp.zeros_like(c.v_mps)
    false = jnp.array(False)
    init = LaneCarry(
        ego_x_m=c.v_mps / c.freq_hz, ego_v_mps=c.v_mps, ego_v_prev_mps=c.v_mps,
        plan_sum=c.v_mps, lead_sum_x=c.v_mps, lead_sum_y=jnp.where(c.lat_steps > 0,
                                                                   c.lat_vel_mps, zero),
        frozen_x_m=zero, frozen_y_m=zero, model_state=model.init(params), was_unsafe=false,
        done=false, crash=false, crash_front=false, watched=false, cfs=zero, pfs=zero,
        speed_difference=zero,
    )

    def body(carry, k):
        new, row = step(model, params, c, carry, k)
        return new, (row if trace else row.active)

    final, rows = jax.lax.scan(body, init, jnp.arange(LOOP_STEPS), unroll=2)
    active = rows.active if trace else rows
    out = LaneOutcome(crash=final.crash, crash_front=final.crash_front, cfs=final.cfs,
                      pfs=final.pfs, speed_difference=final.speed_difference,
                      steps=jnp.sum(active.astype(jnp.int32)))
    return (out, rows) if trace else out


@partial(jax.jit, static_argnums=(0, 1, 2))
def _run(scenario: str, model_name: str, trace: bool, params, cases: LaneCases):
    return jax.vmap(partial(simulate_case, scenario, model_name, trace))(params, cases)


def prepare(scenario: str, model_name: str, cases: LaneCases, params=None, trace=False):
    """Compile (or reuse) the scan for ``cases``; return a function that runs it."""
    return cached_compile(_run, (scenario, model_name, bool(trace)), model_name, cases, params)


def run(scenario: str, model_name: str, cases: LaneCases, params=None, trace=False):
    """Simulate every case with one model; with ``trace`` also per-step rows."""
    return prepare(scenario, model_name, cases, params, trace)()
