"""DBN: CC_human_driver's check enhanced by lateral evidence of a lane change.

After Talluri, Madsen and Weidl's paper (:mod:`jaxcutin.paper`), which built the network in
HUGIN and published no network file; every choice it left open is stated here
and in the README. Per step (10 Hz):

* evidence: ``dy0`` = the cut-in car's near edge to the ego lane's boundary,
  ``y_cut - w_cut / 2 - lane_half_width`` (positive outside the ego lane), and
  its lateral speed ``V``; each read into its measured node's nearest bin;
* ``P(LE | evidence so far)``: the exact forward filter of the LE network
  (:mod:`jaxcutin.lateral_evidence.le_network`) on a moving window of its hidden (dy0, V)
  grid. The evidence is the cut-in car's lateral motion, which no model changes, so
  the filter runs before the closed loop, as the model's pre-pass
  (:func:`prepass`), over the scenario's lateral track: once per distinct track and
  parameter set (the grids' 29,970 cases have 18). ``slices = K > 0`` filters only
  the last K slices instead (the paper's network has 15; K times the cost);
* ``Safe_lat`` (deterministic): lateral clearance
  ``|y_ego - y_cut| - w_ego / 2 - w_cut / 2 > 0``;
* ``Safe`` (deterministic): ``|gap_long / (v_ego - v_cut)| > critical_ttc``, with
  CC_human_driver's gap and critical TTC (2 s);
* prediction: the time to boundary ``ttb = gap_lat / -V`` until the cut-in car
  reaches the ego's side (its lateral clearance rather than ``dy0``: the lane
  boundary lies 0.8 m before the ego's side, and the ego may pass the car in
  that time), and whether the ego is then ahead, centre to centre:
  ``x_ego + v_ego ttb > x_cut + v_cut ttb``;
* decision: lateral danger = ``not Safe_lat`` or (``P(LE) >= threshold`` and the
  prediction does not put the ego ahead); unsafe = the ego is behind, lateral
  danger and ``not Safe``. The reaction is CC_human_driver's;
* end of a case (``--protocol jrc``), as CC_human_driver's ends: the first step
  with the ego behind, lateral danger and Safe.

The sigmoid constants, the threshold and the lane width are per-case pytree
leaves (differentiable); the noise levels and ``slices`` fix the filter's tables
and window, so they are static fields (a change compiles anew).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import ops
from ..lateral_evidence import batched, kernel
from ..lateral_evidence import le_network as le
from . import cc_human_driver as cc
from .base import Check, Obs, SafetyModel, ego_ahead, lat_gap_m

GRID = le.LEGrid()


def _static(default):
    return dataclasses.field(default=default, metadata={"static": True})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DBNParams:
    # P(LE) at or above which the lateral danger holds: fitted outside the evaluation
    # grids, on the paper's calibration scenario (jaxcutin.calibration; README)
    threshold: float = 0.063
    s_v: float = 0.062  # the paper's sigmoid constants
    m_v: float = 8.945
    s_o: float = 3.386
    m_o: float = 7.313
    lane_half_width_m: float = 1.75  # the ego lane: 3.5 m wide, centred on the ego
    cc: cc.CCParams = dataclasses.field(default_factory=cc.CCParams)
    # static: they fix the network's tables and the filter's window
    dy0_sigma_m: float = _static(0.025)
    v_sigma_mps: float = _static(0.025)
    v_process_sigma_mps: float = _static(0.05)
    slices: int = _static(0)  # 0: all evidence so far; K > 0: only the last K slices

    # parameters files (``--params DBN=FILE``) must give these; ranges of every field
    REQUIRED: ClassVar[tuple[str, ...]] = ("threshold", "s_v", "m_v", "s_o", "m_o")
    RANGES: ClassVar[dict] = {
        "threshold": (0.0, 1.0, True, True),  # a probability
        "s_v": (0.0, np.inf, False, False),  # s / (s + exp(.)) is a probability only for s > 0
        "s_o": (0.0, np.inf, False, False),
        "lane_half_width_m": (0.0, 5.0, False, True),
        "dy0_sigma_m": (0.0, 1.0, False, True),  # noise levels: positive (wider: larger window)
        "v_sigma_mps": (0.0, 1.0, False, True),
        "v_process_sigma_mps": (0.0, 1.0, False, True),
        "slices": (0, 350, True, True),
    }

    def le_params(self) -> le.LEParams:
        return le.LEParams(self.s_v, self.m_v, self.s_o, self.m_o, self.dy0_sigma_m,
                           self.v_sigma_mps, self.v_process_sigma_mps)


@functools.lru_cache(maxsize=16)
def tables(dy0_sigma_m: float, v_sigma_mps: float, v_process_sigma_mps: float):
    """The network's measurement and transition tables (constants) and the window:
    :func:`~jaxcutin.lateral_evidence.le_network.host_cpts`, one small program, not one
    per operation."""
    with jax.ensure_compile_time_eval():  # constants, even when first asked for under jit
        c = le.host_cpts(
            le.LEParams(dy0_sigma_m=dy0_sigma_m, v_sigma_mps=v_sigma_mps,
                        v_process_sigma_mps=v_process_sigma_mps), GRID)
        return jax.tree.map(jnp.asarray, c), le.support(c)


def network(p: DBNParams):
    """The tables and window support for ``p`` (cached by its noise levels)."""
    return tables(float(p.dy0_sigma_m), float(p.v_sigma_mps), float(p.v_process_sigma_mps))


class LEPre(NamedTuple):
    """The pre-pass at every loop index: ``P(LE | evidence so far)`` and how many times the
    filter has restarted from the uniform prior so far (readings it could not explain)."""

    p_le: jax.Array
    restarts: jax.Array  # int32, cumulative


class DBNState(NamedTuple):
    brake: cc.BrakeState  # CC_human_driver's reaction state
    # what this step decided, for one-case explanations
    p_le: jax.Array
    safe_lat: jax.Array
    safe_long: jax.Array
    predicted_ahead: jax.Array
    lateral_danger: jax.Array
    restarts: jax.Array = 0  # the filter's restarts over the indices read so far


def init(p: DBNParams) -> DBNState:
    like = jnp.asarray(p.threshold)
    false = ops.current().false(like.dtype)
    return DBNState(
        brake=cc.init(p.cc), p_le=jnp.zeros_like(like), safe_lat=jnp.array(False),
        safe_long=false, predicted_ahead=false, lateral_danger=false,
        restarts=jnp.int32(0),
    )


def lane_offset_m(p: DBNParams, cut_y_m, cut_width_m):
    """``dy0``: the cut-in car's near edge to the ego lane's boundary (> 0 outside)."""
    return (cut_y_m - cut_width_m / 2) - p.lane_half_width_m


def evidence(p: DBNParams, cut_y_m, cut_width_m, cut_vy_mps):
    """The measured nodes' states ``(dy0, V)`` for the cut-in car's lateral position and
    speed (the simulator's exact values, read into the nearest bin)."""
    return (le.evidence_index(lane_offset_m(p, cut_y_m, cut_width_m), GRID.dy0_mess),
            le.evidence_index(cut_vy_mps, GRID.v_mess))


def prepass(p: DBNParams, track) -> LEPre:
    """``P(LE | evidence up to index k)`` at every loop index of a case (and the filter's
    restarts up to ``k``; with ``slices``, the slices whose newest reading the last K could
    not explain): the filter on the
    cut-in car's lateral track, which no model changes, run before the closed loop (once
    per distinct track and parameter set; :func:`jaxcutin.engine.prepare`).

    Slice ``k`` reads the evidence at index ``k``, as a filter inside the loop would from
    the first index on; after a case ends its values are not read.
    """
    c, sup = network(p)
    dtype = jnp.asarray(p.threshold).dtype  # the sweep's (float32 runs keep float32 tables)
    c = jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, c)
    factors = tuple(f.astype(dtype) for f in le.sigmoid_factors(p, GRID))
    e_d, e_v = evidence(p, track.y_m, track.width_m, track.vy_mps)
    if p.slices:
        k = int(p.slices)

        def last_k(carry, xs):
            last_d, last_v, seen = carry
            last_d = jnp.concatenate([last_d[1:], xs[0][None]])
            last_v = jnp.concatenate([last_v[1:], xs[1][None]])
            p_le, restarted = le.sliding_filter(sup, c, last_d, last_v, seen + 1, factors,
                                                restarts=True)
            return (last_d, last_v, seen + 1), (p_le, restarted)

        zeros = jnp.zeros((k,), jnp.int32)
        p_le, restarted = jax.lax.scan(last_k, (zeros, zeros, jnp.int32(0)), (e_d, e_v))[1]
        return LEPre(p_le, jnp.cumsum(restarted.astype(jnp.int32)))

    def window_filter(e_d, e_v, p2, p1):
        def window(w, xs):
            started, ed, ev = xs
            w, p_le = le.window_update(sup, c, w, started, ed, ev, (p2, p1))
            return w, (p_le, w.restarted)

        started = jnp.arange(e_d.shape[0]) > 0
        return jax.lax.scan(window, le.window_start(sup, dtype), (started, e_d, e_v))[1]

    fast = _kernel_tables(p) if dtype == jnp.float64 else None
    if fast is not None:  # vmapped over 128 cases or more: one compiled loop per case
        window_filter = kernel.case_filter(fast, window_filter)
    p_le, restarted = window_filter(e_d, e_v, *factors)
    return LEPre(p_le, jnp.cumsum(restarted.astype(jnp.int32)))


def _kernel_tables(p: DBNParams):
    """The filter kernel's tables (:mod:`~jaxcutin.lateral_evidence.kernel`), or None
    where it is not used (not opted in, several devices, tables without its structure)."""
    if not kernel.enabled() or jax.local_device_count() > 1:
        return None
    return _fast_tables(float(p.dy0_sigma_m), float(p.v_sigma_mps),
                        float(p.v_process_sigma_mps))


@functools.lru_cache(maxsize=16)
def _fast_tables(dy0_sigma_m: float, v_sigma_mps: float, v_process_sigma_mps: float):
    c, sup = tables(dy0_sigma_m, v_sigma_mps, v_process_sigma_mps)
    return batched.fast_tables(jax.tree.map(np.asarray, c), sup, GRID)


def prepass_key(p: DBNParams, track):
    """What :func:`prepass` reads of a lateral track: the measured nodes' states at every
    loop index, one code each (``dy0`` state times the ``V`` states plus the ``V`` state).
    The filter is a function of these and the parameters alone."""
    e_d, e_v = evidence(p, track.y_m, track.width_m, track.vy_mps)
    return e_d * len(GRID.v_mess) + e_v


def predicted_ahead(p: DBNParams, o: Obs):
    """The trajectory prediction: with the cut-in car closing in laterally, is the ego
    ahead of it (centre to centre) when it reaches the ego's side, after
    ``ttb = gap_lat / -V``?"""
    gap = lat_gap_m(o)
    closing = (o.cut_vy_mps < 0) & (gap > 0)
    ttb = jnp.where(closing, gap / jnp.where(closing, -o.cut_vy_mps, o.freq_hz), 0.0)
    op = ops.current()
    return op.and_(closing, op.gt(o.ego_x_m + o.ego_v_mps * ttb, o.cut_x_m + o.cut_vx_mps * ttb))


def check(p: DBNParams, s: DBNState, o: Obs) -> tuple[Check, DBNState]:
    op = ops.current()
    s = s._replace(p_le=o.pre.p_le, restarts=o.pre.restarts)  # this index's, from the pre-pass
    safe_long = cc.large_ttc(p.cc, o)  # CC_human_driver's Safe: TTC above the critical
    safe_lat = lat_gap_m(o) > 0
    ahead_then = predicted_ahead(p, o)
    lateral_danger = op.or_(op.not_(safe_lat),
                            op.and_(op.ge_odds(s.p_le, p.threshold), op.not_(ahead_then)))
    behind_danger = op.and_(op.not_(ego_ahead(o)), lateral_danger)
    zero = jnp.zeros_like(o.ego_v_mps)
    chk = Check(safe=op.not_(op.and_(behind_danger, op.not_(safe_long))),
                stop=op.and_(behind_danger, safe_long), cfs=zero, pfs=zero)
    dtype = s.p_le.dtype
    return chk, s._replace(safe_lat=safe_lat, safe_long=op.flag(safe_long, dtype),
                           predicted_ahead=op.flag(ahead_then, dtype),
                           lateral_danger=op.flag(lateral_danger, dtype))


def react(p: DBNParams, s: DBNState, o: Obs, c: Check) -> tuple[jax.Array, DBNState]:
    v, brake = cc.react(p.cc, s.brake, o, c)
    return v, s._replace(brake=brake)


def outcome(s: DBNState) -> dict:
    """The filter's restarts over the indices the case read (a result column)."""
    return {"le_restarts": s.restarts}


def explain(s: DBNState) -> dict:
    """Per-step columns of ``one-case --model DBN``: why it braked when it did."""
    return {"p_le": s.p_le, "safe_lat": s.safe_lat, "safe_long": s.safe_long,
            "predicted_ahead": s.predicted_ahead, "lateral_danger": s.lateral_danger,
            "model_decel_mps2": s.brake.decel_mps2}


def describe_trace(df, p: DBNParams) -> list[str]:
    """Why the DBN braked when it did (one-case): its nodes at the first unsafe step."""
    run = df[df["active"]]
    le_on = run[run["p_le"] >= p.threshold]
    lines = ["P(LE) first >= threshold {:g}: {}".format(
        p.threshold, "never" if le_on.empty else f"t = {le_on['time_s'].iloc[0]:.1f} s "
        f"(P(LE) = {le_on['p_le'].iloc[0]:.3f})")]
    unsafe = run[~run["safe"]]
    if unsafe.empty:
        return lines
    r = unsafe.iloc[0]
    why = "no lateral clearance (Safe_lat false)" if not r["safe_lat"] else (
        f"P(LE) = {r['p_le']:.3f} >= {p.threshold:g} and the ego not predicted ahead")
    return [*lines, f"first unsafe at t = {r['time_s']:.1f} s: {why}, TTC not above the "
                    "critical (Safe false); trace columns p_le, safe_lat, safe_long, "
                    "predicted_ahead, lateral_danger, safe"]


MODEL = SafetyModel(
    "DBN", DBNParams, init, {"cut_in": check}, react, stops_early=True, smooth=True,
    prepass=prepass, prepass_key=prepass_key, outcome=outcome,
    explain=explain, describe_trace=describe_trace, colour="black", marker="x",
    source="Talluri, Madsen, Weidl, Enhancing Safety Standards in Automated Systems Using "
           "Dynamic Bayesian Networks (jaxcutin.paper)",
)
