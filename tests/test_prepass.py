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
    _, rows = jax.jit(jax.vmap(partial(engine.simulate_case, CUT_IN, DBN, static, True)))(
        params, cases)
    track = jax.jit(jax.vmap(lambda c: CUT_IN.lateral_track(c, static)))(cases)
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


def _alike_readings(n=1024, distinct=40, seed=4, dtype=np.float64):
    """Monte Carlo-like cases: every lateral speed differs (by a little: 1e-9 m/s, or a
    ten-thousandth in float32), but they come from ``distinct`` speeds, so most cases'
    binned readings repeat."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.05, 2.5, distinct)[rng.integers(0, distinct, n)]
    lat = (base * (1 + rng.uniform(0, 1e-4, n)) if dtype == np.float32
           else base + rng.uniform(0, 1e-9, n))
    df = pd.DataFrame({"ego_kmh": rng.uniform(20, 140, n), "long_dist": rng.uniform(1, 80, n),
                       "lat_vel": lat})
    df["cut_in_kmh"] = df["ego_kmh"] * rng.uniform(0.1, 0.9, n)
    return _leaves(df, dtype)


@pytest.mark.parametrize("slices, dtype", [
    (0, np.float64), pytest.param(3, np.float32, marks=pytest.mark.slow)])
def test_prepass_shared_by_readings_equals_one_per_case(slices, dtype, monkeypatch):
    """Cases whose tracks all differ but whose readings repeat share the filter (one per
    distinct reading sequence): every output bit for bit what each case's own gives."""
    cases = _alike_readings(dtype=dtype)
    params = dataclasses.replace(DBN.params_cls(), slices=slices)
    p = engine.broadcast_params(params, cases.n, dtype)
    static = CUT_IN.static(cases)
    assert len(engine.share_tracks(CUT_IN, DBN, p, cases)[0]) > cases.n / 2
    first, index = engine.share_readings(CUT_IN, DBN, static, p, cases)
    assert 10 <= len(first) <= 256
    monkeypatch.setattr(engine, "_COMPILED", engine._Programs())  # this test's programs only
    shared = engine.prepare(CUT_IN, DBN, cases, params)()
    assert [k[5] for k in engine._COMPILED] == [256]  # 256 representatives, not 1,024 cases
    alone = engine.prepare(CUT_IN, DBN, cases, params, share=False)()
    assert shared.keys() == alone.keys()
    for k in shared:
        assert np.asarray(shared[k]).tobytes() == np.asarray(alone[k]).tobytes(), k
    # the pre-pass itself, representatives shuffled across the batch's lanes
    pre = jax.jit(lambda p, c: engine.prepasses(CUT_IN, DBN, static, p, c))
    full = pre(p, cases)
    rep = np.random.default_rng(0).permutation(np.resize(first, 256))
    got = pre(*(jax.tree.map(lambda x: np.asarray(x)[rep], t) for t in (p, cases)))
    where = {int(r): j for j, r in enumerate(rep)}
    at = np.array([where[int(first[i])] for i in index])
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(got), strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b)[at].tobytes()


def test_share_readings_groups_cases_by_equal_readings_and_parameters(monkeypatch):
    cases = _alike_readings(n=600)
    static = CUT_IN.static(cases)
    p = engine.broadcast_params(DBN.params_cls(), cases.n)
    keys = np.asarray(jax.vmap(lambda c: dbn.prepass_key(
        DBN.params_cls(), CUT_IN.lateral_track(c, static)))(cases))
    first, index = engine.share_readings(CUT_IN, DBN, static, p, cases)
    assert (keys[first][index] == keys).all()
    assert len({keys[i].tobytes() for i in first}) == len(first) < 60
    # a parameter that differs per case splits the groups
    half = dataclasses.replace(p, s_v=np.where(np.arange(cases.n) % 2, 0.062, 0.07))
    first2, _ = engine.share_readings(CUT_IN, DBN, static, half, cases)
    assert len(first) < len(first2) <= 2 * len(first)
    # colliding hashes (here: all alike) cost an exact search, not a wrong group
    real = engine._readings

    def colliding(*args):
        k, h = real(*args)
        return k, h * 0

    monkeypatch.setattr(engine, "_readings", colliding)
    first3, index3 = engine.share_readings(CUT_IN, DBN, static, p, cases)
    assert (keys[first3][index3] == keys).all() and len(first3) == len(first)


def test_readings_reuse_a_compiled_program_with_room(monkeypatch):
    monkeypatch.setattr(engine, "_COMPILED", engine._Programs())

    def key_of(n):
        return ("scn", "model", "static", False, 4096, n, "float64")

    assert engine._readings_bucket(100, 4096, key_of) == 256  # two pre-pass chunks at least
    assert engine._readings_bucket(300, 4096, key_of) == 384  # a quarter more, whole chunks
    assert engine._readings_bucket(1900, 4096, key_of) == 2048  # at most half the cases
    assert engine._readings_bucket(1500, 2048, key_of) == 0  # would not halve the work
    engine._COMPILED[key_of(1024)] = object()
    engine._COMPILED[("other", "model", "static", False, 4096, 512, "float64")] = object()
    assert engine._readings_bucket(600, 4096, key_of) == 1024  # one program per run
    assert engine._readings_bucket(1000, 4096, key_of) == 1024
    assert engine._readings_bucket(100, 4096, key_of) == 256  # not four times the room
    assert engine._readings_bucket(1500, 4096, key_of) == 1920
    with pytest.raises(ValueError, match="share must be"):
        engine.plan_sharing(CUT_IN, DBN, None, None, None, share="tracks")


def test_tracks_shared_first_readings_where_asked():
    """Few lateral speeds: shared by track (the grids' way); ``share="readings"`` (rare
    events) shares by readings only, in whole pre-pass chunks, as per case."""
    rng = np.random.default_rng(7)
    frame = pd.DataFrame({"ego_kmh": rng.uniform(20, 140, 1024),
                          "long_dist": rng.uniform(1, 80, 1024),
                          "lat_vel": rng.choice(np.linspace(0.1, 2.5, 18), 1024)})
    frame["cut_in_kmh"] = frame["ego_kmh"] * 0.5
    cases = _leaves(frame)
    static = CUT_IN.static(cases)
    p = engine.broadcast_params(DBN.params_cls(), cases.n)
    first, index, n = engine.plan_sharing(CUT_IN, DBN, static, p, cases)
    assert (len(first), n) == (18, 32)
    lat = frame["lat_vel"].to_numpy()
    assert (lat[first][index] == lat).all()
    first, index, n = engine.plan_sharing(CUT_IN, DBN, static, p, cases, share="readings")
    assert 1 < len(first) <= 18 and n == 256
    small = jax.tree.map(lambda x: x[:256], (p, cases))  # under two chunks' worth of room
    assert engine.plan_sharing(CUT_IN, DBN, static, *small, share="readings")[2] == 0
