"""A model's open-loop pre-pass (the DBN's filter): what it reads, when it is shared."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import engine
from jaxcutin.lateral_evidence import le_network as le
from jaxcutin.models import dbn

CUT_IN = jaxcutin.scenarios.get("cut_in")
DBN = jaxcutin.models.get("DBN")


def _cases(n=40, seed=3):
    rng = np.random.default_rng(seed)
    df = pd.DataFrame({"ego_kmh": rng.uniform(20, 140, n), "long_dist": rng.uniform(1, 80, n),
                       "lat_vel": rng.choice([0.0, 0.3, 1.1, 2.7], n)})
    df["cut_in_kmh"] = df["ego_kmh"] * rng.uniform(0.1, 0.9, n)
    df.loc[:4, "lat_vel"] = rng.uniform(0, 3, 5)  # a few distinct ones
    return df


def _leaves(df, dtype=np.float64):
    frame = CUT_IN.case_frame(cases=df)
    cases, _ = CUT_IN.make_cases(frame, DBN, DBN.params_cls(), dtype)
    return cases


def test_lateral_track_is_what_the_model_observes_bit_for_bit():
    cases = _leaves(_cases())
    static = CUT_IN.static(cases)
    params = engine.broadcast_params(DBN.params_cls(), cases.n)
    _, rows = jax.vmap(partial(engine.simulate_case, CUT_IN, DBN, static, True))(params, cases)
    track = jax.vmap(lambda c: CUT_IN.lateral_track(c, static))(cases)
    valid = np.asarray(rows["valid"])
    assert valid.sum() > 100 * cases.n
    for got, want in ((track.y_m, rows["cut_y_m"]), (track.vy_mps, rows["cut_vy_mps"])):
        got, want = np.asarray(got)[valid], np.asarray(want)[valid]
        assert (got.view(np.int64) == want.view(np.int64)).all()


@pytest.mark.parametrize("slices, dtype", [(0, np.float64), (3, np.float32)])
def test_shared_prepass_equals_one_per_case(slices, dtype):
    cases = _leaves(_cases(), dtype)
    params = dataclasses.replace(DBN.params_cls(), threshold=0.2, slices=slices)
    for protocol_ok in (True, False):
        c = dataclasses.replace(cases, stop_ok=np.full(cases.n, protocol_ok))
        shared = engine.prepare(CUT_IN, DBN, c, params, share=True)()
        alone = engine.prepare(CUT_IN, DBN, c, params, share=False)()
        assert shared.keys() == alone.keys()
        for k in shared:
            a, b = np.asarray(shared[k]), np.asarray(alone[k])
            assert a.tobytes() == b.tobytes(), k


def test_grid_cases_share_one_prepass_per_lateral_speed():
    frame = CUT_IN.case_frame("all")
    cases, _ = CUT_IN.make_cases(frame, DBN, DBN.params_cls(), np.float64)
    params = engine.broadcast_params(DBN.params_cls(), cases.n)
    first, index = engine.share_tracks(CUT_IN, DBN, params, cases)
    assert len(first) == frame["lat_vel"].nunique() == 18
    lat = frame["lat_vel"].to_numpy()
    assert (lat[first][index] == lat).all()
    # a parameter that differs per case splits the groups
    params = dataclasses.replace(params, threshold=np.where(lat > 1, 0.1, 0.2))
    assert len(engine.share_tracks(CUT_IN, DBN, params, cases)[0]) == 18
    params = dataclasses.replace(params, threshold=np.arange(cases.n) // 18 % 2 * 0.1 + 0.05)
    assert len(engine.share_tracks(CUT_IN, DBN, params, cases)[0]) == 36


def test_prepass_is_the_dense_filter_on_the_track():
    cases = _leaves(_cases(12))
    static = CUT_IN.static(cases)
    p = DBN.params_cls()
    track = jax.vmap(lambda c: CUT_IN.lateral_track(c, static))(cases)
    got = np.asarray(jax.vmap(lambda t: dbn.prepass(p, t).p_le)(track))
    e_d, e_v = dbn.evidence(p, track.y_m, track.width_m, track.vy_mps)
    c, _ = dbn.network(p)
    dense = np.asarray(jax.vmap(lambda d, v: le.filter_sequence(c, d, v)[1])(e_d, e_v))
    np.testing.assert_allclose(got, dense, rtol=0, atol=1e-12)
    assert got.std() > 0.05  # P(LE) moves over the cut-ins


def test_a_prepass_needs_a_lateral_track():
    cc = jaxcutin.models.get("CC_human_driver")
    reader = dataclasses.replace(cc, name="LateralReader", prepass=lambda p, t: t.y_m)
    lane = jaxcutin.scenarios.get("cut_out")
    assert "lateral track" in lane.supports(reader)
    assert CUT_IN.supports(reader) is None
