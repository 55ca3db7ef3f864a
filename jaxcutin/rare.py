"""Rare crashes under a scenario distribution: plain sampling, cross-entropy importance
sampling and line sampling along the gap.

The question: the probability ``p = P_f(crash)`` of a crash when the cut-in cases follow a
distribution ``f`` of real traffic (:mod:`jaxcutin.distributions`), where ``p`` is small
(1e-4 to 1e-8), and the cases that make it up. Plain sampling needs about ``100 / p``
cases for 10 % relative error; the two other methods need far fewer where the crash region
is found.

**The danger score.** Every simulated case has ``score = min over its driven steps of
max(longitudinal gap, lateral gap)`` between the boxes (metres;
:func:`jaxcutin.scenarios.cut_in.separation_m`): negative exactly at the steps where the
boxes overlap, so a case crashes if and only if its score is below 0 (the simulator's own
crash flag decides; touching, score 0, is no crash, as in JRC-FSM). It is continuous in
the case's values and falls as a case comes closer to a crash.

**Cross-entropy importance sampling** (``ce``; Rubinstein's multilevel method, as Zhao et
al. used it on cut-ins). Each random variable ``x_j`` of the distribution is mapped to
``z_j = Phi^-1(F_j(x_j))`` (``F_j`` its exact marginal CDF), and the proposal is

    q(x) = a f(x) + (1 - a) g(z(x)) prod_j f_j(x_j) / phi(z_j)

with ``g`` a mixture of Gaussians in ``z`` (at the start the standard normal, so ``q`` is
the product of the marginals: ``f`` itself where the columns are independent) and a
defensive share ``a`` of ``f`` (every weight ``f / q <= 1 / a``, so no weight explodes and
``q > 0`` wherever ``f > 0``: the estimate is unbiased). Level ``t`` draws ``level_size``
cases from the current proposal, simulates them, takes the ``rho`` quantile ``gamma_t`` of
their scores and refits ``g`` by weighted EM on the cases with ``score <= gamma_t``, each
weighted by ``f / q`` of the proposal that drew it. When ``gamma_t <= 0`` (at least a
``rho`` share of the level crashed) the last fit uses the crashes themselves. The estimate
uses fresh cases of the final proposal: ``p = mean(1{crash} f / q)``, its standard error the
weights' spread, its interval normal (95 %). Reported beside it: Kish's effective sample
size of the crash terms ``(sum w)^2 / sum w^2`` and the largest weight's share of the sum
(a few weights carrying most of the estimate make its interval untrustworthy).

**Line sampling along the gap** (``line``; conditional Monte Carlo). The other variables
(ego speed, speed difference or cut-in speed, lateral speed) are drawn from the
distribution or, by default, from the cross-entropy proposal's marginal over them (its
levels are run first and counted), with exact weights ``f_-(x_-) / q_-(x_-)``. On each
line the crash intervals of ``long_dist`` are found with the boundary machinery (a scan
every ``gap_step`` metres over the part of the line holding all but ``tail`` of the gap's
conditional mass, then batched bisection of every change to ``tol``), and the gap's
conditional probability of those intervals is integrated exactly (CDF differences, each
end at its bracket's middle). The estimate is the weighted mean of the lines' crash
masses; its interval comes from their spread. Its bias is bounded per line by
``ends x tol / 2 x max density`` (the ends) plus the tails' ``2 x tail`` and is reported;
an interval narrower than ``gap_step`` that falls between two scanned gaps is missed
(Reg157's mm-wide islands are: :mod:`jaxcutin.boundaries`).

**Plain sampling** (``crude``): the reference. Its interval is Wilson's.

Every method stops at relative error ``target_rel_err`` (the 95 % half-width / 1.96 / p)
or when ``budget`` cases have been simulated: every simulated case counts (levels, scans,
bisection steps). A p of 0 is reported as 0 with its one-sided 95 % upper bound.

Runs are resumable: every simulated batch is written as a Parquet file; batch ``i`` of a
stage draws from ``numpy.random.default_rng([seed, model, stage, i])``, so a rerun reads
the batches on disk instead of simulating them and ends with the same files as a clean run.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.special import logsumexp

from . import api, checks, io
from . import distributions as dists
from .models import params as model_params
from .stats import Z95, wilson

METHODS = ("ce", "line", "crude")
STAGES = {"crude": 0, "level": 1, "final": 2, "line": 3}
LOG_PHI0 = -0.5 * math.log(2 * math.pi)
LINES_PER_BATCH = 128
Z_MAX = 37.5  # the largest normal score a float64 CDF can tell from 1


# ---- the simulator -----------------------------------------------------------------------


class Simulator:
    """The exact simulator of one model: ``sim(cases) -> (crash, score)`` for a frame of
    cut-in cases, in batches of ``batch`` cases (the last padded: one compiled program),
    counting every case it simulates (``sim.simulations``)."""

    def __init__(self, model: str, params=None, protocol: str = "jrc",
                 dtype: str = "float64", batch: int = 2048):
        self.model, self.params, self.protocol, self.dtype = model, params, protocol, dtype
        self.batch = int(batch)
        self.simulations = 0

    def __call__(self, cases: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        crash, score = [], []
        for lo in range(0, len(cases), self.batch):
            part = cases.iloc[lo:lo + self.batch].reset_index(drop=True)
            # padded to a power of two from 256 to the batch (a few compiled programs: a
            # bisection step of a few hundred cases is not padded to thousands); continuous
            # lateral speeds share no track, but the DBN's filter is shared by equal binned
            # readings (engine.share_readings; a compiled program with room is reused)
            size = min(self.batch, max(256, 1 << (len(part) - 1).bit_length()))
            execute, _ = api.prepare("cut_in", self.model, part, self.params, self.dtype,
                                     self.protocol, min_cases=size, share="readings",
                                     measures=False)  # reads the crash and score only
            out = execute()
            crash.append(np.asarray(out["crash"], bool))
            score.append(np.asarray(out["min_sep_m"], np.float64))
            self.simulations += len(part)
        if not crash:
            return np.zeros(0, bool), np.zeros(0)
        return np.concatenate(crash), np.concatenate(score)


# ---- the proposal ------------------------------------------------------------------------


@dataclass
class Proposal:
    """``q = a f + (1 - a) g(z) prod f_j / phi(z_j)``: a Gaussian mixture ``g`` (weights,
    means ``(k, d)``, covariances ``(k, d, d)``) in the variables' normal scores ``z``, and a
    defensive share ``a`` of the distribution ``f`` (see the module's docstring)."""

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    defensive: float = 0.0
    variables: tuple = field(default_factory=tuple)

    @classmethod
    def nominal(cls, dist) -> Proposal:
        d = len(dist.variables)
        return cls(np.ones(1), np.zeros((1, d)), np.eye(d)[None], 0.0, tuple(dist.variables))

    def to_dict(self) -> dict:
        return {"variables": list(self.variables), "defensive": self.defensive,
                "weights": self.weights.tolist(), "means": self.means.tolist(),
                "covs": self.covs.tolist(),
                "space": "z_j = Phi^-1(F_j(x_j)), F_j the distribution's marginal CDF"}

    @classmethod
    def from_dict(cls, doc: Mapping) -> Proposal:
        return cls(np.asarray(doc["weights"], float), np.asarray(doc["means"], float),
                   np.asarray(doc["covs"], float), float(doc["defensive"]),
                   tuple(doc["variables"]))

    def with_defensive(self, a: float) -> Proposal:
        return Proposal(self.weights, self.means, self.covs, float(a), self.variables)

    def marginal(self, keep: list[int]) -> Proposal:
        """The proposal of the variables ``keep`` (a Gaussian mixture's marginal)."""
        idx = np.asarray(keep)
        return Proposal(self.weights, self.means[:, idx], self.covs[:, idx][:, :, idx],
                        self.defensive, tuple(self.variables[i] for i in idx))

    def log_g(self, z: np.ndarray) -> np.ndarray:
        parts = [math.log(w) + _log_normal(z, m, c)
                 for w, m, c in zip(self.weights, self.means, self.covs, strict=True)]
        return logsumexp(np.stack(parts), axis=0)

    def sample_z(self, rng: np.random.Generator, n: int) -> np.ndarray:
        k = rng.choice(len(self.weights), size=n, p=self.weights / self.weights.sum())
        z = np.empty((n, self.means.shape[1]))
        for j in range(len(self.weights)):
            sel = k == j
            z[sel] = rng.multivariate_normal(self.means[j], self.covs[j], size=int(sel.sum()),
                                             method="cholesky")
        return z


class Space:
    """The map between cases and their normal scores for the variables ``names`` of a
    distribution, and the densities of a :class:`Proposal` over them."""

    def __init__(self, dist, names: tuple):
        self.dist, self.names = dist, tuple(names)
        self.marg = [dist.marginal(v) for v in self.names]

    def z(self, x: np.ndarray) -> np.ndarray:
        """The normal scores; a value on its support's end (where a far tail's draw rounds
        to) gets a finite one, +-Z_MAX."""
        z = np.stack([m.to_z(x[:, j]) for j, m in enumerate(self.marg)], axis=1)
        return np.clip(z, -Z_MAX, Z_MAX)

    def x(self, z: np.ndarray) -> np.ndarray:
        return np.stack([m.from_z(z[:, j]) for j, m in enumerate(self.marg)], axis=1)

    def log_q_mix(self, q: Proposal, x: np.ndarray) -> np.ndarray:
        """``log(g(z) prod f_j(x_j) / phi(z_j))``: the mixture's density of ``x``."""
        z = self.z(x)
        jac = sum(m.logpdf(x[:, j]) - (LOG_PHI0 - 0.5 * z[:, j] ** 2)
                  for j, m in enumerate(self.marg))
        return q.log_g(z) + jac


def _log_q(space: Space, q: Proposal, x: np.ndarray, log_f: np.ndarray) -> np.ndarray:
    mix = space.log_q_mix(q, x)
    if q.defensive <= 0:
        return mix
    return np.logaddexp(math.log(q.defensive) + log_f, math.log1p(-q.defensive) + mix)


def draw(space: Space, q: Proposal, rng: np.random.Generator, n: int,
         sample_f: Callable[[np.random.Generator, int], np.ndarray],
         log_f: Callable[[np.ndarray], np.ndarray]):
    """``(x, log_f, log_q)``: ``n`` draws of ``q`` over ``space``'s variables (``sample_f``
    draws from ``f``, ``log_f`` evaluates it)."""
    from_f = rng.random(n) < q.defensive
    x = np.empty((n, len(space.names)))
    if from_f.any():
        x[from_f] = sample_f(rng, int(from_f.sum()))
    if (~from_f).any():
        x[~from_f] = space.x(q.sample_z(rng, int((~from_f).sum())))
    lf = log_f(x)
    return x, lf, _log_q(space, q, x, lf)


FINAL_WIDEN = 2.0  # the estimate's proposal: the last fit's covariance doubled (eigenvalues <= 1)
MEAN_MAX = 5.0  # the largest |mean| of a proposal's component, in normal scores
MIN_FIT_ESS = 10  # the elites' weights are tempered to at least this Kish size for a fit


def temper(logw: np.ndarray, target: float) -> float:
    """The largest power ``beta`` in (0, 1] of the weights ``exp(logw)`` whose Kish size is
    at least ``target`` (1 where the weights already have it). A fit on a few dominant
    weights collapses onto them; tempered weights keep the elites' spread. Only the
    proposal's shape depends on it: the estimate's weights stay exact."""
    def ess(beta):
        w = np.exp(beta * (logw - logw.max()))
        return w.sum() ** 2 / (w ** 2).sum()

    if logw.size == 0 or ess(1.0) >= target:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ess(mid) >= target else (lo, mid)
    return lo


def fit_mixture(z: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator,
                iters: int = 60, floor: float = 0.1) -> Proposal:
    """Weighted EM for a ``k``-component Gaussian mixture (fewer where the weights' Kish
    size is below ``5 (d + 1)`` per component); covariance eigenvalues at least ``floor``."""
    w = np.asarray(w, float) / np.sum(w)
    n, d = z.shape
    ess = 1.0 / np.sum(w ** 2)
    k = int(max(1, min(k, ess // (5 * (d + 1)))))
    centres = z[rng.choice(n, size=k, replace=False, p=w)] if k > 1 else None
    if k == 1:
        resp = np.ones((n, 1))
    else:
        dist2 = ((z[:, None, :] - centres[None]) ** 2).sum(-1)
        resp = np.eye(k)[np.argmin(dist2, axis=1)]
    weights = means = covs = None
    for _ in range(iters if k > 1 else 1):
        nk = (w[:, None] * resp).sum(0) + 1e-300
        weights = nk / nk.sum()
        means = (w[:, None, None] * resp[:, :, None] * z[:, None, :]).sum(0) / nk[:, None]
        covs = np.empty((k, d, d))
        # a float64 case resolves normal scores to about +-8 near a bounded end (beyond,
        # every score maps to the end itself): the means stay within +-MEAN_MAX, so the
        # proposal puts no appreciable mass where its density could not be told apart
        means = np.clip(means, -MEAN_MAX, MEAN_MAX)
        for j in range(k):
            dz = z - means[j]
            c = (w * resp[:, j])[:, None, None] * dz[:, :, None] * dz[:, None, :]
            covs[j] = _floor(c.sum(0) / nk[j], floor)
        if k == 1:
            break
        logp = np.stack([math.log(weights[j]) + _log_normal(z, means[j], covs[j])
                         for j in range(k)], axis=1)
        resp = np.exp(logp - logsumexp(logp, axis=1, keepdims=True))
    return Proposal(weights, means, covs)


def _floor(c: np.ndarray, floor: float) -> np.ndarray:
    """Eigenvalues into ``[floor, 1]``: no wider than the nominal (the optimal proposal
    ``f 1{crash} / p`` restricted to a convex crash region is no wider than ``f`` in any
    direction; a union of regions takes several components)."""
    vals, vecs = np.linalg.eigh((c + c.T) / 2)
    return (vecs * np.clip(vals, floor, 1.0)) @ vecs.T


def _log_normal(z, m, c):
    chol = np.linalg.cholesky(c)
    sol = np.linalg.solve(chol, (z - m).T)
    return -0.5 * (sol ** 2).sum(0) - np.log(np.diag(chol)).sum() + z.shape[1] * LOG_PHI0


# ---- estimates ---------------------------------------------------------------------------


def upper_zero(n: int, scale: float = 1.0) -> float:
    """One-sided 95 % upper bound of a probability with no event in ``n`` draws
    (``1 - 0.05^(1/n)``, about ``3 / n``), times ``scale`` (the largest weight)."""
    return min(1.0, scale * -math.expm1(math.log(0.05) / n)) if n else 1.0


@dataclass
class Tally:
    """Running sums of weighted indicators (importance or line terms) for the estimate."""

    n: int = 0
    s1: float = 0.0
    s2: float = 0.0
    w_max: float = 0.0
    hits: int = 0

    def add(self, terms: np.ndarray) -> None:
        terms = np.asarray(terms, float)
        self.n += terms.size
        self.s1 += float(terms.sum())
        self.s2 += float((terms ** 2).sum())
        self.w_max = max(self.w_max, float(terms.max(initial=0.0)))
        self.hits += int((terms > 0).sum())

    @property
    def p(self) -> float:
        return self.s1 / self.n if self.n else float("nan")

    @property
    def se(self) -> float:
        if self.n < 2:
            return float("nan")
        var = max(self.s2 / self.n - self.p ** 2, 0.0) * self.n / (self.n - 1)
        return math.sqrt(var / self.n)

    @property
    def rel_err(self) -> float:
        return self.se / self.p if self.p > 0 else float("inf")

    @property
    def ess(self) -> float:
        return self.s1 ** 2 / self.s2 if self.s2 > 0 else 0.0

    def interval(self, bound: float) -> tuple[float, float]:
        """A normal 95 % interval (its low end at least 0); with no hit, ``(0, upper
        bound)`` for terms at most ``bound``."""
        if self.hits == 0:
            return 0.0, upper_zero(self.n, bound)
        return max(0.0, self.p - Z95 * self.se), self.p + Z95 * self.se


# ---- a run -------------------------------------------------------------------------------


class Run:
    """A rare-event run's settings, checked (see :func:`rare`)."""

    def __init__(self, distribution, models=None, method: str = "ce", budget: int = 200_000,
                 target_rel_err: float = 0.1, seed: int = 0, protocol: str = "jrc",
                 params: Mapping | None = None, dtype: str = "float64", level_size: int = 2048,
                 rho: float = 0.1, components: int = 1, defensive: float = 0.1,
                 max_levels: int = 25, gap_step: float = 1.0, tol: float = 0.01,
                 tail: float = 1e-7, line_proposal: str = "ce", min_hits: int = 30,
                 min_batches: int = 4):
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
        checks.integer(budget, "budget", 1, 10**12)
        checks.seed(seed)
        checks.integer(level_size, "level_size", 64, 1_000_000)
        checks.integer(components, "components", 1, 16)
        checks.integer(max_levels, "max_levels", 1, 200)
        checks.integer(min_hits, "min_hits", 1, 10**6)
        checks.integer(min_batches, "min_batches", 1, 10**6)
        _check_open("target_rel_err", target_rel_err, 0.0, 1.0)
        _check_open("rho", rho, 0.0, 0.5)
        _check_open("defensive", defensive, 0.0, 1.0)
        _check_open("tail", tail, 0.0, 0.01)
        if not (isinstance(gap_step, (int, float)) and 0 < gap_step <= 50):
            raise ValueError(f"gap_step must be in (0, 50] m; got {gap_step!r}")
        if not (isinstance(tol, (int, float)) and 1e-6 <= tol <= gap_step):
            raise ValueError(f"tol must be in [1e-06, gap_step] m; got {tol!r}")
        if line_proposal not in ("ce", "nominal"):
            raise ValueError(f"line_proposal must be ce or nominal; got {line_proposal!r}")
        self.dist = (distribution if isinstance(distribution, dists.Distribution)
                     else dists.load(distribution))
        if method == "line" and "long_dist" not in self.dist.variables:
            raise ValueError("method line integrates long_dist along each line: the "
                             "distribution must give long_dist a random family, not a value")
        if method == "line" and len(self.dist.variables) < 2:
            raise ValueError("method line draws lines over the other columns: with long_dist "
                             "the only random one, use ce or crude")
        self.models = api.scenario_models("cut_in", models)
        api.check_protocol(protocol)
        dtype = np.dtype(api.check_dtype(dtype)).name
        self.params = api.check_params(self.models, params)
        self.method, self.budget, self.target = method, int(budget), float(target_rel_err)
        self.seed, self.protocol, self.dtype = int(seed), protocol, dtype
        self.level_size, self.rho, self.components = int(level_size), float(rho), components
        self.defensive, self.max_levels = float(defensive), int(max_levels)
        self.gap_step, self.tol, self.tail = float(gap_step), float(tol), float(tail)
        self.line_proposal, self.min_hits = line_proposal, int(min_hits)
        self.min_batches = int(min_batches)

    def settings(self) -> dict:
        keys = ("method", "budget", "target", "seed", "protocol", "dtype", "level_size", "rho",
                "components", "defensive", "max_levels", "gap_step", "tol", "tail",
                "line_proposal", "min_hits", "min_batches", "models")
        return {"version": io.code_version(), "distribution": self.dist.to_dict(),
                "params": {n: model_params.to_dict(p) for n, p in self.params.items()},
                **{k: getattr(self, k) for k in keys}}


def _check_open(name, v, lo, hi):
    ok = isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
    if not ok or not (lo < float(v) < hi):
        raise ValueError(f"{name} must be a number in ({lo:g}, {hi:g}); got {v!r}")


class Store:
    """The batches of a run on disk (Parquet), read back on a rerun instead of simulated;
    ``None`` as the folder keeps nothing. Every batch written gets a record
    (``_records/part-NNNNN.json`` beside it: the run's settings digest, the batch's index,
    rows, bytes and SHA-256); a batch is read back only where its file matches its record,
    else simulated again with a line (``say``) naming it and why."""

    def __init__(self, out: Path | None, run: str = "", say: Callable[[str], None] | None = None):
        self.out, self.run, self.say = out, run, say or (lambda s: None)

    def path(self, kind: str, model: str, index: int) -> Path | None:
        if self.out is None:
            return None
        sub = {"final": "samples", "level": "levels", "line": "lines", "crude": "samples"}[kind]
        return self.out / sub / model / f"part-{index:05d}.parquet"

    def get(self, kind, model, index, make: Callable[[], pd.DataFrame]) -> pd.DataFrame:
        path = self.path(kind, model, index)
        if path is not None and path.exists():
            why = io.check_part(path, f"{self.run}:{kind}:{model}", index)
            if why is None:
                return pd.read_parquet(path)
            self.say(f"batch {path.relative_to(self.out)}: {why}; simulating it again")
        frame = make()
        if path is not None:
            import pyarrow as pa
            import pyarrow.parquet as pq

            path.parent.mkdir(parents=True, exist_ok=True)
            table = pa.Table.from_pandas(frame, preserve_index=False)
            io.replace_atomic(path, lambda f: pq.write_table(table, f))
            io.write_record(path, f"{self.run}:{kind}:{model}", index)
        return frame


def _rng(run: Run, model_index: int, stage: str, index: int) -> np.random.Generator:
    return np.random.default_rng([run.seed, model_index, STAGES[stage], index])


class _Model:
    """One model's estimation state: its simulator, the simulations counted (batches read
    back from disk count as simulated), the distribution's spaces."""

    def __init__(self, run: Run, name: str, index: int, store: Store, say, simulator=None):
        self.run, self.name, self.index, self.store, self.say = run, name, index, store, say
        self.sim = (Simulator(name, run.params[name], run.protocol, run.dtype,
                              batch=min(run.level_size, 4096)) if simulator is None
                    else simulator(name))
        self.simulations = 0
        self.dist = run.dist
        self.space = Space(self.dist, self.dist.variables)

    def left(self) -> int:
        return self.run.budget - self.simulations

    def simulate(self, x: np.ndarray, extra: dict) -> pd.DataFrame:
        cases = self.dist.to_cases(x)
        crash, score = self.sim(cases)
        frame = cases.assign(**extra, score=score, crash=crash)
        return frame

    def sample_f(self, rng, n):
        return self.dist.to_variables(self.dist.sample(rng, n))

    def log_f(self, x):
        return self.dist.log_pdf(self.dist.to_cases(x))


def _weights(log_f, log_q) -> dict:
    return {"log_f": log_f, "log_q": log_q, "weight": np.exp(log_f - log_q)}


def crude(m: _Model) -> dict:
    """Plain sampling from ``f`` until the relative error or the budget."""
    run, t = m.run, Tally()
    i = 0
    while m.left() > 0:
        n = min(run.level_size, m.left())
        rng = _rng(run, m.index, "crude", i)

        def make(rng=rng, n=n):
            x = m.sample_f(rng, n)
            lf = m.log_f(x)
            return m.simulate(x, _weights(lf, lf))

        frame = m.store.get("crude", m.name, i, make)
        m.simulations += len(frame)
        t.add(frame["crash"].to_numpy(float))
        i += 1
        if t.hits >= run.min_hits and _binomial_rel(t) <= run.target:
            break
    k, n = t.hits, t.n
    lo, hi = wilson(k, n) if k else (0.0, upper_zero(n))
    return {"p": k / n, "ci_low": lo, "ci_high": hi, "rel_err": _binomial_rel(t),
            "ess": float(k), "max_weight_share": 1.0 / k if k else float("nan"),
            "converged": bool(k >= run.min_hits and _binomial_rel(t) <= run.target)}


def _binomial_rel(t: Tally) -> float:
    p = t.hits / t.n if t.n else 0.0
    return math.sqrt(p * (1 - p) / t.n) / p if p > 0 else float("inf")


def levels(m: _Model, space: Space | None = None) -> tuple[Proposal, list[dict]]:
    """The cross-entropy levels (see the module's docstring): the final proposal (without
    its defensive share) and one row per level."""
    run = m.run
    space = space or m.space
    q = Proposal.nominal(m.dist)
    rows, pool = [], []  # pool: every level's crashes (z, log f/q), for the last fit
    rho, gamma_prev = run.rho, math.inf
    for t in range(run.max_levels):
        if m.left() < run.level_size * (1 + run.min_batches):  # the estimate's share kept
            m.say(f"{m.name}: the budget ends the cross-entropy levels at level {t}")
            break
        rng = _rng(run, m.index, "level", t)

        def make(rng=rng, q=q):
            x, lf, lq = draw(space, q, rng, run.level_size, m.sample_f, m.log_f)
            return m.simulate(x, _weights(lf, lq))

        frame = m.store.get("level", m.name, t, make)
        m.simulations += len(frame)
        score, crash = frame["score"].to_numpy(), frame["crash"].to_numpy(bool)
        z = space.z(m.dist.to_variables(frame)[:, _columns(m.dist, space)])
        logw = (frame["log_f"] - frame["log_q"]).to_numpy()
        pool.append((z[crash], logw[crash]))
        gamma = float(np.quantile(score, rho))
        pooled = sum(len(w) for _, w in pool)
        # final: a rho share of this level crashed, or the levels have found enough crashes
        # between them (a score that stalls above 0, near misses, never gets there alone)
        final = pooled > 0 and (gamma < 0 or pooled >= run.rho * run.level_size / 2)
        if final:
            z_fit = np.concatenate([a for a, _ in pool])
            w_fit = np.concatenate([w for _, w in pool])
        else:
            z_fit, w_fit = z[score <= gamma], logw[score <= gamma]
        # the last fit on the crashes keeps its weights (tempered only where a few dominate):
        # it is the proposal's shape for the estimate; an intermediate level's fit tempers
        # them to half its elites' number, so that the densest near misses do not pull the
        # proposal back from the lower scores it is to reach
        beta = temper(w_fit, min(MIN_FIT_ESS, len(w_fit) / 2) if final else len(w_fit) / 2)
        q = fit_mixture(z_fit, np.exp(beta * (w_fit - w_fit.max())), run.components,
                        _rng(run, m.index, "level", 10_000 + t))
        if final:  # the estimate's proposal a little wider than its fit (its edges)
            q = Proposal(q.weights, q.means,
                         np.stack([_floor(c * FINAL_WIDEN, 0.1) for c in q.covs]))
        q = Proposal(q.weights, q.means, q.covs, run.defensive, space.names)
        rows.append({"model": m.name, "level": t, "rho": rho, "gamma_m": max(gamma, 0.0),
                     "cases": len(frame), "elite": len(w_fit), "crashes": int(crash.sum()),
                     "weight_power": beta, "components": len(q.weights),
                     "simulations": m.simulations})
        m.say(f"{m.name}: level {t}: score quantile {gamma:.3f} m, {int(crash.sum())} "
              f"crashes of {len(frame):,}")
        if final:
            break
        # a level that does not lower the quantile (a plateau of near misses: a model that
        # stops just short) halves the elite share for the levels after it, down to 20 cases
        stalled = gamma > gamma_prev - 0.01 * abs(gamma_prev)
        rho = max(rho / 2, 20 / run.level_size) if stalled else rho
        gamma_prev = min(gamma, gamma_prev)
    return q, rows


def _columns(dist, space: Space) -> list[int]:
    return [list(dist.variables).index(v) for v in space.names]


def importance(m: _Model, q: Proposal) -> dict:
    """Fresh cases of ``q`` (with its defensive share) until the relative error or the
    budget: ``p = mean(1{crash} f / q)``."""
    run, t = m.run, Tally()
    i = 0
    while m.left() > 0:
        n = min(run.level_size, m.left())
        rng = _rng(run, m.index, "final", i)

        def make(rng=rng, n=n):
            x, lf, lq = draw(m.space, q, rng, n, m.sample_f, m.log_f)
            return m.simulate(x, _weights(lf, lq))

        frame = m.store.get("final", m.name, i, make)
        m.simulations += len(frame)
        t.add(frame["weight"].to_numpy() * frame["crash"].to_numpy(float))
        i += 1
        # at least min_batches batches before the error may stop it: an estimate that
        # happens to lack its large weights also looks precise, so stopping on the first
        # precise-looking batch biases low (measured on FSM, 20 seeds: 0.92 +- 0.02 of the
        # plain-sampling reference after one batch of 1,024; 0.97 +- 0.02 after eight)
        if i >= run.min_batches and t.hits >= run.min_hits and t.rel_err <= run.target:
            break
    lo, hi = t.interval(1.0 / q.defensive)
    return {"p": t.p, "ci_low": lo, "ci_high": hi, "rel_err": t.rel_err, "ess": t.ess,
            "max_weight_share": t.w_max / t.s1 if t.s1 > 0 else float("nan"),
            "converged": bool(t.hits >= run.min_hits and t.rel_err <= run.target)}


def line(m: _Model, q_full: Proposal | None) -> dict:
    """Line sampling along the gap (see the module's docstring)."""
    run, dist = m.run, m.dist
    names = list(dist.variables)
    g = names.index("long_dist")
    others = [j for j in range(len(names)) if j != g]
    space = Space(dist, tuple(names[j] for j in others))
    q = (Proposal.nominal(dist).marginal(others) if q_full is None
         else q_full.marginal(others).with_defensive(run.defensive))

    def sample_f(rng, n):
        return m.sample_f(rng, n)[:, others]

    def with_gap(x_o, gap):
        x = np.empty((len(x_o), len(names)))
        x[:, others], x[:, g] = x_o, gap
        return x

    def log_f_o(x_o):
        marg = dist.marginal("long_dist")
        return dist.log_pdf_except("long_dist", dist.to_cases(with_gap(x_o, marg.low)))

    t, bias, i = Tally(), 0.0, 0
    sims_lines = [0, 0]  # simulations and lines so far: a batch's size from what is left
    while m.left() > 0:
        # the first batch small and its guess high (200 simulations a line), to measure
        per_line = sims_lines[0] / sims_lines[1] if sims_lines[1] else 200.0
        most = LINES_PER_BATCH if sims_lines[1] else 16
        n_lines = int(min(most, m.left() // max(per_line, 1.0)))
        if n_lines < 1:
            break
        rng = _rng(run, m.index, "line", i)

        def make(rng=rng, n_lines=n_lines):
            x_o, lf, lq = draw(space, q, rng, n_lines, sample_f, log_f_o)
            cases = dist.to_cases(with_gap(x_o, dist.marginal("long_dist").low))
            mass, sims, ends, bnd = _line_masses(m, cases)
            return cases.assign(log_f=lf, log_q=lq, weight=np.exp(lf - lq), crash_mass=mass,
                                simulations=sims, ends=ends, bias_bound=bnd)

        frame = m.store.get("line", m.name, i, make)
        used = int(round(frame["simulations"].sum()))
        m.simulations += used
        sims_lines[0] += used
        sims_lines[1] += len(frame)
        terms = frame["weight"].to_numpy() * frame["crash_mass"].to_numpy()
        t.add(terms)
        bias += float((frame["weight"] * frame["bias_bound"]).sum())
        i += 1
        # as in importance: a few batches before the error may stop it (measured on a
        # synthetic event, 16 seeds: 0.970 +- 0.011 of the truth stopping after one batch of
        # 128 lines, 0.997 +- 0.005 after about five)
        if i >= run.min_batches and t.hits >= run.min_hits and t.rel_err <= run.target:
            break
    lo, hi = t.interval(1.0 / run.defensive if q_full is not None else 1.0)
    return {"p": t.p, "ci_low": lo, "ci_high": hi, "rel_err": t.rel_err, "ess": t.ess,
            "max_weight_share": t.w_max / t.s1 if t.s1 > 0 else float("nan"),
            "converged": bool(t.hits >= run.min_hits and t.rel_err <= run.target),
            "lines": t.n, "bias_bound": bias / t.n if t.n else float("nan")}


def _line_masses(m: _Model, cases: pd.DataFrame):
    """Each line's conditional crash probability along the gap: ``(mass, simulations,
    ends, bias bound)`` per line (``cases``: one row per line, any gap)."""
    from .boundaries import bisect_changes, line_cases

    run, dist = m.run, m.dist
    cond = dist.conditional("long_dist", cases)
    n = len(cases)
    lo_s, hi_s = np.asarray(cond.low, float), np.asarray(cond.high, float)
    # the scan: every gap_step over the part holding all but `tail` of each line's mass
    grid = np.unique(np.minimum(np.arange(lo_s.min(), hi_s.max() + run.gap_step,
                                          run.gap_step), hi_s.max()))
    below = cond.mass(np.broadcast_to(lo_s[:, None], (n, grid.size)),
                      np.broadcast_to(grid[None], (n, grid.size)))
    above = 1.0 - below
    keep = (below >= run.tail) & (above >= run.tail)
    # and the two scanned gaps around each line's median: a line whose mass lies between
    # two scanned gaps is still simulated (a narrow conditional density)
    mid = np.clip(np.argmax(below >= 0.5, axis=1), 1, grid.size - 1) if grid.size > 1 else \
        np.zeros(n, int)
    keep[np.arange(n), mid] = True
    keep[np.arange(n), np.maximum(mid - 1, 0)] = True
    # a scanned point on each side of the kept part, and the support's ends
    core = keep.copy()
    keep[:, 1:] |= core[:, :-1]
    keep[:, :-1] |= core[:, 1:]
    keep &= (grid[None] >= lo_s[:, None]) & (grid[None] <= hi_s[:, None])
    line_i, gap_j = np.nonzero(keep)
    sims0 = m.sim.simulations
    frame = cases.iloc[line_i].reset_index(drop=True).assign(long_dist=grid[gap_j])
    crash, _ = m.sim(frame)
    mat = np.zeros((n, grid.size), bool)
    mat[line_i, gap_j] = crash
    # neighbouring scanned gaps of each line that differ: bisect them together
    pairs = [(k, a, b) for k in range(n) for a, b in _neighbours(np.flatnonzero(keep[k]))
             if mat[k, a] != mat[k, b]]
    lines_frame = cases[["ego_kmh", "cut_in_kmh", "lat_vel"]]
    edge = np.zeros(0)
    if pairs:
        k_arr = np.array([p[0] for p in pairs])
        lo = grid[[p[1] for p in pairs]].astype(float)
        hi = grid[[p[2] for p in pairs]].astype(float)
        lo_crash = mat[k_arr, [p[1] for p in pairs]]

        def crash_of(idx, gaps):
            return m.sim(line_cases(lines_frame, idx, gaps))[0]

        lo, hi = bisect_changes(crash_of, k_arr, lo, hi, lo_crash, run.tol)
        edge = (lo + hi) / 2
    spans = [[] for _ in range(n)]  # each line's crash intervals (a, b)
    for k in range(n):
        cols = np.flatnonzero(keep[k])
        # crash runs of this line's scanned gaps, each end refined where it changes; a run
        # reaching the scanned part's end extends to the support's end (the tail's mass)
        refined = {(p[1], p[2]): e for p, e in zip(pairs, edge, strict=True) if p[0] == k}
        start = None
        for idx, j in enumerate(cols):
            if not mat[k, j]:
                continue
            prev = cols[idx - 1] if idx else None
            nxt = cols[idx + 1] if idx + 1 < cols.size else None
            if prev is None or not mat[k, prev]:
                start = lo_s[k] if prev is None else refined[(prev, j)]
            if nxt is None or not mat[k, nxt]:
                spans[k].append((start, hi_s[k] if nxt is None else refined[(j, nxt)]))
    width = max(1, max(len(x) for x in spans))
    a = np.repeat(lo_s[:, None], width, axis=1)
    b = a.copy()
    for k, sp in enumerate(spans):
        for j, (x, y) in enumerate(sp):
            a[k, j], b[k, j] = x, y
    mass = cond.mass(a, b).sum(axis=1) if n else np.zeros(0)
    ends = np.array([2 * len(sp) for sp in spans])
    # each refined end lies within its bracket: its error is at most half the bracket times
    # the density there, taken as the larger of its ends' densities (a bound where the
    # gap's conditional density is monotone within the tol-wide bracket)
    bnd = 2 * run.tail * np.ones(n)
    if pairs:
        dens = np.maximum(cond_rows_pdf(cond, k_arr, lo), cond_rows_pdf(cond, k_arr, hi))
        np.add.at(bnd, k_arr, dens * (hi - lo) / 2)
    sims = np.full(n, (m.sim.simulations - sims0) / max(n, 1))
    return mass, sims, ends, bnd


def cond_rows_pdf(cond, rows: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The conditional density of each row ``rows[i]`` at ``x[i]``."""
    grid = np.zeros((cond.n, len(rows)))
    grid[rows, np.arange(len(rows))] = x
    return cond.pdf(grid)[rows, np.arange(len(rows))]


def _neighbours(cols: np.ndarray):
    return [(int(cols[i]), int(cols[i + 1])) for i in range(cols.size - 1)]



ESTIMATE_COLUMNS = ("model", "method", "p", "ci_low", "ci_high", "rel_err", "simulations",
                    "seconds", "ess", "max_weight_share", "converged")


def estimate_model(run: Run, name: str, index: int, store: Store,
                   say: Callable[[str], None], simulator=None
                   ) -> tuple[dict, list[dict], Proposal | None]:
    """One model's estimate row, its levels (ce, line) and its final proposal."""
    m = _Model(run, name, index, store, say, simulator)
    t0 = time.perf_counter()
    q, rows = None, []
    if run.method == "crude":
        res = crude(m)
    elif run.method == "ce":
        q, rows = levels(m)
        q = q.with_defensive(run.defensive)
        res = importance(m, q)
    else:
        if run.line_proposal == "ce":
            q, rows = levels(m)
            q = q.with_defensive(run.defensive)
        res = line(m, q)
    res = {"model": name, "method": run.method, **res, "simulations": m.simulations,
           "seconds": time.perf_counter() - t0}
    return res, rows, q


def rare(distribution, out=None, models=None, method: str = "ce",
         progress: Callable[[str], None] | None = None, simulator=None,
         **settings) -> pd.DataFrame:
    """Estimate every model's crash probability under ``distribution`` (a
    :class:`~jaxcutin.distributions.Distribution` or a JSON file's path) with ``method``
    (``ce``, ``line`` or ``crude``); ``settings``: those of :class:`Run` (``budget``,
    ``target_rel_err``, ``seed``, ``protocol``, ...). With ``out``: the run's files
    (``estimate.csv``, ``samples/``, ``levels/``, ``levels.csv``, ``proposal.json``,
    ``rare.png``, ``manifest.json``), resumable. Returns the estimate (one row a model,
    :data:`ESTIMATE_COLUMNS` and, for ``line``, the lines and the bias bound).
    ``simulator``: ``simulator(model) -> sim``, ``sim(cases) -> (crash, score)`` with a
    ``simulations`` count, instead of the exact :class:`Simulator` (a synthetic event with a
    known probability checks the estimators without the simulator)."""
    run = Run(distribution, models=models, method=method, **settings)
    say = progress or (lambda s: None)
    folder = None if out is None else check_out(out, run)
    if folder is None:
        return _rare(run, None, Store(None), say, simulator)
    with io.RunLock(folder, "rare-event", tidy=True) as lock:
        if lock.removed:
            say(lock.removed_line())
        settings = json.loads(json.dumps(run.settings()))
        _write_manifest(folder, settings)
        digest = io.settings_digest(settings)
        return _rare(run, folder, Store(folder, digest, say), say, simulator)


def _rare(run: Run, folder: Path | None, store: Store, say, simulator) -> pd.DataFrame:
    rows, level_rows, proposals = [], [], {}
    for index, name in enumerate(run.models):
        res, lv, q = estimate_model(run, name, index, store, say, simulator)
        rows.append(res)
        level_rows += lv
        if q is not None:
            proposals[name] = q.to_dict()
        say(f"{name}: p = {res['p']:.3g} [{res['ci_low']:.3g}, {res['ci_high']:.3g}], "
            f"relative error {res['rel_err']:.3f}, {res['simulations']:,} simulations, "
            f"{res['seconds']:.1f} s")
    est = pd.DataFrame(rows)
    est = est[[c for c in ESTIMATE_COLUMNS if c in est] +
              [c for c in est if c not in ESTIMATE_COLUMNS]]
    if folder is not None:
        io.write_csv_atomic(est, folder / "estimate.csv")
        if level_rows:
            io.write_csv_atomic(pd.DataFrame(level_rows), folder / "levels.csv")
        if proposals:
            text = json.dumps(proposals, indent=1) + "\n"
            io.replace_atomic(folder / "proposal.json", lambda f: f.write(text), mode="w")
        figure(folder, run, est)
    return est


def figure(folder: Path, run: Run, est: pd.DataFrame) -> Path | None:
    """``rare.png``: for each model (a row), the cases of its last stage on pairs of
    variables: the distribution's density shaded (a histogram of its samples, log scale),
    the proposal's cases as contours, the crashes as dots."""
    from .figures import _plt, _save

    names = list(run.dist.variables)
    # the speed difference, gap and lateral speed carry the rarity: their pairs first
    keys = [v for v in names if v != "ego_kmh"] if len(names) > 3 else names
    pairs = [(a, b) for i, a in enumerate(keys) for b in keys[i + 1:]][:3]
    if not pairs:
        return None
    plt = _plt()
    n_models = len(run.models)
    fig, axes = plt.subplots(n_models, len(pairs), figsize=(4.2 * len(pairs), 3.6 * n_models),
                             squeeze=False)
    nominal = run.dist.sample(np.random.default_rng([run.seed, 99]), 200_000)
    nominal_x = run.dist.to_variables(nominal)
    for r, model in enumerate(run.models):
        frame = _last_stage(folder, run, model)
        x = run.dist.to_variables(frame) if frame is not None and len(frame) else None
        crash = None
        if x is not None:  # a line's "crash": some of its gaps crash
            crash = (frame["crash"].to_numpy(bool) if "crash" in frame
                     else frame["crash_mass"].to_numpy() > 0)
        for c, (a, b) in enumerate(pairs):
            ax = axes[r, c]
            ia, ib = names.index(a), names.index(b)
            h, xe, ye = np.histogram2d(nominal_x[:, ia], nominal_x[:, ib], bins=60)
            with np.errstate(divide="ignore"):
                ax.pcolormesh(xe, ye, np.log10(h.T / h.sum()), cmap="Greys", shading="auto",
                              vmin=-7, vmax=-1)
            if x is not None and run.method != "crude":
                hq, xq, yq = np.histogram2d(x[:, ia], x[:, ib], bins=[xe[::3], ye[::3]])
                lv = np.unique(np.quantile(hq[hq > 0], [0.5, 0.9])) if hq.max() > 0 else []
                if len(lv):
                    ax.contour((xq[1:] + xq[:-1]) / 2, (yq[1:] + yq[:-1]) / 2, hq.T,
                               levels=lv, colors="tab:blue", linewidths=1)
            if crash is not None and crash.any():
                ax.scatter(x[crash, ia], x[crash, ib], s=4, c="tab:red", alpha=0.5,
                           label="crash")
            ax.set_xlabel(a)
            ax.set_ylabel(b)
            if c == 0:
                row = est[est["model"] == model].iloc[0]
                ax.set_title(f"{model}: p = {row['p']:.3g}", loc="left", fontsize=10)
    what = {"ce": "shaded: the distribution (log10 density); blue: the final proposal's "
                  "cases; red: its crashes",
            "line": "shaded: the distribution (log10 density); red: the lines' crash "
                    "cases of the scan",
            "crude": "shaded: the distribution (log10 density); red: the crashes sampled"}
    fig.suptitle(f"rare {run.method}: {what[run.method]}", fontsize=10)
    fig.tight_layout()
    return _save(fig, folder / "rare.png")


def _last_stage(folder: Path, run: Run, model: str) -> pd.DataFrame | None:
    sub = {"ce": "samples", "crude": "samples", "line": "lines"}[run.method]
    parts = sorted((folder / sub / model).glob("part-*.parquet"))
    if not parts:
        return None
    return pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)


def check_out(out, run: Run) -> Path:
    """``out`` for ``run``: new, empty, or holding a run with the very same settings
    (nothing is written: the manifest comes with the run, under its lock)."""
    return io.check_run_out(out, json.loads(json.dumps(run.settings())), "rare-event")


def _write_manifest(folder: Path, settings: dict) -> None:
    doc = {"settings": settings, "score": "min over driven steps of max(lon gap, lat gap), m"}
    text = json.dumps(doc, indent=1, sort_keys=True) + "\n"
    io.replace_atomic(folder / "manifest.json", lambda f: f.write(text), mode="w")


__all__ = ["METHODS", "Proposal", "Run", "Simulator", "Space", "fit_mixture", "rare"]
