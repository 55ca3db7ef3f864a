"""The moving-window filter over a batch of cases, with the cases on the minor axis.

Not wired into the DBN as XLA code: measured on this project's 2-core CPU it is no faster
than the vmapped :func:`~jaxcutin.lateral_evidence.le_network.window_update` the pre-pass
runs (0.74x to 1.09x over three runs at 128 and 1,024 cases per batch; docs/development.md,
2026-12-16). Its tables (:func:`fast_tables`) and its arithmetic, operation for operation,
are those of the opt-in filter kernel (:mod:`jaxcutin.lateral_evidence.kernel`: the same
steps as a scalar loop per case, 2 to 3.5x faster than the XLA filter); kept, tested bit
for bit, as the exact element-wise form of that filter (a GPU would run it with the cases
on its lanes).
``python sweeps/bench_le_filter.py --window`` times the two side by side.

The vmapped window filter does per case and slice a gathered ``(3, 12, 12)`` block of
the move table, two batched dot products of tiny matrices and ~20 XLA kernels. Here a
case's ``(12, 3)`` window is a lane of ``(12, 3, n)`` arrays and a slice is element-wise
work with few gathers (XLA's CPU gathers cost ~20 element-wise operations each, measured):

* the window is anchored at the measured state, ``[e_dy0, e_dy0 + 12)``, so that a
  likelihood support of 3 rows (every measured state but the outer lower one, whose
  support is the 12 rows from the grid's start) sits in rows 9..11 and the windows of
  consecutive slices differ by the reading's change, not by the ~10 rows the old
  clamped anchor jumps when a car enters the outer bin. The move of the old window
  onto the new one is then, per V column, a shift by ``dy0 change - floor(V dt /
  step)`` in -2..3 (a 6-way select; outside that range nothing reaches the new
  support: exact zero), with the move table's weights (which differ per row in the
  last bits) recomputed by the float64 arithmetic of
  :func:`~jaxcutin.lateral_evidence.le_network.dy0_shift` (checked against the table);
* it computes the same numbers bit for bit: a product of the move and the belief has
  at most two nonzero terms (three at the clipped lower end, added in row order, as
  the dot product does), the V walk adds its three terms in column order, the window
  sums follow XLA's CPU reduction of a ``(12, 3)`` window (eight float64 or sixteen
  float32 strided accumulators, halved pairwise) on the cells' positions in the old
  window, the normalisation multiplies by the reciprocal (XLA's rewrite of a division
  by a broadcast), and the remaining lookups (likelihood, walk, sigmoid factors) are
  gathers of the same table entries.

Tables without the structure the kernel relies on (other noise levels, another grid)
are refused by :func:`fast_tables` (None).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

ROWS, COLS = 12, 3  # the window: dy0 rows x V columns
SHIFTS = range(-2, 4)  # the row shifts that can reach the new support


@dataclasses.dataclass(frozen=True, eq=False)
class FastTables:
    """Host constants of the batched filter (numpy, float64; see :func:`fast_tables`)."""

    n_dy0: int
    n_v: int
    ld0: np.ndarray  # (12,): P(dy0_mess = 0 | dy0 rows 0..11): the outer lower bin
    ld3: np.ndarray  # (n_dy0_mess, 3): P(dy0_mess = e | dy0 rows e+9 .. e+11), e >= 1
    lv3: np.ndarray  # (n_v_mess, 3): P(V_mess = e | V columns e .. e+2)
    walk: np.ndarray  # (n_v * n_v,): the V random walk, flattened
    dy0_lo: float  # the move table's arithmetic (le_network.dy0_shift)
    step: float
    dt: float
    v_zero: int  # index of V = 0 (V values are (index - v_zero) / 10)
    dy0_zero: int


def _move_weights(dy0, v, dt, dy0_lo, step, n):
    """``(low, w)`` of :func:`le_network.dy0_shift`, with the same float64 operations."""
    pos = (dy0 + v * dt - dy0_lo) / step
    pos = np.clip(pos, 0, n - 1)
    low = np.floor(pos + 1e-9)
    w = np.clip(pos - low, 0.0, 1.0)
    return low, np.where(np.abs(w) < 1e-9, 0.0, w)


def fast_tables(c, s, grid) -> FastTables | None:
    """The batched filter's constants for concrete tables ``c`` (numpy) and support ``s``,
    or None where the tables lack the structure the kernel relies on."""
    dy0, v = np.asarray(grid.dy0), np.asarray(grid.v)
    n_d, n_v = len(dy0), len(v)
    dm, vm = np.asarray(c.dy0_mess, np.float64), np.asarray(c.v_mess, np.float64)
    n_dm, n_vm = dm.shape[1], vm.shape[1]
    d_zero, v_zero = int(np.argmin(np.abs(dy0))), int(np.argmin(np.abs(v)))
    ok = ((s.dy0_size, s.v_size) == (ROWS, COLS) and n_dm + ROWS - 1 == n_d
          and grid.dt_s == 0.1 and np.all(dy0 == (np.arange(n_d) - d_zero) / 10)
          and np.all(v == (np.arange(n_v) - v_zero) / 10) and n_vm + COLS - 1 <= n_v)
    if not ok:
        return None
    nz = dm > 0
    ok = nz[:ROWS, 0].all() and not nz[ROWS:, 0].any()
    for e in range(1, n_dm):  # measured state e: support rows e+9 .. e+11, window [e, e+12)
        ok &= nz[e + ROWS - 3:e + ROWS, e].all() and nz[:, e].sum() == 3
    for e in range(n_vm):
        ok &= (vm[e:e + COLS, e] > 0).all() and (vm[:, e] > 0).sum() == COLS
    # the move: recomputed arithmetically it is the table; every unclipped row moves by
    # floor(V / 10 m/s ... in bins), the shift the kernel uses
    step = float(dy0[1] - dy0[0])
    table = np.asarray(c.dy0_move, np.float64)
    for j in range(n_v):
        low, w = _move_weights(dy0, v[j], grid.dt_s, dy0[0], step, n_d)
        t = np.zeros((n_d, n_d))
        high = np.minimum(low + 1, n_d - 1).astype(int)
        np.add.at(t, (np.arange(n_d), low.astype(int)), 1 - w)
        np.add.at(t, (np.arange(n_d), high), w)
        f = (j - v_zero) // 10
        rows = np.arange(n_d)
        unclipped = (rows + f >= 0) & (dy0 + v[j] * grid.dt_s >= dy0[0])
        ok &= np.array_equal(t, table[j]) and np.all(low[unclipped] == rows[unclipped] + f)
        ok &= np.all(low[~unclipped] == 0) and np.all(w[~unclipped] == 0)
        ok &= (~unclipped).sum() <= -f  # the lower end: at most rows 0 .. -f into row 0
    if not ok:
        return None
    ld3 = np.zeros((n_dm, 3))
    for e in range(1, n_dm):
        ld3[e] = dm[e + ROWS - 3:e + ROWS, e]
    lv3 = np.stack([vm[e:e + COLS, e] for e in range(n_vm)])
    return FastTables(n_d, n_v, dm[:ROWS, 0].copy(), ld3, lv3,
                      np.asarray(c.v_walk, np.float64).reshape(-1), float(dy0[0]), step,
                      float(grid.dt_s), v_zero, d_zero)


def _tree(acc):
    """XLA's CPU halving of its strided reduction accumulators."""
    while len(acc) > 1:
        h = len(acc) // 2
        acc = [acc[i] + acc[i + h] for i in range(h)]
    return acc[0]


def _window_sum(x, e, lanes: int, n_dm: int):
    """``jnp.sum`` of the old window (its XLA CPU order), from ``x`` ``(12, 3, n)`` in the
    new layout (row ``r``: grid row ``e + r``).

    The old window held the outer lower bin's 12 rows at positions ``3 r + j``, and the
    3-row support of every other state at ``3 (e - 20) + m`` (its window clamped at the
    grid's top) or else at ``m``.
    """
    flat = x.reshape((ROWS * COLS,) + x.shape[2:])

    def strided(values, start):
        acc = [None] * lanes
        for m, v in enumerate(values):
            q = (start + m) % lanes
            acc[q] = v if acc[q] is None else acc[q] + v
        zero = jnp.zeros_like(values[0])
        return _tree([zero if a is None else a for a in acc])

    big = strided([flat[m] for m in range(ROWS * COLS)], 0)
    small = [flat[m] for m in range((ROWS - 3) * COLS, ROWS * COLS)]
    top = n_dm - 10  # measured states above it had their window clamped at the grid's top

    def clamped(_):  # another grouping of the nine terms for each clamped state
        out = strided(small, 0)
        for r0 in range(1, n_dm - top):
            if (3 * r0) % lanes:
                out = jnp.where(e == top + r0, strided(small, 3 * r0), out)
        return out

    # readings that far outside the ego lane are rare: their groupings only when present
    out = jax.lax.cond(jnp.any(e > top), clamped, lambda _: strided(small, 0), None)
    return jnp.where(e == 0, big, out)


def _barrier(x, live):
    """``x``, materialised: XLA's CPU fusion would otherwise recompute a cheap-looking
    producer (a window sum: 36 cells) in every element of each consumer. A conditional
    on a runtime-true ``live`` is a fusion boundary (``lax.optimization_barrier`` is not:
    XLA's CPU pipeline drops it before fusing)."""
    return jax.lax.cond(live, lambda v: v, lambda v: jax.tree.map(jnp.zeros_like, v), x)


def _div(x, c: float):
    """``x / c``, rounded as a division: XLA rewrites a division by a constant or a
    broadcast as a product with the reciprocal, but not one by an array of ``x``'s
    shape (``x * 0 + c``: XLA keeps ``x * 0`` for floats)."""
    return x / (x * 0.0 + c)


def _step(t: FastTables, dtype, carry, xs, p2, p1, live):
    """One slice for every case: ``(new carry, (P(LE), restarted))``; arrays ``(..., n)``."""
    cells, e_o, v_o = carry  # (12, 3, n): the window [e_o, e_o + 12) x [v_o, v_o + 3)
    e_n, v_n, started = xs
    f64 = jnp.float64
    lanes = 64 // np.dtype(dtype).itemsize
    n_dm = t.ld3.shape[0]
    rows = jnp.arange(ROWS)[:, None, None]
    cols = jnp.arange(COLS)[:, None]

    # ---- the move of the old window: dy0 by V dt, the table's weights recomputed -------
    vi = v_o[None] + cols  # (3, n): the old columns' V states
    dy0_i = _div((e_o[None, None] + rows - t.dy0_zero).astype(f64), 10.0)  # (12, 1, n)
    vdt = _div((vi - t.v_zero).astype(f64), 10.0) * t.dt
    pos = jnp.clip(_div(dy0_i + vdt[None] - t.dy0_lo, t.step), 0, t.n_dy0 - 1)
    w = jnp.clip(pos - jnp.floor(pos + 1e-9), 0.0, 1.0)
    w = jnp.where(jnp.abs(w) < 1e-9, 0.0, w)
    p_lo, p_hi = cells * (1 - w).astype(dtype), cells * w.astype(dtype)
    # q[s]: what old rows s-1 (its upper share) and s (its lower share) give one new row
    q = _barrier(jnp.concatenate([p_lo[:1], p_hi[:-1] + p_lo[1:], p_hi[-1:]]), live)
    f = jnp.floor_divide(vi - t.v_zero, 10)  # the move in whole rows, rounded down
    shift = e_n[None] - e_o[None] - f  # (3, n): new row r takes q[r + shift]
    pad = jnp.zeros((2,) + q.shape[1:], dtype)
    qp = jnp.concatenate([pad, q, pad])
    moved = jnp.zeros_like(cells)
    for d in SHIFTS:  # outside -2..3 nothing reaches the new support: exact zero
        moved = jnp.where((shift == d)[None], qp[2 + d:2 + d + ROWS], moved)
    # the grid's lower end: old rows 0 .. -f all move into row 0, added in row order
    both_low = (e_n == 0) & (e_o == 0)
    two = p_lo[0] + p_lo[1]
    row0 = jnp.where(both_low & (f == -1), two, moved[0])
    row0 = jnp.where(both_low & (f == -2), two + p_lo[2], row0)
    moved = moved.at[0].set(row0)

    # ---- the V walk (its three terms in column order) and the likelihood -------------
    walk = jnp.asarray(t.walk.astype(dtype))
    wk = walk[vi[:, None] * t.n_v + v_n + cols[None]]  # (3 old, 3 new, n)
    prior = (moved[:, :1] * wk[0][None] + moved[:, 1:2] * wk[1][None]
             + moved[:, 2:] * wk[2][None])
    prior = jnp.where(started, prior, jnp.ones((), dtype))
    small = e_n > 0
    ld3 = jnp.asarray(t.ld3.astype(dtype))[e_n].T  # (3, n)
    ld0 = jnp.asarray(t.ld0.astype(dtype))[:, None]
    ld = jnp.where(small, jnp.concatenate([jnp.zeros((ROWS - 3,) + ld3.shape[1:], dtype), ld3]),
                   ld0)
    lv = jnp.asarray(t.lv3.astype(dtype))[v_n].T  # (3, n)
    lik = ld[:, None] * lv[None]
    post = _barrier(prior * lik, live)

    # ---- normalise (a restart where the readings had no mass) and P(LE) ----------------
    total = _window_sum(post, e_n, lanes, n_dm)
    lik_total = _window_sum(lik, e_n, lanes, n_dm)
    has_mass = total > 0
    # XLA rewrote the reference's division by the (broadcast) total as a product with
    # its reciprocal: so here
    inv, has_mass = _barrier((1.0 / jnp.where(has_mass, total, lik_total), has_mass), live)
    post = jnp.where(has_mass, post, lik) * inv
    p2_top = jnp.take_along_axis(p2, e_n[None] + (ROWS - 3) + cols, 0)  # (3, n)
    p2_rows = jnp.where(small, jnp.concatenate([p2[:ROWS - 3], p2_top]), p2[:ROWS])
    p1_cols = jnp.take_along_axis(p1, v_n[None] + cols, 0)
    le = jnp.minimum(p2_rows[:, None] * p1_cols[None], 1.0)
    p_le = _window_sum(post * le, e_n, lanes, n_dm)
    return (post, e_n, v_n), (p_le, jnp.logical_not(has_mass))


def run(t: FastTables, dtype, e_dy0, e_v, p2, p1):
    """P(LE) and the restarts of every slice: ``e_*`` ``(slices, n)`` int32, ``p2``
    ``(n_dy0, n)``, ``p1`` ``(n_v, n)``; returns two ``(slices, n)`` arrays."""
    n = e_dy0.shape[1]
    index = jnp.zeros((n,), jnp.int32)
    init = (jnp.zeros((ROWS, COLS, n), dtype), index, index)
    started = jnp.arange(e_dy0.shape[0]) > 0

    live = e_dy0[0, 0] >= 0  # readings are state indices: true, but not to XLA

    def body(carry, xs):
        return _step(t, dtype, carry, xs, p2, p1, live)

    _, (p_le, restarted) = jax.lax.scan(body, init, (e_dy0, e_v, started))
    return p_le, restarted


def case_filter(t: FastTables, dtype, reference):
    """``fn(e_dy0, e_v, p2, p1) -> (P(LE), restarted)`` of one case's slices (1-D arrays):
    vmapped (the engine's pre-pass chunks) it runs :func:`run` on the whole batch with the
    cases on the minor axis; differentiated (tuning: the sigmoid factors carry tangents)
    it is ``reference``, the per-case window filter it equals bit for bit."""

    def lanes(x, batched, n):  # the cases last
        return jnp.moveaxis(x, 0, -1) if batched else jnp.broadcast_to(x[..., None],
                                                                        x.shape + (n,))

    @jax.custom_batching.custom_vmap
    def batched(e_dy0, e_v, p2, p1):
        out = run(t, dtype, *(lanes(x, False, 1) for x in (e_dy0, e_v, p2, p1)))
        return tuple(o[:, 0] for o in out)

    @batched.def_vmap
    def _rule(axis_size, in_batched, e_dy0, e_v, p2, p1):
        args = (lanes(x, b, axis_size)
                for x, b in zip((e_dy0, e_v, p2, p1), in_batched, strict=True))
        out = run(t, dtype, *args)
        return tuple(jnp.moveaxis(o, -1, 0) for o in out), (True, True)

    return differentiated_as(batched, reference)


def differentiated_as(fn, reference):
    """``fn`` whose derivatives are ``reference``'s (a function it equals bit for bit):
    tuning differentiates the per-case window filter, whatever form runs forward."""
    wrapped = jax.custom_jvp(fn)
    wrapped.defjvp(lambda primals, tangents: jax.jvp(reference, primals, tangents))
    return wrapped
