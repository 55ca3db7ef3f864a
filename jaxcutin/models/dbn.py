"""DBN (work in progress): CC_human_driver's check enhanced by lateral evidence.

Status: a first, uncalibrated version for the DBN issue. It is NOT in the model
registry (so ``--models all`` and the tests do not run it); ``sweeps/dbn_experiment.py``
registers it for one run and prints what it measures. Missing before it can
join the registry: a threshold fitted outside the evaluation grids, agreement
with the paper's rows, the speed target, ``--dbn-params``, the one-case
explanation columns.

Per step (10 Hz):

* evidence: ``dy0`` = the cut-in car's near edge to the ego lane's boundary,
  ``y_cut - w_cut / 2 - lane_half_width`` (positive outside the lane), and its
  lateral speed; both discretised to the measured nodes' bins;
* ``P(LE | evidence up to t)``: the exact moving-window forward filter of
  :mod:`jaxcutin.dbn.le_network` (its belief is the model's state);
* ``Safe_lat``: lateral clearance ``|y_ego - y_cut| - w/2 - w/2 > 0``;
  ``Safe``: ``|gap_long / (v_ego - v_cut)| > critical_ttc`` (CC_human_driver's);
* decision: unsafe when the ego is behind, lateral danger holds (no lateral
  clearance, or ``P(LE) >= threshold`` while the trajectory prediction does not
  put the ego ahead at the time to boundary) and not Safe; the reaction is
  CC_human_driver's;
* the ``jrc`` protocol ends a case, as CC_human_driver's ends, at the first
  step with lateral danger and Safe.

The LE network's tables are built once from :class:`LEParams` defaults
(module constants); per-case or traced LE parameters are future work.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..dbn import le_network as le
from . import cc_human_driver as cc
from .base import BrakeState, Check, Obs, SafetyModel, ego_ahead, lat_gap_m

GRID = le.LEGrid()
CPTS = le.cpts(le.LEParams(), GRID)
SUPPORT = le.support(jax.tree.map(np.asarray, CPTS))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DBNParams:
    threshold: float = 0.02  # P(LE) at or above which the lateral danger holds (not fitted yet)
    critical_ttc_s: float = 2.0
    lane_half_width_m: float = 1.75
    cc: cc.CCParams = dataclasses.field(default_factory=cc.CCParams)


class DBNState(NamedTuple):
    brake: BrakeState
    belief: Any  # the LE filter's window (dy0 x V)
    dy0_at: Any
    v_at: Any
    started: Any  # whether the filter has had its first slice
    p_le: Any  # P(LE | evidence up to this step)


def init(p: DBNParams) -> DBNState:
    like = jnp.asarray(p.threshold)
    return DBNState(
        brake=cc.init(p.cc),
        belief=jnp.zeros((SUPPORT.dy0_size, SUPPORT.v_size), like.dtype),
        dy0_at=jnp.int32(0), v_at=jnp.int32(0), started=jnp.array(False),
        p_le=jnp.zeros_like(like),
    )


def _filter(p: DBNParams, s: DBNState, o: Obs):
    dy0 = (o.cut_y_m - o.cut_width_m / 2) - p.lane_half_width_m
    e_d = le.evidence_index(dy0, GRID.dy0_mess)
    e_v = le.evidence_index(o.cut_vy_mps, GRID.v_mess)
    first, p_first = le.window_step(SUPPORT, CPTS, None, e_d, e_v)
    later, p_later = le.window_step(SUPPORT, CPTS, le.WindowBelief(s.belief, s.dy0_at, s.v_at),
                                    e_d, e_v)
    w = jax.tree.map(lambda a, b: jnp.where(s.started, a, b), later, first)
    return w, jnp.where(s.started, p_later, p_first)


def predicted_ahead(p: DBNParams, o: Obs):
    """The paper's trajectory prediction: at the time to boundary ``ttb = dy0 / -V_y``,
    is the ego ahead of the cut-in car (``x_ego + v_ego ttb > x_cut + v_cut ttb``)?"""
    dy0 = (o.cut_y_m - o.cut_width_m / 2) - p.lane_half_width_m
    moving_in = (o.cut_vy_mps < 0) & (dy0 > 0)
    ttb = jnp.where(moving_in, dy0 / jnp.where(moving_in, -o.cut_vy_mps, 1.0), 0.0)
    return moving_in & (o.ego_x_m + o.ego_v_mps * ttb > o.cut_x_m + o.cut_vx_mps * ttb)


def check(p: DBNParams, s: DBNState, o: Obs) -> tuple[Check, DBNState]:
    w, p_le = _filter(p, s, o)
    gap = o.cut_x_m - o.ego_x_m - o.length_m / 2 - o.cut_length_m / 2
    safe_long = jnp.abs(jnp.abs(gap) / (o.ego_v_mps - o.cut_vx_mps)) > p.critical_ttc_s
    lateral_danger = (lat_gap_m(o) <= 0) | ((p_le >= p.threshold) & ~predicted_ahead(p, o))
    behind = ~ego_ahead(o)
    zero = jnp.zeros_like(o.ego_v_mps)
    chk = Check(safe=~(behind & lateral_danger & ~safe_long),
                stop=behind & lateral_danger & safe_long, cfs=zero, pfs=zero)
    return chk, DBNState(s.brake, w.belief, w.dy0_at, w.v_at, jnp.array(True), p_le)


def react(p: DBNParams, s: DBNState, o: Obs, c: Check) -> tuple[jax.Array, DBNState]:
    v, brake = cc.react(p.cc, s.brake, o, c)
    return v, s._replace(brake=brake)


# chunks of 1,024 cases keep the filter's tables in cache: 3.9 s instead of 6.1 s for
# both grids (measured; the baselines get slower in chunks, so they run unchunked)
MODEL = SafetyModel("DBN", DBNParams, init, check, react, stops_early=True, batch_chunk=1024)
