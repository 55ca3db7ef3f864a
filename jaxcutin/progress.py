"""The progress bar of the long commands (tqdm on stderr), set up in one place."""

from __future__ import annotations

import sys


def progress_bar(total: int, unit: str, desc: str, show: bool | None = None, **kwargs):
    """A tqdm bar of ``total`` ``unit`` on stderr, or None where there is none to show
    (``show`` None: where stderr is a terminal). ``kwargs``: tqdm's (``unit_scale``)."""
    if not (sys.stderr.isatty() if show is None else show):
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, **kwargs)
