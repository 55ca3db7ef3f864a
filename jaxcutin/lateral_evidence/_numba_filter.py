"""numba code of :mod:`jaxcutin.lateral_evidence.kernel` (imported only where it is used:
numba takes about half a second to import). Top-level functions, so that numba's cache
(``cache=True``, beside this file) keeps their machine code between processes."""

import functools

import numba
import numpy as np
from numba import types

from .batched import COLS, ROWS

LANES = 8  # XLA's strided accumulators of a float64 window sum

i64, f64 = np.int64, np.float64
njit = functools.partial(numba.njit, cache=True, error_model="numpy", fastmath=False)


@njit(inline="always")
def tree(a0, a1, a2, a3, a4, a5, a6, a7):
    """XLA's CPU halving of its 8 strided accumulators."""
    return ((a0 + a4) + (a2 + a6)) + ((a1 + a5) + (a3 + a7))


@njit(inline="always")
def sum36(x):
    """XLA's CPU sum of the 36 cells: 8 strided accumulators, in cell order."""
    a0, a1, a2, a3 = x[0], x[1], x[2], x[3]
    a4, a5, a6, a7 = x[4], x[5], x[6], x[7]
    for m in range(8, ROWS * COLS, 8):
        a0 = a0 + x[m]
        a1 = a1 + x[m + 1]
        a2 = a2 + x[m + 2]
        a3 = a3 + x[m + 3]
        if m + 4 < ROWS * COLS:
            a4 = a4 + x[m + 4]
            a5 = a5 + x[m + 5]
            a6 = a6 + x[m + 6]
            a7 = a7 + x[m + 7]
    return tree(a0, a1, a2, a3, a4, a5, a6, a7)


@njit(inline="always")
def sum9(x, start):
    """The sum of the last 9 cells (a 3-row support) with their first cell on
    accumulator ``start``: that one adds the first and the last cell."""
    b = (ROWS - 3) * COLS
    v0, v1, v2, v3 = x[b], x[b + 1], x[b + 2], x[b + 3]
    v4, v5, v6, v7, v8 = x[b + 4], x[b + 5], x[b + 6], x[b + 7], x[b + 8]
    v0 = v0 + v8
    # accumulator (start + m) % 8 holds v_m: accumulator q holds v[(q - start) % 8]
    v = (v0, v1, v2, v3, v4, v5, v6, v7)
    r = start % LANES
    return tree(v[-r % 8], v[(1 - r) % 8], v[(2 - r) % 8], v[(3 - r) % 8],
                v[(4 - r) % 8], v[(5 - r) % 8], v[(6 - r) % 8], v[(7 - r) % 8])


@njit(inline="always")
def window_sum(x, e, top):
    if e == 0:
        return sum36(x)
    if e > top:
        return sum9(x, 3 * (e - top))
    return sum9(x, 0)


@njit
def run(e_d, e_v, p2, p1, ld0, ld3, lv3, walk, wtab, v_zero, p_le, restarted):
    """The window filter of every case (rows of ``e_d``, ``e_v``) into ``p_le`` and
    ``restarted``; ``wtab``: :func:`jaxcutin.lateral_evidence.kernel.move_weights`."""
    n, slices = e_d.shape
    n_v, n_dm = wtab.shape[1], ld3.shape[0]
    top = n_dm - 10
    cells = np.zeros(ROWS * COLS)
    moved = np.zeros(ROWS * COLS)
    post = np.zeros(ROWS * COLS)
    lik = np.zeros(ROWS * COLS)
    work = np.zeros(ROWS * COLS)
    p_lo = np.zeros(ROWS)
    p_hi = np.zeros(ROWS)
    q = np.zeros(ROWS + 1)
    ld = np.zeros(ROWS)
    for i in range(n):
        e_o, v_o = 0, 0
        for t in range(slices):
            en, vn = e_d[i, t], e_v[i, t]
            if t == 0:
                for m in range(ROWS * COLS):
                    post[m] = 1.0  # the uniform prior
            else:
                for j in range(COLS):  # the move of the old window's column j
                    vi = v_o + j
                    for r in range(ROWS):
                        c = cells[r * COLS + j]
                        w = wtab[e_o + r, vi]
                        p_lo[r] = c * (1 - w)
                        p_hi[r] = c * w
                    q[0] = p_lo[0]
                    for s in range(1, ROWS):
                        q[s] = p_hi[s - 1] + p_lo[s]
                    q[ROWS] = p_hi[ROWS - 1]
                    f = (vi - v_zero) // 10
                    shift = en - e_o - f
                    for r in range(ROWS):
                        k = r + shift
                        ok = -2 <= shift <= 3 and 0 <= k <= ROWS
                        moved[r * COLS + j] = q[k] if ok else 0.0
                    if en == 0 and e_o == 0:  # the grid's lower end, in row order
                        if f == -1:
                            moved[j] = p_lo[0] + p_lo[1]
                        elif f == -2:
                            moved[j] = (p_lo[0] + p_lo[1]) + p_lo[2]
                for r in range(ROWS):  # the V walk, its three terms in column order
                    for k in range(COLS):
                        b = vn + k
                        post[r * COLS + k] = (
                            moved[r * COLS] * walk[v_o * n_v + b]
                            + moved[r * COLS + 1] * walk[(v_o + 1) * n_v + b]
                            + moved[r * COLS + 2] * walk[(v_o + 2) * n_v + b])
            for r in range(ROWS):
                if en > 0:
                    ld[r] = ld3[en, r - (ROWS - 3)] if r >= ROWS - 3 else 0.0
                else:
                    ld[r] = ld0[r]
            for r in range(ROWS):
                for k in range(COLS):
                    m = r * COLS + k
                    lik[m] = ld[r] * lv3[vn, k]
                    post[m] = post[m] * lik[m]
            total = window_sum(post, en, top)
            lik_total = window_sum(lik, en, top)
            has_mass = total > 0
            inv = 1.0 / (total if has_mass else lik_total)
            for r in range(ROWS):
                row = (r if (en == 0 or r < ROWS - 3) else en + r)
                for k in range(COLS):
                    m = r * COLS + k
                    post[m] = (post[m] if has_mass else lik[m]) * inv
                    work[m] = post[m] * min(p2[i, row] * p1[i, vn + k], 1.0)
            p_le[i, t] = window_sum(work, en, top)
            restarted[i, t] = not has_mass
            for m in range(ROWS * COLS):
                cells[m] = post[m]
            e_o, v_o = en, vn


@numba.extending.intrinsic
def _address(typingctx, addr):
    """An address (an int64 read from one of XLA's structs) as a pointer."""
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.voidptr))
    return types.voidptr(types.int64), codegen


@njit(inline="always")
def _words(addr, n):
    return numba.carray(_address(addr), (n,), i64)


# XLA's typed FFI (xla/ffi/api/c_api.h of jaxlib 0.10.2, FFI API 0.3; 64-bit), read as
# int64 words: XLA_FFI_CallFrame's extension_start is word 1, its args' size and array
# words 7 and 9, its rets' words 12 and 14; an XLA_FFI_Buffer's data is its word 3
FFI_API = (0, 3)  # kernel.FFI_API (checked against the jaxlib's headers before this import)
EXTENSION_METADATA = 1


@njit(inline="always")
def _buffer(array_words, k):
    """The data address of buffer ``k`` of an args or rets array."""
    return _words(array_words[k], 4)[3]


@numba.cfunc(types.voidptr(types.CPointer(types.int64)), cache=True, error_model="numpy")
def ffi_handler(frame):
    """The typed FFI handler: a metadata query (the extension XLA may pass first) gets the
    API version and no traits; a call runs :func:`run` on the buffers, in the order of
    :func:`jaxcutin.lateral_evidence.kernel.run`'s operands. Returns no error (null)."""
    if frame[1] != 0:
        ext = _words(frame[1], 4)  # struct_size, type (int32 and padding), next, metadata
        if ext[1] & 0xFFFFFFFF == EXTENSION_METADATA:
            meta = _words(ext[3], 4)  # struct_size, api_version (3 words), traits
            meta[1] = 24  # XLA_FFI_Api_Version: struct_size, extension_start, major, minor
            meta[2] = 0
            meta[3] = FFI_API[0] | (FFI_API[1] << 32)
            numba.carray(_address(ext[3] + 32), (1,), np.uint32)[0] = 0  # traits: none
            return _address(0)
    ins, outs = _words(frame[9], 10), _words(frame[14], 2)
    dims = numba.carray(_address(_buffer(ins, 0)), (7,), i64)
    n, slices, n_d, n_v, n_dm, n_vm = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]

    run(numba.carray(_address(_buffer(ins, 1)), (n, slices), np.int32),
        numba.carray(_address(_buffer(ins, 2)), (n, slices), np.int32),
        numba.carray(_address(_buffer(ins, 3)), (n, n_d), f64),
        numba.carray(_address(_buffer(ins, 4)), (n, n_v), f64),
        numba.carray(_address(_buffer(ins, 5)), (ROWS,), f64),
        numba.carray(_address(_buffer(ins, 6)), (n_dm, 3), f64),
        numba.carray(_address(_buffer(ins, 7)), (n_vm, 3), f64),
        numba.carray(_address(_buffer(ins, 8)), (n_v * n_v,), f64),
        numba.carray(_address(_buffer(ins, 9)), (n_d, n_v), f64), dims[6],
        numba.carray(_address(_buffer(outs, 0)), (n, slices), f64),
        numba.carray(_address(_buffer(outs, 1)), (n, slices), np.bool_))
    return _address(0)
