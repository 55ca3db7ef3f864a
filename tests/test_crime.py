"""The cut-in scenario's criticality measures against CommonRoad-CriMe itself.

Each trace becomes a CommonRoad scenario: two straight 3.5 m lanes along x (the ego's
centred on y = 0, the cut-in car starting on the other's centre), both cars as
4.3 x 1.9 m rectangles of heading 0 with the trace's positions and longitudinal speeds.
CriMe (``commonroad-crime``) then computes HW, THW, ALongReq and TTC at the driven
samples and TET/TIT over the trace, and the test compares them with the scan's columns.

What the comparison changes in CriMe, and why (each a stated difference, not a tolerance):

* CriMe rounds its values (``int_round``: 0.01, TET/TIT 0.0001); the test turns the
  rounding off so that the formulas are compared to 1e-6, not the rounding.
* CriMe's ALongReq and TTC test a lane's orientation for truth (``if not orientation``),
  so on a lane along x (orientation exactly 0.0) ALongReq is always 0; the test returns
  that orientation as 1e-300 (its cosine is exactly 1).
* ``compute_lanelet_width_orientation`` smooths the lane's vertices on every call; the
  test caches that pure function's result (speed only: the values are the same). So it
  does with commonroad-io's occupancy lookup (a scan of the prediction's list per sample)
  and the vehicle parameters CriMe reads from YAML per configuration: 27 to 36 % of the
  oracle's time a trace, every value bit for bit the same; the module's fixture 134 s
  before, 109 s after, traces compiled, nothing beside it (2026-12-25).
* CriMe projects a car's speed magnitude onto the lane; both cars keep heading 0 here,
  so the test hands CriMe the longitudinal speed (``velocity_y = 0``; the positions hold
  the lateral motion).
* ALongReq: CriMe applies ``-(v_other - v_ego)^2 / (2 HW)`` to an opening gap as well;
  ours is 0 there (no braking is needed). Compared where the gap closes; where it opens,
  CriMe's value is checked against the formula.
* TTC: CriMe takes the ego's acceleration as ``np.gradient`` over time stamps ``k * 0.1``,
  which are not evenly spaced in binary, so a constant speed reads a residue of ~1e-15
  m/s^2; where the gap opens that turns the TTC's inf into ~1e14 s. TTCs above 1e6 s count
  as never on both sides.
* THW: CriMe counts the steps until the ego's front reaches where the other car's rear is
  now; ours is the headway over the ego's speed. The ego never speeds up in these runs, so
  CriMe's is never less than ours, and exceeds it by at most one step where the ego keeps
  its speed until then; where CriMe's is inf the ego never gets there within the trace.

THW and ALongReq are compared at up to 40 samples of each trace (CriMe takes ~10 ms a
sample); HW, TTC, TET and TIT at every driven sample. The fixture, 250 traces: 109 s
alone on 2 cores (traces compiled), 255 s inside a whole-suite run (2026-12-25).
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("commonroad_crime")

from jaxcutin import api  # noqa: E402
from jaxcutin.scenarios import cut_in  # noqa: E402

pytestmark = pytest.mark.slow

N_TRACES = int(os.environ.get("JAXCUTIN_CRIME_TRACES", 50))  # per model (50: the issue)
TOL = 1e-6
NEVER_S = 1e6  # TTCs above this are "never" on both sides (CriMe's gradient residue)


def _memo(module, name: str) -> None:
    """Cache a pure function of arrays by their contents (speed only: CriMe's
    ``compute_lanelet_width_orientation`` smooths and measures the same lane on each call)."""
    fn, cache = getattr(module, name), {}

    def cached(*args):
        key = tuple((np.asarray(a).tobytes(), np.shape(a)) if isinstance(a, (np.ndarray, list))
                    else a for a in args)
        if key not in cache:
            cache[key] = fn(*args)
        value = cache[key]
        return np.array(value, copy=True) if isinstance(value, np.ndarray) else value

    setattr(module, name, cached)


def _index_occupancies() -> None:
    """commonroad-io finds a prediction's occupancy at a time step by scanning its list
    (``Prediction.occupancy_at_time_step``), and CriMe asks for it at every sample of every
    measure: a third of the oracle's time. The same first match, from a dict built once
    per list (speed only: the occupancy returned is the one the scan returns)."""
    from commonroad.prediction.prediction import Prediction

    scan = Prediction.occupancy_at_time_step

    def occupancy_at_time_step(self, time_step):
        occupancies = self.occupancy_set
        index = self.__dict__.get("_jaxcutin_occupancies")
        if index is None or index[0] is not occupancies:
            first = None
            if all(type(o.time_step) is int for o in occupancies):
                first = {}
                for o in occupancies:
                    first.setdefault(o.time_step, o)
            index = self.__dict__["_jaxcutin_occupancies"] = (occupancies, first)
        if index[1] is None or type(time_step) is not int:  # intervals: the scan itself
            return scan(self, time_step)
        return index[1].get(time_step)

    Prediction.occupancy_at_time_step = occupancy_at_time_step


def _keep_vehicle_parameters() -> None:
    """CriMe's configuration reads the BMW 320i's parameters from their YAML file each
    time one is made (one per trace: 5 % of the oracle's time). Read once; each
    configuration gets a copy of its own (speed only: the same values)."""
    import copy

    import commonroad_crime.data_structure.configuration as conf

    read, kept = conf.parameters_vehicle2, []

    def parameters_vehicle2():
        if not kept:
            kept.append(read())
        return copy.deepcopy(kept[0])

    conf.parameters_vehicle2 = parameters_vehicle2


def _patch_crime():
    """The changes the module's docstring states (rounding, orientation, caches)."""
    import commonroad_crime.utility.general as ug
    import commonroad_crime.utility.solver as us

    logging.disable(logging.WARNING)
    ug.int_round = lambda x, tolerance=1: x
    orientation = us.compute_lanelet_width_orientation
    if getattr(orientation, "_jaxcutin", False):
        return

    def width_orientation(lanelet, position):
        w, o = orientation(lanelet, position)
        return w, (1e-300 if o == 0 else o)

    width_orientation._jaxcutin = True
    us.compute_lanelet_width_orientation = width_orientation
    _index_occupancies()
    _keep_vehicle_parameters()
    for name in ("smoothing_reference_path", "_compute_width_from_lanalet_boundary",
                 "compute_orientation_from_polyline", "compute_pathlength_from_polyline"):
        _memo(us, name)


def _scenario(tr: pd.DataFrame, cut_v: float):
    """A CriMe configuration of one trace: the ego (id 10) and the cut-in car (id 20)."""
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet, LaneletNetwork
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario, ScenarioID
    from commonroad.scenario.state import CustomState, InitialState
    from commonroad.scenario.trajectory import Trajectory
    from commonroad_crime.data_structure.configuration import CriMeConfiguration

    half = cut_in.LANE_WIDTH_M / 2
    x0 = min(tr.ego_x_m.min(), tr.cut_x_m.min()) - 100
    x1 = max(tr.ego_x_m.max(), tr.cut_x_m.max()) + 100
    xs = np.linspace(x0, x1, 40)

    def lane(lid, yc, **kw):
        line = [np.stack([xs, np.full_like(xs, y)], 1) for y in (yc + half, yc, yc - half)]
        return Lanelet(*line, lid, **kw)

    net = LaneletNetwork.create_from_lanelet_list([
        lane(1, 0.0, adjacent_left=2, adjacent_left_same_direction=True),
        lane(2, cut_in.LANE_WIDTH_M, adjacent_right=1, adjacent_right_same_direction=True)])
    sce = Scenario(1.0 / cut_in.FREQ_HZ, ScenarioID())
    sce.add_objects(net)

    def car(oid, x, y, v, lane_of_start):
        states = [CustomState(time_step=i, position=np.array([xi, yi]), velocity=float(vi),
                              velocity_y=0.0, orientation=0.0)
                  for i, (xi, yi, vi) in enumerate(zip(x, y, v, strict=True))]
        init = InitialState(time_step=0, position=states[0].position,
                            velocity=states[0].velocity, orientation=0.0, acceleration=0.0,
                            yaw_rate=0.0, slip_angle=0.0)
        init.velocity_y = 0.0
        shape = Rectangle(cut_in.LENGTH_M, cut_in.WIDTH_M)
        pred = TrajectoryPrediction(Trajectory(1, states[1:]), shape,
                                    center_lanelet_assignment={0: {lane_of_start}})
        return DynamicObstacle(oid, ObstacleType.CAR, shape, init, pred)

    n = len(tr)
    sce.add_objects(car(10, tr.ego_x_m, np.zeros(n), tr.ego_v_mps, 1))
    sce.add_objects(car(20, tr.cut_x_m, tr.cut_y_m, np.full(n, cut_v), 2))
    cfg = CriMeConfiguration()
    cfg.update(ego_id=10, sce=sce)
    return cfg


def _crime(args):
    """CriMe's values for one trace: HW and TTC at every driven sample (TTC as TIT computes
    it), THW and ALongReq at up to ``PER_TRACE`` samples with a headway (elsewhere CriMe's
    code returns inf/0 from HW's inf, which the HW check covers), TET and TIT."""
    from commonroad_crime.measure import HW, TET, THW, TIT, ALongReq

    _patch_crime()
    tr, cut_v, picks = args
    cfg = _scenario(tr, cut_v)
    driven = np.flatnonzero(tr["active"].to_numpy())
    hw = HW(cfg)
    out = {"driven": driven, "picks": picks,
           "hw": np.array([hw.compute(20, int(i), verbose=False) for i in driven])}
    for name, cls in (("thw", THW), ("areq", ALongReq)):
        m = cls(cfg)
        out[name] = np.array([m.compute(20, int(i), verbose=False) for i in picks])
    tit = TIT(cfg)
    out["tit"] = tit.compute(20, 0, verbose=False)
    out["ttc"] = np.array([tit._ttc_cache[int(i)] for i in driven])
    # TET's own loop, reading the TTCs TIT has just computed (the same TTC object's values)
    tet = TET(cfg)
    tet.ttc_object = _Cached(tit._ttc_cache)
    out["tet"] = tet.compute(20, 0, verbose=False)
    return out


class _Cached:
    """A TTC object that answers from TIT's computed values."""

    def __init__(self, values: dict):
        self.values = values

    def compute(self, vehicle_id, time_step, verbose=True):
        return self.values[time_step]


def _picks(tr: pd.DataFrame, k: int = 40) -> np.ndarray:
    """Driven samples with a headway, at most ``k``: evenly spread, the first and last, and
    the sample of the case's largest required deceleration."""
    driven = np.flatnonzero(tr["active"].to_numpy())
    has = driven[np.isfinite(tr["headway_m"].to_numpy()[driven])]
    if len(has) <= k:
        return has
    keep = set(has[np.linspace(0, len(has) - 1, k - 1).round().astype(int)])
    keep.add(int(has[np.argmin(tr["a_long_req_mps2"].to_numpy()[has])]))
    return np.array(sorted(keep))


def _cases(n: int, seed: int = 11) -> pd.DataFrame:
    """Off-grid cut-ins that reach the ego's lane with a closing gap (many crash)."""
    rng = np.random.default_rng(seed)
    ego = rng.uniform(20, 130, n)
    return pd.DataFrame({"ego_kmh": ego, "cut_in_kmh": ego * rng.uniform(0.1, 0.9, n),
                         "long_dist": rng.uniform(0.5, 40, n),
                         "lat_vel": rng.uniform(0.3, 2.5, n)})


def _driven_trace(tr: pd.DataFrame) -> pd.DataFrame:
    """The samples up to the one after the last driven step (an early stop's later samples
    are the ego's never-driven plan; CriMe reads a trajectory to its end)."""
    last = np.flatnonzero(tr["active"].to_numpy())[-1]
    return tr.iloc[: last + 2].reset_index(drop=True)


def _same(ours, theirs, tol=TOL):
    ours, theirs = np.asarray(ours, float), np.asarray(theirs, float)
    both_inf = np.isinf(ours) & np.isinf(theirs) & (np.sign(ours) == np.sign(theirs))
    with np.errstate(invalid="ignore"):  # inf - inf where both are inf (counted above)
        return both_inf | (np.abs(ours - theirs) <= tol * np.maximum(1.0, np.abs(theirs)))


@pytest.fixture(scope="module")
def compared():
    cases = _cases(N_TRACES)
    jobs, meta = [], []
    for model in api.scenario_models("cut_in", "all"):
        steps, outcomes = api.traces(model, cases)
        for ci, tr in steps.groupby("case", sort=True):
            tr = _driven_trace(tr)
            cut_v = cases.cut_in_kmh[ci] / 3.6
            jobs.append((tr, cut_v, _picks(tr)))
            meta.append((model, ci, tr, outcomes.iloc[ci], cut_v))
    # commonroad_reach builds a Cython module with pyximport into ~/.pyxbld on first
    # import (and again whenever a fresh venv's source is newer than the built file):
    # two workers importing it at once race on that file ("file too short", CI of
    # 2026-12-17). Importing it here first builds it once; the workers then load it.
    import commonroad_crime.measure  # noqa: F401

    # spawned workers: JAX's threads in this process make fork unsafe
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(_crime, jobs, chunksize=4))
    return meta, results


def test_fifty_traces_of_every_model(compared):
    meta, _ = compared
    counts = pd.Series([m for m, *_ in meta]).value_counts()
    assert set(counts.index) == set(api.scenario_models("cut_in", "all"))
    assert (counts >= N_TRACES).all()
    # the cases exercise the measures: headways, crashes, exposure below the threshold
    assert sum(np.isfinite(m[2]["headway_m"]).any() for m in meta) > len(meta) / 2
    assert sum(bool(m[3]["crash"]) for m in meta) >= 10
    assert sum(m[3]["tet_s"] > 0 for m in meta) > 20


def test_headway_and_lane_ttc_equal_crime(compared):
    meta, results = compared
    for (model, ci, tr, _, _), r in zip(meta, results, strict=True):
        hw = tr["headway_m"].to_numpy()
        ok = _same(hw[r["driven"]], r["hw"])
        assert ok.all(), (model, ci, r["driven"][~ok][:5])
        ttc = tr["ttc_lane_s"].to_numpy()[r["driven"]]
        ok = _same(np.minimum(ttc, NEVER_S), np.minimum(r["ttc"], NEVER_S))
        assert ok.all(), (model, ci, r["driven"][~ok][:5], ttc[~ok][:3], r["ttc"][~ok][:3])


def test_tet_and_tit_equal_crime(compared):
    meta, results = compared
    for (model, ci, _, out, _), r in zip(meta, results, strict=True):
        assert abs(out["tet_s"] - r["tet"]) <= TOL, (model, ci, out["tet_s"], r["tet"])
        assert abs(out["tit_s2"] - r["tit"]) <= TOL, (model, ci, out["tit_s2"], r["tit"])


def test_required_deceleration_equals_crime_where_the_gap_closes(compared):
    meta, results = compared
    n_closing = 0
    for (model, ci, tr, out, cut_v), r in zip(meta, results, strict=True):
        has = r["picks"]
        ours = tr["a_long_req_mps2"].to_numpy()[has]
        hw = tr["headway_m"].to_numpy()[has]
        v = tr["ego_v_mps"].to_numpy()[has]
        closing = v > cut_v
        tiny = hw < 1e-6  # touching: the formula's value is ill-conditioned there (1/HW)
        ok = _same(ours, r["areq"]) | ~closing | tiny
        assert ok.all(), (model, ci, has[~ok][:5], ours[~ok][:3], r["areq"][~ok][:3])
        # opening: ours 0, CriMe's the formula all the same
        assert (ours[~closing] == 0).all()
        formula = -((cut_v - v) ** 2) / (2 * hw)
        assert _same(r["areq"][~closing & ~tiny], formula[~closing & ~tiny], 1e-4).all()
        n_closing += int((closing & ~tiny).sum())
        # the case's maximum (its sample is among the picks) is CriMe's there
        if has.size and not tiny.any():
            want = max(0.0, *(-r["areq"][closing])) if closing.any() else 0.0
            assert _same(out["max_req_decel_mps2"], want), (model, ci)
    assert n_closing > 100


def test_time_headway_against_crime_steps(compared):
    meta, results = compared
    dt = 1.0 / cut_in.FREQ_HZ
    n_equal = 0
    for (model, ci, tr, _, _), r in zip(meta, results, strict=True):
        has = r["picks"]
        ours = tr["thw_s"].to_numpy()[has]
        theirs = r["thw"]
        v = tr["ego_v_mps"].to_numpy()
        assert (np.diff(v[: len(tr) - 1]) <= 1e-12).all(), "the ego never speeds up"
        fin = np.isfinite(theirs)
        assert (theirs[fin] >= ours[fin] - TOL).all(), (model, ci)
        for i, o, t in zip(has[fin], ours[fin], theirs[fin], strict=True):
            j = i + int(round(t / dt))
            if np.all(v[i:j + 1] == v[i]):
                assert t - o <= dt + TOL, (model, ci, i, o, t)
                n_equal += 1
        # CriMe's inf: the ego's front never passes that point within the trace
        x = tr["ego_x_m"].to_numpy()
        for i in has[~fin & np.isfinite(ours)]:
            rear = tr["cut_x_m"].to_numpy()[i] - cut_in.LENGTH_M / 2
            assert x[-1] + cut_in.LENGTH_M / 2 <= rear + TOL, (model, ci, i)
    assert n_equal > 100


def test_case_minima_are_the_trace_minima(compared):
    meta, _ = compared
    for model, ci, tr, out, _ in meta:
        driven = tr[tr["active"]]
        hw = driven["headway_m"].to_numpy()
        want = hw.min() if np.isfinite(hw).any() else math.nan
        got = out["min_headway_m"]
        assert (math.isnan(want) and math.isnan(got)) or got == want, (model, ci)
        thw = driven["thw_s"].to_numpy()
        want = thw.min() if np.isfinite(thw).any() else math.nan
        got = out["min_thw_s"]
        assert (math.isnan(want) and math.isnan(got)) or got == want, (model, ci)
