"""Imperfect perception: exact when off, paired and reproducible draws, the noise and the
latency that were asked for, the DBN under noise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import api, engine, models, scenarios
from jaxcutin import perception as percep
from jaxcutin.perception import Perception

MODELS = ["FSM", "RSS", "CC_human_driver", "Reg157", "DBN"]
CASES = pd.DataFrame({
    "ego_kmh": [90.0, 60.0, 130.0, 40.0, 70.0, 110.0],
    "cut_in_kmh": [10.0, 30.0, 100.0, 20.0, 40.0, 10.0],
    "long_dist": [30.0, 12.0, 80.0, 5.0, 45.0, 100.0],
    "lat_vel": [0.5, 1.2, 0.3, 0.0, 1.7, 0.9],
})
NOISY = Perception(pos_sigma_m=0.2, speed_sigma_mps=0.3, latency_s=0.3, latency_mode="poisson")


def _bits_equal(a: pd.DataFrame, b: pd.DataFrame, cols) -> None:
    for c in cols:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":
            assert (x.view(np.int64) == y.view(np.int64)).all(), c
        else:
            assert (x == y).all(), c


@pytest.mark.slow
def test_all_zero_is_todays_sweep_bit_for_bit():
    base = jaxcutin.sweep(cases=CASES)
    zero = jaxcutin.sweep(cases=CASES, perception=Perception(), seed=9)
    assert (zero["draw"] == 0).all() and (zero["noise_pos_m"] == 0).all()
    _bits_equal(base, zero, base.columns)
    # a delay that rounds to 0 steps runs the layer, and is exact too
    short = jaxcutin.sweep(cases=CASES, perception=Perception(latency_s=0.04))
    _bits_equal(base, short, base.columns)


@pytest.mark.parametrize("scenario", [pytest.param("cut_in", marks=pytest.mark.slow),
                                      "cut_out", "car_following"])
def test_the_true_track_is_what_every_models_loop_observes(scenario):
    """The layer's premise: the scenario alone records the watched vehicle bit for bit as
    each model's own loop observes it (while the case runs): a perceived track of zero
    delay and no noise, read as absolute values, gives every outcome exactly."""
    scn = scenarios.get(scenario)
    frame = scn.case_frame(cases=CASES) if scenario == "cut_in" else \
        scn.case_frame("grid").sample(40, random_state=1).reset_index(drop=True)
    for name in api.scenario_models(scenario, None):
        m = models.get(name)
        cases, _ = scn.make_cases(frame, m, m.params_cls(), np.float64)
        static = scn.static(cases)
        # jitted, as the engine runs it (op by op, XLA rounds the lead-in sums otherwise)
        tracks, which = engine.jax.jit(engine.true_tracks, static_argnums=(0, 1))(
            scn, static, cases)
        true = []
        for i in range(4):  # the vehicle watched at each index (a select: signed zeros kept)
            v = np.asarray(tracks[0][i])
            for j in range(1, len(tracks)):
                v = np.where(np.asarray(which) == j, np.asarray(tracks[j][i]), v)
            true.append(v)
        n_lead = engine.initial_carry(scn, m, static, m.params_cls(),
                                      engine.jax.tree.map(lambda x: x[0], cases))[1]
        zero = np.zeros(true[0].shape, np.int32)
        q = percep.Sample(tuple(t[:n_lead] for t in true), tuple(t[n_lead:] for t in true),
                          zero[:n_lead], zero[n_lead:])
        exact = engine.prepare(scn, m, cases, trace=True)()
        seen = engine.prepare(scn, m, cases, trace=True, perception=q)()
        for k in exact[0]:
            a, b = np.asarray(exact[0][k]), np.asarray(seen[0][k])
            assert a.tobytes() == b.tobytes(), (name, k)
        rows = seen[1]
        act = np.asarray(rows["active"])
        for c in percep.CHANNELS:
            got, want = np.asarray(rows[f"perceived_{c}"]), np.asarray(rows[c])
            assert (got[act].view(np.int64) == want[act].view(np.int64)).all(), (name, c)


def _trace(model, perception=NOISY, seed=3, draw=0, cases=CASES.iloc[:1], **kw):
    return api.traces(model, cases, perception=perception, seed=seed, draw=draw, **kw)[0]


def test_every_model_sees_the_same_perceived_trajectory_and_reruns_are_identical():
    cols = [*percep.PERCEIVED, "latency_steps"]
    first = _trace("FSM")
    for m in MODELS[1:]:
        t = _trace(m)
        valid = t["step"] < len(first)
        _bits_equal(first, t[valid], cols)
    _bits_equal(first, _trace("FSM"), cols)  # a rerun
    other = _trace("FSM", seed=4)
    assert not np.allclose(other["perceived_cut_y_m"], first["perceived_cut_y_m"])
    draw1 = _trace("FSM", draw=1)
    assert not np.allclose(draw1["perceived_cut_y_m"], first["perceived_cut_y_m"])


@pytest.mark.slow
def test_a_cases_noise_is_its_own_whatever_its_row_or_batch():
    """The same case in another row, among other cases, or in a batch whose scan is longer
    (a larger lateral speed lengthens the lead-in) perceives the same."""
    alone = _trace("CC_human_driver", cases=CASES.iloc[[1]])
    moved = CASES.iloc[[5, 3, 1]].reset_index(drop=True)
    longer = pd.concat([moved, pd.DataFrame({"ego_kmh": [80.0], "cut_in_kmh": [10.0],
                                             "long_dist": [20.0], "lat_vel": [6.0]})],
                       ignore_index=True)
    for frame in (moved, longer):
        t = api.traces("CC_human_driver", frame, perception=NOISY, seed=3)[0]
        t = t[t["case"] == 2].reset_index(drop=True)
        _bits_equal(alone, t, [*percep.PERCEIVED, "latency_steps", "ego_v_mps"])
    swept = jaxcutin.sweep(models="CC_human_driver,DBN", cases=moved, perception=NOISY, seed=3)
    single = jaxcutin.sweep(models="CC_human_driver,DBN", cases=CASES.iloc[[1]],
                            perception=NOISY, seed=3)
    got = swept[swept["lat_vel"] == 1.2].reset_index(drop=True)
    _bits_equal(single, got, ["crash", "min_ttc", "peak_decel_mps2", "le_restarts"])


def test_the_unrolled_hash_is_jaxs_threefry2x32_bit_for_bit():
    """:func:`perception.threefry2x32` against the primitive under ``jax.random`` (the
    oracle) on random words and on the edges of uint32, jitted and eager, in a batch of
    a multiple of the vector width and one that is not."""
    import jax
    from jax.extend.random import threefry2x32_p

    rng = np.random.default_rng(11)
    edge = np.array([0, 1, 2**31 - 1, 2**31, 2**32 - 2, 2**32 - 1], np.uint32)
    for n in (4096, 37):
        words = rng.integers(0, 2**32, (4, n), dtype=np.uint32)
        # every pairing of edge values in the key words, and (ordered otherwise) in the
        # counter words
        for i, e in enumerate((edge, edge, edge[::-1], edge[::-1])):
            words[i, :edge.size ** 2] = (np.repeat(e, edge.size) if i in (1, 2)
                                         else np.tile(e, edge.size))
        want = threefry2x32_p.bind(*map(jax.numpy.asarray, words))
        for fn in (percep.threefry2x32, jax.jit(percep.threefry2x32)):
            got = fn(*map(jax.numpy.asarray, words))
            for g, w in zip(got, want, strict=True):
                assert g.dtype == np.uint32
                np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert not np.array_equal(np.asarray(got[0]), words[2])  # it hashed something


@pytest.mark.slow
def test_the_noise_has_the_asked_spread():
    p = Perception(pos_sigma_m=0.3, speed_sigma_mps=0.5)
    t = _trace("CC_human_driver", perception=p, protocol="full")
    for c, sigma in (("cut_x_m", 0.3), ("cut_y_m", 0.3), ("cut_vy_mps", 0.5),
                     ("cut_vx_mps", 0.5)):
        err = t[f"perceived_{c}"] - t[c]
        assert abs(err.std() / sigma - 1) < 0.15, c
        assert abs(err.mean()) < 0.2 * sigma, c
    lat_only = Perception(lat_pos_sigma_m=0.2)
    t = _trace("CC_human_driver", perception=lat_only, protocol="full")
    assert (t["perceived_cut_x_m"] == t["cut_x_m"]).all()  # a quiet channel stays exact
    assert abs((t["perceived_cut_y_m"] - t["cut_y_m"]).std() / 0.2 - 1) < 0.15


@pytest.mark.parametrize("latency_s, d", [(0.3, 3), (0.25, 3), (0.05, 1), (0.04, 0)])
def test_constant_latency_reads_the_truth_d_steps_back(latency_s, d):
    t = _trace("CC_human_driver", perception=Perception(latency_s=latency_s), protocol="full")
    # rounded half up to whole steps; the delay applied: less in the first d steps
    assert (t["latency_steps"] == np.minimum(t["step"], d)).all()
    for c in ("cut_x_m", "cut_y_m", "cut_vy_mps"):
        src = np.maximum(np.arange(len(t)) - d, 0)
        assert (t[f"perceived_{c}"].to_numpy() == t[c].to_numpy()[src]).all(), c


def test_latency_is_rounded_half_up_and_says_what_it_became():
    """Constant latency in whole steps, half up (Python's round made 0.05 s no delay and
    0.15 and 0.25 s both 2 steps); a level that is not whole steps says what it became;
    robustness levels that collapse onto the same steps are warned of."""
    from jaxcutin import perception as percep
    from jaxcutin import robustness as rob

    got = {v: percep.latency_steps(v) for v in (0.0, 0.04, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3,
                                                0.35, 0.45, 0.7, 1.25)}
    assert got == {0.0: 0, 0.04: 0, 0.05: 1, 0.1: 1, 0.15: 2, 0.2: 2, 0.25: 3, 0.3: 3,
                   0.35: 4, 0.45: 5, 0.7: 7, 1.25: 13}
    assert percep.max_delay(Perception(latency_s=0.05), 10.0) == 1
    assert Perception(latency_s=0.25).columns()["latency_delay_steps"] == 3.0
    assert Perception(latency_s=0.25, latency_mode="poisson").steps() == pytest.approx(2.5)
    assert percep.latency_note(Perception(latency_s=0.3)) is None
    assert percep.latency_note(Perception(latency_s=0.3, latency_mode="poisson")) is None
    note = percep.latency_note(Perception(latency_s=0.05))
    assert note.startswith("latency 0.05 s is 0.5 steps at 10 Hz: it runs as 1 step (0.1 s")
    assert rob.latency_notes("latency", [0.1, 0.2, 0.3]) == []
    notes = rob.latency_notes("latency", [0.1, 0.15, 0.2, 0.3])
    assert notes[0].startswith("latency 0.15 s is 1.5 steps") and len(notes) == 2
    assert notes[1].startswith("warning: latency levels 0.15, 0.2 s all run as 2 steps")
    assert rob.latency_notes("latency", [0.1, 0.15], "poisson") == []


def test_poisson_latency_has_the_asked_mean():
    t = _trace("CC_human_driver", perception=Perception(latency_s=0.4, latency_mode="poisson"),
               protocol="full", cases=CASES)
    lat = t.loc[t["step"] >= 20, "latency_steps"]  # past the first steps (k - d < 0)
    assert abs(lat.mean() - 4.0) < 0.25 and abs(lat.var() - 4.0) < 0.8
    fixed = _trace("CC_human_driver", perception=Perception(0, 0, 0.4, "fixed_poisson"),
                   cases=CASES, protocol="full")
    per_case = fixed[fixed["step"] >= 20].groupby("case")["latency_steps"]
    assert (per_case.nunique() == 1).all() and per_case.first().nunique() > 1


@pytest.mark.slow
def test_float32_runs_see_the_same_noise():
    a = _trace("CC_human_driver", perception=Perception(0.2, 0.2))
    b = _trace("CC_human_driver", perception=Perception(0.2, 0.2), dtype="float32")
    n = min(len(a), len(b))
    err64 = (a["perceived_cut_y_m"] - a["cut_y_m"])[:n]
    err32 = (b["perceived_cut_y_m"] - b["cut_y_m"])[:n]
    np.testing.assert_allclose(err32, err64, atol=1e-5)


@pytest.mark.slow
def test_the_dbn_under_noise_counts_its_restarts_and_never_gives_nan():
    res = jaxcutin.sweep(models="DBN", cases=CASES, perception=NOISY, draws=2)
    assert (res["le_restarts"] >= 0).all() and res["le_restarts"].sum() > 0
    quiet = jaxcutin.sweep(models="DBN", cases=CASES, perception=Perception())
    assert quiet["le_restarts"].sum() < res.groupby("draw")["le_restarts"].sum().min()
    t = _trace("DBN")
    assert t["p_le"].notna().all() and t["p_le"].between(0, 1).all()
    wide = dataclasses.replace(models.get("DBN").params_cls(), dy0_sigma_m=0.2,
                               v_sigma_mps=0.3)
    matched = jaxcutin.sweep(models="DBN", cases=CASES, perception=NOISY, draws=2,
                             params={"DBN": wide})
    assert matched["le_restarts"].sum() < res["le_restarts"].sum()


@pytest.mark.slow
def test_the_lane_scenarios_take_perception_too():
    for scenario in ("cut_out", "car_following"):
        scn = scenarios.get(scenario)
        frame = scn.case_frame("grid").iloc[::25].reset_index(drop=True)
        res = jaxcutin.sweep(scenario=scenario, models="FSM", cases=frame, perception=NOISY)
        base = jaxcutin.sweep(scenario=scenario, models="FSM", cases=frame)
        assert len(res) == len(base) and (res["pfs"] != base["pfs"]).any(), scenario
        steps = api.traces("FSM", frame.iloc[:2], scenario=scenario, perception=NOISY)[0]
        err = steps["perceived_cut_x_m"] - steps["cut_x_m"]
        assert err.abs().max() > 0.1 and steps["latency_steps"].max() > 0, scenario


def test_cut_out_latency_delays_the_vehicle_watched_now():
    """JRC-FSM's fork perceives the vehicle its loop watches at k (the car moving out once
    it has crashed into the stopped one, else the stopped car) as that vehicle was at
    k - d: after the front crash, the crashed car's own earlier (moving) state."""
    case = pd.DataFrame({"velocity": [50.0], "front_distance": [2.0],
                         "lateral_velocities": [-0.1]})
    d = 5
    t = api.traces("FSM", case, scenario="cut_out", perception=Perception(latency_s=0.5))[0]
    exact = api.traces("FSM", case, scenario="cut_out")[0]
    crashed = np.flatnonzero(t["crash_front_after"].to_numpy())
    j = int(crashed[0])  # the first index watching the crashed car
    ahead = exact["ahead_x_m"].to_numpy()  # the car moving out, index by index
    for k in range(j, j + d + 2):
        want = ahead[max(k - d, 0)] if t["crash_front_after"].iloc[k] else None
        if want is not None:
            assert t["perceived_cut_x_m"].iloc[k] == want, k


@pytest.mark.parametrize("kw, msg", [
    (dict(perception=Perception(pos_sigma_m=-0.1)), "pos_sigma_m must be in [0, 100]"),
    (dict(perception=Perception(latency_s=-1)), "latency_s must be in [0, 10]"),
    (dict(perception=Perception(latency_mode="sometimes")), "latency_mode must be one of"),
    (dict(perception=Perception(0.1), draws=0), "draws must be an integer in [1, 100000]"),
    (dict(perception=Perception(0.1), seed=1.5), "seed must be an integer"),
    (dict(draws=3), "draws > 1 needs perception"),
    (dict(perception=Perception(latency_s=0.3), draws=3), "draws > 1 needs perception"),
    (dict(perception={"noise_pos_m": 0.1}), "perception has unknown field"),
])
def test_bad_perception_settings_are_refused(kw, msg):
    with pytest.raises(ValueError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        jaxcutin.sweep(cases=CASES, **kw)


@pytest.fixture(autouse=True)
def released():
    """Compiled programs and samples dropped before and after each test (the perception
    paths of five models and three scenarios: kept, they add up to the suite's peak
    memory, 2.5 GB for this module against 1.3 GB for its largest test)."""
    import gc

    def release():
        engine._COMPILED.clear()
        api.release_samples()
        engine.jax.clear_caches()
        gc.collect()

    release()
    yield
    release()


@pytest.mark.slow
def test_the_perception_path_is_exact_on_the_grids_for_every_model():
    """All five models: a perceived track equal to the truth (zero delay, no noise, read
    as absolute values through the layer) gives every outcome bit for bit (both grids;
    the DBN, whose per-case filters hold the most memory, on the low grid); and an
    all-zero Perception is today's sweep on both grids."""
    scn = scenarios.get("cut_in")
    for name in MODELS:
        m = models.get(name)
        frame = scn.case_frame("low" if name == "DBN" else "all")
        cases, _ = scn.make_cases(frame, m, m.params_cls(), np.float64)
        static = scn.static(cases)
        tracks, _ = engine.jax.jit(engine.true_tracks, static_argnums=(0, 1))(
            scn, static, cases)
        true = tracks[0]  # cut-in: one vehicle
        n_lead = static + 1
        zero = np.zeros(true[0].shape, np.int32)
        q = percep.Sample(tuple(t[:n_lead] for t in true), tuple(t[n_lead:] for t in true),
                          zero[:n_lead], zero[n_lead:])
        exact = engine.prepare(scn, m, cases)()
        seen = engine.prepare(scn, m, cases, perception=q)()
        for k in exact:
            assert np.asarray(exact[k]).tobytes() == np.asarray(seen[k]).tobytes(), (name, k)
        del tracks, true, q, exact, seen
        engine._COMPILED.clear()
    base = jaxcutin.sweep(models=MODELS)
    zero = jaxcutin.sweep(models=MODELS, perception=Perception())
    _bits_equal(base, zero, base.columns)


@pytest.mark.slow
def test_a_sweep_without_the_measures_drops_their_columns_and_keeps_every_other_bit():
    """What ``robustness`` runs: perception draws of the crash-only scenario."""
    kw = dict(models="CC_human_driver,DBN", cases=CASES, perception=NOISY, draws=2, seed=4)
    full = jaxcutin.sweep(**kw)
    lean = jaxcutin.sweep(**kw, measures=False)
    dropped = list(scenarios.get("cut_in").measure_columns)
    assert set(dropped) <= set(full.columns) and not set(dropped) & set(lean.columns)
    assert list(lean.columns) == [c for c in full.columns if c not in dropped]
    assert full["crash"].any() and not full["crash"].all()
    _bits_equal(full, lean, [c for c in lean.columns if c not in ("model", "speed_range")])
    assert (full["model"] == lean["model"]).all()


@pytest.mark.slow
def test_sweeps_with_noise_and_draws_are_each_protocols_sweep():
    """``sweeps`` under perception, two draws, the protocols in the other order: FSM runs
    once, CC_human_driver and the DBN under each; every frame is that protocol's sweep."""
    kw = dict(models="FSM,CC_human_driver,DBN", cases=CASES, perception=NOISY, draws=2, seed=4)
    lines = []
    got = jaxcutin.sweeps(**kw, protocols=("full", "jrc"), progress=lines.append)
    assert list(got) == ["full", "jrc"]
    for protocol, frame in got.items():
        pd.testing.assert_frame_equal(frame, jaxcutin.sweep(**kw, protocol=protocol),
                                      check_exact=True)
    assert sum("FSM (draw" in x and "is protocol full's run" in x for x in lines) == 2
    assert got["jrc"]["ended_early"].any()  # CC_human_driver ended cases: jrc differs


@pytest.mark.parametrize("kw, msg", [
    (dict(measures="no"), "measures must be True or False"),
    (dict(scenario="cut_out", models="FSM", measures=False), "folds no crash severity"),
])
def test_a_sweep_refuses_measures_it_cannot_leave_out(kw, msg):
    with pytest.raises(ValueError, match=msg):
        jaxcutin.sweep(**{"cases": None, **kw})


@pytest.mark.parametrize("scenario, p", [
    ("cut_in", NOISY), ("cut_in", Perception(pos_sigma_m=0.1, speed_sigma_mps=0.2)),
    ("cut_out", Perception(pos_sigma_m=0.1, speed_sigma_mps=0.2)),  # no lead-in phase
])
def test_a_sample_made_for_the_padded_batch_is_the_padded_sample(scenario, p):
    """What api.prepare asks for: a draw made for the batch the models run (the cases
    padded with the first one) is each case's own sample, padded with the first case's.
    130 cases: generated for 192 columns alone, for 256 padded."""
    scn = scenarios.get(scenario)
    frame = scn.case_frame("grid" if scenario == "cut_out" else "all").sample(
        130, random_state=2).reset_index(drop=True)
    m = models.get("CC_human_driver")
    cases, _ = scn.make_cases(frame, m, m.params_cls(), np.float64)
    values = frame[list(scn.case_columns)].to_numpy(np.float64)
    n, n_pad = len(frame), engine.padded_size(len(frame))
    assert n_pad == 256
    alone = engine.perceive(scn, cases, p, 3, 1, values)
    padded = engine.perceive(scn, cases, p, 3, 1, values, n_pad)
    for a, b in zip(engine.jax.tree.leaves(alone), engine.jax.tree.leaves(padded), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape[1] == n and b.shape[1] == n_pad
        assert a.tobytes() == np.ascontiguousarray(b[:, :n]).tobytes()
        assert (b[:, n:] == b[:, :1]).all()
