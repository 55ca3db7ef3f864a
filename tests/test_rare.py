"""Rare-event estimators: checked on synthetic events of known probability (no simulator),
then on the exact simulator (the danger score against the crash flag, a small run,
resuming, the command line)."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.special import ndtr

from jaxcutin import api, io, rare
from jaxcutin import distributions as dists
from jaxcutin.cli import main

EXAMPLE = {"scenario": "cut_in", "columns": {
    "ego_kmh": {"dist": "normal", "mean": 100, "sd": 15, "low": 60, "high": 130},
    "delta_v_kmh": {"dist": "exponential", "scale": 8, "low": 1, "high": 60},
    "long_dist": {"dist": "lognormal", "mu": 3.4, "sigma": 0.5, "low": 1, "high": 130},
    "lat_vel": {"dist": "uniform", "low": 0.1, "high": 1.7}}}


@pytest.fixture(scope="module")
def dist():
    return dists.from_dict(EXAMPLE)


class HalfSpace:
    """A synthetic crash: ``a . z > t`` in the variables' normal scores (standard normal
    under the distribution, independent columns), so ``p = Phi(-t / |a|)`` exactly; the
    score is ``t - a . z``."""

    def __init__(self, dist, a, t):
        self.dist, self.a, self.t = dist, np.asarray(a, float), float(t)
        self.space = rare.Space(dist, dist.variables)
        self.simulations = 0

    @property
    def p(self) -> float:
        return float(ndtr(-self.t / np.linalg.norm(self.a)))

    def __call__(self, cases):
        z = self.space.z(self.dist.to_variables(cases))
        s = self.t - z @ self.a
        self.simulations += len(cases)
        return s < 0, s


def _run(dist, event, method="ce", **kw):
    kw = {"budget": 200_000, "target_rel_err": 0.1, "level_size": 1000, **kw}
    return rare.rare(dist, models=["FSM"], method=method, simulator=lambda name: event,
                     **kw).iloc[0]


def test_ce_unbiased_over_seeds(dist):
    """The mean of 20 seeds' estimates lies within 3 standard errors of the truth, and
    their 95 % intervals cover it about as often as they should."""
    event = HalfSpace(dist, [0.5, 0.7, -0.4, 0.3], 3.7)
    est = [_run(dist, event, seed=s, target_rel_err=0.2) for s in range(20)]
    p = np.array([e["p"] for e in est])
    se = np.array([e["rel_err"] * e["p"] for e in est])
    assert abs(p.mean() - event.p) < 3 * math.sqrt((se ** 2).sum()) / len(p)
    covered = sum(e["ci_low"] <= event.p <= e["ci_high"] for e in est)
    assert covered >= 16


def test_ce_reaches_one_in_a_million(dist):
    event = HalfSpace(dist, [0.0, 0.8, -0.6, 0.0], 4.75)  # p = 1.02e-6
    e = _run(dist, event, seed=3)
    assert e["converged"] and e["rel_err"] <= 0.1
    assert e["simulations"] <= 200_000
    assert abs(e["p"] - event.p) <= 3 * e["rel_err"] * e["p"]
    assert e["ess"] > 30 and e["max_weight_share"] < 0.2


def test_crude_matches_binomial(dist):
    event = HalfSpace(dist, [1.0, 0.0, 0.0, 0.0], 2.0)  # p = 0.0228
    e = _run(dist, event, method="crude", seed=1)
    assert e["ci_low"] <= event.p <= e["ci_high"]
    assert e["rel_err"] <= 0.1 and e["converged"]


def test_line_exact_along_the_gap(dist):
    """A half-space with the gap in it: each line's crash interval is one end of the gap's
    range, integrated exactly; the estimate's error comes from the lines alone."""
    event = HalfSpace(dist, [0.3, 0.6, -0.7, 0.2], 3.5)
    e = _run(dist, event, method="line", seed=2, gap_step=0.5, tol=0.001)
    assert abs(e["p"] - event.p) <= 3 * e["rel_err"] * e["p"] + e["bias_bound"]
    assert e["converged"]
    # lines drawn from the distribution itself: far worse where the rarity is not the gap's
    nominal = _run(dist, event, method="line", seed=2, gap_step=0.5, tol=0.001,
                   line_proposal="nominal", budget=e["simulations"])
    assert nominal["rel_err"] > 2 * e["rel_err"]


def test_no_crash_reports_an_upper_bound(dist):
    event = HalfSpace(dist, [1.0, 0.0, 0.0, 0.0], 60.0)  # impossible in float64
    e = _run(dist, event, budget=6000, max_levels=3)
    assert e["p"] == 0 and e["ci_low"] == 0
    assert 0 < e["ci_high"] <= 1 and not e["converged"]
    c = _run(dist, event, method="crude", budget=3000)
    assert c["p"] == 0 and c["ci_high"] == pytest.approx(1 - 0.05 ** (1 / 3000))


def test_resume_and_other_settings(dist, tmp_path):
    event = HalfSpace(dist, [0.0, 0.8, -0.6, 0.0], 3.0)
    a = rare.rare(dist, tmp_path / "r", models=["FSM"], simulator=lambda n: event,
                  level_size=500, budget=20_000)
    parts = sorted((tmp_path / "r" / "samples" / "FSM").glob("part-*.parquet"))
    assert parts and (tmp_path / "r" / "levels.csv").exists()
    assert (tmp_path / "r" / "rare.png").stat().st_size > 0
    parts[-1].unlink()  # as if interrupted before the last batch
    before = event.simulations
    b = rare.rare(dist, tmp_path / "r", models=["FSM"], simulator=lambda n: event,
                  level_size=500, budget=20_000)
    assert event.simulations - before == 500  # only the missing batch ran again
    pd.testing.assert_frame_equal(a.drop(columns="seconds"), b.drop(columns="seconds"))
    with pytest.raises(ValueError, match="other settings"):
        rare.rare(dist, tmp_path / "r", models=["FSM"], simulator=lambda n: event,
                  level_size=500, budget=30_000)


def test_damaged_batches_are_simulated_again(dist, tmp_path):
    """A batch truncated to half, one without its record, one with a byte flipped and a
    level's batch copied over another (with its record) are simulated again, each named in
    a line; the files equal a clean run's; a second run into a held --out is refused; a
    numpy dtype is recorded by its name."""
    event = HalfSpace(dist, [0.0, 0.8, -0.6, 0.0], 3.0)
    kw = dict(models=["FSM"], simulator=lambda n: event, level_size=500, budget=20_000)
    clean, hurt = tmp_path / "clean", tmp_path / "hurt"
    a = rare.rare(dist, clean, **kw)
    rare.rare(dist, hurt, **kw)
    samples = hurt / "samples" / "FSM"
    parts = sorted(samples.glob("part-*.parquet"))
    assert len(parts) >= 3
    parts[0].write_bytes(parts[0].read_bytes()[: parts[0].stat().st_size // 2])
    (samples / "_records" / f"{parts[1].stem}.json").unlink()
    raw = bytearray(parts[2].read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # one byte flipped: the same size, another SHA-256
    parts[2].write_bytes(bytes(raw))
    levels = sorted((hurt / "levels" / "FSM").glob("part-*.parquet"))
    levels[0].write_bytes(levels[-1].read_bytes())  # a level's batch over another's,
    (levels[0].parent / "_records" / f"{levels[0].stem}.json").write_text(  # record too
        (levels[-1].parent / "_records" / f"{levels[-1].stem}.json").read_text())
    left = samples / "_records" / f".{parts[1].stem}.json.jx-k1ll3d_x.tmp"  # a killed write's
    left.write_text("{")
    said = []
    before = event.simulations
    b = rare.rare(dist, hurt, progress=said.append, **kw)
    lines = "\n".join(said)
    assert f"batch samples/FSM/{parts[0].name}: truncated" in lines, lines
    assert f"batch samples/FSM/{parts[1].name}: it has no record" in lines, lines
    assert f"batch samples/FSM/{parts[2].name}: damaged" in lines, lines
    assert f"batch levels/FSM/{levels[0].name}: foreign" in lines, lines
    assert "removed 1 temporary file an interrupted run left: samples/FSM/_records/" \
        in lines and not left.exists(), lines
    assert event.simulations - before == 4 * 500
    pd.testing.assert_frame_equal(a.drop(columns="seconds"), b.drop(columns="seconds"))
    for p in sorted(clean.rglob("*.parquet")) + sorted(clean.rglob("_records/*.json")):
        assert (hurt / p.relative_to(clean)).read_bytes() == p.read_bytes(), p
    with io.RunLock(hurt, "rare-event"), pytest.raises(io.OutInUse, match="in use"):
        rare.rare(dist, hurt, **kw)
    run = rare.Run(dist, models=["FSM"], dtype=np.float32)
    assert json.loads(json.dumps(run.settings()))["dtype"] == "float32"
    fresh = rare.check_out(tmp_path / "fresh", run)  # the CLI's check: nothing written
    assert fresh.is_dir() and not list(fresh.iterdir())


def test_mixture_fit_recovers_two_modes():
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.normal(-2, 0.5, (3000, 2)), rng.normal(3, 0.3, (1000, 2))])
    q = rare.fit_mixture(z, np.ones(len(z)), 2, rng)
    order = np.argsort(q.means[:, 0])
    assert np.allclose(q.weights[order], [0.75, 0.25], atol=0.02)
    assert np.allclose(q.means[order, 0], [-2, 3], atol=0.05)


def test_proposal_density_is_normalised(dist):
    """``q``'s log-density integrates to 1: E_f[q / f] = 1, by sampling f."""
    q = rare.Proposal(np.array([0.6, 0.4]), np.array([[1.0, 2, -1, 0], [-1, 1, 0, 1]]),
                      np.stack([np.eye(4) * 0.5, np.eye(4)]), 0.2, dist.variables)
    space = rare.Space(dist, dist.variables)
    rng = np.random.default_rng(1)
    x, lf, lq = rare.draw(space, q, rng, 200_000, lambda r, n: dist.to_variables(
        dist.sample(r, n)), lambda x: dist.log_pdf(dist.to_cases(x)))
    w = np.exp(lf - lq)  # E_q[f / q] = 1
    assert abs(w.mean() - 1) < 4 * w.std() / math.sqrt(w.size)
    assert w.max() <= 1 / 0.2 + 1e-9  # the defensive share bounds every weight


@pytest.mark.slow  # compiles every model twice
def test_score_is_the_crash_flag():
    """The danger score is below 0 exactly where the simulator crashes, every model."""
    frame = api.case_frame("low").iloc[::7].reset_index(drop=True)
    for model in api.scenario_models("cut_in", "all"):
        for protocol in ("jrc", "full"):
            out = api.prepare("cut_in", model, frame, protocol=protocol)[0]()
            crash = np.asarray(out["crash"])
            score = np.asarray(out["min_sep_m"])
            assert crash.any() and (~crash).any()
            assert np.array_equal(score < 0, crash), (model, protocol)


def test_real_simulator_small_run(tmp_path):
    doc = json.loads(json.dumps(EXAMPLE))
    doc["columns"]["delta_v_kmh"]["scale"] = 30  # a harsh one: crashes are common
    path = tmp_path / "d.json"
    path.write_text(json.dumps(doc))
    est = rare.rare(str(path), tmp_path / "out", models=["RSS"], level_size=256,
                    budget=3000, target_rel_err=0.5)
    row = est.iloc[0]
    assert row["simulations"] <= 3000 and 0 < row["p"] < 1
    frame = pd.read_parquet(next((tmp_path / "out" / "samples" / "RSS").glob("*.parquet")))
    assert {"log_f", "log_q", "weight", "score", "crash"} <= set(frame.columns)
    check = api.sweep(models=["RSS"], cases=frame[list(dists.CASE_COLUMNS)])
    assert np.array_equal(check["crash"].to_numpy(), frame["crash"].to_numpy())


@pytest.mark.parametrize("args, flag", [
    (["--method", "mc"], "--method"),
    (["--budget", "0"], "--budget"),
    (["--budget", "x"], "--budget"),
    (["--target-rel-err", "1"], "--target-rel-err"),
    (["--target-rel-err", "0"], "--target-rel-err"),
    (["--rho", "0.7"], "--rho"),
    (["--models", "NOPE"], "--models"),
    (["--protocol", "x"], "--protocol"),
])
def test_cli_bad_input(tmp_path, capsys, monkeypatch, args, flag):
    path = tmp_path / "d.json"
    path.write_text(json.dumps(EXAMPLE))
    monkeypatch.setattr(api, "prepare", lambda *a, **k: pytest.fail("compiled"))
    rc = main(["rare", "--distribution", str(path), "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and flag in err[0], err


def _broken(change):
    doc = json.loads(json.dumps(EXAMPLE))
    change(doc["columns"])
    return doc


@pytest.mark.parametrize("doc, word", [
    (_broken(lambda c: c["ego_kmh"].update(sd=-1)), "sd"),
    (_broken(lambda c: c["ego_kmh"].update(dist="gamma")), "gamma"),
    (_broken(lambda c: c.update(speed_kmh={"dist": "value", "value": 3})), "speed_kmh"),
    (_broken(lambda c: c["ego_kmh"].pop("mean")), "mean"),
    (_broken(lambda c: c["lat_vel"].update(low=1.7, high=0.1)), "low"),
    (_broken(lambda c: c.update(cut_in_kmh={"dist": "uniform", "low": 0, "high": 50})),
     "cut_in_kmh"),
    (_broken(lambda c: c["delta_v_kmh"].update(low=0)), "delta_v_kmh"),
    (_broken(lambda c: c["delta_v_kmh"].update(high=80)), "delta_v_kmh"),
])
def test_cli_bad_distribution(tmp_path, capsys, monkeypatch, doc, word):
    path = tmp_path / "d.json"
    path.write_text(json.dumps(doc))
    monkeypatch.setattr(api, "prepare", lambda *a, **k: pytest.fail("compiled"))
    rc = main(["rare", "--distribution", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--distribution" in err[0] and word in err[0], err
    assert not (tmp_path / "o").exists()


def test_montecarlo_from_a_distribution_file(tmp_path, capsys):
    """``montecarlo --distribution FILE.json`` samples it, with each case's log_f."""
    path = tmp_path / "d.json"
    path.write_text(json.dumps(EXAMPLE))
    rc = main(["montecarlo", "--cases", "600", "--chunk", "300", "--models", "RSS",
               "--distribution", str(path), "--out", str(tmp_path / "mc")])
    assert rc == 0
    chunk = pd.read_parquet(tmp_path / "mc" / "chunks" / "part-00001.parquet")
    dist = dists.from_dict(EXAMPLE)
    np.testing.assert_allclose(chunk["log_f"], dist.log_pdf(chunk[list(dists.CASE_COLUMNS)]))
    rng = np.random.default_rng([0, 1])  # chunk 1 of seed 0
    again = dist.sample(rng, 300)
    np.testing.assert_array_equal(chunk["ego_kmh"], again["ego_kmh"])
    rc = main(["montecarlo", "--cases", "600", "--models", "RSS", "--distribution", str(path),
               "--ranges", "ego_kmh=5:100", "--out", str(tmp_path / "mc2")])
    assert rc == 2 and "--ranges" in capsys.readouterr().err


class GapBelow:
    """A synthetic crash: the gap below ``g`` m (score ``gap - g``, floored at ``floor``)."""

    def __init__(self, g, floor=-np.inf):
        self.g, self.floor, self.simulations = g, floor, 0

    def __call__(self, cases):
        s = np.maximum(cases["long_dist"].to_numpy() - self.g, self.floor)
        self.simulations += len(cases)
        return s < 0, s


def test_line_with_a_narrow_gap_distribution(tmp_path):
    """All of a line's gap mass between two scanned gaps is still simulated (was a line
    mass of 0 and an endless loop)."""
    doc = json.loads(json.dumps(EXAMPLE))
    doc["columns"]["long_dist"] = {"dist": "normal", "mean": 20.4, "sd": 0.05, "low": 20,
                                   "high": 21}
    dist = dists.from_dict(doc)
    e = _run(dist, GapBelow(25.0), method="line", budget=5000, line_proposal="nominal")
    assert e["p"] == pytest.approx(1.0) and e["simulations"] <= 5000


def test_budgets_are_kept(dist):
    """The levels leave the estimate its share (a small budget still estimates), and line
    sampling sizes its batches by what is left."""
    e = _run(dist, HalfSpace(dist, [0.0, 1.0, 0.0, 0.0], 2.0), budget=3000)
    assert np.isfinite(e["p"]) and e["simulations"] <= 3000
    ln = _run(dist, HalfSpace(dist, [0.3, 0.6, -0.7, 0.2], 3.0), method="line", budget=2000)
    assert np.isfinite(ln["p"]) and ln["simulations"] <= 2000 * 1.1  # one batch's guess over


def test_scores_that_touch_but_never_cross():
    """Scores that reach 0 (touching, no crash) do not end the levels on an empty set."""
    dist = dists.from_dict(EXAMPLE)
    e = _run(dist, GapBelow(40.0, floor=0.0), budget=8000, max_levels=4)
    assert e["p"] == 0 and e["ci_high"] > 0


def test_line_needs_another_random_column():
    doc = {"scenario": "cut_in", "columns": {
        "ego_kmh": {"dist": "value", "value": 100}, "cut_in_kmh": {"dist": "value", "value": 60},
        "long_dist": {"dist": "uniform", "low": 1, "high": 50},
        "lat_vel": {"dist": "value", "value": 1.0}}}
    with pytest.raises(ValueError, match="use ce or crude"):
        rare.Run(dists.from_dict(doc), models=["FSM"], method="line")
