"""Gradient-based tuning of the DBN's LE sigmoid (``jaxcutin tune``).

``objective="labels"`` is what the paper did offline: fit ``s_v, m_v, s_o, m_o`` to
lane-change labels of its calibration scenario (100 km/h ego, 60 km/h cut-in,
lateral speeds 0.05 .. 2.0 m/s; :mod:`jaxcutin.dbn.calibrate`), here by minimising
the binary cross-entropy of the filtered ``P(LE)`` (the DBN's own forward pass)
with ``jax.grad`` and optax's Adam. ``s_v`` and ``s_o`` are optimised as logarithms
(they must stay positive); after the fit the threshold is refitted on the same
samples (best balanced accuracy). The calibration cases lie outside both
evaluation grids.

The crash objective (a smooth relaxation of the simulator) is not built yet.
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

from . import io
from .dbn import calibrate
from .models import dbn

OBJECTIVES = ("labels",)
NAMES = ("s_v", "m_v", "s_o", "m_o")
EPS = 1e-12  # P(LE) is clipped to [EPS, 1 - EPS] inside the log-loss


class TuneError(RuntimeError):
    """The fit stopped (a non-finite loss); no parameter file was written."""


class TuneResult(NamedTuple):
    params: dbn.DBNParams  # the fitted constants and the refitted threshold
    losses: np.ndarray  # loss before each step, then the final loss
    start: dbn.DBNParams  # where the fit started
    balanced_accuracy: float  # of the refitted threshold on the calibration samples


def _to_x(p: dbn.DBNParams) -> jnp.ndarray:
    return jnp.array([np.log(p.s_v), p.m_v, np.log(p.s_o), p.m_o])


def _from_x(x, base: dbn.DBNParams) -> dbn.DBNParams:
    return dataclasses.replace(base, s_v=jnp.exp(x[0]), m_v=x[1], s_o=jnp.exp(x[2]), m_o=x[3])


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
        hint = " (the crash objective is not built yet)" if objective == "crashes" else ""
        raise ValueError(f"objective must be one of {list(OBJECTIVES)}; got {objective!r}{hint}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a whole number >= 1; got {steps!r}")
    if not (isinstance(lr, (int, float)) and np.isfinite(lr) and lr > 0):
        raise ValueError(f"learning rate must be a finite number > 0; got {lr!r}")


def tune(objective: str = "labels", steps: int = 300, lr: float = 0.05, seed: int = 0,
         start: dbn.DBNParams | None = None,
         progress: Callable[[int, float], None] | None = None) -> TuneResult:
    """Fit the sigmoid constants (see the module docstring).

    ``start`` defaults to the paper's constants; ``seed`` other than 0 perturbs the
    start (normal noise of 0.1 on log s and 10 % on m) to test that the fit does not
    depend on it. ``progress(step, loss)`` is called every step. A non-finite loss
    raises :class:`TuneError` naming the step.
    """
    import optax

    check_args(objective, steps, lr)
    base = dbn.validate(start or dbn.DBNParams())
    x = _to_x(base)
    if seed:
        noise = np.random.default_rng(seed).normal(size=4) * 0.1
        x = x + jnp.asarray(noise) * jnp.array([1.0, abs(base.m_v), 1.0, abs(base.m_o)])
    start_p = _floats(_from_x(x, base)) if seed else base
    samples = calibrate.label_samples(p=base)

    loss_fn = jax.jit(jax.value_and_grad(lambda x: label_loss(_from_x(x, base), samples)))
    opt = optax.adam(lr)
    state = opt.init(x)
    losses = []
    for step in range(steps + 1):
        loss, grad = loss_fn(x)
        loss = float(loss)
        if not np.isfinite(loss) or not bool(jnp.all(jnp.isfinite(grad))):
            raise TuneError(f"the loss became {loss} at step {step}; stopped, no parameters "
                            "written (try a smaller learning rate)")
        losses.append(loss)
        if progress:
            progress(step, loss)
        if step == steps:
            break
        updates, state = opt.update(grad, state)
        x = optax.apply_updates(x, updates)
    fitted = _floats(_from_x(x, base))
    threshold, bal = calibrate.fit_threshold(samples, fitted)
    fitted = dataclasses.replace(fitted, threshold=threshold)
    return TuneResult(dbn.validate(fitted), np.asarray(losses), start_p, bal)


def write_params(p: dbn.DBNParams, path) -> Path:
    """The ``--dbn-params`` JSON file (atomically)."""
    text = json.dumps(dbn.params_to_dict(p), indent=2) + "\n"
    return io.replace_atomic(Path(path), lambda f: f.write(text), mode="w")
