"""The JRC-FSM cut-in scenario: its grids, cases, the cut-in car's motion, its outputs.

A case is four numbers: ego speed (km/h), cut-in speed (km/h), initial gap
``long_dist`` (m, between the cars' bumpers) and the cut-in vehicle's lateral
speed ``lat_vel`` (m/s). The reference (ec-jrc/JRC-FSM,
``utility/comparison_cut_in.py``) builds from them:

* both cars 4.3 m long and 1.9 m wide, 10 Hz, a 350-sample planned horizon;
* ego at x = 0, y = 0 at constant planned speed;
* the cut-in car at x = long_dist + 4.3, y = 1.6 + 1.9 = 3.5 m, constant
  longitudinal speed, lateral speed -lat_vel for ``int(35 // lat_vel + 1)``
  samples and then 0;
* a lead-in of ``len(arange(0, -lat_vel, -0.15))`` samples (the lateral
  speed ramping up at -1.5 m/s^2) plus one sample, prepended to both cars with
  positions extrapolated backwards, so the loop runs ``350 + lead_len`` steps.

The integer parts (lead-in length, samples of lateral motion) are computed
here on the host with numpy, exactly as the reference computes them (numpy's
float floor division and arange length). Everything else is built inside the
jitted scan (:mod:`jaxcutin.engine`) from the per-case leaves of
:class:`CutInCases`.

Every leaf is a per-case array, constants included: XLA rewrites a division
by a broadcast scalar into a multiplication by its reciprocal, which changes
the last bit; a divisor that is a real per-case array is divided exactly.

The loop (JRC-FSM's ``movement.control`` for index ``i``) checks the state at ``i``,
takes the control step, tests for a crash on the positions at ``i`` (type 1 if the
ego is ahead, else 2; the flag never clears) and moves to ``i + 1``. The reference
stops a case early when CC_human_driver raises its large-TTC flag (protocol
``jrc``); after a stop the ego's samples are its original constant-speed plan, as
the reference's preallocated arrays still hold them, and the minimum TTC (over
all samples, as the reference computes it after its loop) reads those. Lengths
differ per case (``350 + lead_len`` steps); the scan runs the batch's longest
(rounded up to a bucket) and masks the rest.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from .. import models as model_registry
from .. import ops
from ..engine import Scene, compute_once
from ..models.base import LateralTrack, Obs, lat_gap_m, lon_gap_m, py_max
from .base import Scenario, check_columns

LENGTH_M = 4.3
WIDTH_M = 1.9
FREQ_HZ = 10.0
HORIZON_SAMPLES = 350
CUT_Y0_M = 1.6 + WIDTH_M  # lateral start of the cut-in car's centre (3.5 m)
LAT_ACCEL_MPS2 = -1.5  # lead-in ramp of the lateral speed
FOLLOW_ACCEL_MPS2 = 1.0  # ego's +-1 m/s^2 limit while following its plan (max_a_CF)

CASE_COLUMNS = ("ego_kmh", "cut_in_kmh", "long_dist", "lat_vel")

# Allowed ranges of user-given cases: (low, high, low inclusive, high inclusive).
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "ego_kmh": (2.0, 250.0, True, True),
    "cut_in_kmh": (0.0, 250.0, True, False),
    "long_dist": (0.0, 1000.0, True, True),
    "lat_vel": (0.0, 10.0, True, True),
}
UNITS = {"ego_kmh": "km/h", "cut_in_kmh": "km/h", "long_dist": "m", "lat_vel": "m/s"}

SPEED_RANGES = ("low", "high")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CutInCases:
    """Per-case scenario leaves, each an array of shape ``(n,)`` (or scalars for one case)."""

    ego_v_mps: np.ndarray  # ego's planned (initial) speed
    cut_v_mps: np.ndarray  # cut-in car's constant longitudinal speed
    cut_x0_m: np.ndarray  # cut-in car's x at the end of the lead-in: long_dist + length
    lat_vel_mps: np.ndarray  # lateral speed magnitude (the car moves towards -y)
    lead_len: np.ndarray  # int: samples of np.arange(0, -lat_vel, -0.15)
    lat_steps: np.ndarray  # int: samples with lateral speed in the 350-sample profile
    freq_hz: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    cut_y0_m: np.ndarray
    ramp_step_mps: np.ndarray  # lateral-speed step of the lead-in: -1.5 / freq
    follow_accel_mps2: np.ndarray
    one: np.ndarray  # 1.0: dividing by it marks a value for XLA to compute once (engine.py)
    stop_ok: np.ndarray  # bool: a model may end the case early (protocol jrc; False: full)

    @property
    def n(self) -> int:
        return int(np.shape(self.ego_v_mps)[0]) if np.ndim(self.ego_v_mps) else 1

    @property
    def max_lead(self) -> int:
        return int(np.max(self.lead_len))


def grid_frame(speed_range: str) -> pd.DataFrame:
    """The reference's grid for ``speed_range`` ('low' or 'high'), in its loop order.

    low: ego 10..60 km/h, cut-in ``range(10, ego, 10)``, long_dist 1..59 m, lat_vel 0..1.7 m/s.
    high: ego 70/90/110/130 km/h, cut-in ``range(10, ego, 30)``, long_dist 1..119 m step 2.
    Loop order: ego, cut-in, long_dist, lat_vel (innermost).
    """
    if speed_range == "high":
        long_dists = np.arange(1, 120, 2)
        ego_speeds, step = [70, 90, 110, 130], 30
    elif speed_range == "low":
        long_dists = np.arange(1, 60, 1)
        ego_speeds, step = [10, 20, 30, 40, 50, 60], 10
    else:
        raise ValueError(f"speed_range must be one of {', '.join(SPEED_RANGES)}; got "
                         f"{speed_range!r}")
    lat_vels = np.arange(0.0, 1.8, 0.1)  # float noise as in the reference (0.30000000000000004)
    rows = []
    for ego in ego_speeds:
        for cut in range(10, ego, step):
            d, lv = np.meshgrid(long_dists, lat_vels, indexing="ij")
            rows.append(
                pd.DataFrame(
                    {
                        "speed_range": speed_range,
                        "ego_kmh": ego,
                        "cut_in_kmh": cut,
                        "long_dist": d.ravel().astype(np.int64),
                        "lat_vel": lv.ravel(),
                    }
                )
            )
    return pd.concat(rows, ignore_index=True)


def validate_cases(df: pd.DataFrame) -> pd.DataFrame:
    """Check user-given cut-in cases; return them as a float frame or raise ``ValueError``.

    Each column must exist, be numeric and finite, and lie in its range
    (:data:`RANGES`); the cut-in speed must be below the ego speed, since the
    scenario is a slower car cutting in.
    """
    out = check_columns(df, RANGES, UNITS)
    slower = out["cut_in_kmh"].to_numpy() < out["ego_kmh"].to_numpy()
    if not slower.all():
        row = int(np.flatnonzero(~slower)[0])
        raise ValueError(
            "cut_in_kmh must be below ego_kmh (the cut-in car is the slower one); "
            f"row {row} has cut_in_kmh={float(out['cut_in_kmh'].iloc[row])!r}, "
            f"ego_kmh={float(out['ego_kmh'].iloc[row])!r}"
        )
    return out


def lead_in_length(lat_vel: np.ndarray, freq_hz: float = FREQ_HZ) -> np.ndarray:
    """``len(np.arange(0, -lat_vel, LAT_ACCEL / freq))`` for each value, vectorised.

    numpy's arange has ``ceil((stop - start) / step)`` samples (none when that is <= 0).
    """
    step = LAT_ACCEL_MPS2 / freq_hz
    n = np.ceil((-np.asarray(lat_vel, dtype=np.float64) - 0.0) / step)
    return np.maximum(n, 0).astype(np.int64)


def lateral_steps(lat_vel: np.ndarray, freq_hz: float = FREQ_HZ) -> np.ndarray:
    """Samples of lateral motion: ``int(|freq * y0| // |lat_vel| + 1)``, 0 for no lateral speed."""
    lv = np.abs(np.asarray(lat_vel, dtype=np.float64))
    moving = lv != 0
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.floor_divide(np.abs(freq_hz * CUT_Y0_M), np.where(moving, lv, 1.0)) + 1
    return np.where(moving, steps, 0).astype(np.int64)


def make_cases(df: pd.DataFrame | Mapping[str, np.ndarray], dtype=np.float64) -> CutInCases:
    """Build the per-case leaves from columns ``ego_kmh, cut_in_kmh, long_dist, lat_vel``.

    The columns are taken as they are (call :func:`validate_cases` first for user input).
    """
    ego_kmh = np.asarray(df["ego_kmh"], dtype=np.float64)
    cut_kmh = np.asarray(df["cut_in_kmh"], dtype=np.float64)
    long_dist = np.asarray(df["long_dist"], dtype=np.float64)
    lat_vel = np.asarray(df["lat_vel"], dtype=np.float64)
    n = ego_kmh.shape[0]

    def full(value: float) -> np.ndarray:
        return np.full(n, value, dtype=dtype)

    return CutInCases(
        ego_v_mps=(ego_kmh / 3.6).astype(dtype),
        cut_v_mps=(cut_kmh / 3.6).astype(dtype),
        cut_x0_m=(long_dist + LENGTH_M).astype(dtype),
        lat_vel_mps=lat_vel.astype(dtype),
        lead_len=lead_in_length(lat_vel).astype(np.int32),
        lat_steps=np.minimum(lateral_steps(lat_vel), HORIZON_SAMPLES).astype(np.int32),
        freq_hz=full(FREQ_HZ),
        length_m=full(LENGTH_M),
        width_m=full(WIDTH_M),
        cut_y0_m=full(CUT_Y0_M),
        ramp_step_mps=full(LAT_ACCEL_MPS2 / FREQ_HZ),
        follow_accel_mps2=full(FOLLOW_ACCEL_MPS2),
        one=full(1.0),
        stop_ok=np.ones(n, dtype=bool),
    )


# ---- the kernel: the cut-in car's motion, the scene, the outputs ----------------------

MAX_TTC_S = 4.0  # TTC cap of the reference's 2-D TTC
PAST_TTC_S = 10.0  # TTC where the ego is fully past the cut-in car
LAT_SPEED_FLOOR_MPS = 0.001  # a lateral speed of exactly 0 counts as this
NO_SEP_M = 1e9  # the danger score before any driven step (finite: smooth runs mix it)
LEAD_BUCKET = 16  # lead-in lengths are rounded up to this, so few scan lengths get compiled


def bucket_lead(max_lead: int) -> int:
    """The scan's lead-in phase length minus one: ``max_lead`` rounded up to a bucket."""
    return -(-(int(max_lead) + 1) // LEAD_BUCKET) * LEAD_BUCKET - 1


class Lead(NamedTuple):
    """Lead-in positions relative to the start state, per lead-in sample (padded)."""

    ego_x_m: jax.Array
    cut_x_m: jax.Array
    cut_y_m: jax.Array


class LeadSample(NamedTuple):
    """Lead-in values at index ``k`` (cut-in position) and ``k + 1`` (the ego's plan)."""

    cut_x_m: jax.Array
    cut_y_m: jax.Array
    ego_x_next_m: jax.Array


class World(NamedTuple):
    plan_sum: jax.Array  # running cumsum of the ego's planned speeds (main profile)
    cut_sum_x: jax.Array  # running cumsums of the cut-in car's speeds (main profile)
    cut_sum_y: jax.Array
    crash_type: jax.Array  # 0 none, 1 the ego ahead at the first overlap, 2 behind
    min_sep_m: jax.Array  # the danger score: min over driven steps of max(lon gap, lat gap)
    m: Measures  # crash severity and criticality measures (exact runs; NaN in smooth ones)


class Measures(NamedTuple):
    """Crash severity and CommonRoad-CriMe's criticality measures, folded over a case.

    The TTC of sample ``k`` reads the ego's acceleration as CriMe does (``np.gradient``
    of its speeds: a central difference), from the speeds at ``k - 1`` (``v1``), ``k``
    and ``k + 1`` (the one the step's control sets).
    """

    impact_kmh: jax.Array  # |ego speed - cut-in speed| at the first overlap (NaN: none)
    impact_type: jax.Array  # 0 none, 1 rear-end, 2 side, 3 corner (IMPACT_TYPES)
    kind_now: jax.Array  # the impact type an overlap at the next sample would have: from
    # which gap was already negative at this one (3, corner, before the first sample)
    v1: jax.Array  # the ego's speed at the previous sample (NaN before the first)
    min_hw_m: jax.Array  # min headway over driven samples (inf: never one)
    min_thw_s: jax.Array
    max_req_decel_mps2: jax.Array  # max of -ALongReq over driven samples
    tet_s: jax.Array  # time exposed: driven samples with lane TTC <= TET_TAU_S, times dt
    tit_s2: jax.Array  # time integrated: sum of (TET_TAU_S - lane TTC) dt over those


def _measures0(zero) -> Measures:
    inf, nan = zero + jnp.inf, zero + jnp.nan
    return Measures(impact_kmh=nan, impact_type=jnp.array(0, jnp.int32),
                    kind_now=jnp.array(3, jnp.int32), v1=nan,
                    min_hw_m=inf, min_thw_s=inf,
                    max_req_decel_mps2=zero, tet_s=zero, tit_s2=zero)


def _reverse_cumsum(terms, count, size):
    """``cumsum(terms[:count][::-1])[::-1]`` padded to ``size``, summed in the reference's order."""
    js = jnp.arange(size)
    masked = jnp.where(js < count, terms, jnp.zeros_like(terms))

    def add(acc, t):
        acc = acc + t
        return acc, acc

    _, out = jax.lax.scan(add, jnp.zeros_like(masked[0]), masked, reverse=True)
    return out


def lead_in(c: CutInCases, size: int) -> Lead:
    """Positions of the lead-in samples before the start state (one case)."""
    js = jnp.arange(size)
    ones = jnp.ones(size, dtype=c.ego_v_mps.dtype)
    lat_speed = js.astype(c.ego_v_mps.dtype) * c.ramp_step_mps
    return Lead(
        ego_x_m=_reverse_cumsum(-(c.ego_v_mps * ones) / c.freq_hz, c.lead_len, size),
        cut_x_m=_reverse_cumsum(-(c.cut_v_mps * ones) / c.freq_hz, c.lead_len, size),
        cut_y_m=_reverse_cumsum(-lat_speed / c.freq_hz, c.lead_len, size),
    )


def cut_in_state(c: CutInCases, lead: LeadSample | None, w: World, k):
    """The cut-in car's sample at index ``k``: lead-in, start state, or main profile.

    ``lead`` is None in the scan's second phase, where every case is past its lead-in;
    where a small batch runs one loop it is zeros there, and the selects by ``k`` give
    the main profile's values all the same.
    """
    m = k - c.lead_len - 1  # index into the 350-sample main profile
    vy = jnp.where(m < c.lat_steps, -c.lat_vel_mps, jnp.zeros_like(c.lat_vel_mps))
    x = w.cut_sum_x / c.freq_hz + c.cut_x0_m
    y = w.cut_sum_y / c.freq_hz + c.cut_y0_m
    if lead is None:
        return x, y, vy
    in_lead = k < c.lead_len
    at_start = k == c.lead_len
    x = jnp.where(in_lead, lead.cut_x_m + c.cut_x0_m, jnp.where(at_start, c.cut_x0_m, x))
    y = jnp.where(in_lead, lead.cut_y_m + c.cut_y0_m, jnp.where(at_start, c.cut_y0_m, y))
    vy = jnp.where(
        in_lead, k.astype(c.lat_vel_mps.dtype) * c.ramp_step_mps,
        jnp.where(at_start, -c.lat_vel_mps, vy),
    )
    return x, y, vy


def _next_sum_y(c: CutInCases, sum_y, k):
    """The running sum of the cut-in car's lateral speeds after index ``k``."""
    lat_next = jnp.where(
        k - c.lead_len < c.lat_steps, -c.lat_vel_mps, jnp.zeros_like(c.lat_vel_mps)
    )
    return jnp.where(k >= c.lead_len, sum_y + lat_next, sum_y)


def ttc_2d(c: CutInCases, ego_x, ego_v, ego_y, cut_x, cut_y, cut_vy):
    """The reference's post-loop 2-D TTC of one sample (capped, with its special values)."""
    l, w = c.length_m, c.width_m
    headway_lat = jnp.abs(ego_y - cut_y) - w / 2 - w / 2
    headway_lon = (cut_x - ego_x) - l / 2 - l / 2
    rel_lon = ego_v - c.cut_v_mps
    rel_lat = -cut_vy
    rel_lat = jnp.where(rel_lat == 0, LAT_SPEED_FLOOR_MPS, rel_lat)
    ttc_lon = jnp.minimum(headway_lon / rel_lon, MAX_TTC_S)
    ttc_lon = jnp.where(rel_lon < 0, MAX_TTC_S, ttc_lon)
    ttc_lon = jnp.where(headway_lon < -l - l, PAST_TTC_S, ttc_lon)
    ttc_lon = jnp.where((headway_lon > -l - l) & (headway_lon <= 0), 0.0, ttc_lon)
    ttc_lat = jnp.minimum(headway_lat / rel_lat, MAX_TTC_S)
    ttc_lat = jnp.where(headway_lat < 0, 0.0, ttc_lat)
    return jnp.maximum(ttc_lon, ttc_lat)


def separation_m(o: Obs):
    """``max(longitudinal gap, lateral gap)`` between the boxes (m): negative exactly where
    they overlap (the crash test, :func:`~jaxcutin.models.base.overlap`), zero where they
    touch. Its minimum over a case's driven steps is the rare-event methods' danger score
    (:mod:`jaxcutin.rare`): a crash is a score below 0."""
    return jnp.maximum(lon_gap_m(o), lat_gap_m(o))


# ---- crash severity and criticality measures (CommonRoad-CriMe's catalogue) ------------

LANE_WIDTH_M = CUT_Y0_M  # both lanes 3.5 m wide: the cut-in car starts on its lane's centre
TET_TAU_S = 2.0  # TET/TIT's TTC threshold (CriMe's default, ``time.tau``)
KMH_PER_MPS = 3.6
# the per-case outputs of the measures (NaN in crash-only runs; impact_type aside)
MEASURES_OUTPUTS = ("impact_speed_kmh", "min_thw_s", "min_headway_m", "max_req_decel_mps2",
                    "tet_s", "tit_s2")
IMPACT_TYPES = {0: "", 1: "rear-end", 2: "side", 3: "corner"}


def headway_m(o: Obs):
    """CriMe's distance headway (HW): the bumper-to-bumper gap to the cut-in car while its box
    reaches into the ego's lane (centre y = 0) and it is ahead; inf otherwise."""
    in_lane = jnp.abs(o.cut_y_m) - o.cut_width_m / 2 <= LANE_WIDTH_M / 2
    gap = (o.cut_x_m - o.ego_x_m) - o.length_m / 2 - o.cut_length_m / 2
    return jnp.where(in_lane & (gap >= 0), gap, jnp.inf)


def time_headway_s(hw, v):
    """Time headway: the headway over the ego's speed (inf without a headway or at rest).
    CriMe's THW instead counts the steps until the ego's front reaches the point where the
    other car's rear is now (tests/test_crime.py: never less than this, equal up to a step
    where the ego keeps its speed)."""
    ok = jnp.isfinite(hw) & (v > 0)
    return jnp.where(ok, jnp.where(ok, hw, 0) / jnp.where(ok, v, 1), jnp.inf)


def a_long_req_mps2(hw, v_ego, v_cut):
    """CriMe's ALongReq (acceleration mode 1, the cut-in car at constant speed):
    ``-(v_cut - v_ego)^2 / (2 HW)`` while the gap closes, else 0. (CriMe applies the formula
    to an opening gap too; see tests/test_crime.py.)"""
    ok = jnp.isfinite(hw) & (v_ego > v_cut)
    dv = v_cut - v_ego
    return jnp.where(ok, -(dv * dv) / (2 * jnp.where(ok, hw, 1)), jnp.zeros_like(dv))


def ego_accel_mps2(v_prev, v, v_next, dt):
    """The ego's acceleration at a sample as CriMe reads it (``np.gradient`` of the speeds):
    central, one-sided at the first sample (``v_prev`` NaN)."""
    return jnp.where(jnp.isnan(v_prev), (v_next - v) / dt, (v_next - v_prev) / (2 * dt))


def lane_ttc_s(hw, v_ego, a_ego, v_cut):
    """CriMe's TTC: along the lane, constant accelerations (the cut-in car's is 0), from the
    headway; inf without one or where the gap does not close."""
    has = jnp.isfinite(hw)
    d = jnp.where(has, hw, 0)
    dv = v_cut - v_ego
    da = -a_ego
    disc = dv * dv - 2 * d * da
    da_safe = jnp.where(da == 0, 1, da)
    t_const = -(d / jnp.where(dv == 0, 1, dv))
    t_acc = -(dv / da_safe) - jnp.sqrt(jnp.maximum(disc, 0)) / da_safe
    accel = ((dv < 0) & (da != 0)) | ((dv >= 0) & (da < 0))
    ttc = jnp.where((dv < 0) & (jnp.abs(da) <= 0.1), t_const,
                    jnp.where(disc < 0, jnp.inf, jnp.where(accel, t_acc, jnp.inf)))
    return jnp.where(has, ttc, jnp.inf)


def fold_measures(c: CutInCases, m: Measures, o: Obs, v, v_next, hit_first,
                  driven) -> Measures:
    """The measures after sample ``k`` (``o``, the ego's speed ``v`` and the next one,
    ``v_next``, that the step's control set): the first overlap's impact and the driven
    sample's headway measures and lane TTC."""
    dt = 1.0 / c.freq_hz
    lat, lon = lat_gap_m(o), lon_gap_m(o)
    kind = jnp.where(lat < 0, 1, jnp.where(lon < 0, 2, 3)).astype(jnp.int32)
    hw = compute_once(headway_m(o), c.one)  # read by five outputs: computed once
    # an undriven sample has no headway, so its TTC is inf and it is never exposed
    ttc = compute_once(lane_ttc_s(jnp.where(driven, hw, jnp.inf), v,
                                  ego_accel_mps2(m.v1, v, v_next, dt), c.cut_v_mps), c.one)
    exposed = ttc <= TET_TAU_S
    return Measures(
        impact_kmh=jnp.where(hit_first, jnp.abs(v - c.cut_v_mps) * KMH_PER_MPS, m.impact_kmh),
        impact_type=jnp.where(hit_first, m.kind_now, m.impact_type),
        kind_now=kind, v1=v,
        min_hw_m=jnp.where(driven, jnp.fmin(m.min_hw_m, hw), m.min_hw_m),
        min_thw_s=jnp.where(driven, jnp.fmin(m.min_thw_s, time_headway_s(hw, v)), m.min_thw_s),
        max_req_decel_mps2=jnp.where(
            driven, jnp.fmax(m.max_req_decel_mps2, -a_long_req_mps2(hw, v, c.cut_v_mps)),
            m.max_req_decel_mps2),
        tet_s=m.tet_s + jnp.where(exposed, dt, jnp.zeros_like(dt)),
        tit_s2=m.tit_s2 + jnp.where(exposed, (TET_TAU_S - ttc) * dt, jnp.zeros_like(dt)),
    )


class CutIn(Scenario):
    name = "cut_in"
    case_columns = CASE_COLUMNS
    ranges = RANGES
    units = UNITS
    grids = SPEED_RANGES
    protocols = ("jrc", "full")
    measures_ttc = True
    measures = True  # fold the crash severity and criticality measures (crash_only: off)
    horizon_steps = HORIZON_SAMPLES  # the planned horizon's samples (observe, n_steps)
    one_loop_safe = True  # cut_in_state and advance select the lead-in's values by k
    result_columns = (
        "model", "protocol", "speed_range", "ego_kmh", "cut_in_kmh", "long_dist", "lat_vel",
        "crash", "crash_type", "impact_speed_kmh", "impact_type", "min_ttc", "ended_early",
        "pfs", "cfs", "peak_decel_mps2", "peak_jerk_mps3", "first_unsafe_s",
        "min_thw_s", "min_headway_m", "max_req_decel_mps2", "tet_s", "tit_s2",
    )
    measure_columns = ("impact_type", *MEASURES_OUTPUTS)
    one_case_flags = {"ego_kmh": "--ego-speed", "cut_in_kmh": "--cut-in-speed",
                      "long_dist": "--front-distance", "lat_vel": "--lateral-speed"}
    map_axes = ("cut_in_kmh", "ego_kmh")
    map_label = "crash % over long_dist x lat_vel"
    map_panels_per_row = 4
    map_annotate = True
    # what fixes the cut-in car's lateral motion (lateral_track)
    lateral_keys = ("lat_vel_mps", "lead_len", "lat_steps", "freq_hz", "width_m", "cut_y0_m",
                    "ramp_step_mps")

    # ---- cases ------------------------------------------------------------------------
    def grid_frame(self, grid: str) -> pd.DataFrame:
        return grid_frame(grid)

    def crash_only(self) -> CutIn:
        return CRASH_ONLY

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

    def static(self, cases: CutInCases) -> int:
        return bucket_lead(cases.max_lead)

    # ---- kernel -----------------------------------------------------------------------
    def n_steps(self, static: int) -> int:
        return static + 1 + self.horizon_steps

    def start(self, c: CutInCases, static: int):
        # Phase 1 covers every lead-in (indices 0..max_lead), phase 2 the rest, where
        # every case is in its main profile and the lead-in selects drop out (a small
        # batch runs phase 1's step throughout: engine.one_loop_for).
        n_lead = static + 1
        lead = lead_in(c, n_lead)
        zero = jnp.zeros((), c.ego_v_mps.dtype)
        ego_x0 = jnp.where(c.lead_len > 0, lead.ego_x_m[0], zero)
        ego_next = jnp.concatenate([lead.ego_x_m[1:], jnp.zeros((1,), zero.dtype)])
        world = World(plan_sum=zero, cut_sum_x=zero, cut_sum_y=zero,
                      crash_type=jnp.array(0, jnp.int32), min_sep_m=zero + NO_SEP_M,
                      m=_measures0(zero))
        return ego_x0, world, n_lead, LeadSample(lead.cut_x_m, lead.cut_y_m, ego_next)

    def observe(self, c: CutInCases, carry, k, lead):
        n_samples = self.horizon_steps + c.lead_len + 1
        valid = k < n_samples
        op = ops.current()
        active = op.and_(k < n_samples - 1, op.not_(carry.done))
        cut_x, cut_y, cut_vy = compute_once(cut_in_state(c, lead, carry.world, k), c.one)
        ego_y = jnp.zeros_like(carry.ego_x_m)  # the ego keeps to y = 0
        ttc = ttc_2d(c, carry.ego_x_m, carry.ego_v_mps, ego_y, cut_x, cut_y, cut_vy)
        o = Obs(
            ego_x_m=carry.ego_x_m, ego_y_m=ego_y, ego_v_mps=carry.ego_v_mps,
            ego_v_prev_mps=carry.ego_v_prev_mps, cut_x_m=cut_x, cut_y_m=cut_y,
            cut_vx_mps=c.cut_v_mps, cut_vy_mps=cut_vy, length_m=c.length_m, width_m=c.width_m,
            freq_hz=c.freq_hz, cut_length_m=c.length_m, cut_width_m=c.width_m,
        )
        return Scene(obs=o, active=active, controlled=active, valid=valid, ends=None,
                     ttc_s=ttc, extra=None)

    def advance(self, c: CutInCases, carry, scene, hit, k, lead, model, v_next):
        w = carry.world
        op = ops.current()
        hit_first = op.and_(hit, op.not_(carry.crash))
        crash_type = op.where(
            hit_first, jnp.where(carry.ego_x_m > scene.obs.cut_x_m, 1, 2), w.crash_type,
        )
        # the measures read exact runs only (smooth runs differentiate other outputs)
        measures = w.m if op.smooth or not self.measures else fold_measures(
            c, w.m, scene.obs, carry.ego_v_mps, v_next, hit_first, scene.controlled)
        # The next index: the simulated sample, or the ego's plan once the loop has
        # ended (only a model that stops early ever reads the plan).
        main = k >= c.lead_len  # index k + 1 is in the main profile
        plan, plan_sum = None, w.plan_sum
        if model.stops_early:
            plan_sum = jnp.where(main, w.plan_sum + c.ego_v_mps, w.plan_sum)
            plan_x = plan_sum / c.freq_hz
            if lead is not None:
                plan_x = jnp.where(
                    k + 1 < c.lead_len,
                    lead.ego_x_next_m,
                    jnp.where(k + 1 == c.lead_len, jnp.zeros_like(plan_x), plan_x),
                )
            plan = (plan_x, c.ego_v_mps)
        world = World(
            plan_sum=plan_sum,
            cut_sum_x=jnp.where(main, w.cut_sum_x + c.cut_v_mps, w.cut_sum_x),
            cut_sum_y=_next_sum_y(c, w.cut_sum_y, k),
            crash_type=crash_type,
            min_sep_m=op.where(scene.controlled, jnp.fmin(w.min_sep_m, separation_m(scene.obs)),
                               w.min_sep_m),
            m=measures,
        )
        return world, plan

    def lateral_track(self, c: CutInCases, static: int) -> LateralTrack:
        # the cut-in car's lateral motion is open loop: the two phases of the engine's
        # scan, on the lateral sums alone (the same expressions as observe and advance)
        n_lead = static + 1
        _, _, _, lead = self.start(c, static)
        zero = jnp.zeros((), c.ego_v_mps.dtype)

        def at(sum_y, k, lead_k):
            w = World(plan_sum=zero, cut_sum_x=zero, cut_sum_y=sum_y,
                      crash_type=jnp.array(0, jnp.int32), min_sep_m=zero, m=_measures0(zero))
            _, y, vy = cut_in_state(c, lead_k, w, k)
            return _next_sum_y(c, sum_y, k), (y, vy)

        sum_y, (y1, vy1) = jax.lax.scan(lambda s, xs: at(s, *xs), zero,
                                        (jnp.arange(n_lead), lead))
        _, (y2, vy2) = jax.lax.scan(lambda s, k: at(s, k, None), sum_y,
                                    jnp.arange(n_lead, self.n_steps(static)))
        y, vy = jnp.concatenate([y1, y2]), jnp.concatenate([vy1, vy2])
        return LateralTrack(y_m=y, vy_mps=vy, width_m=jnp.broadcast_to(c.width_m, y.shape))

    def fold_surrogates(self, carry, scene, chk, keep):
        return (jnp.where(keep, py_max(chk.cfs, carry.cfs), carry.cfs),
                jnp.where(keep, py_max(chk.pfs, carry.pfs), carry.pfs))

    def row(self, c: CutInCases, carry, new, scene, chk, base: dict) -> dict:
        o = scene.obs
        order = ("valid", "active", "ego_x_m", "ego_v_mps")
        return {
            **{k: base[k] for k in order},
            "cut_x_m": o.cut_x_m, "cut_y_m": o.cut_y_m, "cut_vy_mps": o.cut_vy_mps,
            **{k: base[k] for k in ("ego_v_next_mps", "decel_mps2", "model_decel_mps2", "safe",
                                    "safe_after", "crash_after")},
            "ttc_s": scene.ttc_s,
            "gap_long_m": (o.cut_x_m - carry.ego_x_m) - c.length_m / 2 - c.length_m / 2,
            "gap_lat_m": lat_gap_m(o), "cfs": base["cfs"], "pfs": base["pfs"],
            **self._row_measures(c, carry, new, o),
        }

    def _row_measures(self, c: CutInCases, carry, new, o: Obs) -> dict:
        """The trace's criticality columns at this sample (the lane TTC reads the next
        speed, which the step has just set, and the previous one: NaN without measures)."""
        hw, v = headway_m(o), carry.ego_v_mps
        a = ego_accel_mps2(carry.world.m.v1, v, new.ego_v_mps, 1.0 / c.freq_hz)
        ttc = lane_ttc_s(hw, v, a, c.cut_v_mps)
        return {"headway_m": hw, "thw_s": time_headway_s(hw, v),
                "a_long_req_mps2": a_long_req_mps2(hw, v, c.cut_v_mps),
                "ttc_lane_s": ttc if self.measures else jnp.full_like(ttc, jnp.nan)}

    def outcome(self, world: World) -> dict:
        m = world.m
        out = {"crash_type": world.crash_type, "min_sep_m": world.min_sep_m,
               "impact_speed_kmh": m.impact_kmh, "impact_type": m.impact_type,
               "min_thw_s": m.min_thw_s, "min_headway_m": m.min_hw_m,
               "max_req_decel_mps2": m.max_req_decel_mps2, "tet_s": m.tet_s,
               "tit_s2": m.tit_s2}
        if not self.measures:  # never folded: NaN, not start values that read as results
            out.update(dict.fromkeys(MEASURES_OUTPUTS, jnp.full_like(world.min_sep_m, jnp.nan)))
        return out

    def trace_frame(self, df: pd.DataFrame) -> pd.DataFrame:
        """Every index the reference's arrays hold (the last sample too, and the plan
        after an early stop), with the deceleration and jerk of the steps that ran."""
        df = df[df.pop("valid")].reset_index(drop=True)
        decel = df["decel_mps2"].where(df["active"], 0.0)
        jerk = decel.groupby(df["case"]).diff().fillna(decel) * FREQ_HZ
        df["jerk_mps3"] = jerk.where(df["active"])
        df["decel_mps2"] = df["decel_mps2"].where(df["active"])
        return df

    # ---- outputs ----------------------------------------------------------------------
    def result_frame(self, model, frame, extra, out, protocol) -> pd.DataFrame:
        res = frame.copy()
        res.insert(0, "model", model.name)
        res.insert(1, "protocol", protocol)
        res["crash"] = np.asarray(out["crash"])
        res["crash_type"] = np.asarray(out["crash_type"]).astype(np.int64)
        res["impact_speed_kmh"] = np.asarray(out["impact_speed_kmh"], dtype=np.float64)
        res["impact_type"] = np.array(list(IMPACT_TYPES.values()), dtype=object)[
            np.asarray(out["impact_type"]).astype(np.int64)]
        res["min_ttc"] = np.asarray(out["min_ttc_s"], dtype=np.float64)
        # the model's early stop ended the loop before its last step (protocol jrc); the
        # later samples are the ego's never-driven plan, which the minTTC reads
        horizon = self.horizon_steps + lead_in_length(frame["lat_vel"].to_numpy())
        res["ended_early"] = np.asarray(out["steps"]) < horizon
        nan = np.full(len(frame), np.nan)
        for k in ("pfs", "cfs"):
            res[k] = np.asarray(out[k], dtype=np.float64) if model.writes_fuzzy else nan
        for k in ("peak_decel_mps2", "peak_jerk_mps3", "first_unsafe_s", "max_req_decel_mps2",
                  "tet_s", "tit_s2"):
            res[k] = np.asarray(out[k], dtype=np.float64)
        for k in ("min_thw_s", "min_headway_m"):  # never a headway: empty, not inf
            v = np.asarray(out[k], dtype=np.float64)
            res[k] = np.where(np.isinf(v), np.nan, v)
        return res[list(self.result_columns)]

    def summary(self, results: pd.DataFrame) -> pd.DataFrame:
        """Per (model, protocol, range, ego, cut-in): cases, crashes, crash %, mean
        minTTC of the non-crash cases (as the paper's tables average it: the cases a
        model ended early included), how many of those non-crash cases ended early, and
        the crashes' mean impact speed (km/h; empty without a crash)."""
        keys = ["model", "protocol", "speed_range", "ego_kmh", "cut_in_kmh"]
        g = results.groupby(keys, sort=False)
        out = g.agg(cases=("crash", "size"), crashes=("crash", "sum")).reset_index()
        out["crash_pct"] = 100.0 * out["crashes"] / out["cases"]
        safe = results[~results["crash"]].groupby(keys, sort=False)
        safe = safe.agg(avg_min_ttc=("min_ttc", "mean"), ended_early=("ended_early", "sum"))
        out = out.merge(safe.reset_index(), on=keys, how="left")
        out["ended_early"] = out["ended_early"].fillna(0).astype(np.int64)
        if "impact_speed_kmh" in results.columns:  # frames from before the column: none
            hit = results[results["crash"]].groupby(keys, sort=False)
            impact = hit["impact_speed_kmh"].mean().rename("mean_impact_kmh").reset_index()
            out = out.merge(impact, on=keys, how="left")
        return out

    def jrc_parts(self, results: pd.DataFrame):
        """``cut_in_{low,high}_speed/{model}_{ego}_{cut}.csv`` with the reference's header
        ``long_dist,lat_vel,Crash,Crash type,minTTC`` (``,PFS,CFS`` for models that
        write them, FSM)."""
        on_grid = np.flatnonzero(results["speed_range"].isin(self.grids).to_numpy())
        keys = ["model", "speed_range", "ego_kmh", "cut_in_kmh"]
        groups = results.iloc[on_grid][keys].groupby(keys, sort=False).indices
        for (model, rng, ego, cut), rows in groups.items():
            cols = ["long_dist", "lat_vel", "crash", "crash_type", "min_ttc"]
            if model_registry.get(model).writes_fuzzy:
                cols += ["pfs", "cfs"]
            yield (Path(f"cut_in_{rng}_speed") / f"{model}_{int(ego)}_{int(cut)}.csv",
                   on_grid[rows], {JRC_COLUMNS.get(c, c): c for c in cols})

    def map_data(self, results: pd.DataFrame) -> dict[tuple, pd.DataFrame]:
        rows, cols = self.map_axes
        return {(model, rng): g.pivot_table(index=rows, columns=cols, values="crash",
                                            aggfunc="mean") * 100
                for (model, rng), g in results.groupby(["model", "speed_range"], sort=False)}

    def case_line(self, model: str, values) -> str:
        return (f"model {model}: ego {values['ego_kmh']:g} km/h, cut-in "
                f"{values['cut_in_kmh']:g} km/h, gap {values['long_dist']:g} m, lateral "
                f"{values['lat_vel']:g} m/s")

    def steps_of(self, trace: pd.DataFrame) -> int:
        return len(trace) - 1  # the samples the reference's arrays hold, less the last

    def describe(self, model, outcome) -> list[str]:
        fu = outcome["first_unsafe_s"]
        lines = [
            f"crash: yes, {CRASH_TYPES[int(outcome['crash_type'])]}; impact "
            f"{outcome['impact_speed_kmh']:.1f} km/h, {outcome['impact_type']}"
            if outcome["crash"] else "crash: no",
            f"minTTC: {outcome['min_ttc']:.3f} s" + (
                " (the case ended early: the later samples are the ego's plan, never driven)"
                if outcome["ended_early"] else ""),
            "first unsafe step: " + ("never" if pd.isna(fu) else f"t = {fu:.1f} s"),
            f"peak deceleration: {outcome['peak_decel_mps2']:.2f} m/s^2, "
            f"peak jerk: {outcome['peak_jerk_mps3']:.2f} m/s^3",
        ]
        if model.writes_fuzzy:
            lines.append(f"PFS max {outcome['pfs']:.3f}, CFS max {outcome['cfs']:.3f}")
        hw, thw = outcome["min_headway_m"], outcome["min_thw_s"]
        lines.append(
            ("min headway: none (the cut-in car never ahead in the ego's lane)" if pd.isna(hw)
             else f"min headway: {hw:.2f} m, min THW: {thw:.2f} s") +
            f"; TET {outcome['tet_s']:.1f} s, TIT {outcome['tit_s2']:.2f} s^2 "
            f"(lane TTC <= {TET_TAU_S:g} s)")
        return lines


CRASH_TYPES = {0: "none",  # JRC-FSM's crash types, from the cars' centres at the first overlap
               1: "type 1 (the ego ahead of the cut-in car: the car cut into the ego)",
               2: "type 2 (the ego behind the cut-in car: the ego ran into it)"}
JRC_COLUMNS = {"crash": "Crash", "crash_type": "Crash type", "min_ttc": "minTTC",
               "pfs": "PFS", "cfs": "CFS"}


class CutInCrashOnly(CutIn):
    """The cut-in scenario without the crash severity and criticality measures: the same
    crash, crash type, danger score (``min_sep_m``) and minTTC, bit for bit (tested), and
    the measures' outputs NaN (a trace's lane TTC too; ``impact_type`` 0): not for result
    files. For callers that read nothing else (rare events, crash boundaries, the gradient
    search): the measures are about a third of a baseline's step. Not registered;
    :meth:`CutIn.crash_only` gives it."""

    measures = False

    def crash_only(self) -> CutIn:
        return self


SCENARIO = CutIn()
CRASH_ONLY = CutInCrashOnly()
