"""A smooth relaxation of the DBN's cut-in simulation, for tuning through crashes.

The hard simulator's decisions are comparisons (``P(LE) >= threshold``, the ego
ahead, ``TTC > 2 s``, the reaction time still running, the boxes overlapping);
their outcomes switch the ego's speed between branches. Here every comparison
whose inputs depend on the tuned parameters becomes a sigmoid of its margin at a
temperature ``tau`` (margins: metres for positions and for the TTC test written
as ``|gap| - T |dv|``, log-odds for ``P(LE)`` against the threshold, tenths of a
second for the reaction counter), every branch a mixture weighted by it, and every
``min``, ``max`` and ``abs`` on such values a softplus at the same temperature, so
the ego's speed, its state and a soft crash (the probability of at least one
overlapping step) are smooth in the sigmoid constants and the threshold. At
``tau = 0`` the same code takes the hard comparisons, and as ``tau`` goes to 0 the
relaxed outcomes approach the hard simulator's (measured by :func:`agreement`).

What does not depend on the parameters stays exact: the cut-in car's trajectory
(taken from the hard simulator, :func:`track`), the lateral tests, and the DBN's
posterior over the hidden lateral state (the sigmoid is LE's CPD, a leaf of the
network, so the filter's belief does not depend on it; only P(LE) does).

Only the DBN with CC_human_driver's reaction is relaxed, under the ``full``
protocol (no case ends early) or ``jrc`` (its end rule as a soft survival weight).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import api
from .lateral_evidence import le_network as le
from .models import dbn
from .scenarios import cut_in as sc


class Track(NamedTuple):
    """What the ego's decisions do not change, per case ``(n,)`` and index ``(n, K)``."""

    cut_x: np.ndarray
    cut_y: np.ndarray
    cut_vy: np.ndarray
    active: np.ndarray  # bool (n, K): the reference's loop runs the control step at k
    post: np.ndarray  # (n, K, window): the DBN filter's posterior window at each step
    dy0_at: np.ndarray  # int (n, K): the window's place in the hidden grid
    v_at: np.ndarray
    ego_x0: np.ndarray
    ego_v0: np.ndarray
    cut_v: np.ndarray
    length: np.ndarray
    width: np.ndarray
    freq: np.ndarray


def track(frame: pd.DataFrame, chunk: int = 1024) -> Track:
    """The cut-in trajectories of ``frame``'s cases, from the hard simulator's trace."""
    frame = sc.validate_cases(frame).reset_index(drop=True)
    parts = []
    p = dbn.DBNParams()
    for lo in range(0, len(frame), chunk):
        part = frame.iloc[lo:lo + chunk]
        cases = sc.make_cases(part)
        execute, _ = api.prepare("cut_in", "CC_human_driver", part, protocol="full", trace=True)
        _, rows = execute()
        active = np.asarray(rows["active"])
        cut_y = np.asarray(rows["cut_y_m"])
        post, d_at, v_at = _filter(*dbn.evidence(p, cut_y, sc.WIDTH_M, rows["cut_vy_mps"]), p)
        parts.append(dict(
            cut_x=np.asarray(rows["cut_x_m"]), cut_y=cut_y, cut_vy=np.asarray(rows["cut_vy_mps"]),
            active=active, post=np.asarray(post), dy0_at=np.asarray(d_at),
            v_at=np.asarray(v_at),
            ego_x0=np.asarray(rows["ego_x_m"])[:, 0], ego_v0=np.asarray(cases.ego_v_mps),
            cut_v=np.asarray(cases.cut_v_mps), length=np.asarray(cases.length_m),
            width=np.asarray(cases.width_m), freq=np.asarray(cases.freq_hz)))
    return Track(**{k: np.concatenate([d[k] for d in parts]) for k in parts[0]})


@partial(jax.jit, static_argnames=("p",))
def _filter(e_dy0, e_v, p: dbn.DBNParams):
    """The DBN's window filter over every step: posteriors and their places."""
    c, sup = dbn.network(p)
    ws = jax.vmap(lambda d, v: le.window_beliefs(sup, c, d, v))(e_dy0, e_v)
    return ws.belief, ws.dy0_at, ws.v_at


def p_le(t: Track, p: dbn.DBNParams):
    """P(LE | evidence so far) ``(n, K)`` from the stored posteriors, differentiable in
    the sigmoid constants (the posteriors do not depend on them)."""
    p2, p1 = le.sigmoid_factors(p, dbn.GRID)
    rows, cols = t.post.shape[-2:]
    p2w = p2[jnp.asarray(t.dy0_at)[..., None] + jnp.arange(rows)]  # (n, K, rows)
    p1w = p1[jnp.asarray(t.v_at)[..., None] + jnp.arange(cols)]  # (n, K, cols)
    cpd = jnp.minimum(p2w[..., :, None] * p1w[..., None, :], 1.0)
    return jnp.sum(jnp.asarray(t.post) * cpd, axis=(-2, -1))


class Outcome(NamedTuple):
    crash: jax.Array  # (n,) soft crash in [0, 1] (hard 0/1 at tau = 0)
    decel_sq: jax.Array  # (n,) sum over steps of decel^2 * dt (m^2/s^3)
    peak_decel: jax.Array  # (n,)


def _soft(margin, tau: float, scale: float):
    if tau == 0:
        return (margin > 0).astype(margin.dtype)
    return jax.nn.sigmoid(margin / (tau * scale))


def _smax(a, b, tau: float, scale: float = 1.0):
    """``max(a, b)``, smoothed (softplus) at ``tau > 0``."""
    if tau == 0:
        return jnp.maximum(a, b)
    k = tau * scale
    return b + k * jax.nn.softplus((a - b) / k)


def _smin(a, b, tau: float, scale: float = 1.0):
    return -_smax(-a, -b, tau, scale)


def _sabs(a, tau: float, scale: float = 1.0):
    return _smax(a, -a, tau, scale)


def _logit(p):
    p = jnp.clip(p, 1e-300, 1.0)
    return jnp.log(p) - jnp.log1p(-jnp.minimum(p, 1 - 1e-16))


@partial(jax.jit, static_argnames=("tau", "protocol"))
def run(t: Track, p: dbn.DBNParams, tau: float, protocol: str = "full") -> Outcome:
    """The relaxed DBN over every case of ``t`` (one scan over time, batched)."""
    prob = p_le(t, p)  # (n, K)
    cc = p.cc
    dt = 1.0 / t.freq
    le_on = (_logit(prob) - _logit(jnp.asarray(p.threshold, prob.dtype))) if tau else \
        prob - p.threshold
    ge = _soft(le_on, tau, 1.0) if tau else (le_on >= 0).astype(prob.dtype)  # P(LE) >= thr

    def step(s, xs):
        x, v, w, decel, rt, alive, log_safe, dsq, peak = s
        cut_x, cut_y, cut_vy, act, le_k = xs
        a = act.astype(x.dtype) * alive
        gap_lat = jnp.abs(-cut_y) - t.width / 2 - t.width / 2  # as the hard test rounds
        safe_lat = (gap_lat > 0).astype(x.dtype)
        gap = cut_x - x - t.length / 2 - t.length / 2
        ahead = _soft(x - cut_x, tau, 1.0)
        safe_long = _soft(_sabs(gap, tau) - cc.critical_ttc_s * _sabs(v - t.cut_v, tau),
                          tau, 1.0)
        closing = ((cut_vy < 0) & (gap_lat > 0)).astype(x.dtype)
        ttb = jnp.where(closing > 0, gap_lat / jnp.where(closing > 0, -cut_vy, 1.0), 0.0)
        pred = closing * _soft(x + v * ttb - (cut_x + t.cut_v * ttb), tau, 1.0)
        danger = (1 - safe_lat) + safe_lat * le_k * (1 - pred)
        behind = 1 - ahead
        u = behind * danger * (1 - safe_long)  # unsafe
        stop = behind * danger * safe_long if protocol == "jrc" else jnp.zeros_like(u)
        # the crash test on the positions at k
        lon_gap = _sabs(x - cut_x, tau) - t.length / 2 - t.length / 2
        overlap = (gap_lat < 0).astype(x.dtype) * _soft(-lon_gap, tau, 1.0)
        log_safe = log_safe + jnp.log1p(-jnp.clip(a * overlap, 0.0, 1 - 1e-15))
        # the control step: follow the plan, hold after an unsafe step, or react (CC)
        step_a = 1.0 / t.freq  # +-1 m/s^2 while following the plan
        v_follow = _smax(_smin(t.ego_v0, v + step_a, tau), v - step_a, tau)
        v_safe = w * v + (1 - w) * v_follow
        running = _soft(rt, tau, 0.1)
        decel_brake = _smin(decel + cc.jerk_mps3 / t.freq, cc.max_decel_mps2, tau)
        v_react = running * (v - cc.release_decel_mps2 / t.freq) + \
            (1 - running) * _smax(v - decel_brake / t.freq, 0.0, tau)
        decel_react = running * cc.release_decel_mps2 + (1 - running) * decel_brake
        v_next = (1 - u) * v_safe + u * v_react
        new = (x + v_next / t.freq, v_next, w + u - w * u, (1 - u) * decel + u * decel_react,
               rt - u * running / t.freq)
        x, v_new, w, decel, rt = (a * n + (1 - a) * o for n, o in zip(new, (x, v, w, decel, rt),
                                                                      strict=True))
        ego_decel = (v - v_new) * t.freq
        dsq = dsq + a * ego_decel**2 * dt
        peak = jnp.maximum(peak, a * ego_decel)
        alive = alive * (1 - act.astype(x.dtype) * stop)
        return (x, v_new, w, decel, rt, alive, log_safe, dsq, peak), None

    zero = jnp.zeros_like(t.ego_v0)
    init = (t.ego_x0, t.ego_v0, zero, zero, cc.reaction_time_s + zero, zero + 1.0, zero, zero,
            zero)
    xs = (t.cut_x.T, t.cut_y.T, t.cut_vy.T, t.active.T, ge.T)
    final, _ = jax.lax.scan(step, init, xs)
    return Outcome(crash=1 - jnp.exp(final[6]), decel_sq=final[7], peak_decel=final[8])


def objective(t: Track, p: dbn.DBNParams, tau: float, comfort: float = 0.01,
              protocol: str = "full"):
    """Mean soft crash plus ``comfort`` times the mean of ``sum(decel^2) dt / g^2``."""
    out = run(t, p, tau, protocol)
    return jnp.mean(out.crash) + comfort * jnp.mean(out.decel_sq) / 9.81**2


def agreement(t: Track, hard_crash: np.ndarray, p: dbn.DBNParams, taus,
              protocol: str = "full") -> pd.DataFrame:
    """Share of cases where the relaxed crash (> 0.5) equals the hard simulator's."""
    return _agreement({tau: np.asarray(run(t, p, float(tau), protocol).crash) for tau in taus},
                      hard_crash)


def agreement_on(cases: pd.DataFrame, p: dbn.DBNParams, taus, protocol: str = "full",
                 chunk: int = 5000) -> pd.DataFrame:
    """:func:`agreement` on any cases (an evaluation grid, say), against the hard
    simulator's DBN, in chunks of ``chunk`` cases (a track holds the filter's posteriors)."""
    hard = api.sweep(models=["DBN"], cases=cases, params={"DBN": p}, protocol=protocol)
    soft = {tau: [] for tau in taus}
    for lo in range(0, len(cases), chunk):
        t = track(cases.iloc[lo:lo + chunk])
        for tau in taus:
            soft[tau].append(np.asarray(run(t, p, float(tau), protocol).crash))
    return _agreement({tau: np.concatenate(x) for tau, x in soft.items()},
                      hard["crash"].to_numpy())


def _agreement(soft: dict, hard: np.ndarray) -> pd.DataFrame:
    return pd.DataFrame([{"tau": tau, "agreement": float(np.mean((x > 0.5) == hard)),
                          "mean_abs_diff": float(np.mean(np.abs(x - hard)))}
                         for tau, x in soft.items()])
