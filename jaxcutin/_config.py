"""Process-wide JAX settings that fidelity to the reference depends on.

Two XLA CPU behaviours change float64 results in the last bit, and last bits
decide thresholds in JRC-FSM's models (crash / no crash, safe / unsafe):

* fused multiply-add: XLA lets LLVM contract ``a * b + c`` into one FMA
  instruction (one rounding instead of two) whenever the CPU has FMA. numpy
  and the reference round twice. ``--xla_cpu_max_isa=AVX`` keeps vector code
  (AVX, 4 doubles wide) but leaves FMA out, so every product is rounded.
* ``a / broadcast(b)`` is rewritten to ``a * (1 / b)`` by XLA's algebraic
  simplifier. That one is handled in the kernels: every divisor is a per-case
  array (see :mod:`jaxcutin.scenarios.cut_in`), never a scalar constant.

The flag must be in ``XLA_FLAGS`` before JAX creates its CPU backend, so this
module runs when :mod:`jaxcutin` is imported. Set ``JAXCUTIN_KEEP_XLA_FLAGS=1``
to leave ``XLA_FLAGS`` alone (results may then differ from the reference in
rare threshold cases).

Compiled programs are kept in JAX's persistent compilation cache, in
``$JAXCUTIN_CACHE_DIR`` or else ``$XDG_CACHE_HOME/jaxcutin/xla`` (``~/.cache/...``),
so a second run of any command skips compiling. JAX's cache key covers the
program, the JAX and XLA versions and ``XLA_FLAGS``, so a cached program is the one
a fresh compile would give. ``JAXCUTIN_NO_CACHE=1`` (or the CLI's ``--no-cache``)
turns it off.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

ISA_FLAG = "--xla_cpu_max_isa=AVX"
# every program is kept: a tiny one (an eager operation) takes 40-80 ms to compile and
# about 12 ms to read back (2-core AMD EPYC, 2026-12-24); the fast tier compiled 1,240
# such programs per warm run when only those over 0.2 s were kept
CACHE_MIN_COMPILE_S = 0.0


def configure_xla_flags() -> None:
    """Add the no-FMA flag to ``XLA_FLAGS`` unless the user opted out or set an ISA."""
    if os.environ.get("JAXCUTIN_KEEP_XLA_FLAGS"):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_max_isa" in flags:
        return
    os.environ["XLA_FLAGS"] = (flags + " " + ISA_FLAG).strip()


def cache_dir() -> Path | None:
    """The persistent compilation cache's folder, or None where it is turned off."""
    if os.environ.get("JAXCUTIN_NO_CACHE", "") not in ("", "0"):
        return None
    if os.environ.get("JAXCUTIN_CACHE_DIR"):
        return Path(os.environ["JAXCUTIN_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxcutin" / "xla"


def configure_cache(enabled: bool = True) -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir` (or turn it off);
    effective for every program compiled after the call. Returns the folder used."""
    import jax

    folder = cache_dir() if enabled else None
    jax.config.update("jax_compilation_cache_dir", None if folder is None else str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    return folder


def configure_jax() -> None:
    """Enable float64 and the compilation cache; warn when the CPU backend already started
    without the no-FMA flag."""
    import jax

    jax.config.update("jax_enable_x64", True)
    configure_cache()
    try:
        from jax._src import xla_bridge

        started = bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - private API moved
        started = False
    if started and ISA_FLAG not in os.environ.get("XLA_FLAGS", "") and not os.environ.get(
        "JAXCUTIN_KEEP_XLA_FLAGS"
    ):
        warnings.warn(
            "jaxcutin was imported after JAX started its CPU backend, so XLA may use fused "
            "multiply-add; float64 results can differ from JRC-FSM in the last bit. Import "
            "jaxcutin before using JAX, or set XLA_FLAGS=" + ISA_FLAG,
            stacklevel=3,
        )


def code_sha256() -> str:
    """A SHA-256 of the package's source files (every ``jaxcutin/**/*.py``, in path
    order), the first 16 hex digits: what fixes a run's numbers besides its settings."""
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]
