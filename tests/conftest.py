"""Shared fixtures: the reference outputs (tests/data, copied from JRC-FSM runs) and one sweep."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

import jaxcutin

DATA = Path(__file__).parent / "data"
# session fixtures that sweep whole grids: a test that uses one is in the slow tier
SLOW_FIXTURES = {"grid_results", "dbn_grid", "reproduced", "swept"}


def pytest_collection_modifyitems(config, items):
    """Tests on whole grids are ``slow`` (besides those marked so); ``-m 'not slow'`` is
    the fast tier a developer runs after every change."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
KEYS = ["model", "ego_kmh", "cut_in_kmh", "long_dist", "lat_vel"]
BASELINES = ["FSM", "RSS", "CC_human_driver", "Reg157"]


@pytest.fixture(autouse=True, scope="module")
def _release_compiled():
    """Drop each module's compiled programs when it ends: they are not shared across
    modules, and kept they add up (the suite's peak memory: 3.4 GB for the fast tier
    without this)."""
    yield
    import gc

    import jax

    from jaxcutin import engine, perception

    engine._COMPILED.clear()
    perception._LAST.clear()
    engine._TRUE.clear()
    jax.clear_caches()
    gc.collect()


@pytest.fixture(scope="session")
def reference() -> pd.DataFrame:
    """JRC-FSM's outcomes: the whole low grid and the 90/10 pair of the high grid."""
    low = pd.read_csv(DATA / "cut_in_low.csv.gz").assign(speed_range="low")
    high = pd.read_csv(DATA / "cut_in_high_90_10.csv.gz").assign(speed_range="high")
    return pd.concat([low, high], ignore_index=True)


@pytest.fixture(scope="session")
def reference_traces() -> pd.DataFrame:
    return pd.read_csv(DATA / "cut_in_traces.csv.gz")


@pytest.fixture(scope="session")
def paper_tables() -> pd.DataFrame:
    return jaxcutin.paper.tables()


@pytest.fixture(scope="session")
def grid_results() -> pd.DataFrame:
    """Both grids, the four baselines: one sweep for the whole session."""
    return jaxcutin.sweep(scenario="cut_in", speed_range="all", models=BASELINES)


@pytest.fixture(scope="session")
def dbn_grid() -> pd.DataFrame:
    """Both grids, the DBN (jrc protocol)."""
    return jaxcutin.sweep(scenario="cut_in", speed_range="all", models=["DBN"])


@pytest.fixture(scope="session")
def reproduced(tmp_path_factory):
    """One ``jaxcutin reproduce`` run for the session: its output folder."""
    from jaxcutin import reproduce

    out = tmp_path_factory.mktemp("reproduce")
    reproduce.reproduce(out, figure_worker=True)
    return out
