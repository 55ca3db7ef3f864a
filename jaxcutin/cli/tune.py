"""``jaxcutin tune``: fit the DBN's LE sigmoid with jax.grad (optax Adam)."""

from __future__ import annotations

import argparse

from .. import io
from .common import UsageError, _err, _flagged


def add_parser(sub, common) -> None:
    t = sub.add_parser("tune", parents=[common],
                       help="fit the DBN's LE sigmoid with jax.grad (optax Adam)")
    t.add_argument("--objective", default="labels",
                   help="labels (default): lane-change labels of the paper's calibration "
                        "scenario; crashes: soft crashes and braking comfort through the "
                        "relaxed simulator on a training grid")
    t.add_argument("--out", required=True, help="the --dbn-params JSON file to write")
    t.add_argument("--steps", type=int, default=300, help="optimiser steps (default 300)")
    t.add_argument("--lr", type=float, default=0.05, help="Adam's learning rate (default 0.05)")
    t.add_argument("--seed", type=int, default=0,
                   help="0: start at the paper's constants; other: a perturbed start")


def run(a: argparse.Namespace) -> int:
    from .. import tuning as tune

    try:
        tune.check_args(a.objective, a.steps, a.lr)
        out = io.check_out_file(a.out)
    except ValueError as e:
        raise UsageError(_flagged(str(e))) from None
    every = max(1, a.steps // 20)

    def progress(step: int, loss: float) -> None:
        if step % every == 0 or step == a.steps:
            _err(f"step {step:5d}  loss {loss:.6f}")

    try:
        r = tune.tune(a.objective, a.steps, a.lr, a.seed, progress=progress)
    except tune.TuneError as e:
        raise UsageError(str(e)) from None
    tune.write_params(r.params, out)
    paper = r.start if a.seed == 0 else None
    print(f"loss {r.losses[0]:.4f} -> {r.losses[-1]:.4f} in {a.steps} steps")
    for name in tune.NAMES:
        ref = f" (start {getattr(paper, name):.4g})" if paper is not None else ""
        print(f"{name} = {getattr(r.params, name):.6g}{ref}")
    how = (f"balanced accuracy {r.balanced_accuracy:.3f}" if a.objective == "labels"
           else "fitted with the constants")
    print(f"threshold = {r.params.threshold:.4g} ({how})")
    print(f"wrote {out}; use it with jaxcutin sweep --models DBN --dbn-params {out}")
    return 0
