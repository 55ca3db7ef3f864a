"""A model from another package: examples/plugin-model (TTC3) through the entry point."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

import jaxcutin
from jaxcutin.models import cc_human_driver

# a pip install of the example (about 8 s) and a jaxcutin process per test: slow tier (the
# fast tier registers a model in-process, test_house's sixth, and test_engine_cache checks
# that a plugin's program is traced, not exported)
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "examples" / "plugin-model"


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    """The example plugin pip-installed into a folder of its own (not this venv), from a
    copy: setuptools builds in the source tree (build/, src/*.egg-info), and those stay out
    of this one."""
    import shutil

    site = tmp_path_factory.mktemp("plugin-site")
    src = tmp_path_factory.mktemp("plugin-src") / "plugin-model"
    shutil.copytree(PLUGIN, src, ignore=shutil.ignore_patterns("build", "*.egg-info",
                                                               "__pycache__"))
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-compile",
           "--target", str(site), str(src)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert list(site.glob("jaxcutin_example_model-*.dist-info"))
    assert not (PLUGIN / "build").exists() and not list(PLUGIN.rglob("*.egg-info"))
    return site


def _jaxcutin(site: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    return subprocess.run([sys.executable, "-m", "jaxcutin", *args], env=env,
                          capture_output=True, text=True, timeout=600)


def test_plugin_model_sweeps_beside_a_builtin(plugin_site, tmp_path):
    out = tmp_path / "out"
    r = _jaxcutin(plugin_site, "sweep", "--range", "low", "--models", "TTC3,CC_human_driver",
                  "--out", str(out))
    assert r.returncode == 0, r.stderr
    files = sorted(p.name for p in (out / "cut_in_low_speed").glob("TTC3_*.csv"))
    assert len(files) == 15 and "TTC3_60_10.csv" in files  # every low-grid pair
    res = pd.read_csv(out / "cut_in_results.csv")
    ttc3 = res[res["model"] == "TTC3"].reset_index(drop=True)
    # TTC3 is CC_human_driver with a 3 s critical TTC: the same numbers as CC with that
    # parameter through the API, case for case
    cc3 = jaxcutin.sweep(speed_range="low", models=["CC_human_driver"],
                         params={"CC_human_driver": cc_human_driver.CCParams(critical_ttc_s=3.0)})
    assert (ttc3["crash"].to_numpy() == cc3["crash"].to_numpy()).all()
    pd.testing.assert_series_equal(ttc3["min_ttc"], cc3["min_ttc"], check_names=False)
    cc2 = res[res["model"] == "CC_human_driver"].reset_index(drop=True)
    # and not CC_human_driver's own: with 3 s it reacts in cases that 2 s ends unbraked
    assert (ttc3["first_unsafe_s"].notna() & cc2["first_unsafe_s"].isna()).sum() > 100


def test_plugin_model_without_a_scenario_is_refused(plugin_site, tmp_path):
    r = _jaxcutin(plugin_site, "sweep", "--scenario", "cut_out", "--models", "TTC3",
                  "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "TTC3 has no cut_out check" in lines[0]
    assert not (tmp_path / "o").exists()
