"""``jaxcutin reproduce``: every table and figure of the paper, and a report."""

from __future__ import annotations

import argparse
import time

from .common import UsageError, _devices, _err


def add_parser(sub, common) -> None:
    r = sub.add_parser("reproduce", parents=[common],
                       help="every table and figure of the paper, and a report")
    r.add_argument("--out", required=True, help="output folder (new or empty, or use --force)")
    r.add_argument("--force", action="store_true",
                   help="write into a non-empty --out, replacing the files reproduce writes")


def run(a: argparse.Namespace) -> int:
    from .. import reproduce as rp

    t0 = time.perf_counter()
    try:
        rp.check_out(a.out, a.force)
    except ValueError as e:
        raise UsageError(str(e)) from None

    def progress(msg: str) -> None:
        _err(f"[{time.perf_counter() - t0:5.1f} s] {msg}")

    _err(f"jaxcutin reproduce: every table and figure of the paper into {a.out}, "
         f"{_devices()}")
    path = rp.reproduce(a.out, force=True, progress=progress, figure_worker=True)
    print(f"wrote {path} with its tables and figures ({time.perf_counter() - t0:.1f} s)")
    return 0
