"""What every safety model shares: its signature, its observation, its helpers.

A model is a :class:`SafetyModel` of pure functions on scalars of one case::

    init(params)                       -> state
    checks[scenario](params, state, obs) -> (Check, state)
    react(params, state, obs, check)   -> (v_next_mps, state)

``checks`` maps each scenario the model supports to its check; the check runs
every step, ``react`` only counts on unsafe steps (the engine selects its result
only then), as in JRC-FSM's ``control``.
``params`` is a frozen dataclass registered as a pytree: its leaves can be
batched (one value per case) and differentiated.

The helpers below write the reference's expressions in the reference's order
of operations, so float64 results agree to the last bit; Python's ``min`` and
``max`` are not ``jnp.minimum``/``jnp.maximum`` for NaN and signed zeros, so
they get their own helpers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .. import ops

G_MPS2 = 9.81  # JRC-FSM's g (decelerations given in g)


class Obs(NamedTuple):
    """The state a model reads at loop index ``i`` (scalars of one case).

    ``cut_*`` is the vehicle the ego watches: the cut-in car, or in the lane
    scenarios the car ahead (:mod:`jaxcutin.scenarios`).
    """

    ego_x_m: jax.Array
    ego_y_m: jax.Array
    ego_v_mps: jax.Array
    # speed at i - 1 (the initial speed at i = 0, as in the reference); kept up to date
    # only for models that declare ``reads_prev_speed``
    ego_v_prev_mps: jax.Array
    cut_x_m: jax.Array
    cut_y_m: jax.Array
    cut_vx_mps: jax.Array
    cut_vy_mps: jax.Array
    length_m: jax.Array  # the ego's
    width_m: jax.Array
    freq_hz: jax.Array
    cut_length_m: jax.Array  # the other vehicle's (JRC-FSM's stopped car is 5 m long)
    cut_width_m: jax.Array
    # the model's open-loop pre-pass at this index (``SafetyModel.prepass``), else None
    pre: Any = None


class LateralTrack(NamedTuple):
    """The watched vehicle's lateral motion at every loop index, open loop (arrays over
    the indices of one case): what a model's pre-pass reads (:attr:`SafetyModel.prepass`)."""

    y_m: jax.Array
    vy_mps: jax.Array
    width_m: jax.Array


class Check(NamedTuple):
    safe: jax.Array  # bool
    stop: jax.Array  # bool: end the case after this step (CC_human_driver's large-TTC flag)
    cfs: jax.Array  # FSM's surrogates of this step (0 for other models)
    pfs: jax.Array


class BrakeState(NamedTuple):
    """State of the four baseline reactions."""

    decel_mps2: jax.Array
    rt_left_s: jax.Array  # reaction-time counter, counts down by 1/freq per unsafe step


CheckFn = Callable[[Any, Any, Obs], tuple[Check, Any]]


@dataclasses.dataclass(frozen=True, eq=False)
class SafetyModel:
    """A safety model: its functions, the scenarios it supports and its capabilities.

    Compared and hashed by identity (a static argument of the compiled scan): make one
    per model and register it (:func:`jaxcutin.models.register`, or the entry-point
    group ``jaxcutin.models`` for a model in another package).
    """

    name: str
    params_cls: type
    init: Callable[[Any], Any]
    checks: Mapping[str, CheckFn]  # scenario name -> the check the model uses there
    react: Callable[[Any, Any, Obs, Check], tuple[Any, Any]]
    writes_fuzzy: bool = False  # PFS/CFS are model outputs (FSM)
    reads_prev_speed: bool = False  # the check reads ``Obs.ego_v_prev_mps`` (FSM)
    stops_early: bool = False  # ``Check.stop`` may end a case (CC_human_driver, DBN)
    # check and react write their decisions through jaxcutin.ops, so jaxcutin.relaxed
    # can run them smoothly (all built-in models but FSM)
    smooth: bool = False
    # the lane scenarios' initial gap ``initial_gap_m(params, v_mps)`` (host, numpy);
    # None where JRC-FSM defines none for the model
    initial_gap_m: Callable[[Any, Any], Any] | None = None
    batch_chunk: int = 0  # > 0: simulate the cases in chunks of this size (large states)
    # open-loop work done before the closed loop: ``prepass(params, LateralTrack)`` -> a
    # pytree of arrays over loop indices, of which the check reads index k as ``Obs.pre``.
    # For what depends only on the watched vehicle's lateral motion, which no model
    # changes (the DBN's filter of lateral evidence): the engine runs it once per
    # distinct track and parameter set (:func:`jaxcutin.engine.prepare`)
    prepass: Callable[[Any, LateralTrack], Any] | None = None
    # what of the lateral track the pre-pass reads: ``prepass_key(params, track)`` -> an
    # integer array over loop indices (the DBN: its measured nodes' states). Cases whose
    # keys and parameters are equal have equal pre-passes, bit for bit, so the engine
    # runs it once per distinct key where the tracks themselves all differ (continuous
    # lateral speeds: Monte Carlo, rare events). None: shared only by equal tracks
    prepass_key: Callable[[Any, LateralTrack], Any] | None = None
    # per-case outputs from the final state: ``outcome(state) -> {name: value}`` (the
    # DBN's count of filter restarts); they become result columns of the model's rows
    outcome: Callable[[Any], dict] | None = None
    # named per-step values for traces (one-case): ``explain(state) -> {column: value}``
    explain: Callable[[Any], dict] | None = None
    # one-case's explanation of a trace: ``describe_trace(trace frame, params) -> lines``
    describe_trace: Callable[[Any, Any], list[str]] | None = None
    # parameters from users: beyond the params class's RANGES (``jaxcutin.models.params``),
    # ``validate(params)`` returns them or raises ValueError
    validate: Callable[..., Any] | None = None
    colour: str | None = None  # in figures (None: the next free colour)
    marker: str = "o"
    source: str = ""  # where the model comes from (README's table, --help)

    def __post_init__(self):
        object.__setattr__(self, "checks", MappingProxyType(dict(self.checks)))

    def __repr__(self) -> str:
        return f"<model {self.name}>"


def overlap(o: Obs):
    """The crash test: the boxes overlap laterally and longitudinally."""
    op = ops.current()
    return op.and_(lat_gap_m(o) < 0, op.lt(lon_gap_m(o), 0))


# Python's min and max (exact always; code that may run smooth calls ops.current()'s)
py_min = ops.Exact.py_min
py_max = ops.Exact.py_max


def lat_gap_m(o: Obs):
    """``abs(y_ego - y_cut) - w_ego/2 - w_cut/2``: lateral clearance between the boxes.

    Exact under smooth operations too: no model moves either car sideways."""
    return jnp.abs(o.ego_y_m - o.cut_y_m) - o.width_m / 2 - o.cut_width_m / 2


def lon_gap_m(o: Obs):
    """``abs(x_ego - x_cut) - l_ego/2 - l_cut/2``: longitudinal clearance between the boxes."""
    return ops.current().abs(o.ego_x_m - o.cut_x_m) - o.length_m / 2 - o.cut_length_m / 2


def ego_ahead(o: Obs):
    return ops.current().gt(o.ego_x_m, o.cut_x_m)


def brake_init(rt_s) -> BrakeState:
    return BrakeState(decel_mps2=jnp.zeros_like(rt_s), rt_left_s=rt_s)


def count_down(state: BrakeState, o: Obs) -> tuple[Any, BrakeState]:
    """Whether the reaction time is still running, and the counter after this step."""
    op = ops.current()
    running = op.gt(state.rt_left_s, 0, scale=0.1)  # smooth: margins in tenths of a second
    left = op.where(running, state.rt_left_s - 1 / o.freq_hz, state.rt_left_s)
    return running, state._replace(rt_left_s=left)


def jerk_limited_brake(state: BrakeState, o: Obs, jerk_mps3, max_decel_mps2):
    """Deceleration ramps by ``jerk / freq`` up to ``max_decel``; speed never below 0."""
    op = ops.current()
    decel = op.py_min(state.decel_mps2 + jerk_mps3 / o.freq_hz, max_decel_mps2)
    return decel, op.py_max(o.ego_v_mps - decel / o.freq_hz, 0.0)
