"""XLA compile options against compile time, run time and bit equality, for one model.

    python sweeps/bench_compile_options.py MODEL [N] [--trace]
    python sweeps/bench_compile_options.py MODEL [N] [--trace] --unroll 1 --default-only

Lowers the model's scan over N off-grid cut-in cases (sweeps/snapshot.py's, default 400;
``--trace``: with the per-step rows) once, compiles it under each option set of OPTIONS
in this process, runs each executable (median of 5) and says whether every output is
bit for bit the default's. The persistent cache is off, so every compile is a compile.
Found on 2026-12-24 (docs/development.md): the options that compile faster change the
DBN's trace, so none is used. ``--unroll K``: the main phase's steps per loop iteration
instead of the engine's choice (:func:`jaxcutin.engine.unroll_for`), to time one against
two in fresh processes; ``--default-only``: XLA's default options alone.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np
from snapshot import offgrid

from jaxcutin import _config, api, engine

OPTIONS = [
    {},
    {"xla_backend_optimization_level": 0},
    {"xla_cpu_use_fusion_emitters": False},
    {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False},
    {"xla_llvm_disable_expensive_passes": True},
    {"xla_cpu_parallel_codegen_split_count": 1},
    {"xla_cpu_opt_preset": 0},
]


def lowered(model: str, n: int, trace: bool):
    """The model's lowered scan and its arguments, caught where the engine compiles it."""
    caught = {}

    def catch(static, args):
        caught["lowered"], caught["args"] = engine._run.lower(*static, *args), args
        return lambda *a: None

    real, engine._compile = engine._compile, catch
    try:
        api.prepare("cut_in", model, offgrid(n), trace=trace)
    finally:
        engine._compile = real
    return caught["lowered"], caught["args"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("n", type=int, nargs="?", default=400)
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--unroll", type=int, choices=(1, 2), help="steps per loop iteration")
    ap.add_argument("--default-only", action="store_true", help="no other XLA options")
    a = ap.parse_args()
    _config.configure_cache(enabled=False)
    if a.unroll:
        engine.unroll_for = lambda n_pad: a.unroll
    low, args = lowered(a.model, a.n, a.trace)
    reference = None
    for options in OPTIONS[:1] if a.default_only else OPTIONS:
        t0 = time.perf_counter()
        try:
            compiled = low.compile(compiler_options=options or None)
        except Exception as e:  # not an option of this jaxlib
            print(json.dumps({"options": options, "error": str(e).splitlines()[0]}))
            continue
        compile_s = time.perf_counter() - t0
        runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled(*args))
            runs.append(time.perf_counter() - t0)
        leaves = [np.asarray(x) for x in jax.tree.leaves(out)]
        reference = leaves if reference is None else reference
        equal = all(np.array_equal(x, y, equal_nan=True) for x, y in
                    zip(reference, leaves, strict=True))
        print(json.dumps({"model": a.model, "cases": a.n, "trace": a.trace,
                          "unroll": a.unroll or engine.unroll_for(engine.bucket_cases(a.n)),
                          "options": options,
                          "compile_s": round(compile_s, 2),
                          "run_s": round(float(np.median(runs)), 4), "bit_equal": equal}),
              flush=True)


if __name__ == "__main__":
    main()
