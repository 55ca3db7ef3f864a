"""The DBN's opt-in filter kernel (numba, an XLA custom call) against the XLA filter: the
same bits wherever it runs, the XLA filter wherever it must not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcutin
from jaxcutin import engine, montecarlo
from jaxcutin.lateral_evidence import batched, kernel
from jaxcutin.lateral_evidence import le_network as le
from jaxcutin.models import dbn

CUT_IN = jaxcutin.scenarios.get("cut_in")
DBN = jaxcutin.models.get("DBN")


def test_the_kernel_is_off_unless_asked_for(monkeypatch):
    for value in (None, "0", "1", "yes"):
        if value is None:
            monkeypatch.delenv("JAXCUTIN_KERNEL", raising=False)
        else:
            monkeypatch.setenv("JAXCUTIN_KERNEL", value)
        kernel.reset()
        if value == "yes":
            with pytest.raises(RuntimeError, match="JAXCUTIN_KERNEL must be 0 or 1.*'yes'"):
                kernel.requested()
        else:
            assert kernel.requested() == (value == "1")
    kernel.reset()


def test_asking_for_it_without_numba_is_a_clear_error(monkeypatch, capsys, tmp_path):
    import importlib.util

    monkeypatch.setenv("JAXCUTIN_KERNEL", "1")
    monkeypatch.setattr(kernel, "_compiled", lambda: None)
    kernel.reset()
    with pytest.raises(RuntimeError, match=r"JAXCUTIN_KERNEL=1 needs numba \(pip install"):
        kernel.enabled()
    kernel.reset()
    # the command line says so before anything compiles, without a traceback
    from jaxcutin import cli

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "numba" else find_spec(name, *a))
    monkeypatch.setattr(engine, "prepare", None)  # nothing may run
    out = tmp_path / "out"
    assert cli.main(["sweep", "--range", "low", "--models", "DBN", "--out", str(out)]) == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert "jaxcutin sweep: error: JAXCUTIN_KERNEL=1 needs numba" in err
    assert "Traceback" not in err


def _switch(monkeypatch, on: bool) -> None:
    """The kernel on or off for the programs traced from now on."""
    monkeypatch.setenv("JAXCUTIN_KERNEL", "1" if on else "0")
    monkeypatch.setattr(engine, "_COMPILED", engine._Programs())
    jax.clear_caches()
    kernel.reset()


@pytest.fixture
def switch(monkeypatch):
    """:func:`_switch` for this test; the process's own setting again after it."""
    pytest.importorskip("numba")
    yield lambda on: _switch(monkeypatch, on)
    jax.clear_caches()
    kernel.reset()


def _evidence(n: int, k: int, seed: int = 5):
    """Arbitrary jumps (mostly restarts), random walks of the readings, and cut-in-like
    tracks into the outer lower bin (the windows clamped at both ends of the grid)."""
    grid = dbn.GRID
    rng = np.random.default_rng(seed)
    walk_d = np.cumsum(rng.integers(-3, 4, (n, k)), 1) + rng.integers(0, 30, (n, 1))
    walk_v = np.cumsum(rng.integers(-1, 2, (n, k)), 1) + rng.integers(0, 23, (n, 1))
    speed, y0 = rng.uniform(0, 2.5, (n, 1)), rng.uniform(0.3, 2.6, (n, 1))
    y = y0 - speed * np.arange(k) * 0.1
    inside = y > -2.8
    return [
        (rng.integers(0, 30, (n, k)), rng.integers(0, 23, (n, k))),
        (np.clip(walk_d, 0, 29), np.clip(walk_v, 0, 22)),
        (le.evidence_index(np.where(inside, y, -2.8), grid.dy0_mess),
         le.evidence_index(np.where(inside, -speed, 0.0), grid.v_mess)),
    ]


@pytest.mark.slow  # numba's first compile: about 20 s in a fresh environment
def test_the_kernel_is_the_window_filter_bit_for_bit():
    """:func:`kernel.run` against the vmapped window filter (128 cases: the XLA filter's
    own last bits differ below that), P(LE) and restarts, with per-case sigmoid factors."""
    pytest.importorskip("numba")
    p = dbn.DBNParams()
    c, s = dbn.network(p)
    t = batched.fast_tables(jax.tree.map(np.asarray, c), s, dbn.GRID)
    rng = np.random.default_rng(2)
    n, k = 128, 80
    factors = [np.asarray(f) for f in le.sigmoid_factors(p, dbn.GRID)]
    # the sigmoid factors per case, a little apart (tuning gives every case its own)
    p2, p1 = (f * rng.uniform(0.9, 1.1, (n, 1)) for f in factors)

    def reference(e_d, e_v, p2, p1):
        def body(w, xs):
            w, p_le = le.window_update(s, c, w, *xs, (p2, p1))
            return w, (p_le, w.restarted)
        started = jnp.arange(e_d.shape[0]) > 0
        return jax.lax.scan(body, le.window_start(s, jnp.float64), (started, e_d, e_v))[1]

    ref = jax.jit(jax.vmap(reference))
    fast = jax.jit(lambda *a: kernel.run(t, *a))
    for e_d, e_v in _evidence(n, k):
        args = (np.asarray(e_d, np.int32), np.asarray(e_v, np.int32), p2, p1)
        (want_p, want_r), (got_p, got_r) = ref(*args), fast(*args)
        assert np.asarray(want_r).any() and not np.asarray(want_r).all()
        assert np.array_equal(np.asarray(got_p).view(np.int64), np.asarray(want_p).view(np.int64))
        assert np.array_equal(np.asarray(got_r), np.asarray(want_r))


def _mc_cases(n: int):
    frame = montecarlo.sample(0, 0, n, "uniform", montecarlo.default_ranges())
    cases, _ = CUT_IN.make_cases(CUT_IN.case_frame(cases=frame), DBN, DBN.params_cls(),
                                 np.float64)
    return jaxcutin.api._with_protocol(cases, "jrc")


def _outputs(share, n=384):
    return engine.prepare(CUT_IN, DBN, _mc_cases(n), DBN.params_cls(), share=share)()


@pytest.mark.slow  # four DBN programs
def test_the_dbn_with_the_kernel_gives_every_output_bit_for_bit(switch, monkeypatch):
    """Every case its own filter (384 cases: three chunks of 128) and the filter shared by
    readings, with the kernel and without: the same bytes; the kernel did run."""
    switch(False)
    want = {share: _outputs(share) for share in (False, True)}
    calls = []
    real = kernel.run
    monkeypatch.setattr(kernel, "run", lambda *a: calls.append(a[1].shape) or real(*a))
    switch(True)
    got = {share: _outputs(share) for share in (False, True)}
    assert calls and all(shape[0] == 128 for shape in calls)
    for share in want:
        assert want[share].keys() == got[share].keys()
        for k in want[share]:
            assert np.asarray(want[share][k]).tobytes() == np.asarray(got[share][k]).tobytes(), k


@pytest.mark.slow
def test_small_batches_one_track_and_derivatives_keep_the_xla_filter(switch, monkeypatch):
    """Below 128 cases, one track under many parameter sets, and under jax.grad (tuning),
    the pre-pass is the XLA filter's; 256 tracks run the kernel, to the same bits."""
    calls = []
    real = kernel.run
    monkeypatch.setattr(kernel, "run", lambda *a: calls.append(a[1].shape) or real(*a))
    p = dbn.DBNParams()
    cases = _mc_cases(64)
    static = CUT_IN.static(cases)
    track = jax.vmap(lambda c: CUT_IN.lateral_track(c, static))(cases)

    def p_all(x, n):  # n tracks, one parameter set
        q = dbn.DBNParams(s_v=x[0], m_v=x[1], s_o=x[2], m_o=x[3])
        t = jax.tree.map(lambda a: jnp.resize(a, (n,) + a.shape[1:]), track)
        return jax.vmap(lambda tr: dbn.prepass(q, tr).p_le)(t)

    def mean_p(x, n):
        return p_all(x, n).mean()

    def one_track(xs):  # one track, a parameter set per row of xs
        t = jax.tree.map(lambda a: a[0], track)
        return jax.vmap(lambda x: dbn.prepass(dbn.DBNParams(s_v=x), t).p_le)(xs)

    x = jnp.array([p.s_v, p.m_v, p.s_o, p.m_o])
    xs = p.s_v * jnp.linspace(0.9, 1.1, 256)
    runs = {}
    for on in (True, False):
        switch(on)
        runs[on] = [jax.jit(p_all, static_argnums=1)(x, 64),
                    jax.jit(jax.grad(mean_p), static_argnums=1)(x, 256),
                    jax.jit(one_track)(xs)]
        if on:
            assert calls == []  # 64 cases, derivatives, one track's readings
        runs[on].append(jax.jit(p_all, static_argnums=1)(x, 256))
        if on:
            assert calls  # and 256 tracks forward: the kernel
    for a, b in zip(runs[True], runs[False], strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
