"""The ASAM ALKS 4.4 cut-in (alks_cut_in), OpenSCENARIO variation files as case sets, and
R157's verdict."""

from __future__ import annotations

import itertools
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import cli, engine, openscenario, r157, scenarios
from jaxcutin.scenarios import alks_cut_in as A

DATA = Path(__file__).parent / "data" / "alks"
VARIATION = DATA / "alks_scenario_4_4_1_cut_in_no_collision_variation.xosc"
TEMPLATE = DATA / "concrete_scenarios" / "alks_scenario_4_4_1_cut_in_no_collision_template.xosc"
CATALOG = DATA / "concrete_scenarios" / "catalogs" / "vehicles" / "vehicle_catalog.xosc"
SCN = scenarios.get("alks_cut_in")


def case(**kw) -> pd.DataFrame:
    return pd.DataFrame([{**A.DEFAULTS, **kw}])


def cases(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame([{**A.DEFAULTS, **r} for r in rows])


@pytest.fixture(scope="module")
def variation():
    return openscenario.load(VARIATION, SCN)


# ---- the scenario on its own ------------------------------------------------------------


def test_catalogue_dimensions_from_the_asam_file():
    root = ET.parse(CATALOG).getroot()
    seen = {}
    for v in root.iter("Vehicle"):
        box = v.find("BoundingBox")
        d, c = box.find("Dimensions"), box.find("Center")
        seen[v.get("name")] = (float(d.get("length")), float(d.get("width")), float(c.get("x")))
    assert set(A.CUT_IN_MODELS) | {"car_ego"} == set(seen)
    leaves = A.make_cases(SCN.validate(cases([{A.MODEL: m} for m in A.CUT_IN_MODELS])))
    for i, m in enumerate(A.CUT_IN_MODELS):
        assert leaves.cut_length_m[i] == seen[m][0]
        assert leaves.cut_width_m[i] == seen[m][1]
    assert (leaves.length_m == seen["car_ego"][0]).all()
    assert (leaves.width_m == seen["car_ego"][1]).all()


@pytest.fixture(scope="module")
def traced():
    rows = [{A.VY: vy, A.RATE: rate, A.TARGET: target, A.DX0: dx0, A.MODEL: m, A.LANE: side}
            for vy, rate, target, dx0, m, side in [
                (0.5, 1.5, 60.0, 30.0, "car", 1), (2.0, -3.0, 10.0, 20.0, "truck", -1),
                (3.0, 3.0, 10.0, 10.0, "motorbike", 1), (1.0, 0.0, 40.0, 0.0, "bus", -1),
                (2.0, 3.0, 10.0, 20.0, "truck", -1)]]
    frame = cases(rows)
    steps, out = jaxcutin.traces("CC_human_driver", frame, scenario="alks_cut_in",
                                 protocol="full")
    return frame, steps, out


def test_lateral_profile_peak_rate_and_travel(traced):
    frame, steps, _ = traced
    for i, row in frame.iterrows():
        s = steps[steps["case"] == i]
        vy, side = row[A.VY], row[A.LANE]
        T = math.pi * 3.5 / (2 * vy)
        peak = s["cut_vy_mps"].abs().max()
        assert peak <= vy + 1e-12
        assert peak >= vy * math.cos(math.pi * 0.1 / T)  # a 10 Hz sample within a step of T/2
        dy = np.diff(s["cut_y_m"].to_numpy()) * 10.0  # the positions' own rate
        assert abs(np.abs(dy).max() - vy) <= vy * (1 - math.cos(math.pi * 0.1 / T)) + 1e-9
        assert s["cut_y_m"].iloc[0] == pytest.approx(3.5 * side)
        assert s["cut_y_m"].iloc[-1] == pytest.approx(0.0, abs=1e-12)
        assert np.sign(s["cut_y_m"].iloc[0]) == side
        travel = np.abs(np.diff(s["cut_y_m"].to_numpy())).sum()
        assert travel == pytest.approx(3.5, abs=1e-9)  # monotone: the travel is the lane


def test_lateral_track_is_what_the_models_observe(traced):
    """The DBN's pre-pass reads lateral_track: bit for bit the scan's observations."""
    import jax

    frame, steps, _ = traced
    leaves = A.make_cases(SCN.validate(frame))
    static = SCN.static(leaves)
    for i in range(len(frame)):
        c = jax.tree.map(lambda x, i=i: x[i], leaves)
        track = jax.jit(SCN.lateral_track, static_argnums=1)(c, static)
        s = steps[steps["case"] == i]
        n = len(s)
        side = frame[A.LANE].iloc[i]
        np.testing.assert_array_equal(np.asarray(track.y_m)[:n] * side, s["cut_y_m"])
        np.testing.assert_array_equal(np.asarray(track.vy_mps)[:n] * side, s["cut_vy_mps"])


def test_trigger_at_the_free_space_gap_within_one_step(traced):
    frame, steps, out = traced
    for i, row in frame.iterrows():
        s = steps[steps["case"] == i].reset_index(drop=True)
        moving = np.flatnonzero(s["cut_y_m"].abs().to_numpy() < 3.5 - 1e-12)
        k = int(moving[0]) - 1  # the lane change starts at k: y leaves the lane after it
        gap = s["free_gap_m"].to_numpy()
        assert gap[k] < row[A.DX0] <= gap[k - 1]
        assert out["trigger_s"].iloc[i] == pytest.approx(k / 10)
        assert out["trigger_gap_m"].iloc[i] == pytest.approx(gap[k])
        # the run ends 10 s after the lane change is complete
        done = int(np.flatnonzero(s["cut_y_m"].abs().to_numpy() < 1e-12)[0])
        assert len(s) - 1 == done + 100


def test_speed_reaches_the_target_at_the_rate(traced):
    frame, steps, out = traced
    for i, row in frame.iterrows():
        s = steps[steps["case"] == i].reset_index(drop=True)
        k = int(round(out["trigger_s"].iloc[i] * 10))
        v = s["cut_vx_mps"].to_numpy()
        v0 = (row[A.EGO] + row[A.REL]) / 3.6
        target, rate = row[A.TARGET] / 3.6, abs(row[A.RATE])
        assert (v[: k + 1] == pytest.approx(v0))
        if rate == 0:
            assert v == pytest.approx(v0)
            continue
        n = (abs(target - v0) / rate) * 10  # steps to reach it
        dv = np.diff(v[k:])
        full = int(math.floor(n))
        assert dv[:full] == pytest.approx(np.sign(target - v0) * rate / 10)
        assert v[k + full + 1:] == pytest.approx(target)
        assert v.min() >= 0
    # the sign of the rate is not read: -3 and +3 towards the same target move alike
    a, b = steps[steps["case"] == 1], steps[steps["case"] == 4]
    assert a["cut_vx_mps"].to_numpy() == pytest.approx(b["cut_vx_mps"].to_numpy())


@pytest.mark.parametrize("models", [
    "FSM,CC_human_driver",  # FSM reads the sign of the lateral speed
    pytest.param("all", marks=pytest.mark.slow),  # the DBN's compile alone is a minute
])
def test_left_and_right_give_the_same_outcomes(variation, models, tmp_path):
    rng = np.random.default_rng(4)
    pick = variation.cases.iloc[rng.choice(len(variation.cases), 48, replace=False)]
    left = pick.assign(**{A.LANE: 1})
    right = pick.assign(**{A.LANE: -1})
    res = jaxcutin.sweep("alks_cut_in", cases=pd.concat([left, right]), models=models,
                         protocol="full")
    cols = ["crash", "crash_type", "peak_decel_mps2", "first_unsafe_s", "trigger_gap_m",
            "min_sep_m", "pfs", "cfs"]
    for model, g in res.groupby("model"):
        a, b = g.iloc[:48][cols].reset_index(drop=True), g.iloc[48:][cols].reset_index(drop=True)
        pd.testing.assert_frame_equal(a, b, obj=model)
    assert res["crash"].any() and not res["crash"].all()  # a sample that tells outcomes apart
    from test_io import assert_layout_is_pandas

    assert_layout_is_pandas(res, "alks_cut_in", tmp_path)
    # a case's outcome does not depend on its row or batch: five of them alone
    alone = jaxcutin.sweep("alks_cut_in", cases=right.iloc[:5], models=models, protocol="full")
    for model, g in alone.groupby("model"):
        b = res[res["model"] == model].iloc[48:53][cols].reset_index(drop=True)
        pd.testing.assert_frame_equal(g[cols].reset_index(drop=True), b, check_exact=True)


def test_leaves_finite_over_the_whole_variation(variation):
    leaves = A.make_cases(SCN.validate(variation.cases))
    for name, x in vars(leaves).items():
        assert np.isfinite(np.asarray(x, np.float64)).all(), name
    assert (leaves.trigger_k > 0).all()  # every catalogue case starts with the gap above dx0


def test_bad_cases_name_the_column():
    with pytest.raises(ValueError, match=A.MODEL):
        SCN.validate(case(**{A.MODEL: "tractor"}))
    with pytest.raises(ValueError, match=A.LANE):
        SCN.validate(case(**{A.LANE: 0}))
    with pytest.raises(ValueError, match=A.REL):
        SCN.validate(case(**{A.REL: -70.0}))
    with pytest.raises(ValueError, match="missing"):
        SCN.validate(case().drop(columns=[A.VY]))


def test_models_supported_and_the_registries_unchanged():
    assert jaxcutin.api.scenario_models("alks_cut_in", None) == list(jaxcutin.models.names())
    for name in jaxcutin.models.names():
        m = jaxcutin.models.get(name)
        assert "alks_cut_in" not in m.checks  # the registered models are untouched
        assert SCN.model_for(m).checks["alks_cut_in"] is m.checks["cut_in"]
        assert SCN.model_for(m) is SCN.model_for(m)  # one copy: one compiled program


# ---- expressions and variation files -----------------------------------------------------


def test_expressions():
    v = {"A": 20.0, "B": np.array([-10.0, -30.0])}
    assert openscenario.evaluate("($A + $B[0]) / 3.6".replace("$B[0]", "-10"), v) == \
        pytest.approx(10 / 3.6)
    assert openscenario.evaluate("-$A", v) == -20.0
    assert list(openscenario.evaluate("$A + $B", v)) == [10.0, -10.0]
    assert openscenario.evaluate("pow(2, 3) + round(1.6) * 2 % 3", v) == 8 + (2 * 2) % 3
    assert openscenario.evaluate("not ($A > 3 and $A < 10)", v)
    with pytest.raises(openscenario.XoscError, match=r"\$C"):
        openscenario.evaluate("$C + 1", v)
    with pytest.raises(openscenario.XoscError, match="unknown function"):
        openscenario.evaluate("sin(1)", v)


def test_the_catalogue_variation_counts(variation):
    root = ET.parse(VARIATION).getroot()
    axes = {}
    for d in root.iter("DeterministicSingleParameterDistribution"):
        r = d.find("DistributionRange")
        if r is not None:
            rng = r.find("Range")
            lo, hi = float(rng.get("lowerLimit")), float(rng.get("upperLimit"))
            step = float(r.get("stepWidth"))
            axes[d.get("parameterName")] = list(np.arange(lo, hi + step / 2, step))
        else:
            axes[d.get("parameterName")] = [e.get("value") for e in d.iter("Element")]
    n = math.prod(len(v) for v in axes.values())
    assert variation.combinations == n == 52_500
    # kept: the template's constraints by hand (ego in (0, 60], Vy in (0, Vo0 / 3.6))
    names = list(axes)
    kept = 0
    for combo in itertools.product(*axes.values()):
        c = dict(zip(names, combo, strict=True))
        ego, rel, vy = (c["Ego_InitSpeed_Ve0_kph"], c[A.REL], c[A.VY])
        kept += 0 < ego <= 60 and (rel < 0 or rel > -ego) and 0 < vy < (ego + rel) / 3.6
    assert len(variation.cases) == kept
    assert variation.dropped_total == n - kept
    assert variation.dropped[A.VY] == n - kept and variation.dropped[A.REL] == 0
    assert (variation.cases[A.TARGET] == 40.0).all()  # not varied: the template's value
    lines = variation.report()
    assert f"combinations {n:,}" in lines[1] and f"run {kept:,}" in lines[1]


def write_pair(tmp_path, dist: str, decls: str | None = None, template_name="t.xosc") -> Path:
    decls = decls if decls is not None else (
        '<ParameterDeclaration name="P" parameterType="double" value="1.0">'
        '<ConstraintGroup><ValueConstraint rule="greaterThan" value="0"/>'
        '<ValueConstraint rule="lessThan" value="${$Q * 2}"/></ConstraintGroup>'
        '<ConstraintGroup><ValueConstraint rule="equalTo" value="-5"/></ConstraintGroup>'
        '</ParameterDeclaration>'
        '<ParameterDeclaration name="Q" parameterType="double" value="2.0"/>')
    (tmp_path / "t.xosc").write_text(
        f'<OpenSCENARIO><FileHeader revMajor="1" revMinor="1"/><ParameterDeclarations>{decls}'
        '</ParameterDeclarations></OpenSCENARIO>')
    v = tmp_path / "v.xosc"
    v.write_text(f'<OpenSCENARIO><FileHeader revMajor="1" revMinor="1"/>'
                 f'<ParameterValueDistribution><ScenarioFile filepath="{template_name}"/>'
                 f'{dist}</ParameterValueDistribution></OpenSCENARIO>')
    return v


def test_constraint_groups_are_alternatives_and_a_group_all_of(tmp_path):
    v = write_pair(tmp_path, '<Deterministic><DeterministicSingleParameterDistribution '
                   'parameterName="P"><DistributionSet><Element value="-5"/>'
                   '<Element value="-1"/><Element value="1"/><Element value="3.9"/>'
                   '<Element value="4"/></DistributionSet>'
                   '</DeterministicSingleParameterDistribution>'
                   '<DeterministicSingleParameterDistribution parameterName="Q"><DistributionRange '
                   'stepWidth="1"><Range lowerLimit="1" upperLimit="2"/></DistributionRange>'
                   '</DeterministicSingleParameterDistribution></Deterministic>')
    var = openscenario.load(v)
    assert var.combinations == 10
    kept = sorted(map(tuple, var.cases[["P", "Q"]].to_numpy()))
    # P = -5 (second group) for any Q; 0 < P < 2Q: P = 1 (Q 1, 2), 3.9 (Q 2)
    assert kept == [(-5, 1), (-5, 2), (1, 1), (1, 2), (3.9, 2)]
    assert var.dropped == {"P": 5}


# ---- bad input: one line, exit 2, nothing compiled ---------------------------------------

BAD = {
    "not OpenSCENARIO": ("<Foo/>", "is not OpenSCENARIO"),
    "no distribution": ("<OpenSCENARIO><FileHeader/></OpenSCENARIO>",
                        "has no ParameterValueDistribution"),
}


def run_cli(capsys, tmp_path, path, *extra) -> tuple[int, str]:
    before = list(engine._COMPILED)
    rc = cli.main(["sweep", "--cases", str(path), "--out", str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert list(engine._COMPILED) == before  # nothing compiled (nor evicted)
    return rc, err


@pytest.mark.parametrize("what", BAD)
def test_bad_files(capsys, tmp_path, what):
    text, msg = BAD[what]
    p = tmp_path / "x.xosc"
    p.write_text(text)
    rc, err = run_cli(capsys, tmp_path, p)
    assert rc == 2 and len(err) == 1 and msg in err[0]


def test_bad_variations(capsys, tmp_path):
    single = ('<Deterministic><DeterministicSingleParameterDistribution parameterName="{p}">'
              '{d}</DeterministicSingleParameterDistribution></Deterministic>')
    alks_decls = "".join(
        f'<ParameterDeclaration name="{n}" parameterType="{"string" if n == A.MODEL else "double"}"'
        f' value="{A.DEFAULTS[n]}"/>' for n in A.CASE_COLUMNS)
    radius = ('<ParameterDeclaration name="Road_Radius_m" parameterType="double" '
              'value="0"/>')
    one = '<DistributionSet><Element value="30"/></DistributionSet>'
    checks = [
        (single.format(p="P", d="<DistributionSet/>"), None, "missing.xosc", "cannot be found"),
        (single.format(p=A.EGO, d='<UserDefinedDistribution type="x"/>'), alks_decls, "t.xosc",
         "unsupported distribution element <UserDefinedDistribution>"),
        (single.format(p=A.EGO, d='<DistributionSet><Element value="fast"/></DistributionSet>'),
         alks_decls, "t.xosc", "'fast' is not a number"),
        (single.format(p="Curvature", d=one), alks_decls, "t.xosc",
         "Curvature: parameter not declared"),
        (single.format(p=A.EGO, d=one), alks_decls + radius, "t.xosc",
         "cannot represent parameter(s) Road_Radius_m"),
    ]
    for i, (dist, decls, template, msg) in enumerate(checks):
        folder = tmp_path / f"c{i}"
        folder.mkdir()
        rc, err = run_cli(capsys, folder, write_pair(folder, dist, decls, template))
        assert rc == 2 and len(err) == 1, err
        assert msg in err[0], err[0]


def test_only_supported_filters_with_a_count(tmp_path):
    alks_decls = "".join(
        f'<ParameterDeclaration name="{n}" parameterType="{"string" if n == A.MODEL else "double"}"'
        f' value="{A.DEFAULTS[n]}"/>' for n in A.CASE_COLUMNS)
    v = write_pair(tmp_path, '<Deterministic><DeterministicSingleParameterDistribution '
                   'parameterName="Road_Radius_m"><DistributionSet><Element value="0"/>'
                   '<Element value="250"/><Element value="1000"/></DistributionSet>'
                   '</DeterministicSingleParameterDistribution></Deterministic>',
                   alks_decls + '<ParameterDeclaration name="Road_Radius_m" '
                   'parameterType="double" value="0"/>')
    var = openscenario.load(v, SCN, only_supported=True)
    assert var.combinations == 3 and len(var.cases) == 1 and var.filtered == {"Road_Radius_m": 2}
    assert list(var.cases.columns) == list(A.CASE_COLUMNS)
    assert any("2 filtered" in line for line in var.report())


# ---- R157's verdict ----------------------------------------------------------------------


def test_r157_verdict_by_hand():
    base = cases([{A.DX0: d} for d in (0.0, 10.0, 20.0, 30.0)])
    rows = []
    crashes = {"CC_human_driver": [1, 0, 0, 0], "FSM": [1, 1, 0, 0], "RSS": [0, 1, 1, 0]}
    for model, c in crashes.items():
        rows.append(base.assign(model=model, protocol="full", speed_range="custom",
                                crash=np.array(c, bool)))
    res = pd.concat(rows, ignore_index=True)
    res.attrs["scenario"] = "alks_cut_in"
    table, fails = r157.verdict(res)
    t = table.set_index("model")
    assert t.loc["CC_human_driver", "failures"] == 0
    assert t.loc["FSM", ["crashes", "unavoidable_cases", "crashes_unavoidable", "failures"]
                 ].tolist() == [2, 1, 1, 1]
    assert t.loc["RSS", "failures"] == 2 and t.loc["RSS", "crashes_unavoidable"] == 0
    assert t.loc["RSS", "pass_pct"] == pytest.approx(100 / 3)
    assert sorted(fails[fails["model"] == "RSS"][A.DX0]) == [10.0, 20.0]


@pytest.mark.slow
def test_sweep_the_catalogue_variation_cli(tmp_path, capsys, variation):
    """The whole 4.4.1 variation, five models, protocol full: counts, r157.csv, no NaN."""
    out = tmp_path / "cat"
    rc = cli.main(["sweep", "--cases", str(VARIATION), "--models", "all", "--protocol", "full",
                   "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0
    assert f"run {len(variation.cases):,}" in err
    res = pd.read_csv(out / "cases_results.csv")
    assert len(res) == 5 * len(variation.cases)
    for col in ("crash", "peak_decel_mps2", "trigger_gap_m", "min_sep_m", "end_s"):
        assert res[col].notna().all(), col
    # the trigger fired at the gap dx0 within one step (no model brakes before the cut-in
    # vehicle moves; 1e-9: a gap that lands on dx0 exactly, in the last bits)
    step = -res[A.REL] / 3.6 / 10
    assert (res["trigger_gap_m"] < res[A.DX0] + 1e-9).all()
    assert (res["trigger_gap_m"] >= res[A.DX0] - step - 1e-9).all()
    table = pd.read_csv(out / "r157.csv")
    assert set(table["model"]) == set(jaxcutin.models.names())
    assert (table.loc[table["model"] == "CC_human_driver", "failures"] == 0).all()
