"""A smooth relaxation of the cut-in simulation, for tuning a model through crashes.

The hard simulator's decisions are comparisons (``P(LE) >= threshold``, the ego
ahead, ``TTC > 2 s``, the reaction time still running, the boxes overlapping) whose
outcomes switch the ego's speed between branches. Here the engine's own step and
the model's own ``check`` and ``react`` run unchanged, traced under
:func:`jaxcutin.ops.smooth` at a temperature ``tau``: every such comparison becomes
a sigmoid of its margin (metres for positions and for the TTC test written as
``|gap| - T |dv|``, log-odds for ``P(LE)`` against the threshold, tenths of a second
for the reaction counter), every branch a mixture weighted by it, every ``min``,
``max`` and ``abs`` on such values a softplus, and every latch (unsafe, crash, the
end of a case under ``jrc``) a probability. The ego's speed, the model's state and
a soft crash (the probability of at least one overlapping step) are then smooth in
the model's parameters. At ``tau = 0`` the same code runs with the exact operations:
it is the hard simulator, case for case (tested for the DBN, CC_human_driver, RSS and
Reg157; a
model whose code divides by a parameter may differ in the last bit, since the
parameters are broadcast inside the compiled program here); as ``tau`` falls the
relaxed outcomes approach it (:func:`agreement`). Models that declare
``SafetyModel.smooth`` (written with :mod:`jaxcutin.ops`) relax; others are refused.

What no parameter changes stays exact: the cut-in car's motion, the lateral tests,
the loop's indices, and the DBN filter's posterior over the hidden lateral state
(the sigmoid is LE's CPD, a leaf of the network, so only P(LE) depends on it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import api, engine, ops, scenarios
from . import models as model_registry
from .models.base import G_MPS2
from .scenarios import cut_in as sc


class Outcome(NamedTuple):
    crash: jax.Array  # (n,) soft crash in [0, 1] (hard 0/1 at tau = 0)
    decel_sq: jax.Array | None  # (n,) sum over steps of decel^2 dt (m^2/s^3); None at tau 0
    peak_decel: jax.Array  # (n,)


def cases(frame: pd.DataFrame, protocol: str = "full") -> sc.CutInCases:
    """The per-case leaves of ``frame``'s cut-in cases under ``protocol``."""
    api.check_protocol(protocol)
    c = sc.make_cases(sc.validate_cases(frame).reset_index(drop=True))
    return dataclasses.replace(c, stop_ok=np.full(c.n, protocol == "jrc"))


def run(c: sc.CutInCases, p, tau: float, model: str = "DBN") -> Outcome:
    """The model's relaxed simulation of every case of ``c`` (one scan over time,
    vmapped over cases), differentiable in the leaves of its parameters ``p``."""
    scn = scenarios.get("cut_in")
    m = model_registry.get(model)
    if not m.smooth:
        smooth = ", ".join(n for n in model_registry.names() if model_registry.get(n).smooth)
        raise ValueError(f"{model} is not written with jaxcutin.ops (SafetyModel.smooth), so "
                         f"it has no smooth relaxation; models that have one: {smooth}")
    if m.stops_early and not np.any(c.stop_ok):
        # protocol full: no case may end early, which the engine then knows before it
        # traces; the model's state stays exact where no parameter changes it (the DBN's
        # filter), so its derivatives are not carried through every step (measured: a
        # value-and-gradient step over the training grid 11.0 s -> 2.2 s)
        m = _never_stops(m)
    shared = None
    if m.prepass is not None:  # one pre-pass per distinct lateral track (engine.prepare)
        first, index = engine.share_tracks(scn, m, None, c)
        shared = (jax.tree.map(lambda x: np.asarray(x)[first], c), index)
    return _run(c, p, float(tau), m, scn.static(c), shared)


@functools.cache
def _never_stops(model):
    return dataclasses.replace(model, stops_early=False)


@partial(jax.jit, static_argnames=("tau", "model", "static"))
def _run(c, p, tau: float, model, static, shared=None) -> Outcome:
    scn = scenarios.get("cut_in")
    dtype = c.ego_v_mps.dtype

    def per_case(n):
        return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (n,)), p)

    with ops.smooth(tau) if tau else contextlib.nullcontext():
        # one vmap over every case: the engine's chunks (lax.map) measured slower here,
        # 3.0 s against 2.2 s a value-and-gradient step on the training grid
        unroll = engine.unroll_for(c.ego_v_mps.shape[0])
        if shared is None:
            one = partial(engine.simulate_case, scn, model, static, False, unroll=unroll)
            out = jax.vmap(one)(per_case(c.ego_v_mps.shape[0]), c)
        else:
            reps, index = shared
            one = engine.with_shared_prepass(scn, model, static, False,
                                             (per_case(reps.ego_v_mps.shape[0]), reps), unroll)
            out = jax.vmap(one)(per_case(c.ego_v_mps.shape[0]), (c, index))
    return Outcome(crash=out["crash"].astype(dtype), decel_sq=out.get("decel_sq"),
                   peak_decel=out["peak_decel_mps2"])


def objective(c: sc.CutInCases, p, tau: float, comfort: float = 0.01, model: str = "DBN"):
    """Mean soft crash plus ``comfort`` times the mean of ``sum(decel^2) dt / g^2``
    (at ``tau > 0``)."""
    out = run(c, p, tau, model)
    return jnp.mean(out.crash) + comfort * jnp.mean(out.decel_sq) / G_MPS2**2


def agreement(c: sc.CutInCases, hard_crash: np.ndarray, p, taus,
              model: str = "DBN") -> pd.DataFrame:
    """Share of cases where the relaxed crash (> 0.5) equals the hard simulator's."""
    return _agreement({tau: np.asarray(run(c, p, float(tau), model).crash) for tau in taus},
                      hard_crash)


def agreement_on(frame: pd.DataFrame, p, taus, protocol: str = "full", chunk: int = 5000,
                 model: str = "DBN") -> pd.DataFrame:
    """:func:`agreement` on any cases (an evaluation grid, say), against the hard
    simulator's model, in chunks of ``chunk`` cases (memory)."""
    hard = api.sweep(models=[model], cases=frame, params={model: p}, protocol=protocol)
    soft = {tau: [] for tau in taus}
    for lo in range(0, len(frame), chunk):
        c = cases(frame.iloc[lo:lo + chunk], protocol)
        for tau in taus:
            soft[tau].append(np.asarray(run(c, p, float(tau), model).crash))
    return _agreement({tau: np.concatenate(x) for tau, x in soft.items()},
                      hard["crash"].to_numpy())


def _agreement(soft: dict, hard: np.ndarray) -> pd.DataFrame:
    return pd.DataFrame([{"tau": tau, "agreement": float(np.mean((x > 0.5) == hard)),
                          "mean_abs_diff": float(np.mean(np.abs(x - hard)))}
                         for tau, x in soft.items()])
