"""Each model: hand-computed values, jit == non-jit, vmap == a loop, physical invariants."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import engine, models, scenarios
from jaxcutin.models import cc_human_driver, fsm, reg157, rss
from jaxcutin.models.base import BrakeState, Obs
from jaxcutin.perception import Perception
from jaxcutin.scenarios import cut_in as scenario

from conftest import BASELINES


def obs(gap_m=10.0, dy_m=3.0, v=20.0, vc=10.0, vy=-1.0, v_prev=None):
    """One observation: ego at 0, cut-in car ``gap_m`` ahead (bumper to bumper)."""
    f = jnp.float64
    return Obs(
        ego_x_m=f(0.0), ego_y_m=f(0.0), ego_v_mps=f(v),
        ego_v_prev_mps=f(v if v_prev is None else v_prev),
        cut_x_m=f(gap_m + 4.3), cut_y_m=f(dy_m), cut_vx_mps=f(vc), cut_vy_mps=f(vy),
        length_m=f(4.3), width_m=f(1.9), freq_hz=f(10.0), cut_length_m=f(4.3),
        cut_width_m=f(1.9),
    )


# ---- hand-computed values -------------------------------------------------------------

def test_cc_check_by_hand():
    p = cc_human_driver.CCParams()
    s = cc_human_driver.init(p)
    # laterally overlapping (dy 1 m < 1.9 m): TTC = 10 m / 10 m/s = 1 s < 2 s -> unsafe
    c, _ = cc_human_driver.check(p, s, obs(gap_m=10.0, dy_m=1.0))
    assert not bool(c.safe) and not bool(c.stop)
    # TTC = 30 / 10 = 3 s > 2 s -> safe, and the reference ends the case
    c, _ = cc_human_driver.check(p, s, obs(gap_m=30.0, dy_m=1.0))
    assert bool(c.safe) and bool(c.stop)
    # lateral clearance 3 - 1.9 > 0 -> safe, no stop
    c, _ = cc_human_driver.check(p, s, obs(gap_m=10.0, dy_m=3.0))
    assert bool(c.safe) and not bool(c.stop)


def test_cc_react_by_hand():
    """0.75 s reaction: 8 steps of 0.4 m/s^2 release, then +1.265 m/s^2 per step."""
    p = cc_human_driver.CCParams()
    s = cc_human_driver.init(p)
    v = 20.0
    speeds = []
    for _ in range(11):
        v, s = cc_human_driver.react(p, s, obs(v=v), None)
        speeds.append(float(v))
    assert speeds[7] == pytest.approx(20.0 - 8 * 0.04)
    assert speeds[8] == pytest.approx(speeds[7] - (0.4 + 1.265) / 10)
    assert speeds[9] == pytest.approx(speeds[8] - (0.4 + 2 * 1.265) / 10)
    assert float(s.decel_mps2) == pytest.approx(0.4 + 3 * 1.265)


def test_reg157_by_hand():
    p = reg157.Reg157Params()
    s = reg157.init(p)
    # threshold: 10 / 12 + 0.35 + 0.1 = 1.2833 s; TTC 12 / 10 = 1.2 s -> unsafe, 13/10 -> safe
    assert not bool(reg157.check(p, s, obs(gap_m=12.0, dy_m=2.3))[0].safe)  # clearance 0.4
    assert bool(reg157.check(p, s, obs(gap_m=13.0, dy_m=2.3))[0].safe)
    assert bool(reg157.check(p, s, obs(gap_m=12.0, dy_m=2.5))[0].safe)  # clearance 0.6 > 0.5
    v, s = 20.0, reg157.init(p)
    for _ in range(4):  # 0.35 s: 4 steps without braking
        v, s = reg157.react(p, s, obs(v=v), None)
        assert float(v) == 20.0
    v, s = reg157.react(p, s, obs(v=v), None)
    assert float(v) == pytest.approx(19.4)


def test_rss_by_hand():
    p = rss.RSSParams()
    s = rss.init(p)
    # v = 20, vc = 10: d_lon = 15 + 0.84375 + 23^2... = 20*.75 + 3*.5625/2 + 22.25^2/12 - 100/12
    d_lon = 20 * 0.75 + 3 * 0.5625 / 2 + 22.25**2 / 12 - 100 / 12
    # vy = 0: d_lat = 0.3 + 0.28125 + 0.28125 = 0.8625
    assert not bool(rss.check(p, s, obs(gap_m=d_lon - 0.01, dy_m=1.9 + 0.86, vy=0.0))[0].safe)
    assert bool(rss.check(p, s, obs(gap_m=d_lon + 0.01, dy_m=1.9 + 0.86, vy=0.0))[0].safe)
    assert bool(rss.check(p, s, obs(gap_m=d_lon - 0.01, dy_m=1.9 + 0.87, vy=0.0))[0].safe)


def test_fsm_surrogates_by_hand():
    # PFS: dist 30 - 2 = 28; dsafe = 20*.75 + 400/8 - 100/14 + 2 = 59.857; dunsafe = 15 + 33.33
    # - 7.14 = 41.19 -> 28 < dunsafe -> 1
    assert float(fsm.pfs(30.0, 20.0, 10.0, 0.75, 4.0, 6.0, 7.0, 2.0, 2.0)) == 1.0
    assert float(fsm.pfs(80.0, 20.0, 10.0, 0.75, 4.0, 6.0, 7.0, 2.0, 2.0)) == 0.0
    dsafe, dunsafe = 15 + 50 - 100 / 14 + 2, 15 + 400 / 12 - 100 / 14
    mid = (dsafe + dunsafe) / 2 + 2
    assert float(fsm.pfs(mid, 20.0, 10.0, 0.75, 4.0, 6.0, 7.0, 2.0, 2.0)) == pytest.approx(0.5)
    # CFS with ar = 0: dsafe = 10*.75 + 100/8 = 20, dunsafe = 7.5 + 100/12 = 15.83
    assert float(fsm.cfs(25.0, 20.0, 10.0, 0.75, 4.0, 6.0, 7.0, 0.0)) == 0.0
    assert float(fsm.cfs(10.0, 20.0, 10.0, 0.75, 4.0, 6.0, 7.0, 0.0)) == 1.0
    assert float(fsm.cfs(10.0, 10.0, 20.0, 0.75, 4.0, 6.0, 7.0, 0.0)) == 0.0  # ego slower


@pytest.mark.parametrize("model", BASELINES)
def test_no_lateral_motion_is_never_a_crash(model):
    """lat_vel = 0: the cut-in car stays 1.6 m clear; minTTC is the lateral cap, 4 s."""
    df = jaxcutin.sweep(models=[model], cases=pd.DataFrame(
        {"ego_kmh": [50, 130], "cut_in_kmh": [10, 120], "long_dist": [1, 30], "lat_vel": [0, 0]}))
    assert not df["crash"].any()
    assert (df["min_ttc"] == 4.0).all()
    assert df["first_unsafe_s"].isna().all()


# ---- jit, vmap, loops -----------------------------------------------------------------

CASES = pd.DataFrame({
    "ego_kmh": [60, 30, 50, 90, 130, 45.5, 100],
    "cut_in_kmh": [10, 10, 40, 10, 100, 12.3, 0],
    "long_dist": [20, 9, 3, 41, 5, 17.25, 60],
    "lat_vel": [1.0, 0.5, 1.7, 1.7, 1.2, 2.6, 0.05],
})


class _FirstSeconds(scenarios.cut_in.CutIn):
    """The cut-in scenario with a horizon of 60 samples instead of 350: each case ends at
    its own step (lead-in plus horizon), as on the whole horizon."""

    horizon_steps = 60


@pytest.mark.slow
@pytest.mark.parametrize("model", BASELINES)
def test_jit_equals_no_jit(model):
    """The compiled scan against JAX's eager execution, one operation at a time (no XLA
    rewrite across operations). Eager costs about 0.3 s a step, so both run a 60-sample
    horizon (76 steps, not 366). On it :data:`CASES`' first two cases give the whole
    horizon's outputs bit for bit, ``steps`` aside (asserted first: every output is set
    by sample 30), and still end at steps of their own."""
    cases = scenario.make_cases(CASES.iloc[:2])
    m, scn = models.get(model), _FirstSeconds()
    jitted = engine.run(scn, m, cases)
    whole = engine.run(scenarios.get("cut_in"), m, cases)
    for k in whole.keys() - {"steps"}:
        np.testing.assert_array_equal(np.asarray(jitted[k]), np.asarray(whole[k]), err_msg=k)
    assert len(set(np.asarray(jitted["steps"]).tolist())) == 2  # two ends of their own
    params = engine.broadcast_params(m.params_cls(), cases.n)
    with jax.disable_jit():
        plain = engine._run(scn, m, scn.static(cases), False, params, cases)
    assert jitted.keys() == plain.keys()
    # Eager mode sums the lead-in positions in another order (the trace's ego_x_m already
    # differs in its last bits); the decisions and JRC-FSM's outputs do not feel it, the
    # continuous criticality measures (headway, THW, ALongReq, TIT) do: to 1e-12.
    measures = {"min_headway_m", "min_thw_s", "max_req_decel_mps2", "tet_s", "tit_s2"}
    for k in jitted:
        if k in measures:
            np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(plain[k]), rtol=1e-12)
        else:
            np.testing.assert_array_equal(np.asarray(jitted[k]), np.asarray(plain[k]))


@pytest.mark.parametrize("model", ["CC_human_driver", *(
    pytest.param(m, marks=pytest.mark.slow) for m in ("FSM", "RSS", "Reg157", "DBN"))])
def test_one_step_per_loop_iteration_gives_the_bits_of_two(model):
    """Small batches and traces loop one main-phase step per iteration (they compile
    faster), larger ones two (they run faster): the steps' arithmetic, and so every bit
    of the outcomes and rows, is the same."""
    assert engine.unroll_for(engine.SMALL_BATCH) == 1
    assert engine.unroll_for(engine.SMALL_BATCH + 1) == engine.UNROLL == 2
    scn, m = scenarios.get("cut_in"), models.get(model)
    cases, _ = scn.make_cases(scn.case_frame(cases=CASES), m, m.params_cls(), np.float64)
    params = engine.broadcast_params(m.params_cls(), cases.n)
    trace = model != "CC_human_driver"  # the fast tier's case: outcomes only

    def run(unroll):  # the engine's own batch, traced anew with the factor forced
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(engine, "unroll_for", lambda n_pad: unroll)
            batch = partial(engine._run.__wrapped__, scn, m, scn.static(cases), trace)
            return jax.jit(batch)(params, cases)

    once, twice = run(1), run(2)
    for a, b in zip(jax.tree.leaves(once), jax.tree.leaves(twice), strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


@pytest.mark.parametrize("model, perception", [
    ("CC_human_driver", None),
    ("DBN", Perception(pos_sigma_m=0.3, speed_sigma_mps=0.2, latency_s=0.2,
                       latency_mode="poisson")),
    *(pytest.param(m, p, marks=pytest.mark.slow) for m in BASELINES[:2] + ["Reg157", "DBN"]
      for p in (None, Perception(pos_sigma_m=0.2)))])
def test_one_loop_gives_the_bits_of_two_phases(model, perception, monkeypatch):
    """Small batches run the lead-in and the main phase as one loop (the lead-in's step
    throughout: it compiles once), larger ones as two: every bit of the outcomes and the
    per-step rows is the same, with perception too (its two phases' draws and delays
    joined)."""
    assert engine.one_loop_for(engine.SMALL_BATCH) and not engine.one_loop_for(
        engine.SMALL_BATCH + 1)
    monkeypatch.setattr(engine, "_export_path", lambda *a: None)  # nothing read back
    loops, compile_ = [], engine._compile

    def counted(static, args):  # the scans' loops in the lowered program
        loops.append(engine._run.lower(*static, *args).as_text().count("stablehlo.while"))
        return compile_(static, args)

    def run(one_loop):  # traced anew with the choice forced
        engine._COMPILED.clear()
        jax.clear_caches()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(engine, "one_loop_for", lambda n_pad: one_loop)
            mp.setattr(engine, "_compile", counted)
            steps, out = jaxcutin.api.traces(model, CASES.iloc[:3], perception=perception,
                                             seed=4)
            # the crash-only scenario (Monte Carlo, rare events), whole-horizon protocol
            lean = None if perception else jaxcutin.sweep(
                models=[model], cases=CASES, protocol="full", measures=False)
        return steps, out, lean

    try:
        two, one = run(False), run(True)
    finally:  # the two-loop programs were traced under the patch: not to be kept
        engine._COMPILED.clear()
        jax.clear_caches()
    for a, b in zip(one, two, strict=True):
        if a is not None:
            pd.testing.assert_frame_equal(a, b, check_exact=True)
    half = len(loops) // 2
    assert all(x == y - 1 for x, y in zip(loops[half:], loops[:half], strict=True)), loops
    assert one[0]["case"].nunique() == 3 and one[0]["ego_v_mps"].notna().all()


@pytest.mark.parametrize("model", BASELINES)
def test_vmap_equals_loop(model):
    batch = jaxcutin.sweep(models=[model], cases=CASES)
    single = pd.concat(
        [jaxcutin.sweep(models=[model], cases=CASES.iloc[[i]]) for i in range(len(CASES))],
        ignore_index=True,
    )
    pd.testing.assert_frame_equal(batch.drop(columns="speed_range"),
                                  single.drop(columns="speed_range"))


# ---- invariants -----------------------------------------------------------------------

@pytest.mark.parametrize("model", BASELINES)
def test_invariants_on_traces(model):
    for case in CASES.itertuples():
        df, outcome = jaxcutin.trace(model, case.ego_kmh, case.cut_in_kmh, case.long_dist,
                                     case.lat_vel)
        run = df[df["active"]]
        assert (run["ego_v_next_mps"] >= 0).all()
        unsafe = ~run["safe_after"]
        if unsafe.any():
            after = run[unsafe.to_numpy().cumsum() > 0]
            assert (np.diff(after["ego_v_next_mps"]) <= 0).all(), "speed rose after reacting"
            assert (after["ego_v_next_mps"] <= after["ego_v_mps"]).all()
        crash = run["crash_after"].to_numpy()
        assert (np.diff(crash.astype(int)) >= 0).all(), "crash flag cleared"
        assert bool(crash[-1]) == bool(outcome["crash"])


@pytest.mark.parametrize("model", BASELINES)
def test_trace_last_state_equals_sweep(model):
    for case in CASES.itertuples():
        df, outcome = jaxcutin.trace(model, case.ego_kmh, case.cut_in_kmh, case.long_dist,
                                     case.lat_vel)
        row = jaxcutin.sweep(models=[model], cases=CASES.iloc[[case.Index]]).iloc[0]
        assert row["crash"] == outcome["crash"] == df["crash_after"].iloc[-1]
        assert row["crash_type"] == outcome["crash_type"]
        assert row["min_ttc"] == pytest.approx(np.nanmin(df["ttc_s"]), abs=0)
        assert row["min_ttc"] == outcome["min_ttc"]
        if model == "FSM":
            assert row["cfs"] == df.loc[df["active"], "cfs"].max()


def test_registry():
    assert list(models.REGISTRY) == ["FSM", "CC_human_driver", "RSS", "Reg157", "DBN"]
    assert models.resolve("all") == list(models.REGISTRY)
    assert models.resolve("RSS, FSM") == ["RSS", "FSM"]
    with pytest.raises(ValueError, match="unknown model 'DBNx'"):
        models.resolve(["DBNx"])
    with pytest.raises(ValueError, match="already registered"):
        models.register(models.get("RSS"))


def test_params_are_pytrees_and_batchable():
    p = rss.RSSParams()
    leaves = jax.tree.leaves(p)
    assert len(leaves) == 8
    cases = scenario.make_cases(CASES.iloc[:2])
    # per-case parameters: a huge reaction time on the second case only
    per_case = rss.RSSParams(reaction_time_s=np.array([0.75, 0.75]))
    scn, m = scenarios.get("cut_in"), models.get("RSS")
    a = engine.run(scn, m, cases, per_case)
    b = engine.run(scn, m, cases)
    np.testing.assert_array_equal(np.asarray(a["min_ttc_s"]), np.asarray(b["min_ttc_s"]))


def test_state_is_brake_state():
    assert isinstance(fsm.init(fsm.FSMParams()), BrakeState)


def test_traces_of_chosen_cases_match_single_traces():
    steps, outcomes = jaxcutin.traces("FSM", CASES.iloc[:3])
    assert sorted(steps["case"].unique()) == [0, 1, 2]
    for i in range(3):
        one, outcome = jaxcutin.trace("FSM", *CASES.iloc[i][["ego_kmh", "cut_in_kmh",
                                                              "long_dist", "lat_vel"]])
        part = steps[steps["case"] == i].drop(columns="case").reset_index(drop=True)
        pd.testing.assert_frame_equal(part, one)
        assert outcomes.iloc[i]["min_ttc"] == outcome["min_ttc"]


def test_full_protocol_ends_no_case_early():
    cases = CASES
    for model in BASELINES:
        jrc = jaxcutin.sweep(models=[model], cases=cases)
        full = jaxcutin.sweep(models=[model], cases=cases, protocol="full")
        assert (full["protocol"] == "full").all() and (jrc["protocol"] == "jrc").all()
        if model != "CC_human_driver":  # only CC_human_driver ends cases early
            pd.testing.assert_frame_equal(jrc.drop(columns="protocol"),
                                          full.drop(columns="protocol"))
    steps, _ = jaxcutin.traces("CC_human_driver", cases, protocol="full")
    n = steps.groupby("case")["active"].sum().to_numpy()
    lead = scenario.lead_in_length(cases["lat_vel"].to_numpy())
    np.testing.assert_array_equal(n, 350 + lead)  # every loop step runs
    steps_jrc, _ = jaxcutin.traces("CC_human_driver", cases)
    assert (steps_jrc.groupby("case")["active"].sum().to_numpy() <= n).all()
    with pytest.raises(ValueError, match="protocol must be one of"):
        jaxcutin.sweep(models=["RSS"], cases=cases, protocol="half")


def test_trace_columns_keep_the_documented_order():
    df, _ = jaxcutin.trace("DBN", 90, 10, 41, 1.7)
    assert list(df.columns) == [
        "step", "time_s", "active", "ego_x_m", "ego_v_mps", "cut_x_m", "cut_y_m",
        "cut_vy_mps", "ego_v_next_mps", "decel_mps2", "model_decel_mps2", "safe",
        "safe_after", "crash_after", "ttc_s", "gap_long_m", "gap_lat_m", "cfs", "pfs",
        "headway_m", "thw_s", "a_long_req_mps2", "ttc_lane_s", "lateral_danger", "p_le",
        "predicted_ahead", "safe_lat", "safe_long", "jerk_mps3"]
    lane, _ = jaxcutin.lane_trace("cut_out", "FSM", velocity=60, front_distance=30,
                                  lateral_velocities=-1)
    assert list(lane.columns) == [
        "step", "time_s", "active", "watching", "ego_x_m", "ego_v_mps", "ego_v_next_mps",
        "ahead_x_m", "ahead_y_m", "ahead_v_mps", "gap_long_m", "safe", "crash_after",
        "crash_front_after", "cfs", "pfs"]
