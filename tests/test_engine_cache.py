"""Programs traced once: the exported trace in the cache folder gives the very programs a
trace gives, is rewritten when damaged, and is never used for a plugin's model."""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

import jaxcutin  # noqa: F401  (float64)
from jaxcutin import _config, api, engine, models, scenarios
from jaxcutin._atomic import umask

CASES = pd.DataFrame({"ego_kmh": [60.0, 90.0, 120.0], "cut_in_kmh": [20.0, 50.0, 80.0],
                      "long_dist": [12.0, 30.5, 41.0], "lat_vel": [0.7, 1.3, 2.1]})


def _run(model="CC_human_driver"):
    frame = scenarios.get("cut_in").case_frame(cases=CASES)
    execute, _ = api.prepare("cut_in", model, frame)
    return {k: np.asarray(v) for k, v in execute().items()}


@contextlib.contextmanager
def _cache_in(folder):
    """The compilation cache in ``folder`` (yields its ``programs/``), no program kept in
    memory before or after."""
    before = jax.config.jax_compilation_cache_dir
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXCUTIN_CACHE_DIR", str(folder))
        mp.delenv("JAXCUTIN_NO_CACHE", raising=False)
        _config.configure_cache()
        engine._COMPILED.clear()
        try:
            yield folder / "programs"
        finally:
            engine._COMPILED.clear()
            jax.config.update("jax_compilation_cache_dir", before)


@pytest.fixture
def cache(tmp_path):
    with _cache_in(tmp_path) as programs:
        yield programs


@pytest.fixture(scope="module")
def traced(tmp_path_factory):
    """``traced(model)``: the outputs of the program traced and compiled with the cache off
    (``--no-cache``: no export nor executable written), which every program read back must
    give; made once a module."""
    got = {}

    def get(model):
        if model not in got:
            folder = tmp_path_factory.mktemp("no-cache")
            with _cache_in(folder) as programs:
                _config.configure_cache(enabled=False)
                got[model] = _run(model)
                assert not programs.exists() and not any(folder.iterdir())
        return got[model]

    return get


@pytest.fixture(scope="module")
def primed(tmp_path_factory):
    """``primed(model, into)``: fills the folder ``into`` as a first run of ``model`` from an
    empty cache leaves it (its export and its kept executable) and returns that run's
    outputs. The first run happens once a module, in a folder of its own that each test
    copies (``programs/``), so that the tests below do not each compile the program anew.
    (JAX's own entries are not copied: their keys hold the folder's path, and JAX's cache
    stays in the folder it was set up in, a process's first.)"""
    made = {}

    def prime(model, into):
        if model not in made:
            folder = tmp_path_factory.mktemp("primed")
            with _cache_in(folder) as programs:
                out = _run(model)
                assert len(list(programs.glob("*.jaxexport"))) == 1
                assert len(list(programs.glob("*.xla"))) == 1  # compiled here: kept
            made[model] = folder, out
        shutil.copytree(made[model][0] / "programs", into / "programs", dirs_exist_ok=True)
        return made[model][1]

    return prime


def _equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


# the DBN's: three fresh DBN compiles (traced, exported, read back), 14 to 18 s: slow tier
@pytest.mark.parametrize("model", ["CC_human_driver", pytest.param("DBN", marks=pytest.mark.slow)])
def test_the_exported_program_gives_the_traced_ones_outputs(cache, monkeypatch, model, traced,
                                                            primed):
    first = primed(model, cache.parent)  # traced, exported (and compiled) from empty
    (exe,) = cache.glob("*.xla")
    exe.unlink()  # else the kept executable would be read, not the export

    def no_trace(*a):
        raise AssertionError("traced again although its export is cached")

    monkeypatch.setattr(engine, "_export", no_trace)
    deserialized = []
    real = engine._deserialize
    monkeypatch.setattr(engine, "_deserialize", lambda d: deserialized.append(d) or real(d))
    again = _run(model)  # read back and compiled, not traced
    assert len(deserialized) == 1
    _equal(traced(model), first)
    _equal(traced(model), again)


def test_a_damaged_export_is_traced_anew_and_rewritten(cache, primed):
    good = primed("CC_human_driver", cache.parent)
    (path,) = cache.glob("*.jaxexport")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    for exe in cache.glob("*.xla"):  # the kept executable would be read first
        exe.unlink()
    engine._COMPILED.clear()
    _equal(good, _run())
    assert len(path.read_bytes()) > len(data) // 2
    assert engine._load_exported(path) is not None


@pytest.mark.parametrize("name", ["FSM", "RSS", "CC_human_driver", "Reg157", "DBN"])
def test_the_key_is_the_same_in_every_process(name):
    """No object addresses (``0x...``) in a program's key: another process must find it."""
    desc = repr(engine._describe_model(models.get(name)))
    assert " at 0x" not in desc and "object at" not in desc, desc


def test_variants_and_plugins(cache):
    base = models.get("CC_human_driver")
    assert engine._built_in(scenarios.get("cut_in"), base)
    variant = dataclasses.replace(base, stops_early=False)
    assert engine._describe_model(variant) != engine._describe_model(base)
    plugin = dataclasses.replace(base, react=lambda p, s, o, chk: (o.ego_v_mps, s))
    assert not engine._built_in(scenarios.get("cut_in"), plugin)


def test_the_crash_only_scenario_has_programs_of_its_own(cache, primed):
    """Exported once each, the full and the crash-only cut-in programs are read back as
    themselves: the crash-only one's measures stay NaN, the full one's are values."""
    frame = scenarios.get("cut_in").case_frame(cases=CASES)

    def both():
        full = api.prepare("cut_in", "CC_human_driver", frame)[0]()
        lean = api.prepare("cut_in", "CC_human_driver", frame, measures=False)[0]()
        return ({k: np.asarray(v) for k, v in full.items()},
                {k: np.asarray(v) for k, v in lean.items()})

    primed("CC_human_driver", cache.parent)  # the full program's files
    first = both()
    assert len(list(cache.glob("*.jaxexport"))) == 2
    engine._COMPILED.clear()
    full, lean = both()  # both read back from their files
    _equal(first[0], full)
    _equal(first[1], lean)
    assert np.isnan(lean["tet_s"]).all() and np.isfinite(full["tet_s"]).all()
    np.testing.assert_array_equal(lean["min_sep_m"], full["min_sep_m"])


def _fail(*a):
    raise AssertionError("lowered again although its executable is kept")


@pytest.mark.parametrize("model", ["CC_human_driver", pytest.param("DBN", marks=pytest.mark.slow)])
def test_the_kept_executable_gives_the_traced_ones_outputs(cache, monkeypatch, model, traced,
                                                          primed):
    """A program compiled in this process is kept (``.xla``) and read back by the next
    one without its export or JAX's cache: the same outputs, bit for bit."""
    first = primed(model, cache.parent)  # traced, exported, compiled (JAX's cache empty): kept
    (exe,) = cache.glob("*.xla")
    assert exe.stat().st_mode & 0o777 == 0o666 & ~umask()  # as written (copies keep modes)
    monkeypatch.setattr(engine, "_deserialize", _fail)
    monkeypatch.setattr(engine, "_export", _fail)
    again = _run(model)
    _equal(traced(model), first)
    _equal(traced(model), again)


def test_a_changed_package_finds_the_executable_of_an_unchanged_program(cache, monkeypatch, primed):
    """The export's key holds the package's code hash, so a change of any file exports
    the program again, and JAX's cache then holds its compiled form, which cannot be kept:
    the executable is named by the exported program itself, and found again."""
    good = primed("CC_human_driver", cache.parent)
    (exe,) = cache.glob("*.xla")
    monkeypatch.setattr(engine, "_code_hash", lambda: "another version")
    loaded = []
    real = engine._load_executable

    def load(p):
        got = real(p)
        loaded.append((p, got is not None))
        return got

    monkeypatch.setattr(engine, "_load_executable", load)
    monkeypatch.setattr(engine, "_save_executable", _fail)  # found, so not compiled again
    _equal(good, _run())
    assert len(list(cache.glob("*.jaxexport"))) == 2  # exported again under its new key
    assert list(cache.glob("*.xla")) == [exe] and loaded == [(exe, True)]


def test_a_damaged_executable_is_removed_and_one_from_jaxs_cache_not_kept(cache):
    """A damaged ``.xla`` is compiled anew; a program JAX read from its own cache cannot be
    serialised whole, so none is kept from it (the next process reads the export)."""
    good = _run()  # compiled here: JAX's cache keys hold its folder, copies miss
    (exe,) = cache.glob("*.xla")
    exe.write_bytes(exe.read_bytes()[:1000])
    engine._COMPILED.clear()
    _equal(good, _run())  # JAX's cache now holds the program: read from there
    assert not exe.exists()
    engine._COMPILED.clear()
    _equal(good, _run())
    assert not list(cache.glob("*.xla"))



def test_an_executable_that_cannot_run_is_removed_and_rebuilt(cache, monkeypatch):
    """Were an ``.xla`` written from a program JAX read from its own cache (here: its
    cache hits go unseen), it would load but fail when run: the first run is checked, the
    file removed and the program rebuilt from its export, with the same outputs."""
    good = _run()  # compiled here: JAX's cache keys hold its folder, copies miss
    (exe,) = cache.glob("*.xla")
    exe.unlink()
    engine._COMPILED.clear()
    class Unseen:
        count = property(lambda self: 0, lambda self, v: None)  # the count never moves

    monkeypatch.setattr(engine, "_CACHE_HITS", Unseen())
    _equal(good, _run())  # a JAX cache hit, kept as though compiled here
    assert exe.exists()
    engine._COMPILED.clear()
    _equal(good, _run())  # its first run fails: removed, rebuilt
    assert not exe.exists()


def test_cache_hits_are_counted_per_thread():
    """Programs compile side by side (api.in_threads), each deciding by JAX's cache hits
    in its own thread whether it compiled its program and may keep it: a hit in another
    thread is not one of this thread's."""
    import threading

    hit = "/jax/compilation_cache/cache_hits"
    before = engine._CACHE_HITS.count
    other = threading.Thread(target=lambda: [engine._count_cache_hits(hit) for _ in range(3)])
    other.start()
    other.join()
    assert engine._CACHE_HITS.count == before
    engine._count_cache_hits(hit)
    engine._count_cache_hits("/jax/compilation_cache/cache_misses")
    assert engine._CACHE_HITS.count == before + 1


def test_in_threads_keeps_the_order_and_raises_what_a_job_raises():
    import threading
    import time

    def job(i):
        time.sleep(0.05 * (3 - i))  # the first job finishes last
        return i, threading.current_thread().name

    out = list(api.in_threads(job, range(4), workers=2))
    assert [i for i, _ in out] == [0, 1, 2, 3]
    assert all(name.startswith("jaxcutin-compile") for _, name in out)
    assert [i for i, _ in api.in_threads(job, range(3), workers=1)] == [0, 1, 2]

    def fails(i):
        if i == 1:
            raise ValueError("job 1")
        return i

    with pytest.raises(ValueError, match="job 1"):
        list(api.in_threads(fails, range(3), workers=2))


def test_in_threads_starts_no_more_jobs_once_one_failed():
    import time

    started = []

    def job(i):
        started.append(i)
        if i == 0:
            raise ValueError("job 0")
        time.sleep(0.2)
        return i

    with pytest.raises(ValueError, match="job 0"):
        list(api.in_threads(job, range(8), workers=2))
    assert len(started) <= 3  # job 1, maybe job 2 as job 0 ended: the rest cancelled


def test_a_program_is_made_once_when_threads_need_it_at_once():
    """Two threads preparing the same program (reproduce's jrc and full traces) compile it
    once; the second waits for the first."""
    import threading
    import time

    programs, made = engine._Programs(), []

    def make():
        made.append(threading.current_thread().name)
        time.sleep(0.2)
        return object()

    got = []
    threads = [threading.Thread(target=lambda: got.append(programs.get_or_make("k", make)))
               for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(made) == 1
    assert len({id(fn) for fn, _ in got}) == 1 and sorted(m for _, m in got) == [False, False,
                                                                               True]
    assert programs.get_or_make("k", make) == (got[0][0], False) and len(made) == 1


def test_a_kept_executable_is_named_by_how_it_is_built(tmp_path, monkeypatch):
    """The exported program's bytes do not hold XLA_FLAGS nor JAX's version: the kept
    executable's name does, so that a run with other flags does not load one built
    without them."""
    path, data = tmp_path / "x.jaxexport", b"the same program"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX")
    a = engine._executable_path(path, data)
    assert engine._executable_path(path, data) == a
    monkeypatch.setenv("XLA_FLAGS", "")
    assert engine._executable_path(path, data) != a
    monkeypatch.setattr(engine.jax, "__version__", "0.0.0")
    assert engine._executable_path(path, data) not in (a, engine._executable_path(path, b"x"))


def test_a_killed_writers_temporary_files_are_removed_at_the_first_write(tmp_path):
    """A process killed while writing a program leaves ``replace_atomic``'s temporary file
    in ``programs/``; the next process to write there removes those over an hour old, and
    nothing else: not a temporary file another process may be writing now, nor a file
    that is not one of ours, nor a link."""
    import os
    import time

    programs = tmp_path / "programs"
    programs.mkdir()
    old = programs / ".0123abcd.xla.jx-k2_9zq1a.tmp"
    young = programs / ".4567ef01.jaxexport.jx-abcdefgh.tmp"
    theirs = programs / ".notes.personal.tmp"
    for p in (old, young, theirs):
        p.write_bytes(b"half a program")
    link = programs / ".89ab.xla.jx-linklink.tmp"
    link.symlink_to(theirs)
    hours_ago = time.time() - 2 * engine.STALE_TEMPORARY_S
    for p in (old, theirs):
        os.utime(p, (hours_ago, hours_ago))
    os.utime(link, (hours_ago, hours_ago), follow_symlinks=False)
    engine._write_whole(programs / "feed.jaxexport", b"a program")
    assert (programs / "feed.jaxexport").read_bytes() == b"a program"
    assert sorted(p.name for p in programs.iterdir()) == sorted(
        [young.name, theirs.name, link.name, "feed.jaxexport"])
    old.write_bytes(b"")  # once a process and folder: a later write does not look again
    os.utime(old, (hours_ago, hours_ago))
    engine._write_whole(programs / "feed.jaxexport", b"again")
    assert old.exists()


TRACED = []  # _tiny's traces


@partial(jax.jit, static_argnames=("model", "k"))
def _tiny(x, p, *, model, k):
    TRACED.append(k)  # runs when traced
    return jnp.sin(x) * p.critical_ttc_s + k, x.sum()


def test_any_program_of_a_built_in_model_is_traced_once(cache, monkeypatch):
    """``engine.run_program``: another kind of program (the falsifier's score and
    gradient) goes through the cache folder as the scans do: exported and kept at its
    first call, then read back without tracing, with the function's outputs; its statics
    and its function are in its key; a plugin's program, or a function from outside the
    package, is the function called as it is; a closure is refused."""
    real = engine._package_function
    monkeypatch.setattr(engine, "_package_function",  # _tiny stands for one of the package
                        lambda f: f is _tiny.__wrapped__ or real(f))
    scn, cc = scenarios.get("cut_in"), models.get("CC_human_driver")
    p = cc.params_cls()
    x = jnp.linspace(0.0, 3.0, 7)
    want = [np.asarray(a) for a in _tiny(x, p, model=cc, k=2.0)]
    TRACED.clear()
    got = engine.run_program(_tiny, scn, cc, (x, p), k=2.0)
    assert TRACED == [2.0]  # traced once, to export it
    assert len(list(cache.glob("*.jaxexport"))) == len(list(cache.glob("*.xla"))) == 1
    assert [np.asarray(a).tobytes() for a in got] == [a.tobytes() for a in want]
    engine._COMPILED.clear()  # as a new process finds the folder
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(engine, "_export", _fail)
        mp.setattr(engine, "_deserialize", _fail)
        again = engine.run_program(_tiny, scn, cc, (x, p), k=2.0)
    assert TRACED == [2.0]
    assert [np.asarray(a).tobytes() for a in again] == [a.tobytes() for a in want]
    engine.run_program(_tiny, scn, cc, (x, p), k=3.0)
    assert len(list(cache.glob("*.jaxexport"))) == 2
    plugin = dataclasses.replace(cc, react=lambda p, s, o, chk: (o.ego_v_mps, s))
    TRACED.clear()
    engine.run_program(_tiny, scn, plugin, (x, p), k=4.0)
    assert TRACED == [4.0] and len(list(cache.glob("*.jaxexport"))) == 2  # traced, not kept

    hidden = 5.0
    inner = jax.jit(lambda x, p, *, model, k: x * hidden, static_argnames=("model", "k"))
    monkeypatch.setattr(engine, "_package_function", lambda f: True)
    with pytest.raises(ValueError, match="closes over values"):
        engine.run_program(inner, scn, cc, (x, p), k=1.0)


@pytest.mark.slow
def test_the_falsifiers_score_program_read_back_gives_the_jits_bits(tmp_path):
    """The gradient search's score and gradient through ``engine.run_program`` (exported, then
    its kept executable, then its export read back) equal the jitted function's, bit for
    bit, relaxed and exact."""
    from jaxcutin import falsify
    from jaxcutin.scenarios import cut_in as sc

    cases = pd.DataFrame({"ego_kmh": [100.0, 90.0, 120.0], "cut_in_kmh": [70.0, 80.0, 60.0],
                          "long_dist": [30.0, 25.0, 60.0], "lat_vel": [0.8, 1.2, 0.5]})
    m = models.get("RSS")
    static = sc.bucket_lead(int(sc.lead_in_length(np.array([1.7]))[0]))
    lead, lat = falsify._integers(cases)
    x = jnp.asarray(cases.to_numpy())
    scn = scenarios.get("cut_in").crash_only()
    for smooth, tau in ((True, 0.3), (False, 1.0)):
        args = (x, lead, lat, np.ones(3, bool), m.params_cls(), jnp.asarray(tau))

        want = dict(enumerate(map(np.asarray, falsify._score_grad(
            *args, model=m, static=static, smooth=smooth))))
        folder = tmp_path / str(smooth)
        with _cache_in(folder) as programs:
            for step in ("exported", "kept", "export read"):
                if step == "export read":
                    for exe in programs.glob("*.xla"):
                        exe.unlink()
                engine._COMPILED.clear()
                got = engine.run_program(falsify._score_grad, scn, m, args, static=static,
                                         smooth=smooth)
                _equal(want, dict(enumerate(map(np.asarray, got))))
            assert len(list(programs.glob("*.jaxexport"))) == 1
