"""Benchmark: every model's speed on the reference grids, its limit, and whole commands.

    python sweeps/bench.py                  # the full table (about 4 minutes on 2 cores)
    python sweeps/bench.py --update-readme  # the same, written into docs/performance.md
    python sweeps/bench.py --quick          # steady state only: no limits, no commands
    python sweeps/bench.py --dtype float32 --runs 5
    python sweeps/bench.py --agreement      # float32 against float64, case by case
    python sweeps/bench.py --scenario cut_out       # or car_following: its grid, its models
    python sweeps/bench.py --models DBN --dbn-params p.json   # e.g. {"slices": 15, ...}

One run measures, side by side:

* steady state: the median of ``--runs`` executions of each model's compiled scan
  over both grids (compile apart, with the persistent compilation cache off), ns per
  case-step (the scan's 366 steps per case) and the ratio to CC_human_driver's;
* the DBN without shared tracks: every case filters its own lateral track, as
  continuous Monte Carlo cases do (the grids' 29,970 cases share 18 tracks);
* the limit: XLA's cost analysis of one step of each model (floating-point
  operations and bytes accessed per case-step, the fused kernels per step) against
  this machine's measured peaks (a float64 matmul, and a stream triad with arrays in
  L2 cache and in main memory): how far each step is from compute and memory bounds;
* whole commands, cold (an empty compilation cache) and warm: the five-model sweep
  and ``jaxcutin reproduce``, with their peak memory.

A benchmark, not a test: this machine is shared and noisy, so compare within one run.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("JAXCUTIN_NO_CACHE", "1")  # in-process compile times: no cache

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import jaxcutin  # noqa: E402
from jaxcutin import api, engine  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def _median_time(fn, runs: int) -> tuple[float, float]:
    fn()  # warm-up
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(min(times))


def _grid(scen, speed_range: str, name: str, params, dtype):
    scn = api.check_scenario(scen)  # a name, or a Scenario (cut_in.CRASH_ONLY)
    frame = scn.case_frame(speed_range)
    m = jaxcutin.models.get(name)
    p = m.params_cls() if params is None else params
    cases, _ = scn.make_cases(frame, m, p, api.check_dtype(dtype))
    return scn, m, p, api._with_protocol(cases, "jrc")


def bench_models(models, dtype: str, runs: int, speed_range: str = "all",
                 scen="cut_in", params: dict | None = None,
                 unshared: bool = True) -> pd.DataFrame:
    """Steady state of each model's compiled scan; with ``unshared``, the pre-pass
    models once more with one pre-pass per case. ``scen``: a name or a Scenario."""
    rows = []
    for name in models:
        m = jaxcutin.models.get(name)
        variants = [True] + ([False] if unshared and m.prepass is not None else [])
        for share in variants:
            scn, m, p, cases = _grid(scen, speed_range, name, (params or {}).get(name), dtype)
            engine._COMPILED.clear()
            t0 = time.perf_counter()
            execute = engine.prepare(scn, m, cases, p, share=share)
            compile_s = time.perf_counter() - t0
            steps = scn.n_steps(scn.static(cases))
            med, low = _median_time(lambda ex=execute: ex(), runs)
            n = cases.n
            rows.append({"model": name if share else f"{name}, no shared tracks",
                         "cases": n, "steps": steps, "compile_s": compile_s,
                         "run_s": med, "run_s_min": low, "cases_per_s": n / med,
                         "ns_per_case_step": 1e9 * med / (n * steps)})
    df = pd.DataFrame(rows)
    ref = df.loc[df["model"] == "CC_human_driver", "ns_per_case_step"]
    df["x_cc"] = df["ns_per_case_step"] / ref.iloc[0] if len(ref) else np.nan
    return df


# ---- the limit -------------------------------------------------------------------------

def machine_peaks(runs: int = 5) -> dict:
    """This machine's float64 matmul rate and stream-triad bandwidth, under the same XLA
    flags as the simulations (jaxcutin's no-FMA ISA flag included)."""
    n = 1024
    a = jnp.asarray(np.random.default_rng(0).random((n, n)))
    mm = jax.jit(lambda x, y: x @ y).lower(a, a).compile()
    mm_s, _ = _median_time(lambda: mm(a, a).block_until_ready(), runs)
    out = {"matmul_gflops": 2 * n ** 3 / mm_s / 1e9}
    for where, size in (("l2", 32_768), ("dram", 16_777_216)):  # 3 x 256 KB; 3 x 128 MB
        reps = max(1, 50_000_000 // size)
        # one call, many passes (no dispatch per pass): read x and y, write x
        triad = jax.jit(lambda x, y, reps=reps: jax.lax.fori_loop(
            0, reps, lambda i, z: z * 0.5 + y, x))
        x, y = jnp.ones(size), jnp.full(size, 2.0)
        f = triad.lower(x, y).compile()
        t, _ = _median_time(lambda f=f, x=x, y=y: f(x, y).block_until_ready(), runs)
        out[f"stream_{where}_gbs"] = 3 * 8 * size * reps / t / 1e9
    return out


def _fusions(hlo: str) -> int:
    """Kernels XLA runs for one step: fusions and unfused ops of the entry computation."""
    entry = hlo[hlo.index("ENTRY"):]
    body = entry[:entry.index("\n}")]
    skip = ("parameter(", "constant(", "tuple(", "get-tuple-element(", "bitcast(")
    return sum(1 for line in body.splitlines()[1:] if "=" in line
               and not any(s in line for s in skip))


def step_cost(scen: str, name: str, params=None, dtype="float64", n: int = 4096) -> dict:
    """XLA's cost analysis of one main-phase step of ``n`` grid cases, per case-step."""
    scn, m, p, cases = _grid(scen, "all", name, params, dtype)
    take = partial(jax.tree.map, lambda x: np.asarray(x)[:n])
    c, pc = take(cases), take(engine.broadcast_params(p, cases.n, np.dtype(dtype)))
    static = scn.static(cases)
    _, n_lead, _ = engine.initial_carry(scn, m, static, *jax.tree.map(lambda x: x[0], (pc, c)))
    carry = jax.vmap(lambda p_, c_: engine.initial_carry(scn, m, static, p_, c_)[0])(pc, c)
    pre = None
    if m.prepass is not None:
        pre = jax.vmap(lambda p_, c_: m.prepass(p_, scn.lateral_track(c_, static)))(pc, c)
        pre = jax.tree.map(lambda a: a[:, n_lead], pre)
    k = jnp.int32(n_lead)

    def one(p_, c_, carry_, pre_):
        return engine.step(scn, m, p_, c_, carry_, k, None, pre_)[0]

    compiled = jax.jit(jax.vmap(one)).lower(pc, c, carry, pre).compile()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return {"flops": ca.get("flops", 0.0) / n, "bytes": ca.get("bytes accessed", 0.0) / n,
            "kernels": _fusions(compiled.as_text())}


def filter_cost(n: int = 4096) -> dict:
    """XLA's cost analysis of one slice of the DBN's window filter, per track."""
    from jaxcutin.lateral_evidence import le_network as le
    from jaxcutin.models import dbn

    p = dbn.DBNParams()
    c, sup = dbn.network(p)
    factors = le.sigmoid_factors(p, dbn.GRID)
    w = jax.vmap(lambda _: le.window_start(sup, jnp.float64))(jnp.arange(n))
    ed = jnp.asarray(np.random.default_rng(0).integers(0, 30, n), jnp.int32)
    ev = jnp.asarray(np.random.default_rng(1).integers(0, 23, n), jnp.int32)
    one = jax.vmap(lambda w_, a, b: le.window_update(sup, c, w_, True, a, b, factors))
    compiled = jax.jit(one).lower(w, ed, ev).compile()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return {"flops": ca.get("flops", 0.0) / n, "bytes": ca.get("bytes accessed", 0.0) / n,
            "kernels": _fusions(compiled.as_text())}


def limits(df: pd.DataFrame, scen: str, dtype: str, params: dict | None) -> pd.DataFrame:
    rows = []
    for _, r in df.iterrows():
        name = r["model"].split(",")[0]
        cost = step_cost(scen, name, (params or {}).get(name), dtype)
        if r["model"] != name:  # the DBN without shared tracks: its step plus a filter slice
            f = filter_cost()
            cost = {k: cost[k] + f[k] for k in cost}
        s = r["ns_per_case_step"] * 1e-9
        rows.append({"model": r["model"], "flops": cost["flops"], "bytes": cost["bytes"],
                     "kernels": cost["kernels"], "gflops": cost["flops"] / s / 1e9,
                     "gbs": cost["bytes"] / s / 1e9})
    return pd.DataFrame(rows)


# ---- whole commands ---------------------------------------------------------------------

# the command's own output is kept back, but for its last lines where it fails
_WRAPPER = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
            "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
            "r.returncode and sys.exit((r.stdout + r.stderr)[-6000:]); "
            "print(time.perf_counter() - t, "
            "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


# the baseline's package from another checkout (``--baseline DIR``), not the installed one
_FROM_TREE = ("import runpy, sys; sys.meta_path = [f for f in sys.meta_path "
              "if 'editable' not in repr(f).lower()]; sys.path.insert(0, {tree!r}); "
              "sys.argv = ['jaxcutin', *sys.argv[1:]]; "
              "runpy.run_module('jaxcutin', run_name='__main__')")


BASELINE_PYTHON = [sys.executable]  # --baseline-python: the baseline's own environment


def _jaxcutin(tree: str | None) -> list[str]:
    """The command line that runs ``jaxcutin`` from ``tree`` (None: this checkout)."""
    if tree is None:
        return [sys.executable, "-m", "jaxcutin"]
    return [BASELINE_PYTHON[0], "-c", _FROM_TREE.format(tree=str(Path(tree).resolve()))]


def _run_command(args: list[str], env: dict, tree: str | None = None,
                 prefix: list[str] | None = None) -> tuple[float, float]:
    """``(seconds, peak resident MB)`` of one run of ``jaxcutin ARGS`` (or ``prefix ARGS``)
    in a fresh process."""
    cmd = (prefix or _jaxcutin(tree)) + list(args)
    out = subprocess.run([sys.executable, "-c", _WRAPPER, *cmd], capture_output=True,
                         text=True, env=env, cwd=str(tree) if tree and prefix else None)
    if out.returncode:
        sys.exit(f"bench: {' '.join(cmd[-8:])} failed (exit {out.returncode}); its last "
                 f"output:\n{out.stderr}")
    seconds, kb = out.stdout.split()[-2:]
    return float(seconds), float(kb) / 1024


def bench_command(args: list[str], repeats: int, trees=(None,), warm_only: bool = False,
                  prefix: list[str] | None = None) -> dict:
    """Wall time of a whole ``jaxcutin`` command, cold (an empty compilation cache) then
    warm (again, with the cache the cold run filled), median of ``repeats``, and the
    largest peak memory, for each checkout of ``trees`` (None: this one; a path: the
    baseline), the checkouts taking turns so that the machine's load falls on both.
    ``args`` may hold ``{out}`` for a fresh folder."""
    res = {t: {"cold": [], "warm": [], "rss": 0.0} for t in trees}
    for _ in range(repeats):
        for tree in trees:
            _one_round(args, tree, warm_only, prefix, res[tree], tree or "this checkout")
    out = {tree: _medians(r) for tree, r in res.items()}
    return out if len(trees) > 1 else out[trees[0]]


def bench_alternating(variants: dict[str, list[str]], repeats: int) -> dict:
    """:func:`bench_command` for several command lines of this checkout, taking turns
    (each round: every variant cold, then warm, from its own empty cache)."""
    res = {k: {"cold": [], "warm": [], "rss": 0.0} for k in variants}
    for _ in range(repeats):
        for k, args in variants.items():
            _one_round(args, None, False, None, res[k], k)
    return {k: _medians(r) for k, r in res.items()}


def _one_round(args, tree, warm_only, prefix, r: dict, label: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "JAXCUTIN_CACHE_DIR": f"{tmp}/cache"}
        env.pop("JAXCUTIN_NO_CACHE", None)
        for tag in (("warm",) if warm_only else ("cold", "warm")):
            t, mb = _run_command([x.format(out=f"{tmp}/{tag}") for x in args], env, tree,
                                 prefix)
            r[tag].append(t)
            print(f"  {args[0]} ({label}) {tag}: {t:.1f} s", flush=True)
            r["rss"] = max(r["rss"], mb)


def _medians(r: dict) -> dict:
    return {"cold_s": float(np.median(r["cold"])) if r["cold"] else float("nan"),
            "warm_s": float(np.median(r["warm"])), "warm_s_min": min(r["warm"]),
            "peak_mb": r["rss"]}


def agreement(models) -> pd.DataFrame:
    a = jaxcutin.sweep(models=models, dtype="float64")
    b = jaxcutin.sweep(models=models, dtype="float32")
    rows = []
    for name in models:
        x, y = a[a["model"] == name], b[b["model"] == name]
        ttc = np.abs(x["min_ttc"].to_numpy() - y["min_ttc"].to_numpy())
        rows.append({
            "model": name, "cases": len(x),
            "crash_differs": int((x["crash"].to_numpy() != y["crash"].to_numpy()).sum()),
            "crash_type_differs": int((x["crash_type"].to_numpy()
                                       != y["crash_type"].to_numpy()).sum()),
            "min_ttc_max_abs_diff": float(np.nanmax(ttc)),
            "crash_pct_f64": 100 * x["crash"].mean(), "crash_pct_f32": 100 * y["crash"].mean(),
        })
    return pd.DataFrame(rows)


# ---- the report -------------------------------------------------------------------------

def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 30
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gb": mem,
            "python": platform.python_version(), "jax": jax.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "load": os.getloadavg()[0],
            "date": datetime.date.today().isoformat()}


def _fmt(v, digits=2):
    return f"{v:,.{digits}f}"


def markdown(mach: dict, peaks: dict | None, df: pd.DataFrame, lim: pd.DataFrame | None,
             cmds: dict, runs: int, dtype: str, load_end: float) -> str:
    lines = [
        f"Measured on {mach['date']} with `python sweeps/bench.py --update-readme` "
        f"(one run, every figure side by side): {mach['cpu']}, {mach['cores']} cores, "
        f"{mach['memory_gb']:.0f} GB, Python {mach['python']}, JAX {mach['jax']}, "
        f"`XLA_FLAGS={mach['xla_flags']}`; load average {mach['load']:.2f} at the start, "
        f"{load_end:.2f} at the end (the machine is shared). Steady state is the median of "
        f"{runs} runs of the compiled scan over both grids ({int(df['cases'].iloc[0]):,} "
        f"cases, {int(df['steps'].iloc[0])} steps each), {dtype}, compile apart (persistent "
        "cache off).",
        "",
    ]
    head = "| model | steady | ns per case-step | x CC_human_driver | compile |"
    sep = "| --- | --- | --- | --- | --- |"
    if lim is not None:
        head += " flops / case-step | bytes / case-step | kernels / step | GFLOP/s | GB/s |"
        sep += " --- | --- | --- | --- | --- |"
    lines += [head, sep]
    for i, r in df.iterrows():
        row = (f"| {r['model']} | {r['run_s']:.3f} s | {r['ns_per_case_step']:.1f} | "
               f"{r['x_cc']:.2f} | {r['compile_s']:.1f} s |")
        if lim is not None:
            x = lim.iloc[i]
            row += (f" {x['flops']:,.0f} | {x['bytes']:,.0f} | {x['kernels']} | "
                    f"{x['gflops']:.2f} | {x['gbs']:.1f} |")
        lines.append(row)
    main = df[~df["model"].str.contains(",")]
    lines += ["", f"All models: {main['run_s'].sum():.2f} s steady; the four baselines "
              f"{main[main['model'] != 'DBN']['run_s'].sum():.2f} s."]
    if peaks:
        lines += ["", f"This machine's peaks, same flags: float64 matmul "
                  f"{peaks['matmul_gflops']:.1f} GFLOP/s; stream triad "
                  f"{peaks['stream_l2_gbs']:.0f} GB/s with the arrays in L2 cache, "
                  f"{peaks['stream_dram_gbs']:.1f} GB/s from main memory."]
    if cmds:
        lines += ["", commands_markdown(cmds)]
    return "\n".join(lines) + "\n"


def _cell(r: dict, key: str) -> str:
    return "" if np.isnan(r[key]) else f"{r[key]:.1f} s"


def commands_markdown(cmds: dict, baseline: str | None = None) -> str:
    """Whole commands: cold, warm and peak memory, beside the baseline's where measured."""
    if baseline is None:
        lines = ["| command | cold (empty cache) | warm | peak memory |",
                 "| --- | --- | --- | --- |"]
        for name, r in cmds.items():
            lines.append(f"| `{name}` | {_cell(r, 'cold_s')} | {_cell(r, 'warm_s')} "
                         f"(min {r['warm_s_min']:.1f} s) | {r['peak_mb']:,.0f} MB |")
        return "\n".join(lines)
    lines = [f"| command | baseline ({baseline}) cold | warm | peak | now cold | warm | peak |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in cmds.items():
        b, n = r[baseline], r[None]
        lines.append(f"| `{name}` | {_cell(b, 'cold_s')} | {_cell(b, 'warm_s')} | "
                     f"{b['peak_mb']:,.0f} MB | {_cell(n, 'cold_s')} | {_cell(n, 'warm_s')} | "
                     f"{n['peak_mb']:,.0f} MB |")
    return "\n".join(lines)


def _pytest_prefix(tree: str | None) -> list[str]:
    """The fast tier's command line in ``tree`` (None: this checkout)."""
    run = "import sys, pytest; sys.exit(pytest.main(sys.argv[1:]))"
    if tree is None:
        return [sys.executable, "-c", run]
    run = ("import sys; sys.meta_path = [f for f in sys.meta_path if 'editable' not in "
           f"repr(f).lower()]; sys.path.insert(0, {str(Path(tree).resolve())!r}); " + run)
    return [BASELINE_PYTHON[0], "-c", run]


def whole_commands(a) -> dict:
    """``--commands``: the sweep, reproduce, Monte Carlo and the fast tier, each in fresh
    processes, here and (with ``--baseline``) in the baseline's checkout, taking turns."""
    trees = (a.baseline, None) if a.baseline else (None,)
    cmds = {}
    sweep = ["sweep", "--range", "all", "--models", "all", "--out", "{out}"]
    name = "jaxcutin sweep --range all --models all --out DIR"
    if a.baseline:
        cmds[name] = bench_command(sweep, a.cli_repeats, trees)
    else:  # the opt-out beside it, taking turns (a baseline may predate the flag)
        pair = bench_alternating({name: sweep, f"{name} --no-measures": [
            *sweep, "--no-measures"]}, a.cli_repeats)
        cmds.update(pair)
    if not a.no_reproduce:
        cmds["jaxcutin reproduce --out DIR"] = bench_command(["reproduce", "--out", "{out}"],
                                                             a.cli_repeats, trees)
    if a.montecarlo:
        mc = ["montecarlo", "--cases", str(a.montecarlo), "--models", "all", "--out", "{out}"]
        cmds[f"jaxcutin montecarlo --cases {a.montecarlo:,} --models all"] = bench_command(
            mc, 1, trees, warm_only=True)
        if not a.baseline:  # the opt-out beside it (a baseline may predate the flag)
            cmds[f"jaxcutin montecarlo --cases {a.montecarlo:,} --models all --no-measures"] = (
                bench_command([*mc, "--no-measures"], 1, trees, warm_only=True))
    if a.tests:
        fast = ["-m", "not slow", "-n", "2", "-q", "-p", "no:cacheprovider", "tests"]
        by_tree = {}
        for tree in trees:
            r = bench_command(fast, 1, (tree,), prefix=_pytest_prefix(tree))
            by_tree[tree] = r
        cmds["pytest -m 'not slow'"] = by_tree if len(trees) > 1 else by_tree[None]
    for k, v in cmds.items():
        print(k, v, flush=True)
    return cmds


def update_readme(text: str, path: Path = ROOT / "docs" / "performance.md", begin: str = BEGIN,
                  end: str = END) -> None:
    readme = path.read_text()
    if begin not in readme or end not in readme:
        sys.exit(f"{path} has no {begin} ... {end} block to replace")
    head, rest = readme.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{begin}\n{text}{end}{tail}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="cut_in", help="cut_in, cut_out or car_following")
    ap.add_argument("--models", default=None, help="default: the scenario's models")
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--range", dest="speed_range", default="all")
    ap.add_argument("--quick", action="store_true", help="steady state only")
    ap.add_argument("--cli-repeats", type=int, default=2)
    ap.add_argument("--update-readme", action="store_true",
                    help="write the table into docs/performance.md (between its bench markers)")
    ap.add_argument("--agreement", action="store_true", help="float32 against float64")
    ap.add_argument("--dbn-params", help="JSON file of DBN parameters (e.g. slices 15)")
    ap.add_argument("--commands", action="store_true",
                    help="whole commands only: sweep, reproduce (and --montecarlo, --tests)")
    ap.add_argument("--baseline-python", metavar="PYTHON",
                    help="with --baseline: the interpreter of the baseline's own environment "
                         "(its dependencies' versions; default: this one)")
    ap.add_argument("--baseline", metavar="DIR",
                    help="with --commands: the same beside a checkout of the baseline, e.g. "
                         "`git worktree add --detach ../base main`")
    ap.add_argument("--montecarlo", type=int, default=0, metavar="N",
                    help="with --commands: `montecarlo --cases N --models all`, warm cache "
                         "(without --baseline also with --no-measures)")
    ap.add_argument("--no-reproduce", action="store_true",
                    help="with --commands: leave out reproduce (about 2 minutes a checkout)")
    ap.add_argument("--tests", action="store_true",
                    help="with --commands: the fast tier, empty cache then warm")
    a = ap.parse_args()
    if a.runs < 1:
        ap.error("--runs must be >= 1")
    if a.baseline_python:
        BASELINE_PYTHON[0] = a.baseline_python
    if a.baseline and not (Path(a.baseline) / "jaxcutin" / "__init__.py").is_file():
        ap.error(f"--baseline {a.baseline!r}: no jaxcutin package in that folder")
    if a.montecarlo < 0:
        ap.error("--montecarlo must be >= 0")
    if a.commands:
        mach = machine()
        print(f"{mach['date']}: {mach['cpu']}, {mach['cores']} cores, load {mach['load']:.2f}",
              flush=True)
        cmds = whole_commands(a)
        print(f"\nMeasured {mach['date']} with `python sweeps/bench.py --commands"
              f"{' --baseline ' + a.baseline if a.baseline else ''}"
              f"{' --montecarlo ' + str(a.montecarlo) if a.montecarlo else ''}"
              f"{' --tests' if a.tests else ''}`: load {mach['load']:.2f} at the start, "
              f"{os.getloadavg()[0]:.2f} at the end; median of {a.cli_repeats} "
              "(Monte Carlo and the tests: one run).\n")
        print(commands_markdown(cmds, a.baseline))
        return
    models = api.scenario_models(a.scenario, a.models)
    mach = machine()
    print(f"{mach['date']}: {mach['cpu']}, {mach['cores']} cores, load {mach['load']:.2f}, "
          f"jax {mach['jax']}, XLA_FLAGS={mach['xla_flags']!r}", flush=True)
    pd.set_option("display.width", 200)
    params = ({"DBN": jaxcutin.models.params.load(jaxcutin.models.get("DBN"), a.dbn_params,
                                                  "--dbn-params")} if a.dbn_params else {})
    df = bench_models(models, a.dtype, a.runs, a.speed_range, a.scenario, params)
    print(df.to_string(index=False, float_format=lambda v: f"{v:,.3f}"), flush=True)
    peaks = lim = None
    cmds = {}
    if not a.quick:
        peaks = machine_peaks()
        print(peaks, flush=True)
        lim = limits(df, a.scenario, a.dtype, params)
        print(lim.to_string(index=False, float_format=lambda v: f"{v:,.2f}"), flush=True)
        sweep = ["sweep", "--scenario", a.scenario, "--models", ",".join(models), "--out",
                 "{out}"]
        cmds[f"jaxcutin {' '.join(sweep[:-2])} --out DIR"] = bench_command(sweep, a.cli_repeats)
        if a.scenario == "cut_in":
            cmds["jaxcutin reproduce --out DIR"] = bench_command(["reproduce", "--out", "{out}"],
                                                                 a.cli_repeats)
        for k, v in cmds.items():
            print(k, v, flush=True)
    text = markdown(mach, peaks, df, lim, cmds, a.runs, a.dtype, os.getloadavg()[0])
    print("\n" + text)
    if a.update_readme:
        update_readme(text)
        print("docs/performance.md updated")
    if a.agreement and a.scenario == "cut_in":
        print("\nfloat32 against float64, both grids:")
        print(agreement(models).to_string(index=False))


if __name__ == "__main__":
    main()
