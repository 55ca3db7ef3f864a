"""The moving-window filter as one compiled loop per case: an XLA custom call (numba).
Opt-in: ``JAXCUTIN_KERNEL=1`` (and numba installed: ``pip install numba``).

The DBN's pre-pass filters every case's lateral readings slice by slice. In XLA that is
some 20 kernels a slice over a chunk of 128 cases, with gathers of the move table (about
1.1 to 1.3 us per case-slice on this project's 2-core CPU). Here it is a scalar loop per
case (numba, compiled once and cached beside its source), called from inside the jitted
program as an XLA CPU custom call, so the engine's programs stay whole.

The arithmetic is :mod:`jaxcutin.lateral_evidence.batched`'s, operation for operation (that
module documents why each step gives the window filter's bits: the window anchored at the
reading, the move table's weights in float64 (here a host table of them, computed with the
same IEEE operations), the walk's three terms in column order, XLA's strided window sums,
the normalisation by a reciprocal). So the results are the vmapped window filter's to the
last bit, float64 only, for vmapped chunks of at least 128 cases (below that XLA's own loops
give other last bits: such batches, one track's readings under many parameter sets,
float32 runs, the K-slice network, other noise levels than the tables the kernel knows,
several devices, other backends than the CPU and derivatives keep the XLA filter). numba
compiles without fast-math: no contraction into FMA, no reassociation. The equal bits rest
on how XLA's CPU backend orders a window's sum in this jaxlib under jaxcutin's
``--xla_cpu_max_isa=AVX``: tests/test_kernel.py checks it; another jaxlib or CPU
architecture should pass that test before the kernel is relied on. Whether the kernel is
used is decided once a process, at its first DBN program.

The custom call is XLA's typed FFI: a numba ``cfunc`` reads XLA's ``XLA_FFI_CallFrame``
(``_numba_filter.ffi_handler``: the struct layout of this jaxlib's ``xla/ffi/api/c_api.h``,
FFI API 0.3, and the metadata query XLA may make first), so no C toolchain is needed.

Why opt-in (docs/development.md, 2026-12-24, late): numba's first compile takes about 12 to
20 s in a fresh environment; programs holding the call are compiled, not exported
(:mod:`jaxcutin.engine`); and the bits rest on XLA's summation order on this CPU (above).
"""

from __future__ import annotations

import ctypes
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from .batched import FastTables, differentiated_as

TARGET = "jaxcutin_le_window_filter"
MIN_CASES = 128  # vmapped chunks below this keep the XLA filter (its bits differ below 128)


def requested() -> bool:
    """``JAXCUTIN_KERNEL``: ``1`` asks for the kernel, unset or ``0`` does not; anything
    else is an error (numba is not imported here)."""
    value = os.environ.get("JAXCUTIN_KERNEL", "").strip()
    if value not in ("", "0", "1"):
        raise RuntimeError(f"JAXCUTIN_KERNEL must be 0 or 1 (unset: 0); got {value!r}")
    return value == "1"


def check() -> None:
    """A clear error where the kernel is asked for but cannot run (numba missing), before
    anything compiles; numba itself is imported only when a DBN program is traced."""
    import importlib.util

    if requested() and importlib.util.find_spec("numba") is None:
        raise RuntimeError(_NO_NUMBA)


_NO_NUMBA = ("JAXCUTIN_KERNEL=1 needs numba (pip install 'jaxcutin[kernel]' or pip install "
             "numba); unset it or set it to 0 for the XLA filter")


@functools.cache
def enabled() -> bool:
    """Whether the DBN's pre-pass uses the kernel in this process: ``JAXCUTIN_KERNEL=1``
    (:func:`requested`), numba importable, a CPU backend. Decided once, at the first DBN
    program (programs traced before and after must agree; :func:`reset` for tests)."""
    if not requested() or jax.default_backend() != "cpu":
        return False
    if _compiled() is None:
        raise RuntimeError(_IMPORT_ERROR[0] or _NO_NUMBA)
    return True


def reset() -> None:
    """Decide :func:`enabled` anew (tests that switch the kernel clear JAX's caches and
    the engine's programs too)."""
    enabled.cache_clear()


_IMPORT_ERROR = [""]  # why the kernel cannot run (the whole message), once known


FFI_API = (0, 3)  # the XLA FFI API whose call frame _numba_filter reads (jaxlib 0.10.2)


def ffi_api_version() -> tuple[int, int] | None:
    """The XLA FFI API version of this jaxlib's headers (``XLA_FFI_API_MAJOR``, ``_MINOR``
    in ``jax.ffi.include_dir()``), None where they cannot be read."""
    import re
    from pathlib import Path

    try:
        text = (Path(jax.ffi.include_dir()) / "xla" / "ffi" / "api" / "c_api.h").read_text()
    except (OSError, AttributeError):
        return None
    found = [re.search(rf"#define XLA_FFI_API_{k}\s+(\d+)", text) for k in ("MAJOR", "MINOR")]
    return None if None in found else (int(found[0].group(1)), int(found[1].group(1)))


@functools.cache
def _compiled():
    """The custom call, registered with XLA (None where numba does not import, or this
    jaxlib's FFI API is not the one the handler reads: it reads the call frame's words)."""
    version = ffi_api_version()
    if version != FFI_API:
        _IMPORT_ERROR[0] = (f"JAXCUTIN_KERNEL=1: this jaxlib's XLA FFI API is {version}; "
                            f"the kernel reads the call frame of FFI API {FFI_API} (jaxlib "
                            "0.10.2): unset JAXCUTIN_KERNEL or set it to 0 for the XLA filter")
        return None
    try:
        from ._numba_filter import ffi_handler as fn
    except ImportError as e:
        _IMPORT_ERROR[0] = f"{_NO_NUMBA} ({type(e).__name__}: {e})"
        return None
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(ctypes.c_void_p(fn.address)),
                                platform="cpu", api_version=1)
    return fn


def move_weights(t: FastTables) -> np.ndarray:
    """``w[g, j]``: the move table's upper weight for grid row ``g`` at V state ``j``,
    with :mod:`~jaxcutin.lateral_evidence.batched`'s float64 operations (IEEE, so numpy's
    give XLA's bits)."""
    g = np.arange(t.n_dy0, dtype=np.float64)[:, None]
    j = np.arange(t.n_v, dtype=np.float64)[None, :]
    dy0_i = (g - t.dy0_zero) / 10.0
    vdt = ((j - t.v_zero) / 10.0) * t.dt
    pos = np.clip(((dy0_i + vdt) - t.dy0_lo) / t.step, 0, t.n_dy0 - 1)
    w = np.clip(pos - np.floor(pos + 1e-9), 0.0, 1.0)
    return np.where(np.abs(w) < 1e-9, 0.0, w)


def run(t: FastTables, e_d, e_v, p2, p1):
    """P(LE) and the restarts of every slice of every case: ``e_*`` ``(n, slices)``
    int32, ``p2`` ``(n, n_dy0)``, ``p1`` ``(n, n_v)`` float64; two ``(n, slices)``
    arrays. Inside jit it is one custom call."""
    if _compiled() is None:
        raise RuntimeError(_IMPORT_ERROR[0] or _NO_NUMBA)
    n_dm, n_vm = t.ld3.shape[0], t.lv3.shape[0]
    n, slices = e_d.shape
    dims = np.array([n, slices, t.n_dy0, t.n_v, n_dm, n_vm, t.v_zero], np.int64)
    out = (jax.ShapeDtypeStruct((n, slices), jnp.float64),
           jax.ShapeDtypeStruct((n, slices), jnp.bool_))
    call = jax.ffi.ffi_call(TARGET, out, vmap_method="sequential")
    tables = (t.ld0, t.ld3, t.lv3, t.walk, move_weights(t))
    return call(jnp.asarray(dims), e_d.astype(jnp.int32),
                e_v.astype(jnp.int32), p2.astype(jnp.float64), p1.astype(jnp.float64),
                *(jnp.asarray(a, jnp.float64) for a in tables))


def case_filter(t: FastTables, reference):
    """``fn(e_dy0, e_v, p2, p1) -> (P(LE), restarted)`` of one case's slices (1-D
    arrays), as :func:`~jaxcutin.lateral_evidence.batched.case_filter`: vmapped over at
    least :data:`MIN_CASES` cases' readings it is one :func:`run`; otherwise, and
    differentiated (tuning), it is ``reference``, the per-case window filter it equals bit
    for bit."""

    @jax.custom_batching.custom_vmap
    def batched(e_dy0, e_v, p2, p1):
        return reference(e_dy0, e_v, p2, p1)

    @batched.def_vmap
    def _rule(axis_size, in_batched, e_dy0, e_v, p2, p1):
        # below 128 cases, or one track's readings for many parameter sets, XLA's own
        # filter gives other last bits than its batched form (and the kernel)
        if axis_size < MIN_CASES or not (in_batched[0] and in_batched[1]):
            axes = tuple(0 if b else None for b in in_batched)
            return jax.vmap(reference, in_axes=axes)(e_dy0, e_v, p2, p1), (True, True)
        args = [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
                for x, b in zip((e_dy0, e_v, p2, p1), in_batched, strict=True)]
        return run(t, *args), (True, True)

    return differentiated_as(batched, reference)
