"""Benchmark of the DBN's LE filter alone: dense against moving window, batched.

    python sweeps/bench_le_filter.py [--cases 29970] [--slices 366] [--runs 3] [--dense]

Random evidence, vmapped over cases, scanned over slices; compile time apart;
median of --runs. The dense filter (--dense) is slow: try it with --cases 2000.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxcutin  # noqa: F401  (float64)
from jaxcutin.lateral_evidence import le_network as le


def timed(fn, *args, runs: int):
    """``(compile seconds, median run seconds)`` of a jitted function."""
    t = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return compile_s, float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=29_970)
    ap.add_argument("--slices", type=int, default=366)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--dense", action="store_true", help="also time the dense filter")
    a = ap.parse_args()
    grid = le.LEGrid()
    c = le.cpts(le.LEParams(), grid)
    s = le.support(jax.tree.map(np.asarray, c))
    rng = np.random.default_rng(0)
    e_dy0 = jnp.asarray(rng.integers(0, len(grid.dy0_mess), (a.cases, a.slices)))
    e_v = jnp.asarray(rng.integers(0, len(grid.v_mess), (a.cases, a.slices)))
    steps = a.cases * a.slices
    window = jax.jit(jax.vmap(lambda x, y: le.window_sequence(s, c, x, y)))
    comp, run = timed(window, e_dy0, e_v, runs=a.runs)
    print(f"window {s.dy0_size} x {s.v_size}: compile {comp:.2f} s, run {run:.3f} s, "
          f"{run / steps * 1e9:.0f} ns per case-slice ({a.cases:,} cases x {a.slices} slices)")
    if a.dense:
        dense = jax.jit(jax.vmap(lambda x, y: le.filter_sequence(c, x, y)[1]))
        comp, run = timed(dense, e_dy0, e_v, runs=a.runs)
        print(f"dense {len(grid.dy0)} x {len(grid.v)}: compile {comp:.2f} s, run {run:.3f} s, "
              f"{run / steps * 1e9:.0f} ns per case-slice")


if __name__ == "__main__":
    main()
