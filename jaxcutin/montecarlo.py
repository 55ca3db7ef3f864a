"""Monte Carlo over continuous cut-in cases: sampled, streamed in chunks, resumable.

Chunk ``i`` of a run holds cases ``i * chunk .. (i + 1) * chunk - 1``, drawn from
``numpy.random.default_rng([seed, i])``: a chunk depends only on the seed, the
settings and its own index, so chunks can be run in any order, skipped when already
written, and a resumed run's files equal an uninterrupted run's bit for bit. Every
chunk runs every model through the engine's compiled scan (the last chunk padded to
the chunk size, so one program per model), so memory does not grow with the number
of cases. Each chunk written gets a record (its rows, bytes and SHA-256, and the run's
settings digest: :func:`jaxcutin.io.write_record`), and a rerun reuses a chunk only where
its file matches its record: a damaged, truncated or foreign one is recomputed, named in
a line. One run at a time per folder (:class:`jaxcutin.io.RunLock`).

Distributions (cut-in): ``uniform`` samples each column uniformly in its range, the
cut-in speed below the ego's (uniform between its range's low end and the smaller of
its high end and the ego speed); ``grid`` samples the two grids' own 29,970 cases
uniformly (with replacement), so its estimate estimates the grids' crash %; a
distribution file (``FILE.json``, :mod:`jaxcutin.distributions`) samples traffic's
cut-ins as it describes them, and every case carries its exact ``log_f``.

The estimate's interval is Wilson's score interval at 95 % for each model's crash
probability (binomial: the cases are independent draws).

``measures=False`` (cut-in; the CLI's ``--no-measures``) runs the scenario without its
crash severity and criticality measures (:meth:`~jaxcutin.scenarios.base.Scenario.crash_only`):
the chunks lack the measures' columns (``Scenario.measure_columns``), the rest is the full
run's bit for bit, and the scans are faster.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from . import api, checks, engine, io, scenarios, stats
from . import models as model_registry
from .models import params as model_params
from .progress import progress_bar
from .scenarios import cut_in
from .stats import Z95, wilson  # noqa: F401 (Z95: part of this module's API)

DISTRIBUTIONS = ("uniform", "grid")
DEFAULT_RANGES = {"ego_kmh": (5.0, 150.0), "cut_in_kmh": (0.0, 150.0),
                  "long_dist": (0.5, 130.0), "lat_vel": (0.0, 2.5)}
MAX_CHUNK = 1_000_000


def default_ranges(scenario: str = "cut_in") -> dict:
    """The sampled ranges when none are given: cut-in's above, a lane scenario's valid
    ranges."""
    if scenario == "cut_in":
        return dict(DEFAULT_RANGES)
    # a bound the cases may not take is stepped over by one float (samples lie in [lo, hi))
    return {k: (float(np.nextafter(v[0], v[1])) if not v[2] else float(v[0]), float(v[1]))
            for k, v in scenarios.get(scenario).ranges.items()}


def parse_ranges(text: str | None, scenario: str = "cut_in") -> dict:
    """``ego_kmh=5:150,lat_vel=0:2.5`` -> ``{column: (low, high)}`` over the defaults."""
    ranges = default_ranges(scenario)
    if not text:
        return ranges
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        if name not in ranges:
            raise ValueError(f"ranges: unknown column {name!r}; allowed: "
                             f"{', '.join(ranges)}")
        lo, sep2, hi = value.partition(":")
        try:
            ranges[name] = (float(lo), float(hi))
        except ValueError:
            raise ValueError(f"ranges: {name} must be LOW:HIGH in numbers; got {value!r}") \
                from None
        if not sep or not sep2:
            raise ValueError(f"ranges: {name} must be LOW:HIGH; got {item!r}")
    return ranges


def check_args(cases: int, chunk: int, distribution: str, ranges: Mapping,
               scenario: str = "cut_in") -> None:
    """Raise ``ValueError`` naming the argument and its allowed values."""
    scn = scenarios.get(scenario)
    checks.integer(cases, "cases", 1)
    checks.integer(chunk, "chunk", 1, MAX_CHUNK)
    if distribution not in DISTRIBUTIONS and not _is_file(distribution):
        raise ValueError(f"distribution must be one of {', '.join(DISTRIBUTIONS)} or a "
                         f"distribution file (.json); got {distribution!r}")
    if _is_file(distribution) and scenario != "cut_in":
        raise ValueError("distribution: a distribution file describes cut-in cases; "
                         f"--scenario {scenario} takes uniform or grid")
    for name, (lo, hi) in ranges.items():
        if name not in scn.case_columns:
            raise ValueError(f"ranges: unknown column {name!r}")
        vlo, vhi, lo_in, hi_in = scn.ranges[name]
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
            raise ValueError(f"ranges: {name}={lo:g}:{hi:g} is inverted or not finite")
        ok_lo = lo >= vlo if lo_in else lo > vlo
        ok_hi = hi <= vhi  # samples lie below hi, so an excluded upper bound is never taken
        if not (ok_lo and ok_hi):
            raise ValueError(f"ranges: {name}={lo:g}:{hi:g} is outside the cases' valid "
                             f"range [{vlo:g}, {vhi:g}] {scn.units.get(name, '')}".rstrip())
    if scenario == "cut_in" and ranges["ego_kmh"][0] <= ranges["cut_in_kmh"][0]:
        raise ValueError("ranges: the lowest ego_kmh must be above the lowest cut_in_kmh (the "
                         "cut-in car is the slower one)")


def _is_file(distribution) -> bool:
    """A distribution file (:mod:`jaxcutin.distributions`) rather than a box's name."""
    from . import distributions as dists

    return isinstance(distribution, dists.Distribution) or (
        isinstance(distribution, (str, Path)) and str(distribution).endswith(".json"))


def sample(seed: int, index: int, size: int, distribution, ranges: Mapping,
           grid: pd.DataFrame | None = None, scenario: str = "cut_in") -> pd.DataFrame:
    """Chunk ``index``'s cases (the scenario's case columns; cut-in: ``ego_kmh,
    cut_in_kmh, long_dist, lat_vel``); from a distribution file (a loaded
    :class:`~jaxcutin.distributions.Distribution`) with each case's ``log_f``."""
    rng = np.random.default_rng([int(seed), int(index)])
    scn = scenarios.get(scenario)
    columns = list(scn.case_columns)
    if not isinstance(distribution, str):  # a Distribution
        cases = distribution.sample(rng, size)[columns]
        return cases.assign(log_f=distribution.log_pdf(cases))
    if distribution == "grid":
        grid = scn.case_frame("all") if grid is None else grid
        pick = rng.integers(0, len(grid), size)
        return grid.iloc[pick][columns].reset_index(drop=True)
    if scenario != "cut_in":
        u = rng.random((size, len(columns)))
        return pd.DataFrame({c: ranges[c][0] + (ranges[c][1] - ranges[c][0]) * u[:, j]
                             for j, c in enumerate(columns)})
    u = rng.random((size, 4))
    (e0, e1), (c0, c1) = ranges["ego_kmh"], ranges["cut_in_kmh"]
    (g0, g1), (v0, v1) = ranges["long_dist"], ranges["lat_vel"]
    ego = e0 + (e1 - e0) * u[:, 0]
    top = np.minimum(c1, ego)
    cut = c0 + (top - c0) * u[:, 1]  # u < 1: below the ego's speed
    return pd.DataFrame({"ego_kmh": ego, "cut_in_kmh": cut, "long_dist": g0 + (g1 - g0) * u[:, 2],
                         "lat_vel": v0 + (v1 - v0) * u[:, 3]})


class Run:
    """A Monte Carlo run's settings, chunks and files (see :func:`montecarlo`)."""

    def __init__(self, cases: int, seed: int = 0, models=None, chunk: int = 100_000,
                 distribution: str = "uniform", ranges: Mapping | None = None,
                 protocol: str = "jrc", params: Mapping | None = None,
                 dtype: str = "float64", scenario: str = "cut_in", measures: bool = True):
        self.scn = api.check_scenario(scenario)
        self.scenario = scenario
        self.measures = api.check_measures(self.scn, measures)
        given = {k: tuple(map(float, v)) for k, v in (ranges or {}).items()}
        self.ranges = {**default_ranges(scenario), **given}
        check_args(cases, chunk, distribution, self.ranges, scenario)
        checks.seed(seed)
        self.models = api.scenario_models(scenario, models)
        api.check_protocol(protocol, scenario)
        dtype = np.dtype(api.check_dtype(dtype)).name  # a name in the manifest (np.float32 too)
        self.params = api.check_params(self.models, params)
        self.cases, self.seed, self.chunk = int(cases), int(seed), int(chunk)
        self.distribution, self.protocol, self.dtype = distribution, protocol, dtype
        self.n_chunks = -(-self.cases // self.chunk)
        self._grid = self.scn.case_frame("all") if distribution == "grid" else None
        self.dist = None
        if _is_file(distribution):
            from . import distributions as dists

            try:
                self.dist = (distribution if isinstance(distribution, dists.Distribution)
                             else dists.load(distribution))
            except (ValueError, OSError) as e:
                raise ValueError(f"distribution {distribution}: {e}") from None
            self.distribution = "file"

    def settings(self) -> dict:
        """What fixes the results (the manifest's; a rerun must match it)."""
        return {"version": io.code_version(), "scenario": self.scenario, "cases": self.cases,
                "seed": self.seed,
                "chunk": self.chunk, "distribution": self.distribution,
                "ranges": ({k: list(v) for k, v in self.ranges.items()} if self.dist is None
                           else None),
                **({"distribution_file": self.dist.to_dict()} if self.dist is not None else {}),
                "models": self.models, "protocol": self.protocol, "dtype": self.dtype,
                "params": {n: model_params.to_dict(p) for n, p in self.params.items()},
                **({} if self.measures else {"measures": False})}

    def chunk_cases(self, index: int) -> pd.DataFrame:
        size = min(self.chunk, self.cases - index * self.chunk)
        return sample(self.seed, index, size, self.dist or self.distribution, self.ranges,
                      self._grid, self.scenario)

    def run_chunk(self, index: int) -> pd.DataFrame:
        """Every model's results for chunk ``index`` (the sampled case values included)."""
        frame = self.chunk_cases(index)
        log_f = frame.pop("log_f") if "log_f" in frame else None
        n = len(frame)
        if self.scenario == "cut_in":
            frame = frame.assign(speed_range="sampled")[["speed_range", *cut_in.CASE_COLUMNS]]
        parts = []
        for name in self.models:
            # every chunk as large as the first: one compiled program per model
            execute, extra = api.prepare(self.scenario, name, frame, self.params[name],
                                         self.dtype, self.protocol, min_cases=self.chunk,
                                         measures=self.measures)
            out = {k: np.asarray(v) for k, v in execute().items()}
            part = self.scn.result_frame(model_registry.get(name), frame, extra, out,
                                         self.protocol)
            if not self.measures:  # never folded: left out, not NaN that reads as a result
                part = part.drop(columns=list(self.scn.measure_columns), errors="ignore")
            parts.append(part)
        res = pd.concat(parts, ignore_index=True)
        res.insert(1, "case", np.tile(index * self.chunk + np.arange(n), len(self.models)))
        if log_f is not None:  # each case's exact log-density under the distribution file
            res["log_f"] = np.tile(log_f.to_numpy(), len(self.models))
        return res

    def __iter__(self) -> Iterator[pd.DataFrame]:
        for i in range(self.n_chunks):
            yield self.run_chunk(i)


def iter_chunks(cases: int, **settings) -> Iterator[pd.DataFrame]:
    """Result chunks of a Monte Carlo run, one frame per chunk, without files."""
    return iter(Run(cases, **settings))


def estimate(counts: Mapping[str, tuple[int, int]]) -> pd.DataFrame:
    """Per model: cases, crashes, crash_prob and its Wilson 95 % interval, from
    ``{model: (cases, crashes)}``."""
    return stats.wilson_table(pd.DataFrame(
        [{"model": m, "cases": n, "crashes": k} for m, (n, k) in counts.items()],
        columns=["model", "cases", "crashes"]))


def _part(out: Path, i: int) -> Path:
    return out / "chunks" / f"part-{i:05d}.parquet"


def _write_parquet(df: pd.DataFrame, path: Path) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    return io.replace_atomic(path, lambda f: pq.write_table(table, f))


def _counts(out: Path, run: Run) -> dict:
    import pyarrow.parquet as pq

    counts = {m: [0, 0] for m in run.models}
    for i in range(run.n_chunks):
        t = pq.read_table(_part(out, i), columns=["model", "crash"]).to_pandas()
        for m, g in t.groupby("model", sort=False):
            counts[m][0] += len(g)
            counts[m][1] += int(g["crash"].sum())
    return {m: tuple(v) for m, v in counts.items()}


def check_out(out, run: Run) -> Path:
    """``out`` for ``run``: new, empty, or holding a run with the very same settings."""
    return io.check_run_out(out, json.loads(json.dumps(run.settings())), "Monte Carlo")


def processes() -> tuple[int, int]:
    """``(this process's index, number of processes)``: JAX's, after
    ``jax.distributed.initialize`` (:func:`start_distributed`); ``(0, 1)`` alone."""
    import jax

    return jax.process_index(), jax.process_count()


def start_distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a run of several processes or hosts through ``jax.distributed`` (its
    coordinator service: every process gets its index and the count; chunk ``i`` is
    run by process ``i mod count``)."""
    import jax

    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)


def montecarlo(cases: int, out, progress: Callable[[str], None] | None = None,
               bar: bool | None = None, **settings) -> pd.DataFrame | None:
    """Run (or resume) a Monte Carlo run into ``out``: ``chunks/part-NNNNN.parquet``,
    ``manifest.json``, and ``estimate.csv`` once every chunk is written. Returns the
    estimate (one row per model), or None where other processes of the run still have
    chunks to write. ``settings``: those of :class:`Run`. With several processes
    (:func:`start_distributed`) each runs its share of the chunks into the same ``out``
    (a folder they all see); the last to finish writes the estimate.

    Every chunk written gets a record (``chunks/_records/part-NNNNN.json``: the run's
    settings digest, the chunk's index, rows, bytes and SHA-256); a rerun reuses a chunk
    only where its file matches its record, and recomputes a missing, damaged, truncated
    or foreign one, saying which and why. One run at a time per ``out`` (a lock file;
    the processes of one ``jax.distributed`` run share it): another raises
    :class:`jaxcutin.io.OutInUse`."""
    run = Run(cases, **settings)
    out = check_out(out, run)
    rank, size = processes()
    lock = io.RunLock(out, "Monte Carlo", rank, size, tidy=True)
    try:
        with lock:  # a single process tidies on acquiring, a distributed run's last on release
            if lock.removed and progress is not None:
                progress(lock.removed_line())
            return _montecarlo(run, out, rank, size, progress, bar)
    finally:  # also where the run failed: the last process tidied as it let go
        if size > 1 and lock.removed and progress is not None:
            progress(lock.removed_line())


def _montecarlo(run: Run, out: Path, rank: int, size: int, progress, bar):
    mine = [i for i in range(run.n_chunks) if i % size == rank]
    say = progress or (lambda s: None)
    digest = io.settings_digest(run.settings())
    records = {}
    for i in mine:  # every chunk it would skip, verified against its record
        part = _part(out, i)
        if not part.exists():
            continue
        why = io.check_part(part, digest, i, _rows(run, i))
        if why is None:
            records[i] = io.read_record(part)
        else:
            say(f"chunk {part.relative_to(out)}: {why}; recomputing it")
    _write_manifest(out, run, records)
    done = sorted(records)
    if done:
        say(f"resuming: {len(done)} of {len(mine)} chunks already written, skipped (their "
            "rows and SHA-256 match their records)")
    todo = [i for i in mine if i not in records]
    tq = progress_bar(sum(min(run.chunk, run.cases - i * run.chunk) for i in todo), "cases",
                      "montecarlo", bar, unit_scale=True) if todo else None
    t0, n_run = time.perf_counter(), 0
    made = {m: engine.PROGRAMS[m] for m in run.models}
    for i in todo:
        res = run.run_chunk(i)
        _write_parquet(res, _part(out, i))
        records[i] = io.write_record(_part(out, i), digest, i)
        _write_manifest(out, run, records)
        n = len(res) // len(run.models)
        n_run += n
        if tq is not None:
            tq.update(n)
        else:
            rate = n_run / (time.perf_counter() - t0)
            left = sum(min(run.chunk, run.cases - j * run.chunk) for j in todo) - n_run
            say(f"chunk {i + 1}/{run.n_chunks}: {n:,} cases, {rate:,.0f} cases/s, "
                f"ETA {left / rate:.0f} s")
    if tq is not None:
        tq.close()
    if todo:
        made = {m: engine.PROGRAMS[m] - k for m, k in made.items()}
        say("programs made (compiled, or read from the cache): " + ", ".join(
            f"{m} {k}" for m, k in made.items()) + (
            " (at most one per model)" if set(made.values()) <= {0, 1} else ""))
    # the other processes' chunks: done where their files match their records
    for i in range(run.n_chunks):
        part = _part(out, i)
        if i not in records and part.exists() and io.check_part(part, digest, i,
                                                                _rows(run, i)) is None:
            records[i] = io.read_record(part)
    if len(records) < run.n_chunks:
        say(f"process {rank} of {size}: its chunks are written; the estimate comes with the "
            "last process to finish (or a rerun)")
        return None
    est = estimate(_counts(out, run))
    io.write_csv_atomic(est, out / "estimate.csv")
    _write_manifest(out, run, records)
    return est


def _rows(run: Run, index: int) -> int:
    """The rows of chunk ``index``'s file: its cases times the models."""
    return min(run.chunk, run.cases - index * run.chunk) * len(run.models)


def _write_manifest(out: Path, run: Run, records: Mapping[int, dict]) -> None:
    """The settings and the chunks written with their records, as this process knows them
    (every process may write it: atomic; the last one knows them all)."""
    doc = {"settings": run.settings(), "chunks": run.n_chunks, "chunks_done": sorted(records),
           "chunk_records": {f"{i:05d}": {k: records[i][k] for k in ("rows", "bytes", "sha256")}
                             for i in sorted(records)},
           "interval": "Wilson score interval, 95 %, per model"}
    io.replace_atomic(out / "manifest.json",
                      lambda f: f.write(json.dumps(doc, indent=1, sort_keys=True) + "\n"),
                      mode="w")
