"""The engine: the one step every scenario shares, the scan over time, the vmap over cases.

A scenario (:mod:`jaxcutin.scenarios`) supplies what is its own: its cases, the
other vehicles' motion, what the ego observes, when its loop ends and its outputs.
The engine owns the rest, written once for every scenario and model:

1. the scenario's :class:`Scene` at loop index ``k`` (what the model observes, and
   whether the loop runs and the model drives the ego at this step);
2. JRC-FSM's control law (:func:`control`): safe and never unsafe before: follow
   the plan within +-``follow_accel / freq``; safe after an unsafe step: hold the
   speed; unsafe: the model reacts, and the ego is unsafe for good;
3. the latches and masks: unsafe, crash (boxes overlapping, the flag never
   clears), the end of a case (the scenario's rule, or the model's early stop
   where the protocol allows it);
4. the per-step measures: minimum TTC (where the scenario measures one), PFS/CFS
   (FSM's surrogates, folded as the scenario's reference folds them), peak
   deceleration and jerk, the first unsafe time, the steps run;
5. the ego's next sample: simulated, or its plan where the model does not drive it;
6. the trace row.

Every case runs the same fixed number of steps and masks freeze it after its end,
so a batch is one ``lax.scan`` (a lead-in phase first where the scenario has one,
then the main phase; one loop for both in small batches, :func:`one_loop_for`), one
``vmap`` over cases (in chunks for models with a large
state), compiled once per shape (:func:`prepare`).

The engine receives :class:`~jaxcutin.models.base.SafetyModel` and
:class:`~jaxcutin.scenarios.base.Scenario` objects, not names.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import threading
from collections import Counter, OrderedDict
from collections.abc import Mapping
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import ops
from . import perception as percep
from .models.base import Check, Obs, SafetyModel, overlap

UNROLL = 2  # main-phase steps per loop iteration: halves XLA's carry copies (-10 %)
# Batches of at most this many (padded) cases, traces among them, loop one step per
# iteration: XLA compiles their programs 16 to 35 % faster, they run in well under a
# second, and the results are the same bits (the steps' arithmetic is the same;
# docs/development.md, 2026-12-24). On both grids, one step per iteration ran up to 27 %
# slower (FSM, CC_human_driver, Reg157), so larger batches keep two.
SMALL_BATCH = 1024


def unroll_for(n_pad: int) -> int:
    """Main-phase steps per loop iteration for a batch of ``n_pad`` (padded) cases."""
    return 1 if n_pad <= SMALL_BATCH else UNROLL


# Small batches also run a scenario's lead-in and main phases as one loop (the lead-in's
# code, whose selects then stay in every step; scenarios with Scenario.one_loop_safe):
# XLA compiles the step once instead of twice, 16 to 41 % faster, and the results were
# the same bits (the selects pick what the main phase computes; tested, not guaranteed:
# in the gradient programs, which keep two loops, some last bits moved;
# docs/development.md, 2026-12-25). On both grids one loop ran 3 to 22 % slower
# (CC_human_driver and the DBN the most), so larger batches keep two.
def one_loop_for(n_pad: int) -> bool:
    """Whether a batch of ``n_pad`` (padded) cases runs its phases as one loop."""
    return n_pad <= SMALL_BATCH


class Scene(NamedTuple):
    """What a scenario gives the engine at loop index ``k`` (one case, scalars)."""

    obs: Obs  # what the model reads (the other vehicle it watches, the ego)
    active: jax.Array  # bool: the reference's loop runs this step
    controlled: jax.Array  # bool: the model drives the ego this step (else its plan)
    valid: jax.Array  # bool: the index exists for this case (its TTC sample counts)
    ends: jax.Array | None  # bool: the scenario's loop ends after this step (None: never)
    ttc_s: jax.Array | None  # the sample's TTC, where the scenario measures one
    extra: Any  # the scenario's own values, for its advance and trace row


class Carry(NamedTuple):
    """The engine's state of one case between loop indices."""

    ego_x_m: jax.Array  # the ego's sample at the current index (simulated, or its plan)
    ego_v_mps: jax.Array
    ego_v_prev_mps: jax.Array  # kept only for models that read it
    model_state: Any
    was_unsafe: jax.Array
    done: jax.Array  # the case has ended (its loop stopped)
    crash: jax.Array
    cfs: jax.Array  # FSM's surrogates, folded by the scenario's rule
    pfs: jax.Array
    min_ttc_s: jax.Array | None  # None where the scenario measures no TTC
    decel_prev_mps2: jax.Array
    peak_decel_mps2: jax.Array
    peak_jerk_mps3: jax.Array
    first_unsafe_s: jax.Array
    steps: jax.Array
    world: Any  # the scenario's own state (other vehicles, plan sums, its outputs)
    decel_sq: jax.Array | None  # smooth operations only: sum of decel^2 dt (m^2/s^3)


def compute_once(tree, one):
    """Mark values for XLA to compute once per step and store.

    XLA's CPU fusion copies cheap element-wise producers into every consumer, so a
    value read by several outputs (the other car's state, the model's verdict, the
    new speed) would be recomputed by each. A division is "expensive" to XLA and is
    never duplicated; dividing by a per-case array of ones is exact, so the value
    is unchanged and computed once. Measured: 2.5x faster steady state (4.4 s ->
    1.7 s for the four models on both grids, before the lead-in split).
    """

    def mark(x):
        if x.dtype == jnp.bool_:
            return (jnp.where(x, 1.0, 0.0).astype(one.dtype) / one) != 0
        if jnp.issubdtype(x.dtype, jnp.floating):
            return x / one.astype(x.dtype)
        return x

    return jax.tree.map(mark, tree)


def control(model: SafetyModel, check, params, o: Obs, model_state, was_unsafe, v_plan_next,
            follow_accel, one):
    """JRC-FSM's ``control`` for one step: ``(check result, next speed, next model state)``.

    Safe and never unsafe before: follow the plan within +-``follow_accel / freq``;
    safe after an earlier unsafe step: hold the speed; unsafe: the model reacts
    (only then does its reaction state advance).
    """
    op = ops.current()
    chk, state_checked = compute_once(check(params, model_state, o), one)
    v_react, state_reacted = model.react(params, state_checked, o, chk)
    v = o.ego_v_mps
    step_a = follow_accel / o.freq_hz
    v_follow = op.py_max(op.py_min(v_plan_next, v + step_a), v - step_a)
    v_next = op.where(chk.safe, op.where(was_unsafe, v, v_follow), v_react)
    state = _select(chk.safe, state_checked, state_reacted)
    return chk, v_next, state


def _select(mask, new, old):
    op = ops.current()
    return jax.tree.map(lambda a, b: op.where(mask, a, b), new, old)


def step(scn, model: SafetyModel, params, c, carry: Carry, k, lead, pre=None, seen=None):
    """Loop index ``k`` of one case: the scene at ``k`` and the control step ``k -> k+1``.

    ``lead`` is the scenario's lead-in sample at ``k`` in the lead-in phase, else None
    (in one loop, :func:`one_loop_for`, the lead-in's inputs at every index, zeros past
    it);
    ``pre`` the model's pre-pass at ``k`` (``Obs.pre``), if it has one; ``seen`` the
    perception at ``k`` (``(per-channel values, absolute, delay)``,
    :mod:`jaxcutin.perception`), if any: the model reads the watched vehicle as
    perceived, everything else (the crash test, the TTC, the trace's true columns)
    the truth.
    """
    op = ops.current()
    scene = scn.observe(c, carry, k, lead)
    if pre is not None:
        scene = scene._replace(obs=scene.obs._replace(pre=pre))
    o, active, ctl = scene.obs, scene.active, scene.controlled
    o_model = o if seen is None else percep.perceive(o, seen[0], seen[1])
    min_ttc = carry.min_ttc_s
    if scene.ttc_s is not None:
        min_ttc = jnp.where(scene.valid, jnp.fmin(carry.min_ttc_s, scene.ttc_s), min_ttc)

    v = carry.ego_v_mps
    chk, v_next, state_next = control(
        model, model.checks[scn.name], params, o_model, carry.model_state, carry.was_unsafe,
        c.ego_v_mps, c.follow_accel_mps2, c.one,
    )
    state_next = _select(ctl, state_next, carry.model_state)
    v_next, state_next = compute_once((v_next, state_next), c.one)
    hit = op.and_(ctl, overlap(o))
    unsafe_now = op.and_(ctl, op.not_(chk.safe))
    stop_now = (op.and_(op.and_(ctl, chk.stop), c.stop_ok) if model.stops_early
                else jnp.zeros_like(active))
    keep = op.and_(ctl, op.not_(stop_now))  # the reference breaks before taking the maxima
    if model.writes_fuzzy:
        cfs, pfs = scn.fold_surrogates(carry, scene, chk, keep)
    else:
        cfs, pfs = carry.cfs, carry.pfs

    world, plan = scn.advance(c, carry, scene, hit, k, lead, model, v_next)
    ego_x_next = carry.ego_x_m + v_next / c.freq_hz
    ego_v_next = v_next
    if plan is not None:  # where the model does not drive, the ego follows its plan
        ego_x_next = op.where(ctl, ego_x_next, plan[0])
        ego_v_next = op.where(ctl, v_next, plan[1])
    decel = (v - v_next) * c.freq_hz
    jerk = jnp.abs(decel - carry.decel_prev_mps2) * c.freq_hz
    t_s = k.astype(v.dtype) / c.freq_hz
    # a case ends at most once: the step's end needs the case not ended yet (ctl, active)
    done = op.or_disjoint(carry.done, stop_now) if model.stops_early else carry.done
    if scene.ends is not None:
        done = op.or_disjoint(done, op.and_(active, scene.ends))

    new = Carry(
        ego_x_m=ego_x_next,
        ego_v_mps=ego_v_next,
        ego_v_prev_mps=v if model.reads_prev_speed else carry.ego_v_prev_mps,
        model_state=state_next,
        was_unsafe=op.or_(carry.was_unsafe, unsafe_now),
        done=done,
        crash=op.or_(carry.crash, hit),
        cfs=cfs,
        pfs=pfs,
        min_ttc_s=min_ttc,
        decel_prev_mps2=op.where(active, decel, carry.decel_prev_mps2),
        peak_decel_mps2=op.where(active, jnp.maximum(carry.peak_decel_mps2, decel),
                                 carry.peak_decel_mps2),
        peak_jerk_mps3=op.where(active, jnp.maximum(carry.peak_jerk_mps3, jerk),
                                carry.peak_jerk_mps3),
        first_unsafe_s=op.where(op.and_(unsafe_now, op.not_(carry.was_unsafe)), t_s,
                                carry.first_unsafe_s),
        steps=carry.steps + active.astype(carry.steps.dtype),
        world=world,
        decel_sq=None if carry.decel_sq is None else
        carry.decel_sq + op.where(active, decel * decel / c.freq_hz, 0.0),
    )
    explained = dict(model.explain(state_next)) if model.explain else {}
    base = {
        "valid": scene.valid, "active": active, "ego_x_m": carry.ego_x_m, "ego_v_mps": v,
        "ego_v_next_mps": new.ego_v_mps, "decel_mps2": decel,
        "model_decel_mps2": explained.pop(
            "model_decel_mps2", getattr(state_next, "decel_mps2", jnp.zeros_like(v))),
        "safe": chk.safe, "safe_after": op.not_(new.was_unsafe), "crash_after": new.crash,
        "cfs": chk.cfs, "pfs": chk.pfs,
    }
    # an OrderedDict keeps the scenario's column order through jit (a dict's keys come
    # back sorted); the model's own columns follow, by name
    row = OrderedDict(scn.row(c, carry, new, scene, chk, base))
    row.update((k, explained[k]) for k in sorted(explained))
    if seen is not None:  # the watched vehicle: true (where the scenario's row lacks it), seen
        row.update((k, getattr(o, k)) for k in percep.CHANNELS if k not in row)
        row.update((f"perceived_{k}", getattr(o_model, k)) for k in percep.CHANNELS)
        row["latency_steps"] = (jnp.zeros((), jnp.int32) if seen[2] is None else seen[2])
    return new, row


def initial_carry(scn, model: SafetyModel, static, params, c):
    """``(carry, n_lead, lead_xs)``: one case's state at index 0 and its lead-in phase."""
    op = ops.current()
    dtype = c.ego_v_mps.dtype
    zero = jnp.zeros((), dtype)
    ego_x0, world, n_lead, lead_xs = scn.start(c, static)
    false = op.false(dtype)
    init = Carry(
        ego_x_m=ego_x0, ego_v_mps=c.ego_v_mps, ego_v_prev_mps=c.ego_v_mps,
        model_state=model.init(params), was_unsafe=false, done=false, crash=false,
        cfs=zero, pfs=zero, min_ttc_s=jnp.array(jnp.nan, dtype) if scn.measures_ttc else None,
        decel_prev_mps2=zero, peak_decel_mps2=zero, peak_jerk_mps3=zero,
        first_unsafe_s=jnp.array(jnp.nan, dtype), steps=jnp.array(0, jnp.int32), world=world,
        decel_sq=zero if op.smooth else None,
    )
    return init, n_lead, lead_xs


def simulate_case(scn, model: SafetyModel, static, trace: bool, params, c, pre_at=None,
                  q=None, unroll: int = UNROLL, one_loop: bool = False):
    """One case over the whole horizon: its outcome (a dict) and, with ``trace``, its rows.

    A model with a pre-pass reads it at index ``k`` from ``pre_at(k)``; without
    ``pre_at`` the pre-pass runs here, on this case's own lateral track (as perceived,
    with perception). ``q``: this case's :class:`~jaxcutin.perception.Sample` (the
    watched vehicle as the model perceives it; None: the exact state). ``unroll``: the
    main phase's steps per loop iteration (:func:`unroll_for`; the same results).
    ``one_loop``: the lead-in and the main phase in one loop, the lead-in's step (its
    inputs padded with zeros past it) at every index (:func:`one_loop_for`; the same
    results).
    """
    if model.prepass is not None and pre_at is None:
        track = scn.lateral_track(c, static)
        if q is not None:
            track = percep.lateral_track(track, *percep.lateral(q))
        pre = model.prepass(params, track)

        def pre_at(k):
            return jax.tree.map(lambda a: a[k], pre)

    def pre_of(k):
        return None if pre_at is None else pre_at(k)

    # the perceived values ride along as the scans' xs: step-major, one contiguous block
    # per step (read inside the loop instead, vmap would gather them case by case)
    def seen_xs(values, delays):
        return None if q is None else (values, delays if trace else None)

    absolute = q is not None and q.delay_lead is not None

    def seen_of(xs_q):
        return None if xs_q is None else (xs_q[0], absolute, xs_q[1])

    init, n_lead, lead_xs = initial_carry(scn, model, static, params, c)

    def lead_body(carry, xs):
        k, lead, seen = xs
        new, row = step(scn, model, params, c, carry, k, lead, pre_of(k), seen_of(seen))
        return new, (row if trace else None)

    def main_body(carry, xs):
        k, seen = xs
        new, row = step(scn, model, params, c, carry, k, None, pre_of(k), seen_of(seen))
        return new, (row if trace else None)

    carry, rows = init, []
    n_steps = scn.n_steps(static)
    if n_lead and one_loop and getattr(scn, "one_loop_safe", False):  # one loop
        def pad(a):  # zeros past the lead-in, which its selects never pick there
            return jnp.concatenate([a, jnp.zeros((n_steps - len(a),) + a.shape[1:], a.dtype)])

        def both(lead, main):  # the perceived values: the two phases' rows, one after another
            return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), lead, main)

        seen = None if q is None else seen_xs(both(q.lead, q.main),
                                               both(q.delay_lead, q.delay_main))
        final, rows_all = jax.lax.scan(
            lead_body, init, (jnp.arange(n_steps), jax.tree.map(pad, lead_xs), seen),
            unroll=unroll)
        return _outcome(scn, model, final, trace, rows_all)
    if n_lead:
        carry, rows_lead = jax.lax.scan(
            lead_body, carry,
            (jnp.arange(n_lead), lead_xs, None if q is None else seen_xs(q.lead, q.delay_lead)))
        rows.append(rows_lead)
    final, rows_main = jax.lax.scan(
        main_body, carry,
        (jnp.arange(n_lead, n_steps), None if q is None else seen_xs(q.main, q.delay_main)),
        unroll=unroll)
    rows.append(rows_main)
    rows = rows[0] if len(rows) == 1 else jax.tree.map(lambda *r: jnp.concatenate(r), *rows)
    return _outcome(scn, model, final, trace, rows)


def _outcome(scn, model: SafetyModel, final: Carry, trace: bool, rows):
    """A case's outcome (a dict) from its last carry, and with ``trace`` its rows."""
    out = {
        "crash": final.crash, "cfs": final.cfs, "pfs": final.pfs,
        "peak_decel_mps2": final.peak_decel_mps2, "peak_jerk_mps3": final.peak_jerk_mps3,
        "first_unsafe_s": final.first_unsafe_s, "steps": final.steps,
        **({"min_ttc_s": final.min_ttc_s} if scn.measures_ttc else {}),
        **({"decel_sq": final.decel_sq} if final.decel_sq is not None else {}),
        **scn.outcome(final.world),
        **(model.outcome(final.model_state) if model.outcome is not None else {}),
    }
    return (out, rows) if trace else out


# ---- perception: the watched vehicle's true track, then as perceived -------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _NoParams:
    pass


@functools.cache
def _observer(scn) -> SafetyModel:
    """A model that never brakes: its run of ``scn`` records the watched vehicle."""
    def check(p, s, o):
        no = jnp.zeros((), bool)
        zero = jnp.zeros_like(o.ego_v_mps)
        return Check(safe=jnp.logical_not(no), stop=no, cfs=zero, pfs=zero), s

    return SafetyModel(f"observer of {scn.name}", _NoParams, lambda p: jnp.zeros(()),
                       {scn.name: check}, lambda p, s, o, chk: (o.ego_v_mps, s))


def true_tracks(scn, static, cases):
    """``(tracks, which)``: the true :data:`~jaxcutin.perception.CHANNELS` of every vehicle
    the ego may watch (:meth:`~jaxcutin.scenarios.base.Scenario.watched`; ``tracks[v][i]``:
    vehicle ``v``'s channel ``i``, ``(steps, n)``, step-major) and which of them the ego
    watches at each index (``(steps, n)``). The scenario runs alone (the ego holds its
    first sample): bit for bit what any model's loop observes while its case runs, since
    no scenario moves the watched vehicles by the ego (tested)."""
    model, params = _observer(scn), _NoParams()

    def start(c):
        carry, _, lead_xs = initial_carry(scn, model, static, params, c)
        return carry, lead_xs

    n_lead = initial_carry(scn, model, static, params, jax.tree.map(lambda x: x[0], cases))[1]
    carry, lead_xs = jax.vmap(start)(cases)
    no_hit = jnp.zeros((), bool)

    def one(c, carry, k, lead):
        scene = scn.observe(c, carry, k, lead)
        world, _ = scn.advance(c, carry, scene, no_hit, k, lead, model,
                               carry.ego_v_mps)
        candidates, which = scn.watched(scene)
        return carry._replace(world=world), (
            tuple(tuple(percep.observed(o)) for o in candidates), which)

    def body(carry, xs):  # a step of every case: the outputs stack step-major
        k, lead = xs
        return jax.vmap(one, in_axes=(0, 0, None, 0 if lead is not None else None))(
            cases, carry, k, lead)

    parts = []
    if n_lead:
        lead_steps = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), lead_xs)
        carry, part = jax.lax.scan(body, carry, (jnp.arange(n_lead), lead_steps))
        parts.append(part)
    parts.append(jax.lax.scan(body, carry, (jnp.arange(n_lead, scn.n_steps(static)), None))[1])
    if len(parts) == 1:
        return parts[0]
    return jax.tree.map(lambda *p: jnp.concatenate(p), *parts)


_true_tracks = jax.jit(true_tracks, static_argnums=(0, 1))
_TRUE: dict = {}  # the last cases' true tracks: the same in every draw of a sweep


@partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _perceive(scn, static, pstatic, n, cases, keys, settings, true=None):
    """:func:`perceive` of the first ``n`` cases (the rest pad the generation); ``true``:
    their :func:`true_tracks` (needed with latency)."""
    dtype = cases.freq_hz.dtype
    n_steps = scn.n_steps(static)
    n_lead = initial_carry(scn, _observer(scn), static, _NoParams(),
                           jax.tree.map(lambda x: x[0], cases))[1]
    st = percep.streams(pstatic, settings, keys)

    def at(_, k):  # every case's draws at index k: the outputs stack step-major
        return None, percep.draws_at(pstatic, settings, st, k)

    if true is None:  # noise alone: each phase drawn where it is kept (no copy of a slice)
        def drawn(lo, hi):
            noise = jax.lax.scan(at, None, jnp.arange(lo, hi))[1][0]
            return tuple(None if v is None else v[:, :n] for v in noise)

        return percep.Sample(drawn(0, n_lead), drawn(n_lead, n_steps), None, None)
    noise, delay = jax.lax.scan(at, None, jnp.arange(n_steps))[1]
    values = list(noise)
    if delay is not None:  # latency: the watched vehicle's true values at max(k - d, 0)
        steps = jnp.arange(n_steps, dtype=jnp.int32)[:, None]
        src = jnp.maximum(steps - delay, 0)
        delay = steps - src  # the delay applied (less than d in the first d steps)
        tracks, which = true
        values = []
        for i, z in enumerate(noise):
            seen = jnp.take_along_axis(tracks[0][i], src, axis=0)
            for v in range(1, len(tracks)):  # the vehicle watched at k, as it was at src
                seen = jnp.where(which == v, jnp.take_along_axis(tracks[v][i], src, axis=0),
                                 seen)
            values.append(seen if z is None else seen + z.astype(dtype))

    def phase(lo, hi):
        return (tuple(None if v is None else v[lo:hi, :n] for v in values),
                None if delay is None else delay[lo:hi, :n])

    (lead, d_lead), (main, d_main) = phase(0, n_lead), phase(n_lead, n_steps)
    return percep.Sample(lead, main, d_lead, d_main)


def perceive(scn, cases, perception, seed: int, draw: int, values: np.ndarray,
             n_out: int | None = None):
    """Draw ``draw`` of ``seed``: the watched vehicle of every case as the models perceive
    it (:class:`~jaxcutin.perception.Sample`, for :func:`prepare`'s ``perception``).
    ``values``: the cases' scenario columns (float64, ``(n, columns)``), which key the noise.
    ``n_out``: the sample's case count (default ``n``); more pad it as :func:`prepare` pads
    the cases, the first case's draws repeated, so a sample made for :func:`padded_size`
    cases is used as it is by every model of the draw instead of padded (copied) by each."""
    freq = float(np.asarray(cases.freq_hz).reshape(-1)[0])
    settings, pstatic = percep.settings(perception, freq)
    n = n_cases(cases)
    n_out = n if n_out is None else max(int(n_out), n)
    # whole vector registers for every case: XLA's scalar remainder loop rounds the
    # transcendental functions differently, and a case's noise must not depend on its row
    n_gen = -(-max(n_out, 1) // GEN_LANES) * GEN_LANES
    values = np.concatenate([values, np.repeat(values[:1], n_gen - n, axis=0)])
    padded, static = _pad(cases, n_gen), scn.static(cases)
    true = None
    if pstatic[1] != "none":  # latency: the true tracks, made once for all draws
        leaves = [np.asarray(x) for x in jax.tree.leaves(padded)]
        key = (scn, static, hashlib.sha1(b"".join(x.tobytes() for x in leaves)).hexdigest())
        if key not in _TRUE:
            _TRUE.clear()
            _TRUE[key] = _true_tracks(scn, static, padded)
        true = _TRUE[key]
    return _perceive(scn, static, pstatic, n_out, padded,
                     percep.case_keys(seed, draw, values), settings, true)


GEN_LANES = 64  # perception samples are generated for a multiple of this many cases


def batched(one, model: SafetyModel, params, cases, axes=0):
    """``one(params, case)`` over every case: vmapped, in chunks of ``model.batch_chunk``
    cases that stay in cache for models with a large state. ``axes``: the case axis of
    each leaf of ``cases`` (a prefix tree, as ``vmap``'s ``in_axes``)."""
    n = n_cases(params)
    if model.batch_chunk and n > model.batch_chunk:
        if axes != 0:  # lax.map takes cases on the leading axis
            cases = jax.tree.map(lambda a, x: jnp.moveaxis(x, a, 0), _full_axes(axes, cases),
                                 cases)
        return jax.lax.map(lambda pc: one(*pc), (params, cases), batch_size=model.batch_chunk)
    return jax.vmap(one, in_axes=(0, axes))(params, cases)


def _full_axes(axes, tree):
    """``axes`` (a prefix of ``tree``) broadcast to every leaf of ``tree``."""
    return jax.tree.map(lambda a, sub: jax.tree.map(lambda _: a, sub), axes, tree,
                        is_leaf=lambda x: x is None or isinstance(x, int))


PREPASS_CHUNK = 128  # pre-pass cases per vmap: the DBN's filter windows stay in cache


def prepasses(scn, model: SafetyModel, static, params, cases, q=None):
    """The model's pre-pass on each case's lateral track (as perceived, with ``q``, a
    :class:`~jaxcutin.perception.Sample`): arrays ``(n, loop indices)``, in chunks of
    :data:`PREPASS_CHUNK` cases (measured: a noisy draw's filters over both grids 5.5 s
    in chunks of 128, 11.9 s all at once, on a loaded machine)."""
    lat, absolute = None, False
    if q is not None:  # the lateral channels only, cases on the leading axis (lax.map's)
        lead, main, absolute = percep.lateral(q)
        lat = jax.tree.map(lambda y: jnp.moveaxis(y, 1, 0), (lead, main))

    def one(p, c, lat_c):
        track = scn.lateral_track(c, static)
        if lat_c is not None:
            track = percep.lateral_track(track, *lat_c, absolute)
        return model.prepass(p, track)

    n = jax.tree.leaves(cases)[0].shape[0]
    if n > PREPASS_CHUNK:
        return jax.lax.map(lambda pcl: one(*pcl), (params, cases, lat),
                           batch_size=PREPASS_CHUNK)
    return jax.vmap(one)(params, cases, lat)


def with_prepass(scn, model: SafetyModel, static, trace: bool, pre, unroll: int = UNROLL,
                 one_loop: bool = False):
    """``one(params, (case, index, q))``: :func:`simulate_case` reading its pre-pass from
    row ``index`` of ``pre`` (:func:`prepasses`; ``q``: the case's perception sample)."""
    sim = partial(simulate_case, scn, model, static, trace, unroll=unroll, one_loop=one_loop)

    def one(p, ci):
        c, i, *q = ci
        return sim(p, c, lambda k: jax.tree.map(lambda a: a[i, k], pre),
                   q=q[0] if q else None)

    return one


def with_shared_prepass(scn, model: SafetyModel, static, trace: bool, shared,
                        unroll: int = UNROLL, one_loop: bool = False):
    """:func:`with_prepass` for the pre-pass of ``shared = (params, cases)``, the
    representative cases of the distinct exact tracks, computed once here."""
    return with_prepass(scn, model, static, trace, prepasses(scn, model, static, *shared),
                        unroll, one_loop)


@partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _run(scn, model: SafetyModel, static, trace: bool, params, cases, shared=None, q=None):
    """The batch; ``shared = (params, cases, index)``: the representative cases of the
    distinct pre-pass inputs, and each case's position among them; ``q``: the perceived
    watched vehicle (:class:`~jaxcutin.perception.Sample`; None: the exact state). A
    pre-pass that cannot be shared (``share=False``, perception) runs per case, in chunks,
    before the loop."""
    axes = (0, 0, None if q is None else percep.Sample.case_axes())
    unroll, one_loop = unroll_for(n_cases(params)), one_loop_for(n_cases(params))
    if shared is not None:
        one = with_shared_prepass(scn, model, static, trace, shared[:2], unroll, one_loop)
        return batched(one, model, params, (cases, shared[2], q), axes)
    if model.prepass is not None:
        pre = prepasses(scn, model, static, params, cases, q)
        index = jnp.arange(n_cases(params), dtype=jnp.int32)
        one = with_prepass(scn, model, static, trace, pre, unroll, one_loop)
        return batched(one, model, params, (cases, index, q), axes)
    sim = partial(simulate_case, scn, model, static, trace, unroll=unroll, one_loop=one_loop)
    if q is None:
        return batched(sim, model, params, cases)
    return batched(lambda p, cq: sim(p, cq[0], q=cq[1]), model, params, (cases, q),
                   (0, percep.Sample.case_axes()))


def broadcast_params(params, n: int, dtype=np.float64):
    """Every parameter leaf as a per-case host array of shape ``(n,)``.

    Per-case arrays keep divisions exact (see :mod:`jaxcutin.scenarios.cut_in`) and let
    a sweep vary a parameter across cases.
    """
    return jax.tree.map(lambda x: np.broadcast_to(np.asarray(x, dtype), (n,)).copy(), params)


class _Programs(OrderedDict):
    """The compiled programs of this process, the most recently used last; at most
    :data:`MAX_PROGRAMS` are kept (each holds its executable's memory). Safe to use from
    several threads (programs are prepared side by side: :func:`jaxcutin.api.in_threads`),
    and a program is made once: a thread that needs one another thread is making waits
    for it (:meth:`get_or_make`)."""

    def __init__(self):
        super().__init__()
        self.lock = threading.RLock()
        self._making: dict = {}  # key: the lock held while its program is made

    def get(self, key, default=None):
        with self.lock:
            fn = super().get(key, default)
            if fn is not None:
                self.move_to_end(key)
            return fn

    def __setitem__(self, key, fn):
        with self.lock:
            super().__setitem__(key, fn)
            while len(self) > MAX_PROGRAMS:
                self.popitem(last=False)

    def keys_now(self) -> list:
        """The keys, as a list taken under the lock (another thread may add one)."""
        with self.lock:
            return list(self)

    def get_or_make(self, key, make) -> tuple[Any, bool]:
        """``(program, made)``: the program of ``key``, made by ``make()`` where there is
        none (``made``); one thread makes it, others that need it meanwhile wait."""
        fn = self.get(key)
        if fn is not None:
            return fn, False
        with self.lock:
            making = self._making.setdefault(key, threading.Lock())
        try:
            with making:
                fn = self.get(key)
                if fn is not None:  # made by the thread this one waited for
                    return fn, False
                fn = make()
                self[key] = fn
                return fn, True
        finally:
            with self.lock:
                if self._making.get(key) is making:
                    del self._making[key]


MAX_PROGRAMS = 32
# programs made in this process by model name (compiled, or read from the cache folder):
# what a run's log reports (Monte Carlo: one per model and run)
PROGRAMS: Counter = Counter()
_COMPILED: _Programs = _Programs()
SHARE_MAX = 0.5  # a pre-pass is shared when its distinct tracks are at most this share


def bucket_cases(n: int) -> int:
    """Batch size to compile for: small batches are padded to a power of two (at least 8),
    larger ones (over 4,096) to a multiple of a sixteenth of their octave (at most 6 %
    padding; 29,970 grid cases run as 30,720), so that nearby sizes share a program."""
    if n <= 4096:
        return max(8, 1 << (n - 1).bit_length())
    step = 1 << (n.bit_length() - 5)
    return -(-n // step) * step


def padded_size(n: int, min_cases: int = 0) -> int:
    """The batch that :func:`prepare` runs ``n`` cases in (at least ``min_cases``):
    :func:`bucket_cases`, rounded up to whole shards of the local devices."""
    n_dev = jax.local_device_count()
    return -(-bucket_cases(max(n, min_cases)) // n_dev) * n_dev


def _pad(tree, n_pad: int):
    def pad(x):
        x = np.asarray(x)
        return x if x.shape[0] == n_pad else np.concatenate([x, np.repeat(x[:1], n_pad - len(x))])

    return jax.tree.map(pad, tree)


def _pad_axes(tree, axes, n_pad: int):
    """:func:`_pad` along each leaf's case axis (``axes``: a prefix tree of ints)."""
    def padx(a, x):
        if x.shape[a] == n_pad:
            return x
        first = jax.lax.slice_in_dim(x, 0, 1, axis=a)
        return jnp.concatenate([x, jnp.repeat(first, n_pad - x.shape[a], axis=a)], axis=a)

    def pad(a, sub):
        return jax.tree.map(partial(padx, a), sub)

    return jax.tree.map(pad, axes, tree, is_leaf=lambda x: x is None or isinstance(x, int))


def n_cases(cases) -> int:
    return int(np.shape(jax.tree.leaves(cases)[0])[0])


def _mesh():
    """This process's devices (with several processes, each runs its own work: chunks of
    a Monte Carlo run, :mod:`jaxcutin.montecarlo`)."""
    from jax.sharding import Mesh

    return Mesh(np.array(jax.local_devices()), ("cases",))


def shard_cases(tree, axes=0):
    """Every leaf's case axis (``axes``: a prefix tree; the leading one by default) split
    over all devices (a named sharding)."""
    from jax.sharding import NamedSharding, PartitionSpec

    def put(a, sub):
        spec = PartitionSpec(*([None] * a), "cases")
        return jax.tree.map(lambda x: jax.device_put(x, NamedSharding(_mesh(), spec)), sub)

    if axes == 0:
        return jax.tree.map(lambda x: put(0, np.asarray(x)), tree)
    return jax.tree.map(put, axes, tree, is_leaf=lambda x: x is None or isinstance(x, int))


def replicate(tree):
    """Every leaf on every device."""
    from jax.sharding import NamedSharding, PartitionSpec

    sharding = NamedSharding(_mesh(), PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(np.asarray(x), sharding), tree)


def share_tracks(scn, model: SafetyModel, params, cases):
    """``(representatives, index)`` of the distinct pre-pass inputs (host, numpy).

    A pre-pass reads only the lateral track, which the scenario's :attr:`lateral_keys`
    fix, and the parameters: cases equal in those, bit for bit, share one pre-pass
    (the grids' 29,970 cut-in cases have 18 lateral speeds). ``representatives`` are
    the first case of each distinct input, ``index`` every case's position among them.
    ``params`` None: the parameters are the same for every case.
    """
    cols = [np.asarray(getattr(cases, k)) for k in scn.lateral_keys]
    cols += [np.asarray(x) for x in jax.tree.leaves(params)]  # none for None
    return _groups(_as_bits(cols))


def _as_bits(cols) -> np.ndarray:
    """Columns side by side as int64 bit patterns (floats by their float64 bits)."""
    return np.stack([x.astype(np.float64).view(np.int64) if x.dtype.kind == "f"
                     else x.astype(np.int64) for x in cols], axis=1)


def _groups(rows: np.ndarray):
    """``(first, index)``: the first row of each distinct row, and every row's group."""
    _, first, index = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    return first, index.reshape(-1).astype(np.int32)


READINGS_CHUNK = 1024  # cases per vmap of the pre-pass keys: their tracks stay small


@partial(jax.jit, static_argnums=(0, 1, 2))
def _readings(scn, model: SafetyModel, static, params, cases):
    """Every case's :attr:`~SafetyModel.prepass_key` (``(n, loop indices)`` int32) and two
    32-bit hashes of it, random-weighted sums mod 2**32 (``(n, 2)`` uint32; equal keys,
    equal hashes), in chunks of :data:`READINGS_CHUNK` cases (the tracks are not kept)."""

    def one(pc):
        key = model.prepass_key(pc[0], scn.lateral_track(pc[1], static)).astype(jnp.int32)
        w = np.random.default_rng(20261217).integers(1, 2**32, (2, key.shape[0])) | 1
        return key, jnp.sum(key.astype(jnp.uint32)[None] * jnp.asarray(w, jnp.uint32), axis=1,
                            dtype=jnp.uint32)  # mod 2**32

    return jax.lax.map(one, (params, cases), batch_size=READINGS_CHUNK)


def share_readings(scn, model: SafetyModel, static, params, cases):
    """``(representatives, index)`` of the distinct pre-pass keys and parameters, as
    :func:`share_tracks` gives them for tracks: the pre-pass reads the track only through
    :attr:`~SafetyModel.prepass_key`, so cases equal in their keys (every loop index) and
    parameters share one pre-pass. The keys are hashed; equality is then checked on the
    keys themselves, so a collision of hashes only costs an exact search."""
    keys, h = _readings(scn, model, static, params, cases)
    keys, h = np.asarray(keys), np.asarray(h).astype(np.uint64)
    bits = _as_bits([((h[:, 0] << np.uint64(32)) | h[:, 1]).view(np.int64),
                     *(np.asarray(x) for x in jax.tree.leaves(params))])
    if (bits[:, 1:] == bits[:1, 1:]).all():  # one parameter set (Monte Carlo, rare events)
        bits = bits[:, :1]
    first, index = _groups(bits)
    rep, step = first[index], 8192
    if not all(np.array_equal(keys[i:i + step], keys[rep[i:i + step]])
               for i in range(0, len(keys), step)):  # a collision of hashes: search exactly
        first, index = _groups(np.concatenate(
            [keys, np.ascontiguousarray(bits[:, 1:]).view(np.int32)], axis=1))
    return first, index


READINGS_ROOM = 1.25  # a new program's room for representatives: the next chunks' counts vary


def _new_room(n_reps: int) -> int:
    """A new program's batch for ``n_reps`` representatives: a quarter more, in whole
    pre-pass chunks, at least two."""
    n = -(-int(READINGS_ROOM * n_reps) // PREPASS_CHUNK) * PREPASS_CHUNK
    return max(2 * PREPASS_CHUNK, n)


def _room(n_reps: int, n_pad: int, key_of) -> int:
    """The smallest batch of representatives, in whole pre-pass chunks (at least two), of a
    program already compiled for these inputs that has room for ``n_reps`` and is not over
    twice what a new one would get (0: none). ``k[5]``: a key's representatives (see
    ``key_of`` in :func:`prepare`)."""
    most = min(n_pad // 2, 2 * _new_room(n_reps))
    room = [k[5] for k in _COMPILED.keys_now()
            if isinstance(k, tuple) and len(k) > 5 and isinstance(k[5], int)
            and max(n_reps, 2 * PREPASS_CHUNK) <= k[5] <= most
            and k[5] % PREPASS_CHUNK == 0 and k == key_of(k[5])]
    return min(room, default=0)


def _readings_bucket(n_reps: int, n_pad: int, key_of) -> int:
    """The representatives' batch for :func:`share_readings`: whole pre-pass chunks of
    :data:`PREPASS_CHUNK` (at least two), as the pre-pass runs per case (its last bits
    depend on the batch below 128 cases: docs/development.md, 2026-12-16). The smallest
    program already compiled with room for them is reused; a new one gets a quarter more
    room (:data:`READINGS_ROOM`), so that the next chunks of a Monte Carlo run, whose counts
    differ by a few per cent, fit it: one program per model and run. 0: sharing would not
    halve the work (more representatives than half the cases)."""
    whole = n_pad // 2 // PREPASS_CHUNK * PREPASS_CHUNK  # at most half the cases, whole chunks
    if n_reps > whole:
        return 0
    return _room(n_reps, n_pad, key_of) or min(_new_room(n_reps), whole)


def plan_sharing(scn, model: SafetyModel, static, params, cases, share=True, key_of=None):
    """``(representatives, index, batch)`` of the pre-pass of these (padded) cases, shared
    by tracks or by readings as :func:`prepare` says, or ``(None, None, 0)``: per case.
    ``key_of(batch)``: the program's key (a program with room is reused)."""
    if share not in (True, False, "readings"):
        raise ValueError(f"share must be True, False or 'readings'; got {share!r}")
    n_pad = n_cases(cases)
    readings = (model.prepass_key is not None and jax.local_device_count() == 1
                and n_pad >= 4 * PREPASS_CHUNK)
    if readings:  # every chunk whole: the per-case pre-pass's bits (see _readings_bucket)
        assert n_pad % PREPASS_CHUNK == 0, n_pad
    if share != "readings":
        first, index = share_tracks(scn, model, params, cases)
        # where most tracks differ (continuous lateral speeds) sharing them saves little,
        # and the program's shape would follow the count of distinct tracks
        n = bucket_cases(len(first))
        if len(first) <= SHARE_MAX * n_pad and not (readings and n >= 2 * PREPASS_CHUNK):
            return first, index, n
        # at least two whole pre-pass chunks of tracks: readings are never more, and a
        # program with room for them is reused (a Monte Carlo run's padded last chunk);
        # whole chunks either way, so the same bits
    if readings:
        # the tracks differ, but the pre-pass may read them alike (the DBN's binned
        # readings): shared by key, in whole pre-pass chunks as it runs per case
        first, index = share_readings(scn, model, static, params, cases)
        n_shared = _readings_bucket(len(first), n_pad, key_of or (lambda n: None))
        if n_shared:
            return first, index, n_shared
    return None, None, 0


def prepare(scn, model: SafetyModel, cases, params=None, trace: bool = False,
            share: bool | str = True, min_cases: int = 0, perception=None):
    """Compile (or reuse) the scan of ``model`` over ``cases``; return a function that runs it.

    Parameters are broadcast to per-case arrays, small batches are padded to a bucket
    (:func:`bucket_cases`), and the compiled program is cached by the scenario, the
    model, the scenario's static configuration, the batch bucket, the dtype and the
    parameter structure (at most :data:`MAX_PROGRAMS` kept). A model's pre-pass runs once
    per distinct track (:func:`share_tracks`) where at most :data:`SHARE_MAX` of the
    padded cases have tracks of their own; else, for a model with a
    :attr:`~SafetyModel.prepass_key` and at least 512 padded cases, once per distinct key
    (:func:`share_readings`: the DBN's binned readings, which repeat where the continuous
    tracks do not) where that halves the work; else (and with ``share=False``) once per
    case (:func:`plan_sharing`). Keys are filtered in whole chunks of 128 cases, as per
    case, so they give the per-case numbers bit for bit; shared tracks do too, but that a
    pre-pass's last bits can depend on its batch where fewer than 128 tracks are shared
    (docs/development.md, 2026-12-16). ``share="readings"``: by keys only, never by tracks.
    ``min_cases``: pad to at least that many cases, so that batches of several sizes
    share one compiled program (a Monte Carlo run's last chunk, bisection steps).
    ``perception``: the perceived watched vehicle of these cases (:func:`perceive`;
    None: the model reads the exact state); a pre-pass then reads each case's perceived
    track. The function returns the outcome arrays (a dict of ``(n,)`` NumPy arrays, read-only
    views of the results) for the real cases only,
    and with ``trace`` also the rows (a dict of ``(n, steps)``).
    """
    params = model.params_cls() if params is None else params
    n = n_cases(cases)
    dtype = np.asarray(cases.freq_hz).dtype
    n_dev = jax.local_device_count()
    n_pad = padded_size(n, min_cases)
    p = _pad(broadcast_params(params, n, dtype), n_pad)
    c = _pad(cases, n_pad)
    q = perception
    if q is not None:
        q = _pad_axes(q, percep.Sample.case_axes(), n_pad)
    static = (scn, model, scn.static(cases), bool(trace))

    def key_of(n_shared):
        return (*static, n_pad, n_shared, dtype.name, jax.tree.structure(p),
                None if q is None else jax.tree.map(lambda x: (np.shape(x), x.dtype.name), q))

    shared, n_shared = None, 0
    if model.prepass is not None and share and q is None:
        first, index, n_shared = plan_sharing(scn, model, static[2], p, c, share, key_of)
    if n_shared:
        first = np.concatenate([first, np.repeat(first[:1], n_shared - len(first))])
        shared = (jax.tree.map(lambda x: x[first], p), jax.tree.map(lambda x: x[first], c),
                  index)
    if n_dev > 1:  # the case axis split over every device; the shared pre-pass copied
        p, c = shard_cases(p), shard_cases(c)
        if q is not None:
            q = shard_cases(q, percep.Sample.case_axes())
        if shared is not None:
            shared = (*replicate(shared[:2]), shard_cases(shared[2]))
    key = key_of(n_shared)
    fn, made = _COMPILED.get_or_make(key, lambda: _compile(static, (p, c, shared, q)))
    if made:
        with _COMPILED.lock:
            PROGRAMS[model.name] += 1

    def execute():  # the real cases, sliced on the host: views of the CPU buffers (a
        # device array's slice compiles a program per shape: 280 in the fast tier)
        return jax.tree.map(lambda x: np.asarray(x)[:n], fn(p, c, shared, q))

    return execute


# ---- programs traced once: exported (StableHLO) beside the compilation cache -----------
#
# JAX's persistent cache keeps compiled programs, but every process still traces and
# lowers its programs before it can look one up: about a second a model. A built-in
# model's program is also written, as traced, to ``programs/`` in the cache folder
# (jax.export, keyed by the package's code hash, JAX's version, the flags and every
# static input and shape), and read back instead of tracing. The compiled program is the
# one a trace would give (XLA compiles the same module); plugins trace every time.

EXPORT_FORMAT = 1


def _package_function(f) -> bool:
    f = getattr(f, "func", f)  # functools.partial
    return f is None or (getattr(f, "__module__", None) or "").startswith("jaxcutin.")


def _built_in(scn, model: SafetyModel) -> bool:
    fields = [getattr(model, f.name) for f in dataclasses.fields(model)]
    fns = [f for f in fields if callable(f)] + list(model.checks.values())
    return (type(scn).__module__.startswith("jaxcutin.scenarios.")
            and all(_package_function(f) for f in fns))


def _function_name(f) -> str:
    f = getattr(f, "func", f)
    return f"{getattr(f, '__module__', '?')}.{getattr(f, '__qualname__', repr(f))}"


def _describe_model(model: SafetyModel) -> tuple:
    """Every field of ``model`` that its trace depends on: functions by name (a variant
    made with ``dataclasses.replace`` differs from the original), the rest by value."""
    out = []
    for f in dataclasses.fields(model):
        v = getattr(model, f.name)
        if isinstance(v, Mapping):  # checks: a mappingproxy
            v = tuple(sorted((k, _function_name(fn)) for k, fn in v.items()))
        elif callable(v):
            v = _function_name(v)
        out.append((f.name, repr(v)))
    return tuple(out)


@functools.cache
def _code_hash() -> str:
    from ._config import code_sha256

    return code_sha256()


def _export_path(static, leaves, in_tree):
    """Where the exported program of these inputs lives (None: not cached)."""
    scn, model, scn_static, trace = static
    if not _exportable(scn, model):
        return None
    return _program_path((scn.name, type(scn).__qualname__, _describe_model(model), scn_static,
                          trace), leaves, in_tree)


def _exportable(scn, model: SafetyModel) -> bool:
    """Whether a program of ``model`` in ``scn`` is exported and kept in the cache folder:
    the cache on, one device, the exact arithmetic (:mod:`jaxcutin.ops`), a built-in
    model and scenario, and no custom call (the DBN's opt-in kernel)."""
    return not (jax.config.jax_compilation_cache_dir is None or jax.local_device_count() > 1
                or type(ops.current()) is not ops.Exact or not _built_in(scn, model)
                or (model.prepass is not None and _kernel_on()))


def _program_path(parts: tuple, leaves, in_tree):
    """The file of a program traced from ``parts`` (what its trace depends on besides its
    inputs: the scenario, the model, the static values) and inputs of these shapes,
    keyed also by the package's code, JAX's version and the flags."""
    import os
    from pathlib import Path

    import jaxlib

    desc = repr((EXPORT_FORMAT, _code_hash(), jax.__version__, jaxlib.__version__,
                 jax.default_backend(),
                 os.environ.get("XLA_FLAGS", ""), jax.config.jax_enable_x64, *parts,
                 str(in_tree), [(np.shape(x), x.dtype.name) for x in leaves]))
    name = f"{hashlib.sha256(desc.encode()).hexdigest()[:32]}.jaxexport"
    return Path(jax.config.jax_compilation_cache_dir) / "programs" / name


def _kernel_on() -> bool:
    """The DBN's opt-in filter kernel (:mod:`jaxcutin.lateral_evidence.kernel`): its
    programs hold a custom call, which an export cannot carry; they are compiled (and kept
    in JAX's cache) instead."""
    from .lateral_evidence import kernel

    return kernel.enabled()


def _read(path) -> bytes | None:
    try:
        return path.read_bytes()
    except OSError:
        return None


def _deserialize(data: bytes | None):
    from jax import export

    try:
        return export.deserialize(bytearray(data))
    except Exception:  # missing, damaged or foreign: traced anew (and written over)
        return None


def _load_exported(path):
    return _deserialize(_read(path))


def _without_source_lines():
    """Trace with no Python frames in the program's locations (names only): an export is
    then the same bytes from any caller and after edits that move lines, which is what
    names its kept executable (:func:`_executable_path`). XLA's code does not depend on
    locations; a dump of an exported program names operations, not lines."""
    try:
        from jax._src import config as jax_config

        return jax_config.traceback_in_locations_limit(0)
    except Exception:  # pragma: no cover - private API moved: exported with lines
        return contextlib.nullcontext()


def _export(trace, leaves, in_tree, path):
    """Trace ``trace`` (a function of the inputs' tree) on these inputs' shapes, export it
    and write it to ``path``: ``(exported, its bytes)``."""
    from jax import export

    def flat(*xs):
        return trace(*jax.tree.unflatten(in_tree, xs))

    with _without_source_lines():
        exp = export.export(jax.jit(flat))(
            *[jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves])
    data = bytes(exp.serialize())
    with contextlib.suppress(OSError):  # a read-only cache: the program still runs
        _write_whole(path, data)
    return exp, data


# The compiled program itself is kept beside its export (``.xla``, keyed also by this
# host's CPU): read back, it skips the lowering and JAX's cache lookup as well (about
# half a second a model). It is written only from a program compiled in this process:
# one JAX read from its own cache cannot be serialised whole (it fails when run).

class _CacheHits(threading.local):
    """JAX's cache hits counted per thread (programs may compile side by side, each in a
    thread of its own: another thread's hit must not count as this one's)."""

    count = 0  # each thread's own once it counts


_CACHE_HITS = _CacheHits()


def _count_cache_hits(event: str, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _CACHE_HITS.count += 1


@functools.cache
def _listen_for_cache_hits() -> None:
    jax.monitoring.register_event_listener(_count_cache_hits)


@functools.cache
def _host() -> str:
    """The CPU an XLA:CPU program is built for: its model and feature flags."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags", "Features"))]
    except OSError:
        import platform

        lines = [platform.machine(), platform.processor()]
    dev = jax.devices()[0]
    return repr((sorted(set(lines)), dev.platform, dev.device_kind,
                 dev.client.platform_version))


def _executable_path(path, data: bytes):
    """Where the compiled program of the export ``data`` (read from ``path``) is kept: named
    by the program itself and how it is built here (this host, JAX's and XLA's versions,
    ``XLA_FLAGS``, x64), not by the export's key, so that a change of the package that
    leaves a program as it was (the key holds the code's hash: the program is exported
    again, and JAX's cache then holds its compiled form, which cannot be kept) finds its
    executable again."""
    import os

    import jaxlib

    built = repr((_host(), jax.__version__, jaxlib.__version__, os.environ.get("XLA_FLAGS", ""),
                  jax.config.jax_enable_x64))  # what the export's bytes do not say
    return path.with_name(f"{hashlib.sha256(data + built.encode()).hexdigest()[:32]}.xla")


def _load_executable(path):
    import pickle

    from jax.experimental import serialize_executable

    try:
        payload, in_tree, out_tree = pickle.loads(path.read_bytes())
        return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:  # missing, damaged or foreign: compiled anew (a damaged file removed)
        with contextlib.suppress(OSError):
            if path.exists():
                path.unlink()
        return None


def _save_executable(path, compiled) -> None:
    import pickle

    from jax.experimental import serialize_executable

    try:
        data = pickle.dumps(serialize_executable.serialize(compiled))
    except Exception:  # a program that cannot be serialised: not kept
        return
    with contextlib.suppress(OSError):
        _write_whole(path, data)


STALE_TEMPORARY_S = 3600.0  # a temporary file in programs/ older than this is a killed writer's


@functools.cache
def _tidy_programs(folder) -> None:
    """Once a process and folder, before its first write there: the temporary files that
    writers killed while writing left in ``programs/`` (over an hour old; other processes
    may be writing theirs now)."""
    from ._atomic import remove_stale_temporaries

    remove_stale_temporaries(folder, STALE_TEMPORARY_S)


def _write_whole(path, data: bytes) -> None:
    from ._atomic import replace_atomic  # a temporary file, then renamed: whole

    _tidy_programs(path.parent)
    replace_atomic(path, lambda f: f.write(data), mode="wb")


class _Kept:
    """An executable read back from its ``.xla``: its first run is waited for, and if it
    fails (a file that loads but cannot run, such as one serialised from a program JAX read
    from its own cache) the file is removed and the program rebuilt from its export."""

    def __init__(self, compiled, path, rebuild):
        self.compiled, self.path, self.rebuild, self.checked = compiled, path, rebuild, False

    def __call__(self, *leaves):
        if self.checked:
            return self.compiled(*leaves)
        try:
            out = jax.block_until_ready(self.compiled(*leaves))
        except jax.errors.JaxRuntimeError:
            with contextlib.suppress(OSError):
                self.path.unlink()
            self.compiled = self.rebuild()
            out = self.compiled(*leaves)
        self.checked = True
        return out


def _compile(static, args):
    """The compiled :func:`_run` of ``args = (params, cases, shared, q)``: the kept
    executable where there is one, else from its exported trace where one is cached, else
    traced (and exported and kept, where it can be)."""
    leaves, in_tree = jax.tree.flatten(args)
    path = _export_path(static, leaves, in_tree)
    if path is None:
        return _run.lower(*static, *args).compile()
    return _from_cache(path, lambda *a: _run(*static, *a), leaves, in_tree)


def _from_cache(path, trace, leaves, in_tree):
    """The program ``trace`` of these inputs through the cache folder's ``path``: its kept
    executable, else its export compiled (and kept), else traced, exported and compiled
    (and kept). Returns a function of the inputs' tree."""
    data, exp = _read(path), None
    if data is None:  # not exported yet: traced now (its executable may be kept all the same)
        exp, data = _export(trace, leaves, in_tree, path)
    exe = _executable_path(path, data)

    def from_export(keep: bool):
        got, at = exp or _deserialize(data), exe
        if got is None:  # a damaged export: traced anew
            got, again = _export(trace, leaves, in_tree, path)
            at = _executable_path(path, again)
        _listen_for_cache_hits()
        hits = _CACHE_HITS.count
        compiled = jax.jit(got.call).lower(*leaves).compile()
        if keep and _CACHE_HITS.count == hits:  # compiled here, not read from JAX's cache
            _save_executable(at, compiled)
        return compiled

    compiled = _load_executable(exe)
    if compiled is not None:
        compiled = _Kept(compiled, exe, lambda: from_export(keep=False))
    else:
        compiled = from_export(keep=True)
    return lambda *a: compiled(*jax.tree.leaves(a))


def run_program(fn, scn, model: SafetyModel, args: tuple, **statics):
    """``fn(*args, model=model, **statics)``'s outputs, its program compiled once a process
    and, for a built-in model and a function of this package, traced once: exported to the
    cache folder and its executable kept, as the scans are (:func:`prepare`; keyed by the
    function's name, the scenario, every field of the model, ``statics`` and the inputs'
    shapes). ``fn``: a jitted module-level function whose static arguments are ``model``
    and ``statics``, by keyword (hashable values that ``repr`` tells apart); ``args``:
    arrays (Python numbers become float64 or int64 arrays). Elsewhere (a plugin, the cache
    off, several devices) ``fn`` is called as it is."""
    call = partial(fn, model=model, **statics)
    target = getattr(fn, "__wrapped__", fn)
    if not (_exportable(scn, model) and _package_function(target)):
        return call(*args)
    if getattr(target, "__closure__", None):  # its name would not say what it computes
        raise ValueError(f"{_function_name(target)} closes over values: pass them as statics")
    leaves, in_tree = jax.tree.flatten(args)
    leaves = [x if isinstance(x, jax.Array) else np.asarray(x) for x in leaves]
    name = _function_name(target)
    described = tuple(sorted((k, repr(v)) for k, v in statics.items()))
    key = (name, scn, model, described, str(in_tree),
           tuple((np.shape(x), x.dtype.name) for x in leaves))

    def make():
        parts = (name, scn.name, type(scn).__qualname__, _describe_model(model), described)
        return _from_cache(_program_path(parts, leaves, in_tree), call, leaves, in_tree)

    made, _ = _COMPILED.get_or_make(key, make)
    return made(*leaves)


def run(scn, model: SafetyModel, cases, params=None, trace: bool = False):
    """Simulate every case of ``cases`` with one model: one jitted, vmapped scan."""
    return prepare(scn, model, cases, params, trace)()
