"""The cut-in simulator: one pure step, one ``lax.scan`` over time, one ``vmap`` over cases.

The step reproduces JRC-FSM's ``movement.control`` for loop index ``i``:

1. ``check`` the state at ``i``;
2. safe and never unsafe before: follow the plan (constant speed) within
   +-``follow_accel / freq`` per step; safe after an earlier unsafe step:
   hold the speed; unsafe: ``react``, and the ego is unsafe for good;
3. the crash test on the positions at ``i`` (boxes overlap laterally and
   longitudinally; type 1 if the ego is ahead, else 2; the flag never clears);
4. the ego's speed and position at ``i + 1``.

The reference stops a case early when CC_human_driver raises its large-TTC
flag. Here every case runs the same fixed number of steps and a mask
(``stopped``) freezes it; after a stop the ego's samples are its original
constant-speed plan, as the reference's preallocated arrays still hold them,
and the minimum TTC (computed over all samples, as the reference does after
its loop) reads those.

Lengths differ per case (``350 + lead_len`` steps); the scan runs the batch's
longest and masks the rest.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import models as model_registry
from .models import base as model_base
from .models.base import Obs, py_max, py_min
from .scenario import HORIZON_SAMPLES, CutInCases

UNROLL = 2  # main-phase steps per loop iteration: halves XLA's carry copies (-10 %)
MAX_TTC_S = 4.0  # TTC cap of the reference's 2-D TTC
PAST_TTC_S = 10.0  # TTC where the ego is fully past the cut-in car
LAT_SPEED_FLOOR_MPS = 0.001  # a lateral speed of exactly 0 counts as this


class Lead(NamedTuple):
    """Lead-in positions relative to the start state, per lead-in sample (padded)."""

    ego_x_m: Any
    cut_x_m: Any
    cut_y_m: Any


class Carry(NamedTuple):
    ego_x_m: Any  # the ego's sample at the current index (simulated, or the plan after a stop)
    ego_v_mps: Any
    ego_v_prev_mps: Any
    plan_sum: Any  # running cumsum of the ego's planned speeds (main profile)
    cut_sum_x: Any  # running cumsums of the cut-in car's speeds (main profile)
    cut_sum_y: Any
    model_state: Any
    was_unsafe: Any
    stopped: Any
    crash: Any
    crash_type: Any
    cfs_max: Any
    pfs_max: Any
    min_ttc_s: Any
    decel_prev_mps2: Any
    peak_decel_mps2: Any
    peak_jerk_mps3: Any
    first_unsafe_s: Any
    steps: Any


class Outcome(NamedTuple):
    crash: Any
    crash_type: Any
    min_ttc_s: Any
    pfs: Any
    cfs: Any
    peak_decel_mps2: Any
    peak_jerk_mps3: Any
    first_unsafe_s: Any
    steps: Any  # loop steps the reference runs for this case (fewer after an early stop)


class TraceRow(NamedTuple):
    """One loop index of one case (``trace=True``)."""

    valid: Any  # the index exists for this case
    active: Any  # the control step at this index runs
    ego_x_m: Any
    ego_v_mps: Any
    cut_x_m: Any
    cut_y_m: Any
    cut_vy_mps: Any
    ego_v_next_mps: Any
    decel_mps2: Any  # the ego's deceleration (m/s^2, positive braking) over this step
    model_decel_mps2: Any  # the model's deceleration state after the step
    safe: Any  # this step's check
    safe_after: Any  # the ego has never been unsafe, after this step
    crash_after: Any
    ttc_s: Any
    gap_long_m: Any
    gap_lat_m: Any
    cfs: Any
    pfs: Any
    model: dict  # the model's own named values (``SafetyModel.explain``; empty for most)


def compute_once(tree, one):
    """Mark values for XLA to compute once per step and store.

    XLA's CPU fusion copies cheap element-wise producers into every consumer, so a
    value read by several outputs (the cut-in state, the model's verdict, the new
    speed) would be recomputed by each. A division is "expensive" to XLA and is
    never duplicated; dividing by a per-case array of ones is exact, so the value
    is unchanged and computed once. Measured: 2.5x faster steady state (4.4 s ->
    1.7 s for the four models on both grids, before the lead-in split).
    """

    def mat(x):
        if x.dtype == jnp.bool_:
            return (jnp.where(x, 1.0, 0.0).astype(one.dtype) / one) != 0
        if jnp.issubdtype(x.dtype, jnp.floating):
            return x / one.astype(x.dtype)
        return x

    return jax.tree.map(mat, tree)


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


class LeadSample(NamedTuple):
    """Lead-in values at index ``k`` (cut-in position) and ``k + 1`` (the ego's plan)."""

    cut_x_m: Any
    cut_y_m: Any
    ego_x_next_m: Any


def _cut_in_state(c: CutInCases, lead: LeadSample | None, carry: Carry, k):
    """The cut-in car's sample at index ``k``: lead-in, start state, or main profile.

    ``lead`` is None in the scan's second phase, where every case is past its lead-in.
    """
    m = k - c.lead_len - 1  # index into the 350-sample main profile
    vy = jnp.where(m < c.lat_steps, -c.lat_vel_mps, jnp.zeros_like(c.lat_vel_mps))
    x = carry.cut_sum_x / c.freq_hz + c.cut_x0_m
    y = carry.cut_sum_y / c.freq_hz + c.cut_y0_m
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


def control(model, check, params, o: Obs, model_state, was_unsafe, v_plan_next, follow_accel,
            one):
    """JRC-FSM's ``control`` for one step: ``(check result, next speed, next model state)``.

    Safe and never unsafe before: follow the plan within +-``follow_accel / freq``;
    safe after an earlier unsafe step: hold the speed; unsafe: the model reacts
    (only then does its reaction state advance).
    """
    chk, state_checked = compute_once(check(params, model_state, o), one)
    v_react, state_reacted = model.react(params, state_checked, o, chk)
    v = o.ego_v_mps
    step_a = follow_accel / o.freq_hz
    v_follow = py_max(py_min(v_plan_next, v + step_a), v - step_a)
    v_next = jnp.where(chk.safe, jnp.where(was_unsafe, v, v_follow), v_react)
    state = jax.tree.map(lambda a, b: jnp.where(chk.safe, a, b), state_checked, state_reacted)
    return chk, v_next, state


def _step(model, params, c: CutInCases, lead: LeadSample | None, carry: Carry, k):
    """Loop index ``k`` of one case: the TTC sample at ``k`` and the control step ``k -> k+1``."""
    n_samples = HORIZON_SAMPLES + c.lead_len + 1
    valid = k < n_samples
    active = (k < n_samples - 1) & ~carry.stopped
    cut_x, cut_y, cut_vy = compute_once(_cut_in_state(c, lead, carry, k), c.one)
    ego_y = jnp.zeros_like(carry.ego_x_m)  # the ego keeps to y = 0
    ttc = ttc_2d(c, carry.ego_x_m, carry.ego_v_mps, ego_y, cut_x, cut_y, cut_vy)
    min_ttc = jnp.where(valid, jnp.fmin(carry.min_ttc_s, ttc), carry.min_ttc_s)

    o = Obs(
        ego_x_m=carry.ego_x_m, ego_y_m=ego_y, ego_v_mps=carry.ego_v_mps,
        ego_v_prev_mps=carry.ego_v_prev_mps, cut_x_m=cut_x, cut_y_m=cut_y,
        cut_vx_mps=c.cut_v_mps, cut_vy_mps=cut_vy, length_m=c.length_m, width_m=c.width_m,
        freq_hz=c.freq_hz, cut_length_m=c.length_m, cut_width_m=c.width_m,
    )
    v = carry.ego_v_mps
    chk, v_next, state_next = control(
        model, model.check, params, o, carry.model_state, carry.was_unsafe, c.ego_v_mps,
        c.follow_accel_mps2, c.one,
    )
    state_next = jax.tree.map(
        lambda a, old: jnp.where(active, a, old), state_next, carry.model_state
    )
    v_next, state_next = compute_once((v_next, state_next), c.one)
    overlap = model_base.overlap(o)
    hit = active & overlap
    crash_type = jnp.where(
        hit & ~carry.crash, jnp.where(carry.ego_x_m > cut_x, 1, 2), carry.crash_type
    )
    unsafe_now = active & ~chk.safe
    stop_now = active & chk.stop & c.stop_ok if model.stops_early else jnp.zeros_like(active)
    keep_fuzzy = active & ~stop_now  # the reference breaks before taking the step's maxima

    # The next index: the simulated sample, or the ego's plan once the loop has ended
    # (only a model that stops early ever reads the plan: others keep it constant).
    main = k >= c.lead_len  # index k + 1 is in the main profile
    ego_x_next = carry.ego_x_m + v_next / c.freq_hz
    ego_v_next, plan_sum = v_next, carry.plan_sum
    if model.stops_early:
        plan_sum = jnp.where(main, carry.plan_sum + c.ego_v_mps, carry.plan_sum)
        plan_x = plan_sum / c.freq_hz
        if lead is not None:
            plan_x = jnp.where(
                k + 1 < c.lead_len,
                lead.ego_x_next_m,
                jnp.where(k + 1 == c.lead_len, jnp.zeros_like(plan_x), plan_x),
            )
        ego_x_next = jnp.where(active, ego_x_next, plan_x)
        ego_v_next = jnp.where(active, v_next, c.ego_v_mps)
    fuzzy = model.writes_fuzzy  # only FSM reads the previous speed and keeps PFS/CFS
    lat_next = jnp.where(
        k - c.lead_len < c.lat_steps, -c.lat_vel_mps, jnp.zeros_like(c.lat_vel_mps)
    )
    decel = (v - v_next) * c.freq_hz
    jerk = jnp.abs(decel - carry.decel_prev_mps2) * c.freq_hz
    t_s = k.astype(v.dtype) / c.freq_hz

    new = Carry(
        ego_x_m=ego_x_next,
        ego_v_mps=ego_v_next,
        ego_v_prev_mps=v if fuzzy else carry.ego_v_prev_mps,
        plan_sum=plan_sum,
        cut_sum_x=jnp.where(main, carry.cut_sum_x + c.cut_v_mps, carry.cut_sum_x),
        cut_sum_y=jnp.where(main, carry.cut_sum_y + lat_next, carry.cut_sum_y),
        model_state=state_next,
        was_unsafe=carry.was_unsafe | unsafe_now,
        stopped=carry.stopped | stop_now if model.stops_early else carry.stopped,
        crash=carry.crash | hit,
        crash_type=crash_type,
        cfs_max=jnp.where(keep_fuzzy, py_max(chk.cfs, carry.cfs_max), carry.cfs_max)
        if fuzzy else carry.cfs_max,
        pfs_max=jnp.where(keep_fuzzy, py_max(chk.pfs, carry.pfs_max), carry.pfs_max)
        if fuzzy else carry.pfs_max,
        min_ttc_s=min_ttc,
        decel_prev_mps2=jnp.where(active, decel, carry.decel_prev_mps2),
        peak_decel_mps2=jnp.where(active, jnp.maximum(carry.peak_decel_mps2, decel),
                                  carry.peak_decel_mps2),
        peak_jerk_mps3=jnp.where(active, jnp.maximum(carry.peak_jerk_mps3, jerk),
                                 carry.peak_jerk_mps3),
        first_unsafe_s=jnp.where(unsafe_now & ~carry.was_unsafe, t_s, carry.first_unsafe_s),
        steps=carry.steps + active.astype(carry.steps.dtype),
    )
    explained = dict(model.explain(state_next)) if model.explain else {}
    row = TraceRow(
        valid=valid, active=active, ego_x_m=carry.ego_x_m, ego_v_mps=v, cut_x_m=cut_x,
        cut_y_m=cut_y, cut_vy_mps=cut_vy, ego_v_next_mps=new.ego_v_mps, decel_mps2=decel,
        model_decel_mps2=explained.pop("model_decel_mps2",
                                       getattr(state_next, "decel_mps2", jnp.zeros_like(v))),
        safe=chk.safe, safe_after=~new.was_unsafe, crash_after=new.crash, ttc_s=ttc,
        gap_long_m=(cut_x - carry.ego_x_m) - c.length_m / 2 - c.length_m / 2,
        gap_lat_m=model_base.lat_gap_m(o),
        cfs=chk.cfs, pfs=chk.pfs, model=explained,
    )
    return new, row


PROTOCOLS = ("jrc", "full")


def check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {list(PROTOCOLS)}; got {protocol!r}")
    return protocol


def simulate_case(model_name: str, max_lead: int, trace: bool, params, c: CutInCases):
    """One case over the whole horizon: its :class:`Outcome` (and per-step rows if ``trace``).

    ``c.stop_ok`` is the protocol: True (``"jrc"``) ends cases as JRC-FSM does
    (CC_human_driver's early stop); False (``"full"``) ends no case before its horizon.
    """
    model = model_registry.get(model_name)
    lead = lead_in(c, max_lead + 1)
    dtype = c.ego_v_mps.dtype
    zero = jnp.zeros((), dtype)
    ego_x0 = jnp.where(c.lead_len > 0, lead.ego_x_m[0], zero)
    init = Carry(
        ego_x_m=ego_x0, ego_v_mps=c.ego_v_mps, ego_v_prev_mps=c.ego_v_mps,
        plan_sum=zero, cut_sum_x=zero, cut_sum_y=zero,
        model_state=model.init(params),
        was_unsafe=jnp.array(False), stopped=jnp.array(False), crash=jnp.array(False),
        crash_type=jnp.array(0, jnp.int32), cfs_max=zero, pfs_max=zero,
        min_ttc_s=jnp.array(jnp.nan, dtype), decel_prev_mps2=zero, peak_decel_mps2=zero,
        peak_jerk_mps3=zero, first_unsafe_s=jnp.array(jnp.nan, dtype),
        steps=jnp.array(0, jnp.int32),
    )
    # Phase 1 covers every lead-in (indices 0..max_lead), phase 2 the rest, where
    # every case is in its main profile and the lead-in selects drop out.
    n_lead = max_lead + 1
    ego_next = jnp.concatenate([lead.ego_x_m[1:], jnp.zeros((1,), dtype)])

    def lead_body(carry, xs):
        k, cut_x, cut_y, ego_x_next = xs
        new, row = _step(model, params, c, LeadSample(cut_x, cut_y, ego_x_next), carry, k)
        return new, (row if trace else None)

    def main_body(carry, k):
        new, row = _step(model, params, c, None, carry, k)
        return new, (row if trace else None)

    ks = jnp.arange(n_lead)
    carry, rows_lead = jax.lax.scan(lead_body, init, (ks, lead.cut_x_m, lead.cut_y_m, ego_next))
    final, rows_main = jax.lax.scan(
        main_body, carry, jnp.arange(n_lead, n_lead + HORIZON_SAMPLES), unroll=UNROLL
    )
    rows = (
        jax.tree.map(lambda a, b: jnp.concatenate([a, b]), rows_lead, rows_main) if trace else None
    )
    out = Outcome(
        crash=final.crash, crash_type=final.crash_type, min_ttc_s=final.min_ttc_s,
        pfs=final.pfs_max, cfs=final.cfs_max, peak_decel_mps2=final.peak_decel_mps2,
        peak_jerk_mps3=final.peak_jerk_mps3, first_unsafe_s=final.first_unsafe_s,
        steps=final.steps,
    )
    return (out, rows) if trace else out


@partial(jax.jit, static_argnums=(0, 1, 2))
def _run(model_name: str, max_lead: int, trace: bool, params, cases: CutInCases):
    one = partial(simulate_case, model_name, max_lead, trace)
    chunk = model_registry.get(model_name).batch_chunk
    n = jax.tree.leaves(cases)[0].shape[0]
    if chunk and n > chunk:
        # cases in chunks that stay in cache (models with a large state, the DBN)
        return jax.lax.map(lambda pc: one(*pc), (params, cases), batch_size=chunk)
    return jax.vmap(one)(params, cases)


def broadcast_params(params, n: int, dtype=np.float64):
    """Every parameter leaf as a per-case host array of shape ``(n,)``.

    Per-case arrays keep divisions exact (see :mod:`jaxcutin.scenario`) and let a
    sweep vary a parameter across cases.
    """
    return jax.tree.map(lambda x: np.broadcast_to(np.asarray(x, dtype), (n,)).copy(), params)


_COMPILED: dict = {}
LEAD_BUCKET = 16  # lead-in lengths are rounded up to this, so few scan lengths get compiled


def bucket_lead(max_lead: int) -> int:
    """The scan's lead-in phase length minus one: ``max_lead`` rounded up to a bucket."""
    return -(-(int(max_lead) + 1) // LEAD_BUCKET) * LEAD_BUCKET - 1


def bucket_cases(n: int) -> int:
    """Batch size to compile for: small batches are padded to a power of two (at least 8)."""
    return n if n > 4096 else max(8, 1 << (n - 1).bit_length())


def _pad(tree, n_pad: int):
    def pad(x):
        x = np.asarray(x)
        return x if x.shape[0] == n_pad else np.concatenate([x, np.repeat(x[:1], n_pad - len(x))])

    return jax.tree.map(pad, tree)


def cached_compile(run_fn, static: tuple, model_name: str, cases, params=None):
    """Compile ``run_fn(*static, params, cases)`` once per shape and return a runner.

    Parameters are broadcast to per-case arrays, small batches are padded to a bucket
    (:func:`bucket_cases`), and the compiled program is cached by the static
    arguments, batch bucket, dtype and parameter structure. The runner returns the
    outputs for the real cases only.
    """
    model = model_registry.get(model_name)
    params = model.params_cls() if params is None else params
    n = cases.n
    dtype = np.asarray(cases.freq_hz).dtype
    n_pad = bucket_cases(n)
    p = _pad(broadcast_params(params, n, dtype), n_pad)
    c = _pad(cases, n_pad)
    key = (run_fn, *static, n_pad, dtype.name, jax.tree.structure(p))
    fn = _COMPILED.get(key)
    if fn is None:
        fn = _COMPILED[key] = run_fn.lower(*static, p, c).compile()

    def execute():
        return jax.tree.map(lambda x: x[:n], fn(p, c))

    return execute


def prepare(model_name: str, cases: CutInCases, params=None, trace: bool = False,
            protocol: str = "jrc"):
    """Compile (or reuse) the cut-in scan for ``cases``; return a function that runs it.

    The function returns what :func:`run` returns.
    """
    # the protocol is a per-case leaf, not part of the program: jrc and full share one
    # compiled program per model (only models that end cases early read it)
    stop_ok = np.full(cases.n, check_protocol(protocol) == "jrc")
    cases = dataclasses.replace(cases, stop_ok=stop_ok)
    static = (model_name, bucket_lead(cases.max_lead), bool(trace))
    return cached_compile(_run, static, model_name, cases, params)


def run(model_name: str, cases: CutInCases, params=None, trace: bool = False,
        protocol: str = "jrc"):
    """Simulate every case of ``cases`` with one model: one jitted, vmapped scan.

    ``params`` defaults to the model's literature defaults; leaves may be scalars
    or per-case arrays. Returns an :class:`Outcome` of arrays ``(n,)``; with
    ``trace=True`` also :class:`TraceRow` arrays ``(n, steps)``.
    """
    return prepare(model_name, cases, params, trace, protocol)()
