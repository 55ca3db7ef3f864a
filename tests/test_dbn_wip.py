"""The work-in-progress DBN model (not registered): what can already be pinned down."""

from __future__ import annotations

import dataclasses

import pandas as pd
import pytest

import jaxcutin
from jaxcutin import models
from jaxcutin.models import dbn

CASES = pd.DataFrame({
    "ego_kmh": [60, 30, 90, 130, 45.5], "cut_in_kmh": [10, 10, 10, 100, 12.3],
    "long_dist": [20, 9, 41, 5, 17.25], "lat_vel": [1.0, 0.5, 1.7, 1.2, 2.6],
})


@pytest.fixture()
def registered():
    models.register(dbn.MODEL)
    yield
    del models.REGISTRY["DBN"]


def test_not_registered_by_default():
    assert "DBN" not in models.REGISTRY


def test_without_lateral_evidence_it_is_cc_human_driver(registered):
    """A threshold above 1 switches LE off: the DBN's decision is then CC_human_driver's."""
    off = {"DBN": dataclasses.replace(dbn.DBNParams(), threshold=1.5)}
    ours = jaxcutin.sweep(models=["DBN"], cases=CASES, params=off)
    cc = jaxcutin.sweep(models=["CC_human_driver"], cases=CASES)
    cols = ["crash", "crash_type", "min_ttc", "first_unsafe_s", "peak_decel_mps2"]
    pd.testing.assert_frame_equal(ours[cols], cc[cols])


def test_lateral_evidence_brakes_earlier(registered):
    ours = jaxcutin.sweep(models=["DBN"], cases=CASES)
    cc = jaxcutin.sweep(models=["CC_human_driver"], cases=CASES)
    both = ours["first_unsafe_s"].notna() & cc["first_unsafe_s"].notna()
    assert both.any()
    assert (ours.loc[both, "first_unsafe_s"] <= cc.loc[both, "first_unsafe_s"]).all()
