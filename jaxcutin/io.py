"""Output files: JRC-FSM's folder layout, summaries, all written atomically.

Every file is first written to a temporary file in its target folder and then
renamed over the target, so an interrupted sweep leaves either the old file or
the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import pandas as pd

JRC_COLUMNS = {"crash": "Crash", "crash_type": "Crash type", "min_ttc": "minTTC",
               "pfs": "PFS", "cfs": "CFS"}


def check_out_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and prove it writable; raise ``ValueError`` naming it if not."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".jaxcutin-probe-"):
            pass
    except OSError as e:
        raise ValueError(f"--out {str(out)!r} cannot be written: {e.strerror or e}") from None
    return out


def check_out_file(path: str | os.PathLike) -> Path:
    """Check that ``path`` can be created as a file (its folder exists or can be made)."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"--out {str(p)!r} is a folder; give a file name such as trace.csv")
    check_out_dir(p.parent if str(p.parent) else ".")
    return p


def replace_atomic(path: str | os.PathLike, write, mode: str = "wb") -> Path:
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **({"newline": ""} if "b" not in mode else {})) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_csv_atomic(df: pd.DataFrame, path: str | os.PathLike, **kwargs) -> Path:
    """``df.to_csv(path)`` through a temporary file and a rename."""
    return replace_atomic(path, lambda f: df.to_csv(f, index=False, **kwargs), mode="w")


def jrc_frames(results: pd.DataFrame):
    """``(relative path, frame)`` per (model, grid, ego, cut-in) in JRC-FSM's layout.

    ``cut_in_{low,high}_speed/{model}_{ego}_{cut}.csv`` with the reference's header
    ``long_dist,lat_vel,Crash,Crash type,minTTC`` (``,PFS,CFS`` for FSM).
    """
    grid = results[results["speed_range"].isin(["low", "high"])]
    keys = ["model", "speed_range", "ego_kmh", "cut_in_kmh"]
    for (model, rng, ego, cut), g in grid.groupby(keys, sort=False):
        cols = ["long_dist", "lat_vel", "crash", "crash_type", "min_ttc"]
        if model == "FSM":
            cols += ["pfs", "cfs"]
        frame = g[cols].rename(columns=JRC_COLUMNS)
        yield Path(f"cut_in_{rng}_speed") / f"{model}_{int(ego)}_{int(cut)}.csv", frame


LANE_JRC_COLUMNS = {
    "cut_out": ["velocity", "front_distance", "lateral_velocities", "Crash", "Crash_front",
                "initial_distance", "PFS", "CFS"],
    "car_following": ["max_deceleration", "velocity", "Crash", "initial_distance",
                      "speed_difference", "CFS", "PFS"],
}


def lane_frames(results: pd.DataFrame, scenario: str):
    """``(relative path, frame)`` per model: ``{scenario}/{model}_{scenario}.csv``.

    Columns as JRC-FSM writes them (``PFS``/``CFS`` for FSM only).
    """
    names = {"crash": "Crash", "crash_front": "Crash_front", "pfs": "PFS", "cfs": "CFS"}
    for model, g in results.groupby("model", sort=False):
        cols = [c for c in LANE_JRC_COLUMNS[scenario] if model == "FSM" or c not in ("PFS", "CFS")]
        frame = g.rename(columns=names)[cols]
        yield Path(scenario) / f"{model}_{scenario}.csv", frame


def write_jrc_layout(results: pd.DataFrame, out: Path, scenario: str = "cut_in") -> int:
    """Write every reference-layout file of ``results`` under ``out``; return how many."""
    frames = jrc_frames(results) if scenario == "cut_in" else lane_frames(results, scenario)
    n = 0
    for rel, frame in frames:
        write_csv_atomic(frame, out / rel)
        n += 1
    return n


def write_summary(summary: pd.DataFrame, out: Path, scenario: str) -> Path:
    """Write ``out/summary.csv``, keeping the rows of other scenarios already there.

    Rows of the same scenario and protocol are replaced. The first column is
    ``scenario``, then ``model, protocol``; each scenario keeps its own columns (cut-in:
    ``speed_range, ego_kmh, cut_in_kmh, ... avg_min_ttc``; lane scenarios:
    ``velocity, ..., crash_pct``), empty in the other scenarios' rows.
    """
    path = out / "summary.csv"
    new = summary.drop(columns="scenario", errors="ignore")
    new.insert(0, "scenario", scenario)
    if "protocol" not in new.columns:
        new.insert(2, "protocol", "jrc")
    if path.exists():
        try:
            old = pd.read_csv(path)
        except (pd.errors.ParserError, pd.errors.EmptyDataError):
            old = None
        if old is not None and "scenario" in old.columns:
            protocol = old["protocol"] if "protocol" in old.columns else "jrc"
            same = (old["scenario"] == scenario) & pd.Series(protocol, index=old.index).isin(
                new["protocol"].unique())
            kept = old[~same].dropna(axis=1, how="all")
            if len(kept):
                new = pd.concat([kept, new], ignore_index=True)
    return write_csv_atomic(new, path)
