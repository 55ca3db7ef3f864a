"""Concrete OpenSCENARIO 1.2 out (jaxcutin export), checked by ASAM's own checker
(asam-qc-openscenarioxml), and read back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxcutin import cli, openscenario
from jaxcutin import export as ex
from jaxcutin.scenarios import alks_cut_in as A
from jaxcutin.scenarios import cut_in as C

qc_baselib = pytest.importorskip("qc_baselib")
qc_main = pytest.importorskip("qc_openscenario.main")
from qc_openscenario import constants  # noqa: E402

DATA = Path(__file__).parent / "data" / "alks"
VARIATION = DATA / "alks_scenario_4_4_1_cut_in_no_collision_variation.xosc"


def check(path: Path):
    """ASAM's checker bundle on one file: ``{checker id: (status, issue count)}``."""
    config = qc_baselib.Configuration()
    config.set_config_param("InputFile", str(path))
    config.register_checker_bundle(constants.BUNDLE_NAME)
    result = qc_baselib.Result()
    result.register_checker_bundle(name=constants.BUNDLE_NAME, description="",
                                   version=constants.BUNDLE_VERSION, summary="")
    result.set_result_version(version=constants.BUNDLE_VERSION)
    qc_main.run_checks(config, result)
    bundle = result.get_checker_bundle_result(constants.BUNDLE_NAME)
    return {c.checker_id: (c.status.name, len(c.issues)) for c in bundle.checkers}


def clean(report) -> bool:
    return all(status == "COMPLETED" and n == 0 for status, n in report.values())


def sample_cases(n_alks: int, n_jrc: int, seed: int = 0):
    var = openscenario.load(VARIATION, None)
    rng = np.random.default_rng(seed)
    alks = var.cases.iloc[rng.choice(len(var.cases), n_alks, replace=False)][list(A.CASE_COLUMNS)]
    alks = alks.assign(model=rng.choice(list(ex.ESMINI_MODEL), n_alks))
    jrc = pd.DataFrame({"ego_kmh": rng.choice([20.0, 60.0, 90.0, 130.0], n_jrc),
                        "long_dist": rng.integers(1, 120, n_jrc).astype(float),
                        "lat_vel": np.round(rng.uniform(0, 1.7, n_jrc), 1)})
    jrc["cut_in_kmh"] = jrc["ego_kmh"] - 10
    return alks.reset_index(drop=True), jrc[list(C.CASE_COLUMNS)]


def round_trip(paths, frame, columns):
    for path, (_, row) in zip(paths, frame.iterrows(), strict=True):
        back = openscenario.read_concrete(path)
        assert set(back) == set(columns)
        for c in columns:
            assert back[c] == row[c], (path.name, c)


def test_a_few_exports_pass_and_read_back(tmp_path):
    alks, jrc = sample_cases(4, 2)
    paths = ex.export(alks, "alks_cut_in", tmp_path)
    paths += ex.export(jrc, "cut_in", tmp_path / "jrc", model="DBN")
    for p in paths:
        report = check(p)
        assert len(report) >= 17 and clean(report), (p.name, report)
    round_trip(paths[:4], alks, A.CASE_COLUMNS)
    round_trip(paths[4:], jrc, C.CASE_COLUMNS)
    assert "ramps the lateral speed" in paths[4].read_text()  # the difference, stated
    assert 'value="ReferenceDriver"' in paths[4].read_text()  # the DBN's counterpart


def test_the_checker_catches_a_broken_reference(tmp_path):
    """The oracle can fail: a storyboard reference to an action that does not exist."""
    alks, _ = sample_cases(1, 0)
    path = ex.export(alks, "alks_cut_in", tmp_path)[0]
    path.write_text(path.read_text().replace('storyboardElementRef="CutInAction"',
                                             'storyboardElementRef="NoSuchAction"'))
    report = check(path)
    rule = "check_asam_xosc_reference_control_resolvable_storyboard_element_reference"
    assert report[rule][1] > 0


def test_export_bad_input_exits_2(tmp_path, capsys):
    cases = tmp_path / "c.csv"
    pd.DataFrame({"ego_kmh": [50.0]}).to_csv(cases, index=False)
    rc = cli.main(["export", "--cases", str(cases), "--scenario", "cut_in", "--out",
                   str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "missing column" in err[0]
    rc = cli.main(["export", "--cases", str(cases), "--scenario", "cut_out", "--out",
                   str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--scenario" in err[0]


@pytest.mark.slow
def test_100_exports_pass_asams_checker_and_read_back(tmp_path):
    alks, jrc = sample_cases(80, 20, seed=1)
    paths = ex.export(alks, "alks_cut_in", tmp_path / "alks")
    paths += ex.export(jrc, "cut_in", tmp_path / "jrc")
    assert len(paths) == 100
    bad = {p.name: r for p in paths if not clean(r := check(p))}
    assert not bad
    round_trip(paths[:80], alks, A.CASE_COLUMNS)
    round_trip(paths[80:], jrc, C.CASE_COLUMNS)


@pytest.mark.slow
def test_the_qc_openscenario_command(tmp_path):
    """The checker's own command line on an exported file: a result with no issues."""
    alks, _ = sample_cases(1, 0)
    path = ex.export(alks, "alks_cut_in", tmp_path)[0]
    config = qc_baselib.Configuration()
    config.set_config_param("InputFile", str(path))
    config.register_checker_bundle(constants.BUNDLE_NAME)
    config.set_checker_bundle_param(constants.BUNDLE_NAME, "resultFile",
                                    str(tmp_path / "result.xqar"))
    config.write_to_file(str(tmp_path / "config.xml"))
    exe = Path(sys.executable).with_name("qc_openscenario")
    subprocess.run([str(exe), "-c", str(tmp_path / "config.xml")], check=True,
                   capture_output=True, cwd=tmp_path, timeout=120)
    result = qc_baselib.Result()
    result.load_from_file(str(tmp_path / "result.xqar"))
    bundle = result.get_checker_bundle_result(constants.BUNDLE_NAME)
    assert len(bundle.checkers) >= 17
    assert all(c.status.name == "COMPLETED" and not c.issues for c in bundle.checkers)
