"""Benchmark of the DBN's LE filter per case: the DBN without shared tracks against
CC_human_driver, per case-step, side by side in one process.

    python sweeps/bench_le_filter.py [--cases 4096,65536] [--runs 5] [--prepass] [--kernel]
    python sweeps/bench_le_filter.py --window [--cases 128,1024] [--slices 366]

Cases are a Monte Carlo run's (``montecarlo.sample``, the uniform distribution: every
case has a lateral track of its own, as in Monte Carlo, perception and rare-event
runs). For each batch size each row compiles apart (``engine.prepare``, compilation
cache off) and reports the median of ``--runs`` steady runs of the whole scan:
``CC_human_driver`` (the baseline step), ``DBN, no shared tracks`` (every case
filters its own lateral track in the pre-pass, ``share=False``) and ``DBN, shared
readings`` (what Monte Carlo runs: one filter per distinct sequence of binned readings,
``engine.share_readings``; the time includes ``prepare``, which computes and searches
the readings every run); with ``--prepass`` also the pre-pass alone
(``engine.prepasses``), per case-slice; with ``--kernel`` also the DBN without shared
tracks with the opt-in filter kernel (``JAXCUTIN_KERNEL=1``,
:mod:`jaxcutin.lateral_evidence.kernel`), its outputs checked bit for bit against the XLA
filter's.

``--window`` times the bare filters on random evidence instead, the DBN's window filter
(vmapped ``window_update``) against the batched reformulation
(:mod:`jaxcutin.lateral_evidence.batched`), alternating, after checking that the two
agree bit for bit (batches of at least 128 cases: below that the vmapped filter's own
last bits differ). A benchmark, not a test: the machine is shared, so compare rows of
one run; ``uptime``'s load is printed.
"""

from __future__ import annotations

import argparse
import os
import time
from functools import partial

os.environ.setdefault("JAXCUTIN_NO_CACHE", "1")  # in-process compile times: no cache

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench import _median_time  # noqa: E402  (sweeps/, beside this script)

import jaxcutin  # noqa: E402
from jaxcutin import api, engine, montecarlo  # noqa: E402
from jaxcutin.lateral_evidence import batched  # noqa: E402
from jaxcutin.lateral_evidence import le_network as le  # noqa: E402
from jaxcutin.models import dbn  # noqa: E402


def load() -> str:
    return "load " + " / ".join(f"{x:.2f}" for x in os.getloadavg())


def median_s(fn, runs: int) -> float:
    """The median of ``runs`` timed calls after a warm-up (bench.py's)."""
    return _median_time(fn, runs)[0]


def timed(fn, *args, runs: int):
    """``(compile seconds, median run seconds)`` of a jitted function."""
    t = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t
    return compile_s, median_s(lambda: jax.block_until_ready(compiled(*args)), runs)


def _cases(n: int, name: str):
    scn = jaxcutin.scenarios.get("cut_in")
    frame = montecarlo.sample(0, 0, n, "uniform", montecarlo.default_ranges())
    frame = scn.case_frame(cases=frame)
    m = jaxcutin.models.get(name)
    cases, _ = scn.make_cases(frame, m, m.params_cls(), np.float64)
    return scn, m, api._with_protocol(cases, "jrc")


def _kernel(on: bool) -> None:
    """The DBN's filter kernel on or off for the programs traced from now on."""
    os.environ["JAXCUTIN_KERNEL"] = "1" if on else "0"
    engine._COMPILED.clear()
    jax.clear_caches()


def bench_cases(n: int, runs: int, prepass: bool, kernel: bool = False) -> list[dict]:
    rows = []
    _kernel(False)
    for name in ("CC_human_driver", "DBN"):
        scn, m, cases = _cases(n, name)
        static = scn.static(cases)
        steps = scn.n_steps(static)
        engine._COMPILED.clear()
        t0 = time.perf_counter()
        execute = engine.prepare(scn, m, cases, m.params_cls(), share=False)
        compile_s = time.perf_counter() - t0
        run_s = median_s(lambda ex=execute: ex(), runs)
        label = name if m.prepass is None else f"{name}, no shared tracks"
        rows.append({"what": label, "compile_s": compile_s, "run_s": run_s,
                     "ns": 1e9 * run_s / (n * steps)})
        if kernel and m.prepass is not None:  # the same with the filter kernel
            want = execute()
            _kernel(True)
            t0 = time.perf_counter()
            fast = engine.prepare(scn, m, cases, m.params_cls(), share=False)
            compile_s = time.perf_counter() - t0
            got = fast()
            assert all(np.asarray(want[k]).tobytes() == np.asarray(got[k]).tobytes()
                       for k in want), "the kernel's outputs differ"
            run_s = median_s(lambda ex=fast: ex(), runs)
            rows.append({"what": f"{name}, no shared tracks, filter kernel (bit for bit)",
                         "compile_s": compile_s, "run_s": run_s,
                         "ns": 1e9 * run_s / (n * steps)})
            _kernel(False)
        if m.prepass_key is not None:  # the tracks differ; their binned readings repeat
            engine._COMPILED.clear()
            t0 = time.perf_counter()
            engine.prepare(scn, m, cases, m.params_cls())
            compile_s = time.perf_counter() - t0
            p = engine.broadcast_params(m.params_cls(), n)
            distinct = len(engine.share_readings(scn, m, static, p, cases)[0])
            # prepare in the time: the readings' keys and their search are per-run work
            run_s = median_s(lambda s=scn, m=m, c=cases: engine.prepare(s, m, c, m.params_cls())(),
                runs)
            rows.append({"what": f"{name}, shared readings ({distinct:,} distinct; prepare "
                                 "timed)", "compile_s": compile_s, "run_s": run_s,
                         "ns": 1e9 * run_s / (n * steps)})
        if prepass and m.prepass is not None:  # the pre-pass alone
            p = engine.broadcast_params(m.params_cls(), n)
            pre = jax.jit(partial(engine.prepasses, scn, m, static))
            comp, run = timed(pre, p, cases, runs=runs)
            rows.append({"what": f"{name} pre-pass alone", "compile_s": comp, "run_s": run,
                         "ns": 1e9 * run / (n * steps)})
    cc = rows[0]["ns"]
    for r in rows:
        r["x_cc"] = r["ns"] / cc
    return rows


def bench_window(n: int, slices: int, runs: int) -> None:
    """The bare filters on random evidence (arbitrary jumps: mostly restarts)."""
    p = dbn.DBNParams()
    c, s = dbn.network(p)
    t = batched.fast_tables(jax.tree.map(np.asarray, c), s, dbn.GRID)
    factors = le.sigmoid_factors(p, dbn.GRID)
    rng = np.random.default_rng(0)
    e_dy0 = jnp.asarray(rng.integers(0, len(dbn.GRID.dy0_mess), (n, slices)), jnp.int32)
    e_v = jnp.asarray(rng.integers(0, len(dbn.GRID.v_mess), (n, slices)), jnp.int32)

    def one(ed, ev):
        def body(w, xs):
            w, p_le = le.window_update(s, c, w, *xs, factors)
            return w, p_le
        started = jnp.arange(slices) > 0
        return jax.lax.scan(body, le.window_start(s, jnp.float64), (started, ed, ev))[1]

    p2 = jnp.broadcast_to(factors[0][:, None], (len(dbn.GRID.dy0), n))
    p1 = jnp.broadcast_to(factors[1][:, None], (len(dbn.GRID.v), n))
    fns = {"window filter (vmapped window_update)": jax.jit(jax.vmap(one)),
           "batched (cases on the minor axis)":
               jax.jit(lambda a, b: batched.run(t, jnp.float64, a.T, b.T, p2, p1)[0].T)}
    compiled, times = {}, {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        compiled[name] = fn.lower(e_dy0, e_v).compile()
        print(f"{name}: compile {time.perf_counter() - t0:.2f} s")
        times[name] = []
    a, b = (np.asarray(f(e_dy0, e_v)) for f in compiled.values())
    assert np.array_equal(a.view(np.int64), b.view(np.int64)), "not bit for bit"
    for _ in range(runs):  # alternating: the same load for both
        for name, f in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(e_dy0, e_v))
            times[name].append(time.perf_counter() - t0)
    for name, ts in times.items():
        print(f"{name}: {np.median(ts) / (n * slices) * 1e9:.0f} ns per case-slice, median of "
              f"{runs} ({n:,} cases x {slices} slices; bit for bit equal)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="4096,65536", help="batch sizes, comma-separated")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--prepass", action="store_true", help="also the DBN's pre-pass alone")
    ap.add_argument("--kernel", action="store_true",
                    help="also the DBN with the opt-in filter kernel (JAXCUTIN_KERNEL=1)")
    ap.add_argument("--window", action="store_true", help="the bare filters instead")
    ap.add_argument("--slices", type=int, default=366)
    a = ap.parse_args()
    print(f"{load()} (start); JAX {jax.__version__}, {os.cpu_count()} CPUs")
    if a.window:
        for n in (int(x) for x in a.cases.split(",")):
            bench_window(n, a.slices, a.runs)
        print(f"{load()} (end)")
        return
    print("| cases | what | compile | run (median) | ns per case-step | x CC_human_driver |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in (int(x) for x in a.cases.split(",")):
        for r in bench_cases(n, a.runs, a.prepass, a.kernel):
            print(f"| {n:,} | {r['what']} | {r['compile_s']:.1f} s | {r['run_s']:.3f} s | "
                  f"{r['ns']:.0f} | {r['x_cc']:.1f} |", flush=True)
    print(f"{load()} (end)")


if __name__ == "__main__":
    main()
