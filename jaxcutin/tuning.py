"""Gradient-based tuning of the DBN's LE sigmoid (``jaxcutin tune``).

``objective="labels"`` is what the paper did offline: fit ``s_v, m_v, s_o, m_o`` to
lane-change labels of its calibration scenario (100 km/h ego, 60 km/h cut-in,
lateral speeds 0.05 .. 2.0 m/s; :mod:`jaxcutin.calibration`), here by minimising
the binary cross-entropy of the filtered ``P(LE)`` (the DBN's own forward pass)
with ``jax.grad`` and optax's Adam; after the fit the threshold is refitted on the
same samples (best balanced accuracy).

``objective="crashes"`` fits the four constants and the threshold end to end
through the relaxed simulator (:mod:`jaxcutin.relaxed`, temperature ``TAU``): the
mean soft crash plus ``COMFORT`` times the mean of ``sum(decel^2) dt / g^2``, on
:func:`training_grid` (no ego speed of either evaluation grid), under the ``full``
protocol (under ``jrc`` a fit could lower crashes by ending cases early instead of
braking earlier).

``s_v`` and ``s_o`` are optimised as logarithms, the threshold as log-odds (they
must stay positive, and in (0, 1)).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import calibration as calibrate
from . import io
from .models import dbn
from .models import params as model_params

OBJECTIVES = ("labels", "crashes")
TAU = 0.1  # the relaxed simulator's temperature for the crash objective
COMFORT = 0.01
NAMES = ("s_v", "m_v", "s_o", "m_o")
EPS = 1e-12  # P(LE) is clipped to [EPS, 1 - EPS] inside the log-loss


class TuneError(RuntimeError):
    """The fit stopped (a non-finite loss); no parameter file was written."""


class TuneResult(NamedTuple):
    params: dbn.DBNParams  # the fitted constants and the refitted threshold
    losses: np.ndarray  # loss before each step, then the final loss
    start: dbn.DBNParams  # where the fit started
    balanced_accuracy: float  # labels: of the refitted threshold on the calibration samples


def _to_x(p: dbn.DBNParams, threshold: bool = False) -> jnp.ndarray:
    x = [np.log(p.s_v), p.m_v, np.log(p.s_o), p.m_o]
    return jnp.array(x + [np.log(p.threshold / (1 - p.threshold))] if threshold else x)


def _from_x(x, base: dbn.DBNParams) -> dbn.DBNParams:
    p = dataclasses.replace(base, s_v=jnp.exp(x[0]), m_v=x[1], s_o=jnp.exp(x[2]), m_o=x[3])
    return dataclasses.replace(p, threshold=jax.nn.sigmoid(x[4])) if x.shape[0] > 4 else p


def training_grid() -> pd.DataFrame:
    """The crash objective's cases (4,760): ego 35 .. 125 km/h every 10 (no ego speed of
    the evaluation grids), cut-in 15 km/h and every 20 below the ego, gaps 3 .. 115 m
    every 7 m, lateral speeds 0.15 .. 1.65 m/s every 0.2 m/s."""
    rows = [(e, c, d, v) for e in range(35, 126, 10) for c in range(15, e, 20)
            for d in range(3, 116, 7) for v in np.round(np.arange(0.15, 1.7, 0.2), 2)]
    return pd.DataFrame(rows, columns=["ego_kmh", "cut_in_kmh", "long_dist", "lat_vel"])


def crash_loss_fn(base: dbn.DBNParams, cases: pd.DataFrame | None = None, tau: float = TAU,
                  comfort: float = COMFORT):
    """``loss(x)`` of the crash objective, ``x = (log s_v, m_v, log s_o, m_o, logit thr)``."""
    from . import relaxed

    c = relaxed.cases(training_grid() if cases is None else cases, protocol="full")
    return lambda x: relaxed.objective(c, _from_x(x, base), tau, comfort)


def _floats(p: dbn.DBNParams) -> dbn.DBNParams:
    return jax.tree.map(lambda v: float(v) if isinstance(v, jax.Array) else v, p)


def label_loss(p: dbn.DBNParams, samples: calibrate.Samples):
    """Mean binary cross-entropy of ``P(LE)`` against the labels (labelled steps only)."""
    prob = jnp.clip(calibrate.p_le(samples, p), EPS, 1 - EPS)
    y = jnp.asarray(samples.label, prob.dtype)
    keep = jnp.asarray(samples.keep, prob.dtype)
    bce = -(y * jnp.log(prob) + (1 - y) * jnp.log1p(-prob))
    return jnp.sum(bce * keep) / jnp.sum(keep)


def check_args(objective: str, steps: int, lr: float) -> None:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}; got {objective!r}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a whole number >= 1; got {steps!r}")
    if not (isinstance(lr, (int, float)) and np.isfinite(lr) and lr > 0):
        raise ValueError(f"learning rate must be a finite number > 0; got {lr!r}")


def tune(objective: str = "labels", steps: int = 300, lr: float = 0.05, seed: int = 0,
         start: dbn.DBNParams | None = None,
         progress: Callable[[int, float], None] | None = None) -> TuneResult:
    """Fit the sigmoid constants (see the module docstring).

    ``start`` defaults to the paper's constants (and the default threshold); ``seed``
    other than 0 perturbs the start (normal noise of 0.1 on log s and log-odds, 10 % on
    m) to test that the fit does not depend on it. ``progress(step, loss)`` is called
    every step. A non-finite loss raises :class:`TuneError` naming the step.
    """
    import optax

    check_args(objective, steps, lr)
    base = model_params.validate(start or dbn.DBNParams())
    crashes = objective == "crashes"
    x = _to_x(base, threshold=crashes)
    if seed:
        noise = np.random.default_rng(seed).normal(size=x.shape[0]) * 0.1
        scale = jnp.array([1.0, abs(base.m_v), 1.0, abs(base.m_o), 1.0][:x.shape[0]])
        x = x + jnp.asarray(noise) * scale
    start_p = _floats(_from_x(x, base)) if seed else base
    if crashes:
        loss = crash_loss_fn(base)
    else:
        samples = calibrate.label_samples(p=base)

        def loss(x):
            return label_loss(_from_x(x, base), samples)

    loss_fn = jax.jit(jax.value_and_grad(loss))
    opt = optax.adam(lr)
    state = opt.init(x)
    losses = []
    for step in range(steps + 1):
        value, grad = loss_fn(x)
        value = float(value)
        if not np.isfinite(value) or not bool(jnp.all(jnp.isfinite(grad))):
            raise TuneError(f"the loss became {value} at step {step}; stopped, no parameters "
                            "written (try a smaller learning rate)")
        losses.append(value)
        if progress:
            progress(step, value)
        if step == steps:
            break
        updates, state = opt.update(grad, state)
        x = optax.apply_updates(x, updates)
    fitted = _floats(_from_x(x, base))
    bal = float("nan")
    if not crashes:
        threshold, bal = calibrate.fit_threshold(samples, fitted)
        fitted = dataclasses.replace(fitted, threshold=threshold)
    return TuneResult(model_params.validate(fitted), np.asarray(losses), start_p, bal)


def write_params(p: dbn.DBNParams, path) -> Path:
    """The ``--dbn-params`` JSON file (atomically)."""
    text = json.dumps(model_params.to_dict(p), indent=2) + "\n"
    return io.replace_atomic(Path(path), lambda f: f.write(text), mode="w")
