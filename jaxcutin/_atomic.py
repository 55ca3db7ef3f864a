"""Files written whole: a temporary file beside the target, then renamed over it (no
package imports: :mod:`jaxcutin.io` and the engine's program cache both use it)."""

from __future__ import annotations

import contextlib
import os
import re
import stat
import tempfile
import time
from pathlib import Path

# the names replace_atomic's temporary files get: ".{target}.jx-{8 random characters}.tmp"
# (tempfile.mkstemp's alphabet; "jx-" marks them as ours); a process killed while writing
# one leaves it behind
MARK = "jx-"
TEMPORARY = re.compile(r"\..+\." + MARK + r"[a-z0-9_]{8}\.tmp")
# a folder holding one of these is another run's (a run nested in a run's folder)
RUN_MARKERS = ("manifest.json", ".jaxcutin.lock")


def umask() -> int:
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
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{MARK}", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~umask())
        with os.fdopen(fd, mode, **({"newline": ""} if "b" not in mode else {})) as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def remove_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary files :func:`replace_atomic` left in ``folder`` and its
    subfolders (a process killed while writing): only files named as it names them, no
    links, and no subfolder that is another run's (it holds a ``manifest.json`` or a lock
    file). Call it only while no other process writes into ``folder``. Returns the files
    removed, in order."""
    gone = []
    for top, dirs, files in os.walk(folder):  # links to folders are not followed
        if top != os.fspath(folder):
            here = set(files)
            if any(m in here for m in RUN_MARKERS):
                dirs[:] = []
                continue
        dirs.sort()
        for name in sorted(files):
            p = Path(top) / name
            if TEMPORARY.fullmatch(name) and not p.is_symlink() and p.is_file():
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    gone.append(p)
    return gone


def remove_stale_temporaries(folder: str | os.PathLike, older_than_s: float) -> list[Path]:
    """Remove the temporary files :func:`replace_atomic` left in ``folder`` itself (not its
    subfolders) that were last written over ``older_than_s`` seconds ago: a killed
    process's, in a folder other processes may be writing into now (the compilation
    cache's ``programs/``; a write takes seconds, so an older one is nobody's). Only files
    named as it names them, no links. Returns the files removed, in order."""
    gone = []
    now = time.time()
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return gone
    for name in names:
        if not TEMPORARY.fullmatch(name):
            continue
        p = Path(folder) / name
        with contextlib.suppress(OSError):
            st = p.lstat()
            if stat.S_ISREG(st.st_mode) and now - st.st_mtime > older_than_s:
                p.unlink()
                gone.append(p)
    return gone
