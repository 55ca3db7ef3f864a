"""The JRC-FSM cut-in scenario: its grids, arbitrary cases, and their checks.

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
jitted kernel (:mod:`jaxcutin.simulate`) from the per-case leaves of
:class:`CutInCases`.

Every leaf is a per-case array, constants included: XLA rewrites a division
by a broadcast scalar into a multiplication by its reciprocal, which changes
the last bit; a divisor that is a real per-case array is divided exactly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import numpy as np
import pandas as pd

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
    one: np.ndarray  # 1.0: dividing by it marks a value for XLA to compute once (simulate.py)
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
        raise ValueError(f"speed_range must be one of {SPEED_RANGES}, got {speed_range!r}")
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


def speed_ranges(name: str) -> tuple[str, ...]:
    """Expand a ``--range`` value: 'low', 'high' or 'all'."""
    if name == "all":
        return SPEED_RANGES
    if name in SPEED_RANGES:
        return (name,)
    raise ValueError(f"speed_range must be one of 'low', 'high', 'all'; got {name!r}")


def check_columns(df: pd.DataFrame, ranges: Mapping, units: Mapping) -> pd.DataFrame:
    """Each column of ``ranges`` present, numeric, finite and in range; a float frame."""
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"cases must be a pandas DataFrame, got {type(df).__name__}")
    names = list(ranges)
    missing = [c for c in names if c not in df.columns]
    if missing:
        raise ValueError(
            f"cases is missing column(s) {missing}; it needs {names} "
            f"({', '.join(f'{n} in {units[n]}' for n in names)})"
        )
    if len(df) == 0:
        raise ValueError("cases is empty: give at least one row")
    out = pd.DataFrame(index=df.index)
    for name in names:
        col = pd.to_numeric(df[name], errors="coerce")
        bad = col.isna() & df[name].notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise ValueError(f"{name} must be a number; row {row} has {df[name].iloc[row]!r}")
        values = col.to_numpy(dtype=np.float64)
        lo, hi, lo_in, hi_in = ranges[name]
        ok = np.isfinite(values)
        ok &= values >= lo if lo_in else values > lo
        ok &= values <= hi if hi_in else values < hi
        if not ok.all():
            row = int(np.flatnonzero(~ok)[0])
            interval = f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"
            raise ValueError(
                f"{name} must be finite and in {interval} {units[name]}; "
                f"row {row} has {float(values[row])!r}"
            )
        out[name] = values
    return out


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


def validate_one(**values: float) -> None:
    """Check one case given as keyword values of :data:`CASE_COLUMNS`."""
    validate_cases(pd.DataFrame({k: [v] for k, v in values.items()}))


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
