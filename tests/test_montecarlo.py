"""`jaxcutin montecarlo`: sampled cases in chunks, resumable, with Wilson intervals."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import jaxcutin
from jaxcutin import cli
from jaxcutin import montecarlo as mc


def test_wilson_interval_by_hand():
    lo, hi = mc.wilson(10, 100)
    # (p + z^2/2n) / (1 + z^2/n) +- z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n)
    z, p, n = mc.Z95, 0.1, 100
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert (lo, hi) == pytest.approx((c - h, c + h))
    assert mc.wilson(0, 50)[0] == pytest.approx(0.0, abs=1e-15) and 0 < mc.wilson(0, 50)[1] < 0.1
    assert mc.wilson(50, 50)[1] == 1.0


def test_samples_are_per_chunk_reproducible_and_in_range():
    ranges = mc.parse_ranges("ego_kmh=20:100,lat_vel=0.5:1")
    a = mc.sample(3, 7, 5000, "uniform", ranges)
    assert a.equals(mc.sample(3, 7, 5000, "uniform", ranges))
    assert not a.equals(mc.sample(3, 8, 5000, "uniform", ranges))
    assert (a["cut_in_kmh"] < a["ego_kmh"]).all() and a["ego_kmh"].between(20, 100).all()
    assert a["lat_vel"].between(0.5, 1).all() and a["long_dist"].between(0.5, 130).all()
    g = mc.sample(0, 0, 1000, "grid", ranges)
    grid = jaxcutin.api.case_frame("all")
    assert len(g.merge(grid, on=list(g.columns))) >= 1000  # every case a grid case


def _run(out, cases=1500, chunk=500, **kw):
    return mc.montecarlo(cases, out, bar=False, models=["RSS"], chunk=chunk, **kw)


def _files(out: Path) -> dict:
    """Every file but the manifest (and the shared lock file a jax.distributed run's
    processes may leave: the last to release it removes it where it can)."""
    return {p.relative_to(out).as_posix(): p.read_bytes()
            for p in sorted(out.rglob("*")) if p.is_file()
            and p.name not in ("manifest.json", jaxcutin.io.RunLock.NAME)}


def test_resume_skips_written_chunks_and_equals_a_clean_run(tmp_path, capsys):
    clean, resumed = tmp_path / "clean", tmp_path / "resumed"
    est = _run(clean)
    assert list(est.columns) == ["model", "cases", "crashes", "crash_prob", "ci_low", "ci_high"]
    assert est["cases"].iloc[0] == 1500
    _run(resumed)
    (resumed / "chunks" / "part-00001.parquet").unlink()  # as if killed during chunk 1
    (resumed / "estimate.csv").unlink()
    # what a kill can leave: the temporary files of a chunk, its record and the manifest,
    # and a killed jax.distributed run's per-process lock file; a user's hidden files and
    # another run's folder inside this one stay
    left = [resumed / "chunks" / ".part-00001.parquet.jx-a1b2c3d4.tmp",
            resumed / "chunks" / "_records" / ".part-00001.json.jx-zz_9y8x7.tmp",
            resumed / ".manifest.json.jx-q0w9e8r7.tmp", resumed / ".jaxcutin.lock.1"]
    mine = [resumed / ".notes.personal.tmp", resumed / ".report.20261224.tmp",
            resumed / "other" / "manifest.json", resumed / "other" / ".x.csv.jx-abcdefgh.tmp"]
    for p in left + mine:
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(b"half")
    said = []
    mc.montecarlo(1500, resumed, progress=said.append, bar=False, models=["RSS"], chunk=500)
    assert said[0] == ("removed 3 temporary files an interrupted run left: "
                       ".manifest.json.jx-q0w9e8r7.tmp, "
                       "chunks/.part-00001.parquet.jx-a1b2c3d4.tmp, "
                       "chunks/_records/.part-00001.json.jx-zz_9y8x7.tmp"), said
    assert said[1].startswith("resuming: 2 of 3 chunks already written")
    assert not any(p.exists() for p in left) and all(p.exists() for p in mine)
    for p in mine:
        p.unlink()
    (resumed / "other").rmdir()
    assert _files(resumed) == _files(clean)
    manifest = json.loads((resumed / "manifest.json").read_text())
    assert manifest["chunks_done"] == [0, 1, 2] and manifest["settings"]["seed"] == 0
    chunk = pd.read_parquet(clean / "chunks" / "part-00002.parquet")
    assert list(chunk["case"]) == list(range(1000, 1500))
    assert {"ego_kmh", "cut_in_kmh", "long_dist", "lat_vel", "crash", "ended_early"} <= set(
        chunk.columns)


def test_damaged_truncated_and_foreign_chunks_are_recomputed(tmp_path):
    """A rerun verifies every chunk it would skip against its record (rows, bytes,
    SHA-256, the run and the index): a chunk truncated to half, one copied from another
    chunk (with its record) and one without a record are recomputed, each named in a
    line, and the files equal a clean run's."""
    clean, hurt = tmp_path / "clean", tmp_path / "hurt"
    _run(clean, cases=2000)
    _run(hurt, cases=2000)
    chunks = hurt / "chunks"
    part = chunks / "part-00001.parquet"
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    (chunks / "part-00000.parquet").write_bytes((chunks / "part-00003.parquet").read_bytes())
    (chunks / "_records" / "part-00000.json").write_text(
        (chunks / "_records" / "part-00003.json").read_text())
    (chunks / "_records" / "part-00002.json").unlink()
    (hurt / "estimate.csv").unlink()
    said = []
    est = mc.montecarlo(2000, hurt, progress=said.append, bar=False, models=["RSS"],
                        chunk=500)
    lines = "\n".join(said)
    assert "chunk chunks/part-00001.parquet: truncated" in lines, lines
    assert "chunk chunks/part-00000.parquet: foreign" in lines, lines
    assert "chunk chunks/part-00002.parquet: it has no record" in lines, lines
    assert "resuming: 1 of 4 chunks already written" in lines, lines
    assert _files(hurt) == _files(clean)
    assert est.equals(pd.read_csv(clean / "estimate.csv"))
    manifest = json.loads((hurt / "manifest.json").read_text())
    assert manifest["chunks_done"] == [0, 1, 2, 3]
    rec = manifest["chunk_records"]["00001"]
    assert rec["rows"] == 500 and rec["bytes"] == (clean / "chunks" / "part-00001.parquet"
                                                   ).stat().st_size
    assert not [q for q in hurt.rglob(".*") if q.is_file()]  # no lock or temporary file
    # the records keep out of a dataset read of the folder
    assert len(pd.read_parquet(hurt / "chunks")) == 2000


def test_a_second_run_into_a_locked_out_is_refused(tmp_path, capsys, monkeypatch):
    """While a run holds --out, a second montecarlo (or rare) into it says so in one
    line, exit 2, before anything compiles; the processes of one jax.distributed run share
    the folder, and two of the same rank do not."""
    out = tmp_path / "run"
    out.mkdir()
    monkeypatch.setattr(jaxcutin.api, "prepare", lambda *a, **k: pytest.fail("compiled"))
    with jaxcutin.io.RunLock(out, "Monte Carlo"):
        assert cli.main(["montecarlo", "--cases", "10", "--models", "RSS", "--out",
                         str(out)]) == 2
        err = capsys.readouterr().err
        assert "--out" in err and "is in use by another Monte Carlo run" in err, err
        assert f"(process {os.getpid()})" in err and err.count("\n") == 1, err
        with pytest.raises(jaxcutin.io.OutInUse):
            mc.montecarlo(10, out, bar=False, models=["RSS"])
    assert not (out / jaxcutin.io.RunLock.NAME).exists()  # removed on release
    with jaxcutin.io.RunLock(out, "Monte Carlo", 0, 2):
        jaxcutin.io.RunLock(out, "Monte Carlo", 1, 2).acquire().release()  # one run's
        with pytest.raises(jaxcutin.io.OutInUse):
            jaxcutin.io.RunLock(out, "Monte Carlo", 0, 2).acquire()  # another run's rank 0
        with pytest.raises(jaxcutin.io.OutInUse):
            jaxcutin.io.RunLock(out, "Monte Carlo").acquire()  # a single process
    assert not list(out.iterdir())


def test_a_jax_distributed_runs_last_process_removes_the_temporaries(tmp_path):
    """With several processes, a temporary file may be another process's write under way:
    none is removed on acquiring, and the last process to release removes them."""
    left = tmp_path / "chunks" / ".part-00003.parquet.jx-abcdefgh.tmp"
    left.parent.mkdir()
    left.write_bytes(b"half")
    first = jaxcutin.io.RunLock(tmp_path, "Monte Carlo", 0, 2, tidy=True).acquire()
    second = jaxcutin.io.RunLock(tmp_path, "Monte Carlo", 1, 2, tidy=True).acquire()
    assert first.removed == second.removed == [] and left.exists()
    first.release()
    assert left.exists()  # the other process may be writing it
    second.release()
    assert not left.exists() and not list(tmp_path.rglob(".*"))
    alone = jaxcutin.io.RunLock(tmp_path, "Monte Carlo", tidy=False)
    left.write_bytes(b"half")
    alone.acquire().release()
    assert left.exists()  # only where asked (io.check_unlocked does not tidy)


def test_a_jax_distributed_runs_last_process_logs_what_it_removed(tmp_path, monkeypatch):
    """The run's log says which files the last process removed (after its chunks, when it
    releases the folder); the other processes' logs say nothing of them."""
    from jaxcutin import montecarlo as mc

    left = tmp_path / ".manifest.json.jx-abcdefgh.tmp"  # a killed run's, before any chunk
    left.write_bytes(b"half")
    monkeypatch.setattr(mc, "_montecarlo", lambda *a: "estimate")  # the chunks: not run here
    other = jaxcutin.io.RunLock(tmp_path, "Monte Carlo", 0, 2, tidy=True).acquire()
    logs = {0: [], 1: []}
    monkeypatch.setattr(mc, "processes", lambda: (1, 2))
    assert mc.montecarlo(100, tmp_path, logs[1].append, chunk=50) == "estimate"
    assert left.exists() and logs[1] == []  # process 0 still holds the folder
    other.release()  # alone by then: removes it (a process without a log here)
    assert not left.exists()
    left.write_bytes(b"half")  # another killed run's; process 0 now comes last
    monkeypatch.setattr(mc, "processes", lambda: (0, 2))
    assert mc.montecarlo(100, tmp_path, logs[0].append, chunk=50) == "estimate"
    assert not left.exists()
    assert logs[0] == ["removed 1 temporary file an interrupted run left: "
                       ".manifest.json.jx-abcdefgh.tmp"]


def test_no_temporary_is_removed_without_the_lock(tmp_path, monkeypatch):
    """On a file system without locks (flock: ENOLCK) the run goes on unguarded, and then
    another run's temporary files may be live: none is removed; nor by a run refused
    because another holds the folder."""
    import errno
    import fcntl

    left = tmp_path / ".manifest.json.jx-abcdefgh.tmp"
    left.write_bytes(b"half")
    with jaxcutin.io.RunLock(tmp_path, "Monte Carlo"), pytest.raises(jaxcutin.io.OutInUse):
        jaxcutin.io.RunLock(tmp_path, "Monte Carlo", 0, 2, tidy=True).acquire()
    assert left.exists()

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    lock = jaxcutin.io.RunLock(tmp_path, "Monte Carlo", tidy=True).acquire()
    assert lock.removed == [] and left.exists()
    lock.release()


@pytest.mark.slow
def test_a_second_process_into_a_running_out_exits_2(tmp_path):
    """A real second `jaxcutin montecarlo` into the --out of one still running (in its
    chunks): one line, exit 2."""
    env = {**os.environ, "JAXCUTIN_NO_CACHE": "1"}
    args = [sys.executable, "-m", "jaxcutin", "montecarlo", "--cases", "400000", "--chunk",
            "2000", "--models", "RSS", "--out", str(tmp_path / "run")]
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env=env)
    try:
        deadline = time.time() + 120
        while not (tmp_path / "run" / "chunks" / "part-00000.parquet").exists() and \
                time.time() < deadline:
            time.sleep(0.05)
        second = subprocess.run(args, capture_output=True, text=True, env=env)
        assert first.poll() is None, "the first run ended before the second started"
    finally:
        first.kill()
        first.wait()
    assert second.returncode == 2, second.stderr
    assert second.stderr.count("\n") == 1 and "is in use by another Monte Carlo run" in \
        second.stderr, second.stderr


def test_other_settings_into_the_same_out_are_refused(tmp_path):
    out = tmp_path / "run"
    _run(out, cases=600)
    before = _files(out)
    with pytest.raises(ValueError, match="other settings .*seed"):
        _run(out, cases=600, seed=1)
    assert _files(out) == before
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("keep")
    with pytest.raises(ValueError, match="holds no Monte Carlo run"):
        _run(tmp_path / "other", cases=600)


def test_chunks_of_other_code_are_refused_and_dtype_objects_recorded(tmp_path):
    """The manifest records the code (package, a hash of its sources, JAX); a run of other
    code is refused, not mixed in; a numpy dtype object is recorded by its name."""
    out = tmp_path / "run"
    _run(out, cases=600)
    manifest = json.loads((out / "manifest.json").read_text())
    version = manifest["settings"]["version"]
    assert set(version) == {"package", "code_sha256", "jax"}
    manifest["settings"]["version"]["code_sha256"] = "0" * 16
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="other settings .*version"):
        _run(out, cases=600)
    run = mc.Run(600, models=["RSS"], chunk=300, dtype=np.float32)
    assert json.loads(json.dumps(run.settings()))["dtype"] == "float32"


@pytest.mark.parametrize("models", [["FSM", "DBN"], pytest.param(
    ["RSS", "CC_human_driver", "Reg157"], marks=pytest.mark.slow)])
def test_a_run_without_the_measures_has_the_same_crashes_and_no_measure_columns(tmp_path,
                                                                                models):
    """``measures=False`` (``--no-measures``) runs the crash-only scenario: every column it
    keeps equals the full run's bit for bit (FSM's surrogates, the DBN's pre-pass; the other
    baselines in the slow tier), the measures' columns are left out (not NaN), and the
    settings say so: a rerun of the other setting into either folder is refused."""
    full, lean = tmp_path / "full", tmp_path / "lean"
    est = mc.montecarlo(900, full, bar=False, models=models, chunk=600)
    est_lean = mc.montecarlo(900, lean, bar=False, models=models, chunk=600, measures=False)
    pd.testing.assert_frame_equal(est, est_lean)
    a, b = pd.read_parquet(full / "chunks"), pd.read_parquet(lean / "chunks")
    scn = jaxcutin.scenarios.get("cut_in")
    assert set(a.columns) - set(b.columns) == set(scn.measure_columns)
    assert list(b.columns) == [c for c in a.columns if c not in scn.measure_columns]
    pd.testing.assert_frame_equal(a[list(b.columns)], b)
    assert a["crash"].any() and a["impact_speed_kmh"].notna().any()  # the measures were on
    if "FSM" in models:  # its surrogates compared as numbers, not as empty columns
        assert a.loc[a["model"] == "FSM", "cfs"].notna().all()
    manifest = json.loads((lean / "manifest.json").read_text())
    assert manifest["settings"]["measures"] is False
    assert "measures" not in json.loads((full / "manifest.json").read_text())["settings"]
    with pytest.raises(ValueError, match="other settings .*measures"):
        mc.montecarlo(900, lean, bar=False, models=models, chunk=600)
    with pytest.raises(ValueError, match="other settings .*measures"):
        mc.montecarlo(900, full, bar=False, models=models, chunk=600, measures=False)
    with pytest.raises(ValueError, match="measures must be True or False"):
        mc.Run(10, measures="no")


def test_iterator_gives_the_same_chunks(tmp_path):
    parts = list(mc.iter_chunks(1200, models=["RSS"], chunk=500))
    assert [len(p) for p in parts] == [500, 500, 200]
    _run(tmp_path / "r", cases=1200)
    written = pd.read_parquet(tmp_path / "r" / "chunks" / "part-00002.parquet")
    pd.testing.assert_frame_equal(parts[2], written)


@pytest.mark.parametrize("argv, message", [
    (["--cases", "0"], "--cases must be a whole number >= 1"),
    (["--cases", "10", "--chunk", "0"], "--chunk must be a whole number in [1, 1,000,000]"),
    (["--cases", "10", "--ranges", "lat_vel=2:1"], "--ranges: lat_vel=2:1 is inverted"),
    (["--cases", "10", "--ranges", "speed=1:2"], "--ranges: unknown column 'speed'"),
    (["--cases", "10", "--ranges", "lat_vel=0:20"], "--ranges: lat_vel=0:20 is outside"),
    (["--cases", "10", "--ranges", "lat_vel=0"], "--ranges: lat_vel must be LOW:HIGH"),
    (["--cases", "10", "--distribution", "normal"], "--distribution must be one of uniform, grid"),
    (["--cases", "10", "--models", "FSM", "--out", "/proc/nope"], "cannot be written"),
    (["--cases", "10", "--scenario", "cut_out", "--no-measures"],
     "--no-measures: scenario cut_out folds no crash severity"),
])
def test_bad_input_names_the_flag_before_compiling(argv, message, tmp_path, capsys,
                                                   monkeypatch):
    monkeypatch.setattr(jaxcutin.api, "prepare", lambda *a, **k: pytest.fail("compiled"))
    args = ["montecarlo", *argv]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "out")]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


@pytest.mark.slow
def test_killed_run_resumes_to_the_clean_runs_files(tmp_path):
    """SIGKILL after some chunks, rerun: it completes, says what it skipped, and its files
    equal a clean run's bit for bit. The three processes share a compilation cache of
    their own (the kill comes after every compile: the programs are made in chunk 0),
    so only the first compiles."""
    env = {**os.environ, "JAXCUTIN_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("JAXCUTIN_NO_CACHE", None)
    args = [sys.executable, "-m", "jaxcutin", "montecarlo", "--cases", "12000", "--chunk",
            "2000", "--models", "RSS,Reg157", "--seed", "5"]
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    subprocess.run([*args, "--out", str(clean)], check=True, capture_output=True, env=env)
    p = subprocess.Popen([*args, "--out", str(killed)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 120
    while not (killed / "chunks" / "part-00001.parquet").exists() and time.time() < deadline:
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert not (killed / "estimate.csv").exists()
    r = subprocess.run([*args, "--out", str(killed)], check=True, capture_output=True,
                       text=True, env=env)
    assert "chunks already written, skipped" in r.stderr
    assert _files(killed) == _files(clean)
    assert not [q for q in killed.rglob(".*") if q.is_file()]  # no temporary file left


@pytest.mark.slow
def test_grid_distribution_agrees_with_the_grids(tmp_path, grid_results, dbn_grid):
    est = mc.montecarlo(20_000, tmp_path / "g", bar=False, distribution="grid", seed=1,
                        chunk=10_000).set_index("model")
    grid = pd.concat([grid_results, dbn_grid])
    for model, g in grid.groupby("model"):
        p = g["crash"].mean()
        se = math.sqrt(p * (1 - p) / 20_000)
        assert abs(est.loc[model, "crash_prob"] - p) < 3 * se, model


@pytest.mark.slow
def test_two_processes_through_jax_distributed_equal_one(tmp_path):
    """Two local processes joined by jax.distributed split the chunks (i mod 2); their
    files together equal one process's run, bit for bit."""
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "JAXCUTIN_NO_CACHE": "1"}
    args = [sys.executable, "-m", "jaxcutin", "montecarlo", "--cases", "9000", "--chunk",
            "2000", "--models", "RSS,Reg157", "--seed", "3"]
    one, two = tmp_path / "one", tmp_path / "two"
    subprocess.run([*args, "--out", str(one)], check=True, capture_output=True, env=env)
    dist = ["--coordinator", f"localhost:{port}", "--num-processes", "2"]
    procs = [subprocess.Popen([*args, "--out", str(two), *dist, "--process-id", str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env) for i in (0, 1)]
    logs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), logs
    assert _files(two) == _files(one)
    assert sorted(json.loads((two / "manifest.json").read_text())["chunks_done"]) == [0, 1, 2,
                                                                                      3, 4]


def test_lane_scenarios_sample_their_own_columns(tmp_path):
    ranges = mc.parse_ranges("velocity=30:90", "car_following")
    s = mc.sample(0, 0, 2000, "uniform", ranges, scenario="car_following")
    assert list(s.columns) == ["max_deceleration", "velocity"]
    assert s["velocity"].between(30, 90).all() and (s["max_deceleration"] > 0).all()
    est = mc.montecarlo(6000, tmp_path / "cf", bar=False, scenario="car_following",
                        distribution="grid", chunk=3000).set_index("model")
    grid = jaxcutin.sweep(scenario="car_following")
    for model, g in grid.groupby("model"):
        p = g["crash"].mean()
        assert abs(est.loc[model, "crash_prob"] - p) <= 3 * math.sqrt(p * (1 - p) / 6000), model
    with pytest.raises(ValueError, match="unknown column 'ego_kmh'"):
        mc.parse_ranges("ego_kmh=1:2", "cut_out")


def _dbn_run(out, said=None):
    return mc.montecarlo(1650, out, progress=None if said is None else said.append, bar=False,
                         models=["DBN"],
                         chunk=600, seed=3)


def test_a_dbn_run_makes_one_program_and_shares_its_filter_by_readings(tmp_path, monkeypatch):
    """Three chunks (the last, 450 cases, padded): every case its own lateral track, the
    filter shared by binned readings, and one program for the run, said in the log."""
    from jaxcutin import engine

    monkeypatch.setattr(engine, "_COMPILED", engine._Programs())
    plans = []
    real = engine.plan_sharing

    def watch(*a, **k):
        plans.append(real(*a, **k))
        return plans[-1]

    monkeypatch.setattr(engine, "plan_sharing", watch)
    said = []
    _dbn_run(tmp_path / "shared", said)
    assert "programs made (compiled, or read from the cache): DBN 1 (at most one per model)" \
        in said
    assert len(plans) == 3 and all(0 < len(p[0]) < p[2] <= 512 for p in plans)
    assert len({p[2] for p in plans}) == 1  # the last chunk in the first chunk's program


@pytest.mark.slow
def test_a_dbn_run_shared_by_readings_equals_one_filter_per_case(tmp_path, monkeypatch):
    from jaxcutin import engine

    monkeypatch.setattr(engine, "_COMPILED", engine._Programs())
    _dbn_run(tmp_path / "shared")
    monkeypatch.setattr(engine, "_COMPILED", engine._Programs())
    monkeypatch.setattr(engine, "plan_sharing", lambda *a, **k: (None, None, 0))
    _dbn_run(tmp_path / "alone")
    assert _files(tmp_path / "shared") == _files(tmp_path / "alone")
