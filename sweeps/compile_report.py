"""What a test run spends compiling: a pytest plugin, and its report.

    out=$(mktemp -d)
    JAXCUTIN_CACHE_DIR=$(mktemp -d) COMPILE_REPORT_DIR=$out PYTHONPATH=sweeps \\
        python -m pytest -m "not slow" -n 2 -p compile_report      # an empty cache: cold
    python sweeps/compile_report.py $out                          # the report

Each pytest process (each xdist worker) writes ``COMPILE_REPORT_DIR/<worker>.json``:

* per test, its wall time (setup, call and teardown) and JAX's own compile events
  (``jax.monitoring``: tracing, lowering, XLA's backend compile, what the persistent cache
  saved);
* every scan program that ``engine.prepare`` makes (``engine._compile``: a program not in
  this process's memory), with what fixes it (the scenario, every field of the model as
  the engine's export key names it, the scenario's static configuration, trace, the shared
  pre-pass's batch, the perception sample's shapes, dtype, parameters), its batch, when it
  started and the seconds it took (tracing or reading the export, then compiling or reading
  the executable).

Not counted as programs: ``engine.run_program``'s (the falsifier's gradient), the engine's
small jitted helpers, eager operations and subprocesses; JAX's events include them.
Programs prepared in threads side by side (a sweep's models) overlap in time, so their
seconds add up to more than the wall time they took.

The report says how many distinct programs the run made, what their first making cost
(the earliest, over every worker), how often one was made again (by the other worker, or
read back after a module released its programs), and how much would go if programs that
differ only in their batch, or only in the cut-in's lead-in bucket, were one: the figures
of docs/performance.md's "Issue 21's targets on this machine (2026-12-25)". A measuring
tool, not a test: nothing in the package changes.
"""

from __future__ import annotations

import collections
import json
import os
import sys
import time
from pathlib import Path

import pytest

_TEST = ["<collection>"]
_EVENTS: dict = collections.defaultdict(lambda: collections.defaultdict(float))
_PROGRAMS: list = []


def _describe(static, args) -> tuple[dict, int]:
    import jax
    import numpy as np

    from jaxcutin import engine

    scn, model, scn_static, trace = static
    params, cases, shared, q = args
    leaves = jax.tree.leaves(cases)
    n = int(np.shape(leaves[0])[0]) if leaves else 0
    what = {
        "scenario": f"{scn.name} ({type(scn).__qualname__})", "model": model.name,
        "fields": repr(engine._describe_model(model)), "static": repr(scn_static),
        "trace": bool(trace),
        "shared": None if shared is None else int(np.shape(jax.tree.leaves(shared[1])[0])[0]),
        "perception": None if q is None else repr(
            jax.tree.map(lambda x: (np.shape(x), np.dtype(x.dtype).name), q)),
        "dtype": str(np.asarray(cases.freq_hz).dtype), "params": str(jax.tree.structure(params)),
    }
    return what, n


def pytest_configure(config):
    import jax

    from jaxcutin import engine

    def on_event(event, duration, **_):
        _EVENTS[_TEST[0]][event] += duration
        _EVENTS[_TEST[0]][event + " (count)"] += 1

    jax.monitoring.register_event_duration_secs_listener(on_event)
    compile_ = engine._compile

    def timed(static, args):
        what, n = _describe(static, args)
        start = time.time()
        t = time.perf_counter()
        out = compile_(static, args)
        _PROGRAMS.append({"test": _TEST[0], "what": what, "cases": n, "start": start,
                          "seconds": time.perf_counter() - t})
        return out

    engine._compile = timed


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _TEST[0] = item.nodeid
    t = time.perf_counter()
    yield
    _EVENTS[item.nodeid]["wall"] += time.perf_counter() - t


def pytest_sessionfinish(session):
    folder = os.environ.get("COMPILE_REPORT_DIR")
    if not folder:
        return
    Path(folder).mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    (Path(folder) / f"{worker}.json").write_text(
        json.dumps({"events": _EVENTS, "programs": _PROGRAMS}))


def report(folder: Path) -> str:
    events, programs = collections.Counter(), []
    for path in sorted(folder.glob("*.json")):
        data = json.loads(path.read_text())
        for per_test in data["events"].values():
            events.update(per_test)
        programs += data["programs"]
    first: dict = {}  # a program's first making, over every worker (later ones: made again)
    for p in sorted(programs, key=lambda p: p["start"]):
        key = (json.dumps(p["what"], sort_keys=True), p["cases"])
        first.setdefault(key, p)

    from jaxcutin.engine import SMALL_BATCH  # the batches that run as one loop

    def merged(drop_cases: bool, drop_lead: bool) -> float:
        """Seconds saved if programs equal but for their batch / lead-in were one."""
        groups = collections.defaultdict(list)
        for p in first.values():
            w, n = dict(p["what"]), p["cases"]
            if drop_lead and w["scenario"].startswith("cut_in "):
                w["static"] = "lead"
            groups[(json.dumps(w, sort_keys=True), None if drop_cases and n <= SMALL_BATCH
                    else n)].append(p["seconds"])
        return sum(sum(s) - max(s) for s in groups.values())

    made = sum(p["seconds"] for p in first.values())
    again = sum(p["seconds"] for p in programs) - made
    by_cases = collections.Counter(n for _, n in first)
    lines = [
        f"tests: {events['wall']:.0f} s of the workers' time",
        f"JAX: tracing {events['/jax/core/compile/jaxpr_trace_duration']:.0f} s, lowering "
        f"{events['/jax/core/compile/jaxpr_to_mlir_module_duration']:.0f} s, XLA compiles "
        f"{events['/jax/core/compile/backend_compile_duration']:.0f} s "
        f"({events['/jax/core/compile/backend_compile_duration (count)']:.0f} programs, "
        f"small ones among them), the persistent cache saved "
        f"{max(0.0, events['/jax/compilation_cache/compile_time_saved_sec']):.0f} s",
        f"engine programs: {len(first)} distinct, {made:.0f} s to make them; "
        f"{len(programs) - len(first)} made again (by the other worker, or read back after a "
        f"module released its programs), {again:.0f} s",
        "distinct programs by batch: " + ", ".join(f"{n}: {c}" for n, c in sorted(
            by_cases.items())),
        f"saved if programs differing only in a batch of <= {SMALL_BATCH:,} cases were one: "
        f"{merged(True, False):.0f} s; only in the lead-in bucket: {merged(False, True):.0f} s;"
        f" both merges together: {merged(True, True):.0f} s (of the programs' seconds)",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) != 2 or not Path(sys.argv[1]).is_dir():
        sys.exit("usage: python sweeps/compile_report.py COMPILE_REPORT_DIR")
    print(report(Path(sys.argv[1])))
