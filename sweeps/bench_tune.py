"""Benchmark: one gradient step of the crash objective over the training grid.

    python sweeps/bench_tune.py [--runs 5] [--tau 0.1]

Compiles value-and-gradient of the relaxed objective (the engine and the DBN's own
code under smooth operations, jaxcutin.relaxed) over the training grid and times it:
median of --runs, compile apart. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import jaxcutin
from jaxcutin import relaxed
from jaxcutin import tuning as tune
from jaxcutin.models import dbn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--tau", type=float, default=tune.TAU)
    a = ap.parse_args()
    cases = tune.training_grid()
    c = relaxed.cases(cases)
    base = dbn.DBNParams()
    x = tune._to_x(base, threshold=True)
    step = jax.jit(jax.value_and_grad(
        lambda x: relaxed.objective(c, tune._from_x(x, base), a.tau)))
    t = time.perf_counter()
    compiled = step.lower(x).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(x))
    times = []
    for _ in range(a.runs):
        t = time.perf_counter()
        jax.block_until_ready(compiled(x))
        times.append(time.perf_counter() - t)
    steps = jaxcutin.scenarios.get("cut_in").n_steps(jaxcutin.scenarios.get("cut_in").static(c))
    print(f"training grid {len(cases):,} cases x {steps} steps: "
          f"compile {compile_s:.1f} s, one value-and-gradient step "
          f"{np.median(times):.2f} s median of {a.runs} (min {min(times):.2f} s)")


if __name__ == "__main__":
    main()
