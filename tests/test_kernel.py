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


@pytest.mark.slow  # numba's first compile (the handler)
def test_the_handler_answers_xlas_metadata_query_and_reads_the_call_frame():
    """The typed FFI handler, called by hand through the C structs of c_api.h: a metadata
    query gets FFI API 0.3 and no traits (and nothing runs); a call frame with the
    kernel's buffers fills the results as :func:`kernel.run` does under jit."""
    pytest.importorskip("numba")
    import ctypes

    from jaxcutin.lateral_evidence import _numba_filter as nf

    c = ctypes
    handler = c.CFUNCTYPE(c.c_void_p, c.c_void_p)(nf.ffi_handler.address)

    class Version(c.Structure):
        _fields_ = [("struct_size", c.c_size_t), ("ext", c.c_void_p), ("major", c.c_int),
                    ("minor", c.c_int)]

    class Metadata(c.Structure):
        _fields_ = [("struct_size", c.c_size_t), ("api_version", Version),
                    ("traits", c.c_uint32), ("state_type_id", c.c_int64)]

    class Extension(c.Structure):
        _fields_ = [("struct_size", c.c_size_t), ("type", c.c_int), ("next", c.c_void_p),
                    ("metadata", c.POINTER(Metadata))]

    class Array(c.Structure):  # XLA_FFI_Args and XLA_FFI_Rets
        _fields_ = [("struct_size", c.c_size_t), ("ext", c.c_void_p), ("size", c.c_int64),
                    ("types", c.c_void_p), ("items", c.POINTER(c.c_void_p))]

    class Frame(c.Structure):
        _fields_ = [("struct_size", c.c_size_t), ("ext", c.c_void_p), ("api", c.c_void_p),
                    ("ctx", c.c_void_p), ("stage", c.c_int), ("args", Array),
                    ("rets", Array), ("attrs", c.c_byte * 48), ("future", c.c_void_p)]

    class Buffer(c.Structure):
        _fields_ = [("struct_size", c.c_size_t), ("ext", c.c_void_p), ("dtype", c.c_int),
                    ("data", c.c_void_p), ("rank", c.c_int64), ("dims", c.c_void_p)]

    assert Frame.args.offset == 40 and Frame.rets.offset == 80  # words 5 and 10
    meta = Metadata(traits=7)
    ext = Extension(struct_size=c.sizeof(Extension), type=1, metadata=c.pointer(meta))
    frame = Frame(ext=c.cast(c.pointer(ext), c.c_void_p))
    assert handler(c.addressof(frame)) is None  # no error
    assert (meta.api_version.major, meta.api_version.minor, meta.traits) == (0, 3, 0)
    assert nf.FFI_API == kernel.FFI_API  # the version checked is the one answered
    assert meta.api_version.struct_size == c.sizeof(Version)

    pr = dbn.DBNParams()
    cn, sn = dbn.network(pr)
    t = batched.fast_tables(jax.tree.map(np.asarray, cn), sn, dbn.GRID)
    n, slices = 128, 40
    e_d, e_v = (np.asarray(a, np.int32) for a in next(iter(_evidence(n, slices))))
    p2, p1 = (np.ascontiguousarray(np.broadcast_to(f, (n, f.shape[-1])), np.float64)
              for f in le.sigmoid_factors(pr, dbn.GRID))
    dims = np.array([n, slices, t.n_dy0, t.n_v, t.ld3.shape[0], t.lv3.shape[0], t.v_zero],
                    np.int64)
    ins = [dims, e_d, e_v, p2, p1] + [np.ascontiguousarray(a, np.float64) for a in (
        t.ld0, t.ld3, t.lv3, t.walk, kernel.move_weights(t))]
    outs = [np.full((n, slices), np.nan), np.zeros((n, slices), np.bool_)]

    def array(arrays):
        bufs = [Buffer(struct_size=c.sizeof(Buffer), data=a.ctypes.data, rank=a.ndim)
                for a in arrays]
        items = (c.c_void_p * len(bufs))(*[c.addressof(b) for b in bufs])
        return Array(size=len(bufs), items=items), bufs, items

    alive = array(ins), array(outs)  # the structs stay referenced while the handler runs
    frame = Frame(args=alive[0][0], rets=alive[1][0])
    assert handler(c.addressof(frame)) is None
    want = jax.jit(lambda *a: kernel.run(t, *a))(e_d, e_v, p2, p1)
    np.testing.assert_array_equal(outs[0], np.asarray(want[0]))
    np.testing.assert_array_equal(outs[1], np.asarray(want[1]))
    assert np.isfinite(outs[0]).all()


def test_another_ffi_api_is_refused_with_a_clear_error(monkeypatch):
    """The handler reads the call frame as FFI API 0.3 lays it out: this jaxlib's headers
    say 0.3; any other version makes ``JAXCUTIN_KERNEL=1`` an error naming both (numba is
    not imported)."""
    assert kernel.ffi_api_version() == kernel.FFI_API == (0, 3)
    monkeypatch.setenv("JAXCUTIN_KERNEL", "1")
    monkeypatch.setattr(kernel, "ffi_api_version", lambda: (0, 4))
    kernel._compiled.cache_clear()
    kernel.reset()
    try:
        with pytest.raises(RuntimeError, match=r"XLA FFI API is \(0, 4\); the kernel reads"):
            kernel.enabled()
    finally:
        kernel._compiled.cache_clear()
        kernel.reset()
        kernel._IMPORT_ERROR[0] = ""
