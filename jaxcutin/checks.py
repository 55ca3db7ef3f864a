"""The checks of integer arguments, seeds and draws, one place each (the API's and the
command line's: a flag's text is parsed with ``text=True``). Each returns the value as an
``int`` or raises ``ValueError`` naming the argument (or the user's flag) and its range.

Counts (cases, chunks, budgets) are "whole numbers" with thousands separators in their
range; seeds and draws are "integers" (``[0, 2**63)``, ``[1, 100000]``, ``[0, 99999]``).
"""

from __future__ import annotations

import numpy as np

SEED_END = 2**63  # seeds lie in [0, 2**63)
MAX_DRAWS = 100_000  # draws per case; a draw's index lies in [0, MAX_DRAWS - 1]


def as_int(value, text: bool = False) -> int | None:
    """``value`` as an ``int``, or None where it is none (a bool, a float, another type; with
    ``text``, a string that :class:`int` does not parse)."""
    if text and isinstance(value, str):
        try:
            return int(value)
        except ValueError:
            return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        return None
    return int(value)


def integer(value, name: str, lo: int, hi: int | None = None, *, text: bool = False) -> int:
    """A whole number in ``[lo, hi]`` (``hi`` None: ``>= lo``)."""
    v = as_int(value, text)
    if v is None or v < lo or (hi is not None and v > hi):
        bound = f">= {lo:,}" if hi is None else f"in [{lo:,}, {hi:,}]"
        raise ValueError(f"{name} must be a whole number {bound}; got {value!r}")
    return v


def seed(value, name: str = "seed", *, text: bool = False) -> int:
    """A random seed: an integer in ``[0, 2**63)``."""
    v = as_int(value, text)
    if v is None or not 0 <= v < SEED_END:
        raise ValueError(f"{name} must be an integer in [0, 2**63); got {value!r}")
    return v


def draws(value, name: str = "draws", *, text: bool = False) -> int:
    """How many draws a case runs: an integer in ``[1, 100000]``."""
    v = as_int(value, text)
    if v is None or not 1 <= v <= MAX_DRAWS:
        raise ValueError(f"{name} must be an integer in [1, {MAX_DRAWS}]; got {value!r}")
    return v


def draw(value, name: str = "draw", *, text: bool = False) -> int:
    """Which draw of a seed: an integer in ``[0, 99999]``."""
    v = as_int(value, text)
    if v is None or not 0 <= v < MAX_DRAWS:
        raise ValueError(f"{name} must be an integer in [0, {MAX_DRAWS - 1}]; got {value!r}")
    return v


def parse(raw, name: str, kind: type = int):
    """A flag's text as ``kind`` (``int`` or ``float``), its range checked later."""
    try:
        return kind(raw)
    except ValueError:
        raise ValueError(f"{name} must be a {'whole ' if kind is int else ''}number; "
                         f"got {raw!r}") from None

