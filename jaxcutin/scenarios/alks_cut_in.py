"""The ASAM OSC-ALKS-scenarios 4.4 cut-in (UN R157 Annex 5, 4.4) on a straight road.

The specification is ASAM's template ``alks_scenario_4_4_1_cut_in_no_collision_template.xosc``
(asam-oss/OSC-ALKS-scenarios, MPL-2.0); the case columns are its parameters:

=============================================  ==========================================
``Ego_InitSpeed_Ve0_kph``                      the ego's initial (and planned) speed
``CutInVehicle_RelativeInitSpeed_Ve0_Vo0_kph`` the cut-in vehicle's speed minus the ego's
``CutInVehicle_HeadwayDistanceTrigger_dx0_m``  the free-space gap that starts the lane change
``CutInVehicle_LaneChange_MaxLateralVelocity_Vy_mps``  peak lateral speed of the sinusoid
``CutInVehicle_Acceleration_Rate_mps2``        speed change rate during the cut-in
``CutInVehicle_Acceleration_Target_kph``       the speed it changes to
``CutInVehicle_Model``                         car, truck, van, bus, motorbike (catalogue)
``CutInVehicle_InitPosition_RelativeLaneId``   +1 from the left lane, -1 from the right
=============================================  ==========================================

What it builds (10 Hz, positions of the bounding boxes' centres, the ego's at x = 0, y = 0):

* the ego is the catalogue's ``car_ego`` (5.0 m x 2.0 m, its box centre 1.4 m ahead of
  its reference point); the cut-in vehicle has its catalogue entry's box (car 5.0 x 2.0,
  truck 18.75 x 2.5, van 4.5 x 1.8, bus 13.5 x 2.5, motorbike 2.2 x 0.9);
* the cut-in vehicle starts one 3.5 m lane to the side, its reference point
  ``dx0 + 10 s * |Ve0 - Vo0|`` ahead of the ego's (the template's ``ds``), at
  ``Ve0 + relative`` km/h;
* the lane change starts at the first step at which the longitudinal free-space gap
  (its rear minus the ego's front, negative once they overlap) is below ``dx0``; the
  lateral position follows the sinusoid ``y(t) = D (1 + cos(pi t / T)) / 2`` over
  ``D = 3.5`` m with ``T = pi D / (2 Vy)``, so the peak lateral speed is ``Vy``;
* from the same step its speed moves towards the target at ``|rate|`` (the sign of the
  rate is ignored: the direction is the target's, as OpenSCENARIO 1.2 defines a rate
  as non-negative and esmini's TransitionDynamics::UpdateRate does) and stays there;
* the ego's ALKS controller is activated at 3 s (the template's
  ``ActivateALKSControllerEvent``): before that the ego keeps its speed;
* the run ends 10 s after the lane change is complete (the template's StopTrigger).

Choices the standard leaves open (docs/alks.md says why):

* the trigger: the gaps of the planned motions (both vehicles at their initial
  speeds) decide the step, on the host; it is the step of the simulated gaps as long
  as the ego has not braked before the cut-in vehicle moves, which holds for the five
  models on the whole 4.4.1 variation (``trigger_gap_m`` is the simulated gap at that
  step, tested). A gap already below ``dx0`` at the start starts the lane change at once.
* the models see the true boxes of both vehicles (``Obs.cut_length_m``,
  ``cut_width_m``: a truck is 18.75 m long to every model); they are written for a
  vehicle coming from +y, so a cut-in from the right is given to them mirrored
  (y -> -y, exact on a straight road); the crash test and the trace use the true side.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from .. import ops
from ..engine import Scene, compute_once
from ..models.base import LateralTrack, Obs, lat_gap_m, lon_gap_m, py_max
from .base import Scenario, check_columns

FREQ_HZ = 10.0
LANE_WIDTH_M = 3.5  # alks_road_straight.xodr: every driving lane 3.5 m
FOLLOW_ACCEL_MPS2 = 1.0  # the ego's +-1 m/s^2 while following its plan (as cut_in)
ACTIVATE_S = 3.0  # the ALKS controller's activation (SimulationTimeCondition 3.0)
END_DELAY_S = 10.0  # StopTrigger: 10 s after the lane change's completeState
HEADSTART_S = 10.0  # the template's ds: dx0 + 10 s of the speed difference
STEP_BUCKET = 64  # scan lengths are rounded up to this, so few get compiled

# the ASAM vehicle catalogue (catalogs/vehicles/vehicle_catalog.xosc): BoundingBox
# length, width and its centre's x ahead of the reference point (m)
VEHICLES: dict[str, tuple[float, float, float]] = {
    "car_ego": (5.0, 2.0, 1.4),
    "car": (5.0, 2.0, 1.4),
    "truck": (18.75, 2.5, 7.0),
    "van": (4.5, 1.8, 1.3),
    "bus": (13.5, 2.5, 4.0),
    "motorbike": (2.2, 0.9, 0.4),
}
CUT_IN_MODELS = ("car", "truck", "van", "bus", "motorbike")

EGO = "Ego_InitSpeed_Ve0_kph"
REL = "CutInVehicle_RelativeInitSpeed_Ve0_Vo0_kph"
DX0 = "CutInVehicle_HeadwayDistanceTrigger_dx0_m"
VY = "CutInVehicle_LaneChange_MaxLateralVelocity_Vy_mps"
RATE = "CutInVehicle_Acceleration_Rate_mps2"
TARGET = "CutInVehicle_Acceleration_Target_kph"
MODEL = "CutInVehicle_Model"
LANE = "CutInVehicle_InitPosition_RelativeLaneId"
CASE_COLUMNS = (EGO, REL, DX0, VY, RATE, TARGET, MODEL, LANE)

# numeric columns: (low, high, low inclusive, high inclusive)
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    EGO: (0.0, 250.0, False, True),
    REL: (-250.0, 0.0, True, False),
    DX0: (0.0, 1000.0, True, True),
    VY: (0.0, 10.0, False, True),
    RATE: (-20.0, 20.0, True, True),
    TARGET: (0.0, 250.0, True, True),
    LANE: (-1.0, 1.0, True, True),
}
UNITS = {EGO: "km/h", REL: "km/h", DX0: "m", VY: "m/s", RATE: "m/s^2", TARGET: "km/h",
         LANE: "(+1 left, -1 right)", MODEL: f"({', '.join(CUT_IN_MODELS)})"}
# the template's defaults (its ParameterDeclarations)
DEFAULTS = {EGO: 60.0, REL: -20.0, DX0: 30.0, VY: 2.0, RATE: 0.0, TARGET: 40.0,
            MODEL: "car", LANE: -1}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AlksCases:
    """Per-case leaves, each an array of shape ``(n,)``."""

    ego_v_mps: np.ndarray  # the ego's initial and planned speed
    cut_x0_m: np.ndarray  # the cut-in vehicle's box centre at t = 0 (the ego's at 0)
    cut_v0_mps: np.ndarray  # its initial speed
    cut_accel_mps2: np.ndarray  # signed towards the target, |rate|
    cut_accel_s: np.ndarray  # how long it changes speed (0: never)
    trigger_k: np.ndarray  # int: the step the lane change (and speed change) starts
    end_k: np.ndarray  # int: the run's last step (10 s after the lane change is complete)
    activate_k: np.ndarray  # int: the first step the model drives the ego
    lane_change_s: np.ndarray  # T = pi D / (2 Vy)
    lane_dy_m: np.ndarray  # D, the lateral travel
    vy_max_mps: np.ndarray
    side: np.ndarray  # +1 from the left, -1 from the right (the true y's sign)
    # the lane change's lateral position and speed, j steps after the trigger (the models'
    # frame, from +y), one (n,) leaf per j, computed on the host: the cosine of a vmapped
    # scan rounds differently in vector and scalar lanes, so a kernel cosine would make a
    # case's last bits depend on its row and on the batch (and differ from lateral_track)
    lat_y_m: tuple
    lat_vy_mps: tuple
    length_m: np.ndarray  # the ego's box
    width_m: np.ndarray
    cut_length_m: np.ndarray
    cut_width_m: np.ndarray
    freq_hz: np.ndarray
    follow_accel_mps2: np.ndarray
    one: np.ndarray
    stop_ok: np.ndarray


def validate_cases(df: pd.DataFrame) -> pd.DataFrame:
    """User cases checked: every column present, numbers finite and in range, the
    vehicle a catalogue entry, the lane +-1 and the cut-in vehicle's initial speed
    positive (the template's constraint ``relative > -Ve0``); ``ValueError`` if not."""
    numeric = {k: v for k, v in RANGES.items()}
    missing = [c for c in CASE_COLUMNS if c not in df.columns] if isinstance(
        df, pd.DataFrame) else []
    if missing:
        raise ValueError(f"cases is missing column(s) {missing}; alks_cut_in needs "
                         f"{list(CASE_COLUMNS)}")
    out = check_columns(df, numeric, UNITS)
    models = df[MODEL].astype(str).str.strip().to_numpy()
    bad = ~np.isin(models, CUT_IN_MODELS)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{MODEL} must be one of {', '.join(CUT_IN_MODELS)}; row {row} has "
                         f"{df[MODEL].iloc[row]!r}")
    out[MODEL] = models
    lane = out[LANE].to_numpy()
    if not np.isin(lane, (-1.0, 1.0)).all():
        row = int(np.flatnonzero(~np.isin(lane, (-1.0, 1.0)))[0])
        raise ValueError(f"{LANE} must be 1 or -1; row {row} has {lane[row]!r}")
    out[LANE] = lane.astype(np.int64)
    slower = out[EGO].to_numpy() + out[REL].to_numpy() > 0
    if not slower.all():
        row = int(np.flatnonzero(~slower)[0])
        raise ValueError(f"{REL} must be above -{EGO} (the cut-in vehicle moves); row {row} "
                         f"has {out[REL].iloc[row]!r} with {EGO} {out[EGO].iloc[row]!r}")
    return out[list(CASE_COLUMNS)]


def dimensions(models) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(length, width, centre x ahead of the reference point)`` of catalogue entries."""
    dims = np.array([VEHICLES[str(m)] for m in np.asarray(models).reshape(-1)],
                    dtype=np.float64).reshape(-1, 3)
    return dims[:, 0], dims[:, 1], dims[:, 2]


def free_gap0_m(frame) -> np.ndarray:
    """The longitudinal free-space gap at t = 0: the cut-in vehicle's rear minus the
    ego's front (the template's ``ds`` between the reference points)."""
    le, _, ce = VEHICLES["car_ego"]
    lc, _, cc = dimensions(frame[MODEL])
    ds = (np.asarray(frame[DX0], np.float64)
          + HEADSTART_S * (-np.asarray(frame[REL], np.float64) / 3.6))
    return ds + (cc - lc / 2) - (ce + le / 2)


def trigger_step(frame) -> np.ndarray:
    """The first step at which the planned free-space gap is below ``dx0`` (0 if it
    already is at the start): ``gap0 - k * dv / f < dx0``."""
    gap0 = free_gap0_m(frame)
    dx0 = np.asarray(frame[DX0], np.float64)
    dv = -np.asarray(frame[REL], np.float64) / 3.6  # the ego minus the cut-in vehicle
    k = np.floor((gap0 - dx0) * FREQ_HZ / dv) + 1
    k = np.maximum(k, 0)
    # the same float expression the tests and the kernel use, stepped to the exact edge
    for _ in range(2):
        k = np.where((k > 0) & (gap0 - (k - 1) * dv / FREQ_HZ < dx0), k - 1, k)
        k = np.where(gap0 - k * dv / FREQ_HZ >= dx0, k + 1, k)
    return k.astype(np.int64)


def lane_change_s(frame) -> np.ndarray:
    return math.pi * LANE_WIDTH_M / (2 * np.asarray(frame[VY], np.float64))


def end_step(frame) -> np.ndarray:
    done = trigger_step(frame) + np.ceil(lane_change_s(frame) * FREQ_HZ - 1e-9)
    return (done + round(END_DELAY_S * FREQ_HZ)).astype(np.int64)


TABLE_BUCKET = 16  # lane-change tables are rounded up to this many steps


def lateral_table(frame) -> tuple[np.ndarray, np.ndarray]:
    """``(y, vy)``, each ``(steps, n)``: the sinusoid ``y = D (1 + cos(pi tau / T)) / 2``
    and ``vy = -Vy sin(pi tau / T)`` at ``tau = j / f`` after the trigger, j = 0 .. steps - 1
    (0 from ``tau >= T``: the last row is always 0)."""
    T = lane_change_s(frame)
    vy_max = np.asarray(frame[VY], np.float64)
    n_rows = int(np.ceil(np.max(T) * FREQ_HZ)) + 1
    n_rows = -(-n_rows // TABLE_BUCKET) * TABLE_BUCKET
    tau = np.arange(n_rows, dtype=np.float64)[:, None] / FREQ_HZ
    during = tau < T
    phase = np.pi * np.minimum(tau, T) / T
    y = np.where(during, LANE_WIDTH_M * (1 + np.cos(phase)) / 2, 0.0)
    vy = np.where(during & (tau > 0), -vy_max * np.sin(phase), 0.0)
    return y, vy


def make_cases(frame: pd.DataFrame, dtype=np.float64) -> AlksCases:
    """The per-case leaves of validated cases (:func:`validate_cases`)."""
    n = len(frame)
    le, we, ce = VEHICLES["car_ego"]
    lc, wc, cc = dimensions(frame[MODEL])
    ego = np.asarray(frame[EGO], np.float64) / 3.6
    v0 = ego + np.asarray(frame[REL], np.float64) / 3.6
    target = np.asarray(frame[TARGET], np.float64) / 3.6
    rate = np.abs(np.asarray(frame[RATE], np.float64))
    dv = target - v0
    moving = (rate > 0) & (dv != 0)
    accel_s = np.where(moving, np.abs(dv) / np.where(rate > 0, rate, 1.0), 0.0)
    ds = (np.asarray(frame[DX0], np.float64)
          + HEADSTART_S * (-np.asarray(frame[REL], np.float64) / 3.6))

    def full(value) -> np.ndarray:
        return np.full(n, value, dtype=dtype)

    ys, vys = lateral_table(frame)
    return AlksCases(
        ego_v_mps=ego.astype(dtype),
        cut_x0_m=(ds + cc - ce).astype(dtype),
        cut_v0_mps=v0.astype(dtype),
        cut_accel_mps2=(np.sign(dv) * rate * moving).astype(dtype),
        cut_accel_s=accel_s.astype(dtype),
        trigger_k=trigger_step(frame).astype(np.int32),
        end_k=end_step(frame).astype(np.int32),
        activate_k=np.full(n, round(ACTIVATE_S * FREQ_HZ), np.int32),
        lane_change_s=lane_change_s(frame).astype(dtype),
        lane_dy_m=full(LANE_WIDTH_M),
        vy_max_mps=np.asarray(frame[VY], np.float64).astype(dtype),
        side=np.asarray(frame[LANE], np.float64).astype(dtype),
        lat_y_m=tuple(y.astype(dtype) for y in ys),
        lat_vy_mps=tuple(v.astype(dtype) for v in vys),
        length_m=full(le), width_m=full(we),
        cut_length_m=lc.astype(dtype), cut_width_m=wc.astype(dtype),
        freq_hz=full(FREQ_HZ), follow_accel_mps2=full(FOLLOW_ACCEL_MPS2), one=full(1.0),
        stop_ok=np.ones(n, dtype=bool),
    )


# ---- the kernel ------------------------------------------------------------------------


class World(NamedTuple):
    crash_type: jax.Array  # 0 none, 1 the ego ahead at the first overlap, 2 behind
    trigger_gap_m: jax.Array  # the simulated free-space gap at the trigger step
    min_sep_m: jax.Array  # min over driven steps of max(lon gap, lat gap): < 0 a crash


def lateral(c: AlksCases, k):
    """``(y, vy)`` of the cut-in vehicle at step ``k`` in the models' frame (it comes
    from +y): the sinusoid from ``D`` to 0 over ``T`` from the trigger step, read from
    the host's table (:func:`lateral_table`)."""
    j = jnp.clip(k - c.trigger_k, 0, len(c.lat_y_m) - 1)
    return jnp.stack(c.lat_y_m)[j], jnp.stack(c.lat_vy_mps)[j]


def longitudinal(c: AlksCases, k):
    """``(x, vx)`` of the cut-in vehicle's box centre at step ``k``: its initial speed,
    then from the trigger a linear speed change for ``cut_accel_s``."""
    dt = c.ego_v_mps.dtype
    t = k.astype(dt) / c.freq_hz
    tau = jnp.maximum(k - c.trigger_k, 0).astype(dt) / c.freq_hz
    ta = jnp.minimum(tau, c.cut_accel_s)
    x = c.cut_x0_m + c.cut_v0_mps * t + c.cut_accel_mps2 * (ta * ta / 2 + (tau - ta) * ta)
    return x, c.cut_v0_mps + c.cut_accel_mps2 * ta


def free_gap_m(c: AlksCases, ego_x, cut_x):
    """The longitudinal free-space gap: the cut-in vehicle's rear minus the ego's front."""
    return (cut_x - c.cut_length_m / 2) - (ego_x + c.length_m / 2)


def separation_m(o: Obs):
    return jnp.maximum(lon_gap_m(o), lat_gap_m(o))


class AlksCutIn(Scenario):
    name = "alks_cut_in"
    case_columns = CASE_COLUMNS
    ranges = RANGES
    units = UNITS
    grids = ("template",)
    protocols = ("jrc", "full")
    measures_ttc = False
    result_columns = (
        "model", "protocol", "speed_range", *CASE_COLUMNS,
        "crash", "crash_type", "ended_early", "pfs", "cfs", "peak_decel_mps2",
        "peak_jerk_mps3", "first_unsafe_s", "trigger_s", "lane_change_end_s", "end_s",
        "trigger_gap_m", "min_sep_m",
    )
    map_axes = (DX0, EGO)  # crash maps: numeric axes (plots.py reads them as numbers)
    map_label = "crash %"
    map_annotate = True
    lateral_keys = ("trigger_k", "lane_change_s", "lane_dy_m", "vy_max_mps", "cut_width_m",
                    "freq_hz")
    # the models run here with their cut_in checks (model_for)
    check_of = "cut_in"

    def supports(self, model) -> str | None:
        if self.check_of not in model.checks:
            return f"{model.name} has no cut_in check, which alks_cut_in uses"
        return None

    def model_for(self, model):
        """The model with its cut-in check under this scenario's name (the engine looks
        a check up by the scenario's name)."""
        if self.name in model.checks:
            return model
        cached = _ADAPTED.get(id(model))
        if cached is None or cached[0] is not model:
            checks = {**model.checks, self.name: model.checks[self.check_of]}
            cached = _ADAPTED[id(model)] = (model, dataclasses.replace(model, checks=checks))
        return cached[1]

    # ---- cases ------------------------------------------------------------------------
    def grid_frame(self, grid: str) -> pd.DataFrame:
        """The template's own case (its defaults) for each vehicle and side: 10 cases."""
        rows = [{**DEFAULTS, MODEL: m, LANE: side} for m in CUT_IN_MODELS for side in (1, -1)]
        frame = validate_cases(pd.DataFrame(rows))
        frame.insert(0, "speed_range", grid)
        return frame

    def case_frame(self, grid: str = "all", cases: pd.DataFrame | None = None) -> pd.DataFrame:
        if cases is not None:
            frame = self.validate(cases).reset_index(drop=True)
            frame.insert(0, "speed_range", "custom")
            return frame
        return super().case_frame(grid)

    def validate(self, df: pd.DataFrame) -> pd.DataFrame:
        return validate_cases(df)

    def make_cases(self, frame, model, params, dtype):
        return make_cases(frame, dtype=dtype), {}

    def static(self, cases: AlksCases) -> tuple[int, int]:
        """(scan steps, lane-change table rows): both fix the program's shapes."""
        n = int(np.max(cases.end_k)) + 1
        return -(-n // STEP_BUCKET) * STEP_BUCKET, len(cases.lat_y_m)

    # ---- kernel -----------------------------------------------------------------------
    def n_steps(self, static) -> int:
        return static[0]

    def start(self, c: AlksCases, static):
        zero = jnp.zeros((), c.ego_v_mps.dtype)
        world = World(crash_type=jnp.array(0, jnp.int32), trigger_gap_m=zero + jnp.nan,
                      min_sep_m=zero + 1e9)
        return zero, world, 0, None

    def observe(self, c: AlksCases, carry, k, lead):
        op = ops.current()
        valid = k <= c.end_k
        active = op.and_(valid, op.not_(carry.done))
        controlled = op.and_(active, k >= c.activate_k)
        (x, vx), (y, vy) = compute_once((longitudinal(c, k), lateral(c, k)), c.one)
        ego_y = jnp.zeros_like(carry.ego_x_m)
        o = Obs(
            ego_x_m=carry.ego_x_m, ego_y_m=ego_y, ego_v_mps=carry.ego_v_mps,
            ego_v_prev_mps=carry.ego_v_prev_mps, cut_x_m=x, cut_y_m=y, cut_vx_mps=vx,
            cut_vy_mps=vy, length_m=c.length_m, width_m=c.width_m, freq_hz=c.freq_hz,
            cut_length_m=c.cut_length_m, cut_width_m=c.cut_width_m,
        )
        return Scene(obs=o, active=active, controlled=controlled, valid=valid, ends=None,
                     ttc_s=None, extra=None)

    def advance(self, c: AlksCases, carry, scene, hit, k, lead, model, v_next):
        w = carry.world
        op = ops.current()
        o = scene.obs
        crash_type = op.where(op.and_(hit, op.not_(carry.crash)),
                              jnp.where(carry.ego_x_m > o.cut_x_m, 1, 2), w.crash_type)
        world = World(
            crash_type=crash_type,
            trigger_gap_m=jnp.where(k == c.trigger_k, free_gap_m(c, carry.ego_x_m, o.cut_x_m),
                                    w.trigger_gap_m),
            min_sep_m=op.where(scene.controlled, jnp.fmin(w.min_sep_m, separation_m(o)),
                               w.min_sep_m),
        )
        # before the controller's activation (and after the run) the ego keeps its plan
        plan = (carry.ego_x_m + c.ego_v_mps / c.freq_hz, c.ego_v_mps)
        return world, plan

    def lateral_track(self, c: AlksCases, static) -> LateralTrack:
        ks = jnp.arange(self.n_steps(static))
        y, vy = jax.vmap(lambda k: lateral(c, k))(ks)
        return LateralTrack(y_m=y, vy_mps=vy, width_m=jnp.broadcast_to(c.cut_width_m, y.shape))

    def fold_surrogates(self, carry, scene, chk, keep):
        return (jnp.where(keep, py_max(chk.cfs, carry.cfs), carry.cfs),
                jnp.where(keep, py_max(chk.pfs, carry.pfs), carry.pfs))

    def row(self, c: AlksCases, carry, new, scene, chk, base: dict) -> dict:
        o = scene.obs
        order = ("valid", "active", "ego_x_m", "ego_v_mps")
        return {
            **{k: base[k] for k in order},
            "cut_x_m": o.cut_x_m, "cut_y_m": o.cut_y_m * c.side, "cut_vx_mps": o.cut_vx_mps,
            "cut_vy_mps": o.cut_vy_mps * c.side,
            **{k: base[k] for k in ("ego_v_next_mps", "decel_mps2", "model_decel_mps2", "safe",
                                    "safe_after", "crash_after")},
            "controlled": scene.controlled,
            "free_gap_m": free_gap_m(c, carry.ego_x_m, o.cut_x_m),
            "gap_long_m": lon_gap_m(o), "gap_lat_m": lat_gap_m(o),
            "cfs": base["cfs"], "pfs": base["pfs"],
        }

    def outcome(self, world: World) -> dict:
        return {"crash_type": world.crash_type, "trigger_gap_m": world.trigger_gap_m,
                "min_sep_m": world.min_sep_m}

    def trace_frame(self, df: pd.DataFrame) -> pd.DataFrame:
        return df[df.pop("valid")].reset_index(drop=True)

    # ---- outputs ----------------------------------------------------------------------
    def result_frame(self, model, frame, extra, out, protocol) -> pd.DataFrame:
        res = frame.copy()
        res.insert(0, "model", model.name)
        res.insert(1, "protocol", protocol)
        if "speed_range" not in res.columns:
            res.insert(2, "speed_range", "custom")
        res["crash"] = np.asarray(out["crash"])
        res["crash_type"] = np.asarray(out["crash_type"]).astype(np.int64)
        end = end_step(frame)
        res["ended_early"] = np.asarray(out["steps"]) < end + 1
        nan = np.full(len(frame), np.nan)
        for k in ("pfs", "cfs"):
            res[k] = np.asarray(out[k], dtype=np.float64) if model.writes_fuzzy else nan
        for k in ("peak_decel_mps2", "peak_jerk_mps3", "first_unsafe_s", "trigger_gap_m",
                  "min_sep_m"):
            res[k] = np.asarray(out[k], dtype=np.float64)
        res["trigger_s"] = trigger_step(frame) / FREQ_HZ
        res["lane_change_end_s"] = res["trigger_s"] + lane_change_s(frame)
        res["end_s"] = end / FREQ_HZ
        return res[list(self.result_columns)]

    def summary(self, results: pd.DataFrame) -> pd.DataFrame:
        """Per (model, protocol, vehicle, acceleration rate): cases, crashes, crash %."""
        keys = ["model", "protocol", MODEL, RATE]
        g = results.groupby(keys, sort=False)
        out = g.agg(cases=("crash", "size"), crashes=("crash", "sum")).reset_index()
        out["crash_pct"] = 100.0 * out["crashes"] / out["cases"]
        return out

    def jrc_parts(self, results: pd.DataFrame):
        """``alks_cut_in/{model}_alks_cut_in.csv``: the case columns and the outcomes."""
        cols = [*CASE_COLUMNS, "crash", "crash_type", "first_unsafe_s", "trigger_gap_m"]
        for model, rows in results.groupby("model", sort=False).indices.items():
            yield Path("alks_cut_in") / f"{model}_alks_cut_in.csv", rows, {c: c for c in cols}

    def case_line(self, model: str, values: Mapping) -> str:
        return f"model {model}, alks_cut_in: " + ", ".join(f"{k} {v}" for k, v in values.items())


_ADAPTED: dict = {}
SCENARIO = AlksCutIn()
