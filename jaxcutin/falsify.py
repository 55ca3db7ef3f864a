"""Falsification: each model's most likely crash under a scenario distribution.

The most likely crash is the exact crash of largest log-density ``log f(x)``; only the
exact simulator decides a crash. Three searches, at the same budget of simulations:

* ``random``: cases drawn from the distribution, simulated exactly;
* ``ce``: the cross-entropy levels of :mod:`jaxcutin.rare`, then cases of their final
  proposal, every one simulated exactly;
* ``gradient``: many starts (drawn from the distribution) ascend, in the variables'
  normal scores ``z`` (:class:`jaxcutin.rare.Space`), the objective
  ``log f(x) - lam max(score(x) + margin, 0)``, where ``score`` is the danger score
  (:func:`jaxcutin.scenarios.cut_in.separation_m`'s minimum over the case, below 0 at a
  crash) from the relaxed simulator (:mod:`jaxcutin.relaxed`'s smooth operations at a
  temperature ``tau``, annealed to 0: the exact simulator) with its gradient in the case's
  values, the lead-in included (its integer lengths held at each step's values: they are
  piecewise constant); ``lam`` doubles every ``steps / 6`` steps (a penalty method:
  first reach the crash region, then climb the density along its edge). All starts run as
  one vmapped batch (Adam, optax). Every ``confirm_every`` steps the current cases are
  simulated exactly: a crash found counts only then. FSM is not written with the smooth
  operations (its fuzzy surrogates), so its search differentiates the exact simulator
  (``tau = 0`` throughout: the derivative of the motion with every decision held), and
  says so. ``log f``'s derivative is a central difference on the host (four variables).

A relaxed value-and-gradient of one case is counted as ``factor`` simulations, ``factor``
its measured time over an exact simulation's (per case, the same batch), stated in the
output. ``simulations_to_first_crash`` counts every simulation up to the first exact crash.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from . import api, checks, engine, io, ops, rare, scenarios
from . import distributions as dists
from . import models as model_registry
from .scenarios import cut_in as sc

METHODS = ("gradient", "ce", "random")
COLUMNS = ("model", "method", "seed", "found", "simulations_to_first_crash", "simulations",
           "best_log_density", "ego_kmh", "cut_in_kmh", "long_dist", "lat_vel", "crash_type",
           "seconds", "gradient_factor", "gradient_mode")


TOP = 8  # crashes kept for the gradient search's last, exact climb
_FACTOR: dict = {}  # a relaxed value-and-gradient's cost in exact simulations, measured


class Tracker:
    """Every exact simulation of a search: the first crash and the most likely one."""

    def __init__(self, dist, sim: rare.Simulator):
        self.dist, self.sim = dist, sim
        self.simulations = 0.0
        self.first = None
        self.top: list = []  # the most likely crashes found: (log_f, case row), best first

    @property
    def best(self):
        return self.top[0] if self.top else None

    def run(self, cases: pd.DataFrame) -> np.ndarray:
        crash, score = self.sim(cases)
        logf = self.dist.log_pdf(cases)
        if crash.any():
            idx = np.flatnonzero(crash)
            if self.first is None:
                self.first = self.simulations + idx[0] + 1
            best = idx[np.argsort(-logf[idx])[:TOP]]
            self.top += [(float(logf[j]), cases.iloc[j].to_dict()) for j in best]
            self.top = sorted(self.top, key=lambda t: -t[0])[:TOP]
        self.simulations += len(cases)
        return crash, score

    def charge(self, n: float) -> None:
        self.simulations += n


def search_random(tr: Tracker, rng, budget: int, batch: int) -> None:
    while tr.simulations < budget:
        n = int(min(batch, budget - tr.simulations))
        tr.run(tr.dist.sample(rng, n))


def search_ce(tr: Tracker, run: rare.Run, name: str, budget: int, seed: int) -> None:
    """The cross-entropy levels (every level's cases simulated exactly), then its final
    proposal's cases until the budget."""

    class Sim:  # rare's model state, simulating through the tracker
        def __init__(self):
            self.simulations = 0

        def __call__(self, cases):
            self.simulations += len(cases)
            return tr.run(cases)

    m = rare._Model(run, name, 0, rare.Store(None), lambda s: None, lambda n: Sim())
    q, _ = rare.levels(m)
    q = q.with_defensive(run.defensive)
    i = 0
    while tr.simulations < budget:
        n = int(min(run.level_size, budget - tr.simulations))
        x, _, _ = rare.draw(m.space, q, np.random.default_rng([seed, 7, i]), n, m.sample_f,
                            m.log_f)
        tr.run(tr.dist.to_cases(x))
        i += 1


# ---- the gradient search -------------------------------------------------------------------


def _jax_cases(x, lead_len, lat_steps, stop_ok):
    """:class:`~jaxcutin.scenarios.cut_in.CutInCases` from ``x = (ego_kmh, cut_in_kmh,
    long_dist, lat_vel)`` (``(n, 4)``, traced: differentiable) and the integer lengths."""
    n, dtype = x.shape[0], x.dtype

    def full(v):
        return jnp.full((n,), v, dtype)

    return sc.CutInCases(
        ego_v_mps=x[:, 0] / 3.6, cut_v_mps=x[:, 1] / 3.6, cut_x0_m=x[:, 2] + sc.LENGTH_M,
        lat_vel_mps=x[:, 3], lead_len=lead_len, lat_steps=lat_steps, freq_hz=full(sc.FREQ_HZ),
        length_m=full(sc.LENGTH_M), width_m=full(sc.WIDTH_M), cut_y0_m=full(sc.CUT_Y0_M),
        ramp_step_mps=full(sc.LAT_ACCEL_MPS2 / sc.FREQ_HZ),
        follow_accel_mps2=full(sc.FOLLOW_ACCEL_MPS2), one=full(1.0), stop_ok=stop_ok)


@partial(jax.jit, static_argnames=("model", "static", "smooth"))
def _score_grad(x, lead_len, lat_steps, stop_ok, p, tau, model, static: int, smooth: bool):
    """Every case's danger score and its gradient in ``x`` (relaxed at ``tau``, a traced
    value: one program for every temperature; ``smooth`` False: the exact simulator)."""
    scn = scenarios.get("cut_in").crash_only()  # as the exact simulator it is priced by
    n = x.shape[0]
    pc = jax.tree.map(lambda v: jnp.broadcast_to(jnp.asarray(v, x.dtype), (n,)), p)

    def total(x):
        c = _jax_cases(x, lead_len, lat_steps, stop_ok)
        with ops.smooth(tau) if smooth else contextlib.nullcontext():
            sim = partial(engine.simulate_case, scn, model, static, False,
                          unroll=engine.unroll_for(n))
            out = jax.vmap(sim)(pc, c)
        return out["min_sep_m"].sum(), out["min_sep_m"]

    (_, score), g = jax.value_and_grad(total, has_aux=True)(x)
    return score, g


def _integers(cases: pd.DataFrame):
    lat = cases["lat_vel"].to_numpy()
    return (sc.lead_in_length(lat).astype(np.int32),
            np.minimum(sc.lateral_steps(lat), sc.HORIZON_SAMPLES).astype(np.int32))


@dataclasses.dataclass
class Gradient:
    """The gradient search's settings."""

    starts: int = 16  # few: a relaxed batch costs 10 to 30 exact simulations a case here
    steps: int = 0  # 0: as many as the budget allows (a tenth kept for the exact climb)
    lr: float = 0.15
    lam: float = 2.0  # nats per metre of score at the start; doubles every steps / 6
    margin_m: float = 0.05
    taus: tuple = (0.3, 0.1, 0.03, 0.0)  # annealed over the steps (FSM: 0 throughout)
    confirm_every: int = 2


def search_gradient(tr: Tracker, space: rare.Space, name: str, params, protocol: str,
                    rng, budget: int, g: Gradient, say) -> dict:
    import optax

    from .relaxed import _never_stops

    dist = tr.dist
    m = model_registry.get(name)
    if m.stops_early and protocol == "full":
        m = _never_stops(m)
    smooth = bool(m.smooth)
    taus = g.taus if smooth else (0.0,)
    hi_lat = dist.marginal("lat_vel").high if "lat_vel" in dist.variables else \
        dist.fixed["lat_vel"]
    static = sc.bucket_lead(int(sc.lead_in_length(np.array([hi_lat]))[0]))
    stop_ok = np.full(g.starts, protocol == "jrc")
    z = space.z(dist.to_variables(dist.sample(rng, g.starts)))
    cols = list(dists.CASE_COLUMNS)

    def cases_of(z):
        return dist.to_cases(space.x(z))

    def relaxed(cases, tau):
        lead, lat = _integers(cases)
        x = jnp.asarray(cases[cols].to_numpy(np.float64))
        args = (x, lead, lat, stop_ok, params, jnp.asarray(float(tau or 1.0)))
        # traced once: exported to the cache folder with its executable, as the scans are
        score, gx = engine.run_program(_score_grad, scenarios.get("cut_in").crash_only(), m,
                                       args, static=static, smooth=bool(tau))
        return np.asarray(score), np.asarray(gx)

    # the cost of a relaxed value-and-gradient in exact simulations, per case: measured
    # once a process (a property of the machine and the model, not of the search: the
    # timing runs are not counted; every relaxed evaluation of the search is)
    cases = cases_of(z)
    tr.run(cases)  # confirms the starts (counted)
    key = (name, protocol, g.starts, smooth, static)
    if key not in _FACTOR:
        relaxed(cases, taus[0])  # compiles
        # the exact simulator timed on a whole batch of its program (the starts repeated),
        # per case: a batch of fewer cases is padded to it and would flatter the relaxed one
        full = pd.concat([cases] * -(-tr.sim.batch // len(cases)), ignore_index=True)
        full = full.iloc[:tr.sim.batch]
        t_rel, t_exact = [], []
        for _ in range(3):  # medians: the machine is shared
            t0 = time.perf_counter()
            relaxed(cases, taus[0])
            t1 = time.perf_counter()
            tr.sim(full)
            t_rel.append((t1 - t0) / len(cases))
            t_exact.append((time.perf_counter() - t1) / len(full))
        _FACTOR[key] = max(float(np.median(t_rel) / np.median(t_exact)), 1.0)
    factor = _FACTOR[key]
    how = ("relaxed, tau " + "/".join(f"{t:g}" for t in taus) if smooth
           else "FSM: the exact simulator differentiated, its decisions held")
    say(f"{name}: a relaxed value-and-gradient costs {factor:.1f} exact simulations ({how})")
    # the map from the variables to the case columns is linear (delta_v: cut = ego - dv)
    jac = _case_jacobian(dist)
    opt = optax.adam(g.lr)
    state = opt.init(z)
    lam = g.lam
    per_step = g.starts * (factor + 1 / g.confirm_every)
    n_steps = g.steps or max(6, int((0.9 * budget - tr.simulations) / per_step))
    reserve = budget - 0.9 * budget if not g.steps else 0
    step = 0
    while tr.simulations + factor * g.starts <= budget - reserve and step < n_steps:
        tau = taus[min(step * len(taus) // n_steps, len(taus) - 1)]
        cases = cases_of(z)
        tr.charge(factor * g.starts)
        score, gx = relaxed(cases, tau)
        x = space.x(z)
        dxdz = np.stack([np.exp(rare.LOG_PHI0 - 0.5 * z[:, j] ** 2 - mm.logpdf(x[:, j]))
                         for j, mm in enumerate(space.marg)], axis=1)
        g_score = (gx @ jac) * dxdz  # d score / d z
        g_logf = _grad_logf(dist, space, z)
        active = (score + g.margin_m) > 0
        grad = g_logf - lam * active[:, None] * g_score
        grad = np.where(np.isfinite(grad), grad, 0.0)
        upd, state = opt.update(-grad, state, z)  # ascent
        z = np.asarray(optax.apply_updates(z, upd))
        step += 1
        if step % max(1, n_steps // 6) == 0:
            lam *= 2
        if step % g.confirm_every == 0 and tr.simulations + g.starts <= budget:
            tr.run(cases_of(z))
    if tr.simulations + g.starts <= budget:
        tr.run(cases_of(z))
    _polish(tr, space, budget, g)
    return {"gradient_factor": factor,
            "gradient_mode": "relaxed" if smooth else "exact (FSM: not smooth)"}


def _polish(tr: Tracker, space: rare.Space, budget: int, g: Gradient, rounds: int = 3,
            halvings: int = 8) -> None:
    """Climb the density along the crash region's edge, exactly: from each of the most
    likely crashes found (:data:`TOP`), the ray towards higher density (``d log f / d z``)
    is bisected on the exact simulator for its farthest crash (up to 2 in ``z``), all rays
    in one batch, ``rounds`` times."""
    dist = tr.dist
    for _ in range(rounds):
        if not tr.top:
            return
        z0 = space.z(dist.to_variables(pd.DataFrame([c for _, c in tr.top])))
        k = len(z0)
        if tr.simulations + k * (halvings + 1) > budget:
            return
        d = _grad_logf(dist, space, z0)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        lo, hi = np.zeros(k), np.full(k, 2.0)
        far = tr.run(dist.to_cases(space.x(z0 + hi[:, None] * d)))[0]
        lo = np.where(far, hi, lo)  # still a crash two units up: nothing to bisect
        for _ in range(halvings):
            mid = (lo + hi) / 2
            crash = tr.run(dist.to_cases(space.x(z0 + mid[:, None] * d)))[0]
            lo, hi = np.where(crash, mid, lo), np.where(crash, hi, mid)


def _case_jacobian(dist) -> np.ndarray:
    """``d case columns / d variables``: ``(4, d)`` (the map is linear)."""
    d = len(dist.variables)
    base = dist.to_cases(np.zeros((1, d)) + 1.0)[list(dists.CASE_COLUMNS)].to_numpy()[0]
    jac = np.zeros((4, d))
    for j in range(d):
        v = np.ones((1, d))
        v[0, j] += 1.0
        jac[:, j] = dist.to_cases(v)[list(dists.CASE_COLUMNS)].to_numpy()[0] - base
    return jac


def _grad_logf(dist, space: rare.Space, z: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """``d log f(x(z)) / d z`` by central differences."""
    out = np.zeros_like(z)
    for j in range(z.shape[1]):
        e = np.zeros(z.shape[1])
        e[j] = h
        up = dist.log_pdf(dist.to_cases(space.x(z + e)))
        dn = dist.log_pdf(dist.to_cases(space.x(z - e)))
        out[:, j] = (up - dn) / (2 * h)
    return out


# ---- the command -----------------------------------------------------------------------


def check_args(method: str, budget, seed) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    checks.integer(budget, "budget", 1, 10**12)
    checks.seed(seed)


def falsify(distribution, out=None, models=None, method: str = "gradient",
            budget: int = 20_000, seed: int = 0, protocol: str = "jrc", params=None,
            progress: Callable[[str], None] | None = None,
            gradient: Gradient | None = None) -> pd.DataFrame:
    """Each model's most likely crash found by ``method`` within ``budget`` simulations
    (one row a model, :data:`COLUMNS`). With ``out``: ``failures.csv``, ``cases.csv`` (the
    failures found, as cases for ``sweep --cases``), a trace per failure
    (``traces/{model}.csv``) and ``failures.png``."""
    check_args(method, budget, seed)
    dist = (distribution if isinstance(distribution, dists.Distribution)
            else dists.load(distribution))
    names = api.scenario_models("cut_in", models)
    api.check_protocol(protocol)
    all_params = api.check_params(names, params)
    folder = None if out is None else io.check_out_dir(Path(out))
    say = progress or (lambda s: None)
    g = gradient or Gradient()
    rows, found = [], {}
    for name in names:
        t0 = time.perf_counter()
        sim = rare.Simulator(name, all_params[name], protocol, batch=256)
        tr = Tracker(dist, sim)
        rng = np.random.default_rng([seed, 3])
        extra = {"gradient_factor": float("nan"), "gradient_mode": ""}
        if method == "random":
            search_random(tr, rng, budget, 256)
        elif method == "ce":
            run = rare.Run(dist, models=[name], budget=budget, seed=seed, protocol=protocol,
                           params={name: all_params[name]}, level_size=256)
            search_ce(tr, run, name, budget, seed)
        else:
            space = rare.Space(dist, dist.variables)
            extra = search_gradient(tr, space, name, all_params[name], protocol, rng, budget,
                                    g, say)
        best = tr.best
        row = {"model": name, "method": method, "seed": seed, "found": best is not None,
               "simulations_to_first_crash": tr.first if tr.first is not None else np.nan,
               "simulations": tr.simulations,
               "best_log_density": best[0] if best else np.nan,
               **{c: (best[1][c] if best else np.nan) for c in dists.CASE_COLUMNS},
               "crash_type": 0, "seconds": time.perf_counter() - t0, **extra}
        if best is not None:
            one = api.sweep(models=[name], cases=pd.DataFrame([best[1]])[
                list(dists.CASE_COLUMNS)], protocol=protocol, params={name: all_params[name]})
            row["crash_type"] = int(one["crash_type"].iloc[0])
            found[name] = best[1]
        rows.append(row)
        what = f"most likely crash log f = {best[0]:.2f}" if best else "no crash"
        first = f"{tr.first:,.0f}" if tr.first else "none"
        say(f"{name}: {what} after {tr.simulations:,.0f} simulations (first crash: {first})")
    df = pd.DataFrame(rows)[list(COLUMNS)]
    if folder is not None:
        io.write_csv_atomic(df, folder / "failures.csv")
        # the failures found, as cases for `sweep --cases` and `one-case`
        io.write_csv_atomic(df[df["found"]][list(dists.CASE_COLUMNS)], folder / "cases.csv")
        for name, case in found.items():
            steps, _ = api.trace(name, case["ego_kmh"], case["cut_in_kmh"], case["long_dist"],
                                 case["lat_vel"], params=all_params[name], protocol=protocol)
            io.write_csv_atomic(steps, folder / "traces" / f"{name}.csv")
        figure(df, dist, folder / "failures.png")
    return df


def figure(df: pd.DataFrame, dist, path: Path) -> Path:
    """Each model's most likely crash on the distribution's speed difference and gap (the
    density shaded from its samples)."""
    from .figures import _plt, _save, style

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    s = dist.sample(np.random.default_rng(0), 200_000)
    dv = s["ego_kmh"] - s["cut_in_kmh"]
    h, xe, ye = np.histogram2d(dv, s["long_dist"], bins=80)
    with np.errstate(divide="ignore"):
        ax.pcolormesh(xe, ye, np.log10(h.T / h.sum()), cmap="Greys", shading="auto", vmin=-7,
                      vmax=-1)
    for r in df[df["found"]].itertuples(index=False):
        colour, marker = style(r.model)
        ax.scatter([r.ego_kmh - r.cut_in_kmh], [r.long_dist], c=colour, marker=marker, s=70,
                   edgecolors="black", label=f"{r.model}: log f {r.best_log_density:.1f}")
    ax.set_xlabel("speed difference ego - cut-in (km/h)")
    ax.set_ylabel("initial gap long_dist (m)")
    ax.set_title(f"most likely crash per model ({df['method'].iloc[0]}); shaded: the "
                 "distribution (log10)", fontsize=9)
    if df["found"].any():
        ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


__all__ = ["COLUMNS", "METHODS", "Gradient", "falsify"]

