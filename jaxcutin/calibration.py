"""Calibration of the DBN's LE threshold on lane-change labels, outside the evaluation grids.

The paper fitted its LE sigmoid on samples of a 100 km/h ego / 60 km/h cut-in
scenario; the threshold on ``P(LE)`` is not in the paper. Here it is fitted on
that same scenario, which is not in either evaluation grid (their egos are
10..60 and 70/90/110/130 km/h):

* cases: ego 100 km/h, cut-in 60 km/h, lateral speeds 0.05 .. 2.0 m/s every
  0.05 m/s (the gap does not enter the lateral evidence, so one gap, 30 m);
* samples: every 0.1 s step before the cut-in car's near edge crosses the ego
  lane's boundary, with its ``P(LE | evidence so far)`` from the DBN's filter;
* label: the near edge crosses the boundary within the next ``horizon_s = 2 s``
  (the lane change the ego must react to);
* fit: the threshold with the highest balanced accuracy (the mean of the true
  positive and true negative rates: positives are rare at small lateral speeds).

:func:`label_samples` is also what a sigmoid fit to labels minimises its loss on.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import api, paper
from .lateral_evidence import le_network as le
from .models import dbn
from .scenarios import cut_in as scenario

EGO_KMH, CUT_IN_KMH = paper.CALIBRATION_EGO_KMH, paper.CALIBRATION_CUT_IN_KMH
LONG_DIST_M = 30.0  # the gap does not enter the lateral evidence
LAT_VELS = paper.CALIBRATION_LAT_VELS  # 0.05 .. 2.0 m/s
HORIZON_S = 2.0


class Samples(NamedTuple):
    """Evidence sequences (padded, causal) and the labelled steps."""

    e_dy0: np.ndarray  # (cases, steps) measured-bin indices
    e_v: np.ndarray
    label: np.ndarray  # (cases, steps) bool
    keep: np.ndarray  # (cases, steps) bool: a labelled sample (before the crossing)
    lat_vel: np.ndarray  # (cases,)


def label_samples(lat_vels=LAT_VELS, horizon_s: float = HORIZON_S,
                  p: dbn.DBNParams | None = None) -> Samples:
    """The calibration scenario's evidence and labels (the cut-in car's motion does not
    depend on the ego's model; CC_human_driver's trace under ``full`` supplies it)."""
    p = p or dbn.DBNParams()
    cases = pd.DataFrame({"ego_kmh": EGO_KMH, "cut_in_kmh": CUT_IN_KMH,
                          "long_dist": LONG_DIST_M, "lat_vel": list(lat_vels)})
    steps, _ = api.traces("CC_human_driver", cases, protocol="full")
    k = int(round(horizon_s * scenario.FREQ_HZ))  # steps in the label's horizon
    n = int(steps.groupby("case").size().max())
    e_d = np.zeros((len(cases), n), np.int32)
    e_v = np.zeros_like(e_d)
    label = np.zeros((len(cases), n), bool)
    keep = np.zeros_like(label)
    for i, g in steps.groupby("case"):
        cut_y, cut_vy = g["cut_y_m"].to_numpy(), g["cut_vy_mps"].to_numpy()
        m = len(cut_y)
        inside = dbn.lane_offset_m(p, cut_y, scenario.WIDTH_M) < 0
        d, v = (np.asarray(e) for e in dbn.evidence(p, cut_y, scenario.WIDTH_M, cut_vy))
        e_d[i], e_v[i] = d[-1], v[-1]  # padding after the end: later slices only
        e_d[i, :m], e_v[i, :m] = d, v
        ahead = np.array([inside[j:j + k + 1].any() for j in range(m)])
        label[i, :m] = ahead
        keep[i, :m] = ~inside
    return Samples(e_d, e_v, label, keep, np.asarray(lat_vels, float))


def p_le(samples: Samples, p: dbn.DBNParams | None = None):
    """``P(LE | evidence so far)`` at every step of every calibration case (cases, steps);
    differentiable in the sigmoid constants of ``p``."""
    p = p or dbn.DBNParams()
    c, sup = dbn.network(p)
    factors = le.sigmoid_factors(p, dbn.GRID)
    run = jax.vmap(lambda d, v: le.window_sequence(sup, c, d, v, factors))
    return run(jnp.asarray(samples.e_dy0), jnp.asarray(samples.e_v))


def balanced_accuracy(prob: np.ndarray, label: np.ndarray, threshold: float) -> float:
    pred = prob >= threshold
    tpr = (pred & label).sum() / max(label.sum(), 1)
    tnr = (~pred & ~label).sum() / max((~label).sum(), 1)
    return float((tpr + tnr) / 2)


def fit_threshold(samples: Samples | None = None, p: dbn.DBNParams | None = None):
    """``(threshold, balanced accuracy)``: the threshold with the best balanced accuracy,
    halfway between the lowest ``P(LE)`` it calls positive and the next lower one."""
    samples = samples or label_samples()
    prob = np.asarray(p_le(samples, p))[samples.keep]
    label = samples.label[samples.keep]
    order = np.argsort(-prob, kind="stable")
    prob_sorted, lab = prob[order], label[order]
    tp = np.cumsum(lab)
    fp = np.cumsum(~lab)
    # predicting positive for the first j+1 samples (threshold = prob_sorted[j]);
    # only the last of a run of equal values is a real threshold
    last = np.r_[prob_sorted[1:] != prob_sorted[:-1], True]
    bal = (tp / lab.sum() + 1 - fp / (~lab).sum()) / 2
    j = int(np.argmax(np.where(last, bal, -1)))
    below = prob_sorted[j + 1] if j + 1 < len(prob_sorted) else 0.0
    return float((prob_sorted[j] + below) / 2), float(bal[j])
