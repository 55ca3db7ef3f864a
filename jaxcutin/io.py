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

import numpy as np
import pandas as pd

from . import scenarios
from ._atomic import remove_temporaries, replace_atomic, umask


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


_CSV_SPECIAL = (",", '"', "\n", "\r")


def _csv_column(col: pd.Series) -> list[str] | None:
    """The column's fields exactly as ``to_csv`` writes them, or None where it is not a
    plain column (pandas then writes the frame itself). Floats: numpy's shortest
    round-trip text, as pandas itself formats them (``astype(str)``), NaN empty. Each
    distinct value is formatted once (results repeat their grid values)."""
    if isinstance(col.dtype, pd.StringDtype):  # pandas 3's default for text
        values = col.to_numpy(dtype=object, na_value=None)
    elif not isinstance(col.dtype, np.dtype):  # other extension types: pandas' own text
        return None
    else:
        values = col.to_numpy()
    kind = values.dtype.kind
    if not (kind in "iub" or (kind == "f" and values.dtype.itemsize in (4, 8)) or kind == "O"):
        return None
    if kind == "f":  # by bit pattern: -0.0 is written apart from 0.0
        bits = np.ascontiguousarray(values).view(np.int64 if values.itemsize == 8 else np.int32)
        codes, uniques = pd.factorize(bits)
        uniques = np.asarray(uniques).view(values.dtype)
        text = uniques.astype(str).astype(object)
        text[np.isnan(uniques)] = ""
        return text[codes].tolist()
    try:
        codes, uniques = pd.factorize(values, use_na_sentinel=False)
    except TypeError:  # unhashable values (lists, dicts): pandas writes them
        return None
    uniques = np.asarray(uniques)
    if kind == "O":  # plain text; a missing value (None, NaN, NA) is written empty
        text = uniques.astype(object)
        missing = pd.isna(text)
        if not all(type(v) is str and not any(c in v for c in _CSV_SPECIAL)
                   for v in text[~missing]):
            return None
        text[missing] = ""
        return text[codes].tolist()
    return uniques.astype(str).astype(object)[codes].tolist()


def _fast_text(names: list, cols: list) -> str | None:
    """The CSV text of columns ``cols`` (each its fields, from :func:`_csv_column`) under
    the header ``names``, or None where pandas must write it (a column left to pandas, one
    column only, a label that is not plain text)."""
    if (len(names) < 2 or any(c is None for c in cols)
            or any(not isinstance(n, str) or not n or any(ch in n for ch in _CSV_SPECIAL)
                   for n in names)):
        return None
    return "\n".join([",".join(names), *map(",".join, zip(*cols, strict=True))]) + "\n"


def csv_text(df: pd.DataFrame) -> str:
    """``df.to_csv(index=False)``, byte for byte (tested), several times faster for the
    plain frames results are (numbers, booleans, simple strings): a sweep writes about
    150,000 rows in 141 files. Anything else is left to pandas."""
    names = list(df.columns)
    cols = [_csv_column(df.iloc[:, j]) for j in range(len(names))] if len(names) > 1 else []
    text = _fast_text(names, cols)
    return df.to_csv(index=False, lineterminator="\n") if text is None else text


def write_csv_atomic(df: pd.DataFrame, path: str | os.PathLike, **kwargs) -> Path:
    """``df.to_csv(path)`` through a temporary file and a rename (:func:`csv_text` where
    no ``to_csv`` options are given)."""
    if kwargs:
        return replace_atomic(path, lambda f: df.to_csv(f, index=False, **kwargs), mode="w")
    return replace_atomic(path, lambda f: f.write(csv_text(df)), mode="w")


def write_jrc_layout(results: pd.DataFrame, out: Path, scenario: str = "cut_in") -> int:
    """Write every reference-layout file of ``results`` under ``out`` (the scenario's
    ``jrc_parts``, or ``jrc_frames`` where a plugin defines only those); return how many.
    Each results column is formatted once for all its files (a sweep writes 140), its
    fields as :func:`csv_text` writes them; a file with a column the fast writer leaves
    to pandas is written by pandas."""
    scn = scenarios.get(scenario)
    # the class nearest the scenario's own that gives either: a subclass may override frames
    nearest = next(k for k in type(scn).__mro__ if {"jrc_parts", "jrc_frames"} & set(vars(k)))
    if "jrc_parts" not in vars(nearest) or nearest is scenarios.Scenario:
        n = 0
        for rel, frame in scn.jrc_frames(results):
            write_csv_atomic(frame, out / rel)
            n += 1
        return n
    fields: dict[str, np.ndarray | None] = {}
    n = 0
    for rel, rows, cols in scn.jrc_parts(results):
        for c in cols.values():
            if c not in fields:
                text = _csv_column(results[c])
                fields[c] = None if text is None else np.array(text, dtype=object)
        header = list(cols)
        text = _fast_text(header, [None if fields[c] is None else fields[c][rows].tolist()
                                   for c in cols.values()])
        if text is None:
            frame = results.iloc[rows][list(cols.values())]
            frame.columns = header
            write_csv_atomic(frame, out / rel)
        else:
            replace_atomic(out / rel, lambda f, text=text: f.write(text), mode="w")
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
    import jax

    from . import __version__
    from ._config import code_sha256

    return {"package": __version__, "code_sha256": code_sha256(), "jax": jax.__version__}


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
            diff = [k for k in {**settings, **have} if have.get(k) != settings.get(k)]
            raise ValueError(f"--out {str(out)!r} holds a {what} run with other settings "
                             f"({', '.join(diff)} differ); nothing was overwritten: choose "
                             "another --out or rerun with the same settings to resume")
    elif out.is_dir() and any(not q.name.startswith(".") for q in out.iterdir()):
        raise ValueError(f"--out {str(out)!r} is not empty and holds no {what} run; "
                         "choose a new or empty folder")
    return check_out_dir(out)


# ---- resumable runs: each chunk's record, and one run per folder ----------------------------

RECORDS = "_records"  # beside a run's part files; "_" keeps it out of pyarrow's dataset reads


def settings_digest(settings: dict) -> str:
    """A short SHA-256 of a run's settings (JSON-able): the run a chunk's record belongs to."""
    import hashlib
    import json

    text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_sha256(path: str | os.PathLike) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def record_path(part: Path) -> Path:
    """Where a part file's record lives: ``{folder}/_records/{stem}.json``."""
    return part.parent / RECORDS / f"{part.stem}.json"


def write_record(part: Path, run: str, index: int) -> dict:
    """Record ``part`` (just written): its run's digest, its index, its row count, size
    and SHA-256, atomically in :func:`record_path`. Returns the record."""
    import json

    import pyarrow.parquet as pq

    rec = {"run": run, "index": int(index), "rows": int(pq.ParquetFile(part).metadata.num_rows),
           "bytes": part.stat().st_size, "sha256": file_sha256(part)}
    replace_atomic(record_path(part), lambda f: f.write(json.dumps(rec, sort_keys=True) + "\n"),
                   mode="w")
    return rec


def read_record(part: Path) -> dict | None:
    import json

    try:
        rec = json.loads(record_path(part).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def check_part(part: Path, run: str, index: int, rows: int | None = None) -> str | None:
    """Why the part file ``part`` cannot be reused by run ``run`` as chunk ``index`` (None:
    it can): no record, another run's or chunk's record, a size, SHA-256 or row count that
    differs from the record (or from ``rows``, the rows the chunk must hold)."""
    rec = read_record(part)
    if rec is None:
        return "it has no record (written by an interrupted run or another tool)"
    if rec.get("run") != run or rec.get("index") != index:
        return "foreign: its record belongs to another run or chunk"
    size = part.stat().st_size
    if size != rec.get("bytes"):
        what = "truncated" if size < (rec.get("bytes") or 0) else "damaged"
        return f"{what}: {size:,} bytes, its record says {rec.get('bytes'):,}"
    if file_sha256(part) != rec.get("sha256"):
        return "damaged: its SHA-256 differs from its record"
    if rows is not None and rec.get("rows") != rows:
        return f"foreign: {rec.get('rows'):,} rows where the chunk holds {rows:,}"
    return None


class OutInUse(ValueError):
    """Another process runs into the same ``--out``."""


class RunLock:
    """One run per ``--out``: an ``fcntl.flock`` on ``out/.jaxcutin.lock``, exclusive for a
    single process; the processes of one ``jax.distributed`` run (``count`` > 1) share it,
    each holding ``.jaxcutin.lock.{rank}`` exclusively. A second run into the folder gets
    :class:`OutInUse` naming the holder's process id. The lock files are removed on release
    (the shared one by the last process that can take it alone).

    ``tidy``: remove the temporary files an interrupted run left in ``out``
    (:func:`remove_temporaries`) while this process holds it alone: a single process on
    acquiring (:attr:`removed` lists them), the last process of a ``jax.distributed`` run
    on releasing (while the run goes on, another process may be writing one)."""

    NAME = ".jaxcutin.lock"

    def __init__(self, out, what: str, rank: int = 0, count: int = 1, tidy: bool = False):
        self.out, self.what, self.rank, self.count = Path(out), what, int(rank), int(count)
        self.tidy, self.removed = tidy, []
        self._held: list[tuple[int, Path]] = []

    def _take(self, path: Path, exclusive: bool) -> None:
        import fcntl

        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~umask())
            try:
                fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 64).decode(errors="replace").strip()
                os.close(fd)
                self.release(tidy=False)  # another run holds the folder: touch nothing
                by = f" (process {holder})" if holder else ""
                raise OutInUse(f"--out {str(self.out)!r} is in use by another {self.what} "
                               f"run{by}: one run at a time per folder; wait for it to end or "
                               "choose another --out") from None
            except OSError:  # a file system without locks (ENOLCK): run unguarded
                os.close(fd)
                with contextlib.suppress(OSError):
                    os.unlink(path)
                return
            try:
                same = os.fstat(fd).st_ino == os.stat(path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # a finishing run removed the file after we opened it: again
        if exclusive:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        self._held.append((fd, path))

    def acquire(self) -> RunLock:
        if self.count > 1:
            self._take(self.out / self.NAME, exclusive=False)
            self._take(self.out / f"{self.NAME}.{self.rank}", exclusive=True)
        else:
            self._take(self.out / self.NAME, exclusive=True)
            if self.tidy and self._held:  # held (a file system without locks: not)
                self.removed = self._tidy()
        return self

    def _tidy(self) -> list[Path]:
        """With ``.jaxcutin.lock`` held exclusively (no process of any run is in the
        folder): the temporary files, and the per-process lock files a killed
        ``jax.distributed`` run left."""
        import fcntl

        for p in sorted(self.out.glob(f"{self.NAME}.*")):
            if not p.name[len(self.NAME) + 1:].isdigit() or p.is_symlink():
                continue
            with contextlib.suppress(OSError):
                fd = os.open(p, os.O_RDWR)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    os.unlink(p)
                finally:
                    os.close(fd)
        return remove_temporaries(self.out)

    def release(self, tidy: bool = True) -> None:
        import fcntl

        while self._held:
            fd, path = self._held.pop()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # alone now: remove the file
                if tidy and self.tidy and self.count > 1 and path.name == self.NAME:
                    self.removed = self._tidy()
                with contextlib.suppress(OSError):
                    os.unlink(path)
            except BlockingIOError:
                pass  # other processes of the run still hold it
            finally:
                os.close(fd)

    def removed_line(self) -> str:
        """The log's line on :attr:`removed`."""
        n = len(self.removed)
        return (f"removed {n} temporary file{'s' * (n != 1)} an interrupted run left: "
                + ", ".join(p.relative_to(self.out).as_posix() for p in self.removed))

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def check_unlocked(out, what: str, rank: int = 0, count: int = 1) -> None:
    """Raise :class:`OutInUse` now (before anything compiles) where another run holds
    ``out``; nothing is kept locked."""
    if Path(out).is_dir():
        RunLock(out, what, rank, count).acquire().release()
