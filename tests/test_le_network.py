"""The LE network's exact forward filter against brute force and against pgmpy."""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest

import jaxcutin  # noqa: F401  (float64)
from jaxcutin.lateral_evidence import le_network as le

SMALL = le.LEGrid(dy0=(-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3), v=(-1.5, -0.75, 0.0, 0.2, 0.5),
                  dy0_mess=(-0.2, -0.1, 0.0, 0.1, 0.2), v_mess=(-1.0, -0.5, 0.0, 0.5))
PARAMS = le.LEParams(dy0_sigma_m=0.08, v_sigma_mps=0.4, v_process_sigma_mps=0.6)


def tables(params, grid):
    """The DBN's tables (host_cpts, bit for bit the eager cpts: tested below), as JAX
    arrays: eager cpts compiles about 90 small programs in every module that calls it."""
    return jax.tree.map(jax.numpy.asarray, le.host_cpts(params, grid))


def small_cpts():
    return jax.tree.map(np.asarray, tables(PARAMS, SMALL))


def random_evidence(rng, n):
    return (rng.integers(0, len(SMALL.dy0_mess), n), rng.integers(0, len(SMALL.v_mess), n))


def brute_force(c, e_dy0, e_v):
    """Posterior of the last slice by summing the unrolled network over every path."""
    states = list(itertools.product(range(len(SMALL.dy0)), range(len(SMALL.v))))
    n = len(e_dy0)
    post = np.zeros(c.le.shape)
    for path in itertools.product(states, repeat=n):
        p = 1.0 / len(states)
        for t, (d, v) in enumerate(path):
            if t:
                d0, v0 = path[t - 1]
                p *= c.dy0_move[v0, d0, d] * c.v_walk[v0, v]
            p *= c.dy0_mess[d, e_dy0[t]] * c.v_mess[v, e_v[t]]
        post[path[-1]] += p
    return post / post.sum()


def test_cpts_are_distributions_and_moves_are_by_hand():
    c = jax.tree.map(np.asarray, tables(le.LEParams(), le.LEGrid()))
    for table in (c.dy0_mess, c.v_mess, c.v_walk):
        np.testing.assert_allclose(table.sum(axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(c.dy0_move.sum(axis=2), 1, atol=1e-12)
    grid = le.LEGrid()
    j = grid.v.index(-1.0)  # -1 m/s for 0.1 s: exactly one 0.1 m bin towards -2
    i = grid.dy0.index(0.5)
    assert c.dy0_move[j, i, grid.dy0.index(0.4)] == pytest.approx(1.0)
    j = grid.v.index(-1.5)  # 0.15 m: half a bin further
    assert c.dy0_move[j, i, grid.dy0.index(0.4)] == pytest.approx(0.5)
    assert c.dy0_move[j, i, grid.dy0.index(0.3)] == pytest.approx(0.5)
    assert c.dy0_move[j, 0, 0] == pytest.approx(1.0)  # clipped at the range's end
    # truncation at 4 sigma (0.1 m) bounds the support: 3 measured bins per real bin
    assert (c.dy0_mess[grid.dy0.index(0.5)] > 0).sum() == 3
    assert c.dy0_mess[grid.dy0.index(0.5), grid.dy0_mess.index(0.5)] > 0.95


@pytest.mark.parametrize("grid, params", [
    (le.LEGrid(), le.LEParams()),
    (le.LEGrid(), le.LEParams(s_v=0.1, m_v=7.0, dy0_sigma_m=0.013, v_sigma_mps=0.37,
                              v_process_sigma_mps=0.0041)),
    (le.LEGrid(), le.LEParams(s_v=0.08, m_v=7.0, s_o=2.5, m_o=6.0)),  # as the sigmoid test
    (SMALL, PARAMS),
])
def test_host_tables_equal_the_eager_ones_bit_for_bit(grid, params):
    """The DBN's tables (host_cpts: numpy and one compiled program) are the eager JAX
    tables (cpts), every bit: its outputs rest on them."""
    with jax.ensure_compile_time_eval():
        eager = jax.tree.map(np.asarray, le.cpts(params, grid))
    host = le.host_cpts(params, grid)
    for name in ("le", "dy0_mess", "v_mess", "dy0_move", "v_walk"):
        a, b = getattr(host, name), getattr(eager, name)
        assert a.shape == b.shape and a.dtype == b.dtype == np.float64, name
        assert np.array_equal(a.view(np.int64), b.view(np.int64)), name


def test_le_cpd_is_the_paper_sigmoid():
    grid = le.LEGrid()
    c = tables(le.LEParams(), grid)
    v, d = -0.8, 0.3
    p1 = 0.062 / (0.062 + np.exp(8.945 * v))
    p2 = 3.386 / (3.386 + np.exp(7.313 * d))
    assert float(c.le[grid.dy0.index(d), grid.v.index(v)]) == pytest.approx(min(p1 * p2, 1))


@pytest.mark.parametrize("seed", range(4))
def test_filter_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    e_dy0, e_v = random_evidence(rng, 3)
    c = small_cpts()
    beliefs, p_le = le.filter_sequence(tables(PARAMS, SMALL), e_dy0, e_v)
    exact = brute_force(c, e_dy0, e_v)
    np.testing.assert_allclose(np.asarray(beliefs[-1]), exact, rtol=0, atol=1e-12)
    assert float(p_le[-1]) == pytest.approx(float((exact * c.le).sum()), abs=1e-12)


def test_filter_equals_pgmpy_forward_inference():
    pgmpy = pytest.importorskip("pgmpy")
    from pgmpy.factors.discrete import TabularCPD
    from pgmpy.inference import DBNInference
    from pgmpy.models import DynamicBayesianNetwork as DBN

    del pgmpy
    c = small_cpts()
    nd, nv = c.le.shape
    ndm, nvm = c.dy0_mess.shape[1], c.v_mess.shape[1]
    net = DBN()
    net.add_edges_from([
        (("D", 0), ("DM", 0)), (("V", 0), ("VM", 0)), (("D", 0), ("LE", 0)), (("V", 0), ("LE", 0)),
        (("D", 0), ("D", 1)), (("V", 0), ("D", 1)), (("V", 0), ("V", 1)),
    ])
    le_table = np.stack([1 - c.le.reshape(-1), c.le.reshape(-1)])  # columns: D slowest
    move = np.transpose(c.dy0_move, (2, 1, 0)).reshape(nd, nd * nv)  # [D1, (D0, V0)]
    cpds = [
        TabularCPD(("D", 0), nd, np.full((nd, 1), 1 / nd)),
        TabularCPD(("V", 0), nv, np.full((nv, 1), 1 / nv)),
        TabularCPD(("DM", 0), ndm, c.dy0_mess.T, evidence=[("D", 0)], evidence_card=[nd]),
        TabularCPD(("VM", 0), nvm, c.v_mess.T, evidence=[("V", 0)], evidence_card=[nv]),
        TabularCPD(("LE", 0), 2, le_table, evidence=[("D", 0), ("V", 0)],
                   evidence_card=[nd, nv]),
        TabularCPD(("D", 1), nd, move, evidence=[("D", 0), ("V", 0)], evidence_card=[nd, nv]),
        TabularCPD(("V", 1), nv, c.v_walk.T, evidence=[("V", 0)], evidence_card=[nv]),
    ]
    net.add_cpds(*cpds)
    net.initialize_initial_state()
    rng = np.random.default_rng(11)
    e_dy0, e_v = random_evidence(rng, 3)
    evidence = {}
    for t in range(3):
        evidence[("DM", t)] = int(e_dy0[t])
        evidence[("VM", t)] = int(e_v[t])
    _, p_le = le.filter_sequence(tables(PARAMS, SMALL), e_dy0, e_v)
    inf = DBNInference(net)
    for t in range(3):
        ev = {k: v for k, v in evidence.items() if k[1] <= t}
        got = inf.forward_inference([("LE", t)], ev)[("LE", t)].values[1]
        assert float(p_le[t]) == pytest.approx(float(got), abs=1e-9), t


def test_gradients_flow_through_the_sigmoid():
    e_dy0 = le.evidence_index(np.array([1.2, 1.0, 0.8, 0.6]), le.LEGrid().dy0_mess)
    e_v = le.evidence_index(np.array([-1.2, -1.2, -1.3, -1.3]), le.LEGrid().v_mess)

    @jax.jit  # one program for the three evaluations
    def p_last(s_v):
        p = le.LEParams(s_v=s_v)
        return le.filter_sequence(le.cpts(p, le.LEGrid()), e_dy0, e_v)[1][-1]

    g = jax.grad(p_last)(0.062)
    h = 1e-6
    fd = (p_last(0.062 + h) - p_last(0.062 - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-5)


@pytest.mark.parametrize("seed", range(3))
def test_moving_window_filter_equals_dense_filter(seed):
    """Exact, not approximate: the window always covers the likelihood's support."""
    grid = le.LEGrid()
    c = tables(le.LEParams(), grid)
    s = le.support(jax.tree.map(np.asarray, c))
    assert (s.dy0_size, s.v_size) == (12, 3)  # 36 of the 1,025 joint states
    rng = np.random.default_rng(seed)
    n = 60
    e_dy0 = rng.integers(0, len(grid.dy0_mess), n)  # arbitrary jumps included
    e_v = rng.integers(0, len(grid.v_mess), n)
    _, dense = le.filter_sequence(c, e_dy0, e_v)
    window = le.window_sequence(s, c, e_dy0, e_v)
    assert np.isfinite(np.asarray(dense)).all()  # impossible jumps restart the filter
    np.testing.assert_allclose(np.asarray(window), np.asarray(dense), rtol=0, atol=1e-12)
    # a cut-in-like trajectory: the car crosses the boundary at 1 m/s
    y = 0.8 - np.arange(n) * 0.1
    e_dy0 = le.evidence_index(y, grid.dy0_mess)
    e_v = le.evidence_index(np.full(n, -1.0), grid.v_mess)
    _, dense = le.filter_sequence(c, e_dy0, e_v)
    np.testing.assert_allclose(np.asarray(le.window_sequence(s, c, e_dy0, e_v)),
                               np.asarray(dense), rtol=0, atol=1e-12)


def test_sigmoid_factors_and_window_le_equal_the_table():
    """The DBN's per-case factors give the same P(LE) as the CPD table."""
    grid = le.LEGrid()
    p = le.LEParams(s_v=0.08, m_v=7.0, s_o=2.5, m_o=6.0)
    c = tables(p, grid)
    s = le.support(jax.tree.map(np.asarray, c))
    rng = np.random.default_rng(4)
    e_dy0 = rng.integers(0, len(grid.dy0_mess), 40)
    e_v = rng.integers(0, len(grid.v_mess), 40)
    by_table = le.window_sequence(s, c, e_dy0, e_v)
    by_factors = le.window_sequence(s, c, e_dy0, e_v, le.sigmoid_factors(p, grid))
    np.testing.assert_allclose(np.asarray(by_factors), np.asarray(by_table), rtol=0, atol=1e-15)


@pytest.mark.parametrize("k", [1, 5, pytest.param(15, marks=pytest.mark.slow)])
def test_sliding_filter_equals_dense_filter_on_the_last_k_slices(k):
    """The paper's K-slice network: P(LE) from the last K readings only, from the prior."""
    grid = le.LEGrid()
    c = tables(le.LEParams(), grid)
    s = le.support(jax.tree.map(np.asarray, c))
    rng = np.random.default_rng(k)
    n = 30
    e_dy0 = rng.integers(0, len(grid.dy0_mess), n)
    e_v = rng.integers(0, len(grid.v_mess), n)
    pad = np.zeros(k, np.int64)
    for t in range(n):
        lo = max(0, t + 1 - k)
        want = le.filter_sequence(c, e_dy0[lo:t + 1], e_v[lo:t + 1])[1][-1]
        last_d = np.concatenate([pad, e_dy0[:t + 1]])[-k:]
        last_v = np.concatenate([pad, e_v[:t + 1]])[-k:]
        got = le.sliding_filter(s, c, last_d, last_v, t + 1)
        assert float(got) == pytest.approx(float(want), abs=1e-12)


@pytest.mark.slow  # about 30 s: four programs of 80 slices compiled
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_batched_filter_is_the_window_filter_bit_for_bit(dtype):
    """The cases-on-the-minor-axis form (lateral_evidence.batched) gives the window
    filter's P(LE) and restarts to the last bit: arbitrary jumps, random walks of the
    readings and cut-in-like tracks, through its vmap rule. 128 cases: the vmapped window
    filter's own last bits differ between batches below 128 cases and from 128 on (XLA
    picks other loops); the batched form's do not depend on the batch."""
    from jaxcutin.lateral_evidence import batched

    grid = le.LEGrid()
    p = le.LEParams()
    c = jax.tree.map(np.asarray, tables(p, grid))
    s = le.support(c)
    t = batched.fast_tables(c, s, grid)
    assert t is not None
    assert batched.fast_tables(jax.tree.map(np.asarray, tables(PARAMS, SMALL)),
                               le.support(small_cpts()), SMALL) is None
    cd = jax.tree.map(lambda a: jax.numpy.asarray(a.astype(dtype) if a.dtype.kind == "f" else a),
                      c)
    factors = tuple(f.astype(dtype) for f in le.sigmoid_factors(p, grid))

    def reference(e_d, e_v, p2, p1):
        def body(w, xs):
            w, p_le = le.window_update(s, cd, w, *xs, (p2, p1))
            return w, (p_le, w.restarted)
        started = np.arange(e_d.shape[0]) > 0
        return jax.lax.scan(body, le.window_start(s, dtype), (started, e_d, e_v))[1]

    rng = np.random.default_rng(5)
    n, k = 128, 80
    walk_d = np.cumsum(rng.integers(-3, 4, (n, k)), 1) + rng.integers(0, 30, (n, 1))
    walk_v = np.cumsum(rng.integers(-1, 2, (n, k)), 1) + rng.integers(0, 23, (n, 1))
    speed, y0 = rng.uniform(0, 2.5, (n, 1)), rng.uniform(0.3, 2.6, (n, 1))
    y = y0 - speed * np.arange(k) * 0.1
    inside = y > -2.8
    evidence = [
        (rng.integers(0, 30, (n, k)), rng.integers(0, 23, (n, k))),
        (np.clip(walk_d, 0, 29), np.clip(walk_v, 0, 22)),
        (le.evidence_index(np.where(inside, y, -2.8), grid.dy0_mess),
         le.evidence_index(np.where(inside, -speed, 0.0), grid.v_mess)),
    ]
    p2, p1 = (np.broadcast_to(f, (n,) + f.shape) for f in factors)
    fast = jax.jit(jax.vmap(batched.case_filter(t, dtype, reference)))
    ref = jax.jit(jax.vmap(reference))
    bits = np.int64 if dtype == np.float64 else np.int32
    for e_d, e_v in evidence:
        args = (np.asarray(e_d, np.int32), np.asarray(e_v, np.int32), p2, p1)
        (want_p, want_r), (got_p, got_r) = ref(*args), fast(*args)
        assert np.array_equal(np.asarray(got_p).view(bits), np.asarray(want_p).view(bits))
        assert np.array_equal(np.asarray(got_r), np.asarray(want_r))
