"""The checks written once (integers, seeds, draws), the progress bar, the Wilson tables, and
the command line's layout (a module a command)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from jaxcutin import checks, progress, stats


@pytest.mark.parametrize("fn, value, message", [
    (lambda v: checks.integer(v, "cases", 1), 0, "cases must be a whole number >= 1; got 0"),
    (lambda v: checks.integer(v, "chunk", 1, 10**6), 0,
     "chunk must be a whole number in [1, 1,000,000]; got 0"),
    (lambda v: checks.integer(v, "budget", 1), True, "budget must be a whole number"),
    (lambda v: checks.integer(v, "budget", 1), 2.0, "budget must be a whole number"),
    (checks.seed, -1, "seed must be an integer in [0, 2**63); got -1"),
    (checks.seed, 2**63, "seed must be an integer in [0, 2**63)"),
    (checks.seed, 1.5, "seed must be an integer in [0, 2**63); got 1.5"),
    (checks.draws, 0, "draws must be an integer in [1, 100000]; got 0"),
    (checks.draws, 100_001, "draws must be an integer in [1, 100000]"),
    (checks.draw, 100_000, "draw must be an integer in [0, 99999]"),
    (lambda v: checks.draws(v, "--draws", text=True), "x", "--draws must be an integer in [1"),
    (lambda v: checks.seed(v, "--seed", text=True), "1.5",
     "--seed must be an integer in [0, 2**63); got '1.5'"),
    (lambda v: checks.parse(v, "budget"), "1e3", "budget must be a whole number; got '1e3'"),
    (lambda v: checks.parse(v, "rho", float), "x", "rho must be a number; got 'x'"),
])
def test_bad_values_are_named_with_their_range(fn, value, message):
    with pytest.raises(ValueError) as e:
        fn(value)
    assert message in str(e.value)


def test_good_values_come_back_as_ints():
    assert checks.seed(np.int64(7)) == 7 and type(checks.seed(np.int64(7))) is int
    assert checks.seed(2**63 - 1) == 2**63 - 1
    assert checks.draws("3", text=True) == 3
    assert checks.draw(0) == 0 and checks.draw(99_999) == 99_999
    assert checks.integer(10**12, "budget", 1, 10**12) == 10**12
    assert checks.parse("0.25", "rho", float) == 0.25


def test_no_bar_off_a_terminal(capsys):
    assert progress.progress_bar(10, "cases", "x", show=False) is None
    bar = progress.progress_bar(10, "cases", "x", show=True)
    bar.update(10)
    bar.close()
    assert "x" in capsys.readouterr().err


def test_wilson_table_gives_the_intervals_each_caller_computed():
    rng = np.random.default_rng(0)
    n = 400
    df = pd.DataFrame({"model": np.repeat(["A", "B"], n), "case": np.tile(np.arange(n) // 4, 2),
                       "crash": rng.uniform(size=2 * n) < 0.1})
    t = stats.wilson_table(df)  # independent rows
    for row, (model, g) in zip(t.itertuples(), df.groupby("model", sort=False), strict=True):
        assert row.model == model and row.cases == len(g) and row.crashes == g["crash"].sum()
        assert (row.ci_low, row.ci_high) == stats.wilson(int(g["crash"].sum()), len(g))
        assert row.crash_prob == g["crash"].sum() / len(g)
    c = stats.wilson_table(df, "model", cluster=["case"])  # a case's rows: one cluster
    for row, (_, g) in zip(c.itertuples(), df.groupby("model", sort=False), strict=True):
        assert (row.ci_low, row.ci_high) == stats.wilson_clustered(
            g["crash"].to_numpy(), g.groupby(["case"], sort=False).ngroup().to_numpy())
    labels = df.groupby("case", sort=False).ngroup()
    s = stats.wilson_table(df, ["model"], cluster=labels)
    assert s[["ci_low", "ci_high"]].equals(c[["ci_low", "ci_high"]])
    counted = pd.DataFrame({"model": ["A", "B"], "cases": [10, 0 + 5], "crashes": [0, 5]})
    k = stats.wilson_table(counted)
    assert list(k.columns) == ["model", "cases", "crashes", "crash_prob", "ci_low", "ci_high"]
    assert (k["ci_low"].iloc[0], k["ci_high"].iloc[1]) == (0.0, 1.0)


def test_every_command_is_a_module_with_its_parser_and_run():
    from jaxcutin import cli

    for name, module in cli.COMMANDS.items():
        if name == "export":
            continue
        assert callable(module.add_parser) and callable(module.run), name
    assert cli.cmd_sweep is cli.sweep.run and cli.main is not None


def test_sweep_takes_the_scenario_and_models_as_objects(monkeypatch):
    """The names are looked up once, at the door: what reaches ``prepare`` are objects."""
    from jaxcutin import api, scenarios
    from jaxcutin import models as model_registry

    seen = []

    def fake_prepare(scenario, model, *a, **k):
        seen.append((scenario, model))
        raise RuntimeError("stop")

    monkeypatch.setattr(api, "prepare", fake_prepare)
    with pytest.raises(RuntimeError, match="stop"):
        api.sweep(scenario="cut_out", models="RSS")
    assert seen == [(scenarios.get("cut_out"), model_registry.get("RSS"))]
    assert api.scenario_models(scenarios.get("cut_out"), None) == \
        api.scenario_models("cut_out", None)
    assert api.check_protocol("jrc", scenarios.get("cut_out")) == "jrc"
