"""Output files: JRC-FSM's folder layout, summaries, all written atomically.

Every file is first written to a temporary file in its target folder and then
renamed over the target, so an interrupted sweep leaves either the old file or
the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import functools
import os
import tempfile
from pathlib import Path

import pandas as pd

from . import scenarios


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
    """Check that ``path`` can be created as a file in a folder that exists."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"--out {str(p)!r} is a folder; give a file name such as trace.csv")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.exists():
        raise ValueError(f"--out {str(p)!r}: the folder {str(folder)!r} does not exist")
    check_out_dir(folder)
    return p


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def replace_atomic(path: str | os.PathLike, write, mode: str = "wb") -> Path:
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it to ``path``.

    The file gets the permissions ``open()`` would give it (``0o666`` less the umask),
    not the temporary file's private ``0o600``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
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


def write_jrc_layout(results: pd.DataFrame, out: Path, scenario: str = "cut_in") -> int:
    """Write every reference-layout file of ``results`` under ``out`` (the scenario's
    ``jrc_frames``); return how many."""
    n = 0
    for rel, frame in scenarios.get(scenario).jrc_frames(results):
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


@functools.cache
def code_version() -> dict:
    """What fixes a run's numbers besides its settings: the package's version, a SHA-256
    of its source files (every ``jaxcutin/**/*.py``, in path order) and JAX's version. A
    resumable run (Monte Carlo, rare events) records it and refuses to mix its files with
    those of other code."""
    import hashlib

    import jax

    from . import __version__

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return {"package": __version__, "code_sha256": h.hexdigest()[:16], "jax": jax.__version__}


def check_run_out(out, settings: dict, what: str) -> Path:
    """``out`` for a resumable run (``what``: "Monte Carlo", "rare-event"): new, empty, or
    holding a run whose manifest has the very same ``settings`` (JSON-able); otherwise a
    ``ValueError`` naming the settings that differ. Returns the folder, created."""
    import json

    out = Path(out)
    manifest = out / "manifest.json"
    if manifest.exists():
        have = json.loads(manifest.read_text()).get("settings", {})
        if have != settings:
            diff = [k for k in settings if have.get(k) != settings[k]]
            raise ValueError(f"--out {str(out)!r} holds a {what} run with other settings "
                             f"({', '.join(diff)} differ); nothing was overwritten: choose "
                             "another --out or rerun with the same settings to resume")
    elif out.is_dir() and any(not q.name.startswith(".") for q in out.iterdir()):
        raise ValueError(f"--out {str(out)!r} is not empty and holds no {what} run; "
                         "choose a new or empty folder")
    return check_out_dir(out)
