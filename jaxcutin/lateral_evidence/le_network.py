"""The DBN's lateral-evidence (LE) network and its exact forward filter.

The network and its filters, tested against independent oracles (brute force,
pgmpy); the DBN safety model that uses them is :mod:`jaxcutin.models.dbn`.

The network, per 0.1 s time slice (the paper's table "LE Nodes and State
Discretization"; the paper built it in HUGIN and published no network file):

* hidden ``dy0`` (``dy0_lat, real``): lateral distance of the cut-in car to the
  ego lane, bins -2.0 .. 2.0 m every 0.1 m (41 states);
* hidden ``V`` (``V_lat, real``): its lateral speed, -1.9 .. 0.5 m/s every 0.1 m/s
  (25 states; negative is towards the ego lane);
* measured ``dy0_mess`` (-1.0 .. 1.9 m, 30 states) and ``V_mess`` (-1.8 .. 0.4 m/s,
  23 states), children of their hidden node;
* ``LE``: ``P(LE | V, dy0) = min(P1 * P2, 1)``, ``P1 = s_v / (s_v + exp(m_v V))``,
  ``P2 = s_o / (s_o + exp(m_o dy0))``, at the bin values.

Choices the paper leaves open, and why:

* measurement CPTs ``P(mess | real)`` are discretised Gaussians around the real
  bin's value with the sigma node's value (default 0.025, the middle of the
  state 0.001 - 0.05), truncated at ``truncate`` sigmas and renormalised, so a
  measurement only ever touches a few bins (the support an efficient filter
  needs); the outer measured bins take the tails;
* the sigma nodes are taken as known (evidence), so they are parameters here;
* temporal links: ``dy0(t) | dy0(t-1), V(t-1)`` moves by ``V dt``, mass split
  linearly between the two neighbouring bins when the move is a fraction of a
  bin, clipped at the range's ends; ``V(t) | V(t-1)`` is a discretised Gaussian
  random walk with ``v_process_sigma_mps`` per step (the lateral acceleration's
  noise times dt), truncated like the measurements;
* ``A_lat``: the table lists its nodes but not their links; with the
  simulator's exact lateral speed as evidence it adds no information about LE,
  so it is not part of the hidden state;
* the prior of the first slice is uniform; readings the network cannot explain
  (zero posterior mass: a lateral speed beyond the V grid moves the car further
  per slice than any state allows) restart the filter from the uniform prior.

The filter is exact for this network: ``belief_t ∝ L_t ⊙ T(belief_{t-1})``, with
the transition applied per V column (a shift of the dy0 column) and then along V.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr


def _bins(lo: float, hi: float, step: float) -> tuple[float, ...]:
    n = int(round((hi - lo) / step)) + 1
    return tuple(round(lo + i * step, 10) for i in range(n))


@dataclasses.dataclass(frozen=True)
class LEGrid:
    """The discretisation (static: it fixes array shapes)."""

    dy0: tuple[float, ...] = _bins(-2.0, 2.0, 0.1)
    v: tuple[float, ...] = _bins(-1.9, 0.5, 0.1)
    dy0_mess: tuple[float, ...] = _bins(-1.0, 1.9, 0.1)
    v_mess: tuple[float, ...] = _bins(-1.8, 0.4, 0.1)
    dt_s: float = 0.1
    truncate: float = 4.0  # sigmas at which the Gaussian CPTs are cut

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.dy0), len(self.v)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LEParams:
    """Continuous, differentiable parameters of the LE network."""

    s_v: float = 0.062
    m_v: float = 8.945
    s_o: float = 3.386
    m_o: float = 7.313
    dy0_sigma_m: float = 0.025
    v_sigma_mps: float = 0.025
    v_process_sigma_mps: float = 0.05


def sigmoid_factors(p, grid: LEGrid):
    """``(P2 over the dy0 bins, P1 over the V bins)``: LE's CPD is ``min(P2 P1^T, 1)``.

    The DBN keeps these two short vectors per case instead of a table per case.
    """
    p1 = p.s_v / (p.s_v + jnp.exp(p.m_v * jnp.asarray(grid.v)))
    p2 = p.s_o / (p.s_o + jnp.exp(p.m_o * jnp.asarray(grid.dy0)))
    return p2, p1


def le_cpd(p: LEParams, grid: LEGrid):
    """``P(LE = true | dy0, V)`` on the grid, shape ``(n_dy0, n_v)``."""
    p2, p1 = sigmoid_factors(p, grid)
    return jnp.minimum(p2[:, None] * p1[None, :], 1.0)


def gaussian_cpt(centres, states, sigma, truncate: float):
    """``P(state j | centre i)``: a Gaussian around each centre, truncated, binned.

    Bin edges lie halfway between neighbouring states; the outer states extend to
    infinity. Shape ``(n_centres, n_states)``; every row sums to 1.
    """
    centres = jnp.asarray(centres)[:, None]
    states = np.asarray(states)
    mid = (states[1:] + states[:-1]) / 2
    lo = jnp.asarray(np.concatenate([[-np.inf], mid]))[None, :]
    hi = jnp.asarray(np.concatenate([mid, [np.inf]]))[None, :]
    lo = jnp.maximum(lo, centres - truncate * sigma)
    hi = jnp.minimum(hi, centres + truncate * sigma)
    mass = jnp.where(hi > lo, ndtr((hi - centres) / sigma) - ndtr((lo - centres) / sigma), 0.0)
    return mass / jnp.sum(mass, axis=1, keepdims=True)


def dy0_shift(grid: LEGrid) -> np.ndarray:
    """``T[j, i, k] = P(dy0(t) = k | dy0(t-1) = i, V(t-1) = j)``: a move by ``V dt``."""
    dy0 = np.asarray(grid.dy0)
    step = dy0[1] - dy0[0]
    n = len(dy0)
    t = np.zeros((len(grid.v), n, n))
    for j, v in enumerate(grid.v):
        pos = (dy0 + v * grid.dt_s - dy0[0]) / step  # fractional bin index after the move
        pos = np.clip(pos, 0, n - 1)
        low = np.floor(pos + 1e-9).astype(int)
        w = np.clip(pos - low, 0.0, 1.0)
        w[np.abs(w) < 1e-9] = 0.0
        high = np.minimum(low + 1, n - 1)
        np.add.at(t[j], (np.arange(n), low), 1 - w)
        np.add.at(t[j], (np.arange(n), high), w)
    return t


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LECpts:
    """The network's tables for one parameter set (arrays; see :func:`cpts`)."""

    le: jax.Array  # (n_dy0, n_v)
    dy0_mess: jax.Array  # (n_dy0, n_dy0_mess): P(mess | real)
    v_mess: jax.Array  # (n_v, n_v_mess)
    dy0_move: jax.Array  # (n_v, n_dy0, n_dy0)
    v_walk: jax.Array  # (n_v, n_v): P(V(t) = k | V(t-1) = j)


def cpts(p: LEParams, grid: LEGrid) -> LECpts:
    return LECpts(
        le=le_cpd(p, grid),
        dy0_mess=gaussian_cpt(grid.dy0, grid.dy0_mess, p.dy0_sigma_m, grid.truncate),
        v_mess=gaussian_cpt(grid.v, grid.v_mess, p.v_sigma_mps, grid.truncate),
        dy0_move=jnp.asarray(dy0_shift(grid)),
        v_walk=gaussian_cpt(grid.v, grid.v, p.v_process_sigma_mps, grid.truncate),
    )


def _cpt_bounds(centres, states, sigma: float, truncate: float):
    """Host half of :func:`gaussian_cpt`: ``(z of the bins' upper edges, of their lower
    edges, the bins inside the truncation)``, each ``(n_centres, n_states)``. numpy does
    the arithmetic as JAX's eager operations do it, bit for bit: a division by the scalar
    ``sigma`` is a product with its reciprocal (XLA's rewrite of ``a / broadcast(b)``)."""
    centres = np.asarray(centres, np.float64)[:, None]
    states = np.asarray(states, np.float64)
    mid = (states[1:] + states[:-1]) / 2
    lo = np.maximum(np.concatenate([[-np.inf], mid])[None, :], centres - truncate * sigma)
    hi = np.minimum(np.concatenate([mid, [np.inf]])[None, :], centres + truncate * sigma)
    lo, hi = np.broadcast_arrays(lo, hi)
    centres = np.broadcast_to(centres, lo.shape)
    inv = 1.0 / sigma
    return (hi - centres) * inv, (lo - centres) * inv, hi > lo


@jax.jit
def _host_transcendentals(z_hi, z_lo, x_v, x_dy0):
    """The only XLA half of :func:`host_cpts`: the normal CDF's bin masses and the
    sigmoids' exponentials, in one program (XLA's, so bit for bit the eager values)."""
    return ndtr(z_hi) - ndtr(z_lo), jnp.exp(x_v), jnp.exp(x_dy0)


def host_cpts(p: LEParams, grid: LEGrid) -> LECpts:
    """:func:`cpts` as numpy arrays, bit for bit (tested), computed with one compiled
    program: run eagerly, :func:`cpts` compiles one small program per operation (about
    90; 3.4 s at the start of every process that runs the DBN). Row sums are taken left
    to right and normalised by the reciprocal, as XLA's eager reduce and divide do."""
    specs = ((grid.dy0, grid.dy0_mess, p.dy0_sigma_m), (grid.v, grid.v_mess, p.v_sigma_mps),
             (grid.v, grid.v, p.v_process_sigma_mps))
    parts = [_cpt_bounds(c, s, float(sigma), grid.truncate) for c, s, sigma in specs]
    v, dy0 = np.asarray(grid.v, np.float64), np.asarray(grid.dy0, np.float64)
    mass, e_v, e_dy0 = (np.asarray(x) for x in _host_transcendentals(
        np.concatenate([z.ravel() for z, _, _ in parts]),
        np.concatenate([z.ravel() for _, z, _ in parts]), p.m_v * v, p.m_o * dy0))
    tables, at = [], 0
    for _, _, inside in parts:
        m = np.where(inside, mass[at:at + inside.size].reshape(inside.shape), 0.0)
        at += inside.size
        total = m[:, :1].copy()
        for j in range(1, m.shape[1]):
            total = total + m[:, j:j + 1]
        tables.append(m * (1.0 / total))
    p1 = p.s_v / (p.s_v + e_v)
    p2 = p.s_o / (p.s_o + e_dy0)
    return LECpts(le=np.minimum(p2[:, None] * p1[None, :], 1.0), dy0_mess=tables[0],
                  v_mess=tables[1], dy0_move=dy0_shift(grid), v_walk=tables[2])


def evidence_index(value, states) -> jax.Array:
    """The measured node's state for a continuous reading: the nearest bin, clipped."""
    lo, step, n = states[0], states[1] - states[0], len(states)
    return jnp.clip(jnp.round((value - lo) / step), 0, n - 1).astype(jnp.int32)


def likelihood(c: LECpts, e_dy0, e_v):
    """``P(dy0_mess = e_dy0 | dy0) P(V_mess = e_v | V)`` over the hidden grid."""
    return c.dy0_mess[:, e_dy0][:, None] * c.v_mess[:, e_v][None, :]


def predict(c: LECpts, belief):
    """One slice forward: dy0 moves by V dt, then V takes its random-walk step."""
    moved = jnp.einsum("jik,ij->kj", c.dy0_move, belief)
    return moved @ c.v_walk


def _posterior(prior, lik):
    """``prior * lik``, normalised. Readings the network cannot explain from the prior
    (a car faster than the V grid's end, say, moves further than any state allows) give
    a zero product: the filter then restarts from the uniform prior (the likelihood)."""
    post = prior * lik
    total = jnp.sum(post)
    post = jnp.where(total > 0, post, lik)
    return post / jnp.where(total > 0, total, jnp.sum(lik))


def filter_step(c: LECpts, belief, e_dy0, e_v, first=False):
    """``(belief_t, P(LE | evidence up to t))``; ``first`` starts from the uniform prior."""
    prior = jnp.where(first, jnp.full_like(belief, 1.0 / belief.size), predict(c, belief))
    post = _posterior(prior, likelihood(c, e_dy0, e_v))
    return post, jnp.sum(post * c.le)


def filter_sequence(c: LECpts, e_dy0, e_v):
    """Filter a whole evidence sequence (arrays of state indices); P(LE) per slice."""
    n_dy0, n_v = c.le.shape
    b0 = jnp.full((n_dy0, n_v), 1.0 / (n_dy0 * n_v), dtype=c.le.dtype)

    def body(belief, xs):
        i, ed, ev = xs
        belief, p_le = filter_step(c, belief, ed, ev, first=i == 0)
        return belief, (belief, p_le)

    idx = jnp.arange(jnp.shape(e_dy0)[0])
    _, (beliefs, p_le) = jax.lax.scan(body, b0, (idx, jnp.asarray(e_dy0), jnp.asarray(e_v)))
    return beliefs, p_le


# ---- the same filter on a moving window --------------------------------------------------
#
# The posterior of a slice is zero wherever that slice's likelihood is zero, and the
# truncated measurement tables make the likelihood's support a short run of bins
# (see ``support``). A window that covers the likelihood's support of the current
# readings therefore holds the whole posterior: filtering on it is exact, not an
# approximation, and costs (window size)^2 instead of (grid size)^2 per step.


@dataclasses.dataclass(frozen=True)
class Support:
    """Per measured state: the first real bin with nonzero likelihood, and the window."""

    dy0_lo: tuple[int, ...]
    v_lo: tuple[int, ...]
    dy0_size: int  # window rows: the widest support over the measured states
    v_size: int


def support(c: LECpts) -> Support:
    """The likelihood supports of concrete tables (host; fixes the window's shape)."""

    def runs(table):
        nz = np.asarray(table) > 0  # (n_real, n_mess)
        lo = nz.argmax(axis=0)
        hi = nz.shape[0] - 1 - nz[::-1].argmax(axis=0)
        return tuple(int(x) for x in lo), int((hi - lo + 1).max())

    d_lo, d_size = runs(c.dy0_mess)
    v_lo, v_size = runs(c.v_mess)
    return Support(d_lo, v_lo, d_size, v_size)


class WindowBelief(NamedTuple):
    belief: jax.Array  # (dy0_size, v_size)
    dy0_at: jax.Array  # grid index of the window's first row
    v_at: jax.Array
    # this slice's readings had zero mass under the prediction: the filter restarted
    # from the uniform prior (:func:`_posterior`)
    restarted: jax.Array = False


def _window_at(s: Support, c: LECpts, e_dy0, e_v):
    n_d, n_v = c.le.shape
    d_at = jnp.minimum(jnp.asarray(s.dy0_lo, jnp.int32)[e_dy0], n_d - s.dy0_size)
    v_at = jnp.minimum(jnp.asarray(s.v_lo, jnp.int32)[e_v], n_v - s.v_size)
    return d_at.astype(jnp.int32), v_at.astype(jnp.int32)


def _window_likelihood(s: Support, c: LECpts, d_at, v_at, e_dy0, e_v):
    ld = jax.lax.dynamic_slice(c.dy0_mess[:, e_dy0], (d_at,), (s.dy0_size,))
    lv = jax.lax.dynamic_slice(c.v_mess[:, e_v], (v_at,), (s.v_size,))
    return ld[:, None] * lv[None, :]


def window_update(s: Support, c: LECpts, w: WindowBelief | None, started, e_dy0, e_v,
                  factors=None):
    """One slice on the window: ``(new window belief, P(LE | evidence up to t))``.

    From ``w`` where ``started`` (may be traced), else (or with ``w`` None: the first
    slice) from the uniform prior. With ``factors`` (:func:`sigmoid_factors`, traced or
    not) LE's CPD comes from them instead of ``c.le``: the DBN's sigmoid constants stay
    differentiable per case.
    """
    d_at, v_at = _window_at(s, c, e_dy0, e_v)
    lik = _window_likelihood(s, c, d_at, v_at, e_dy0, e_v)
    if w is None:
        prior = jnp.ones_like(lik)
    else:
        move = jax.lax.dynamic_slice(c.dy0_move, (w.v_at, w.dy0_at, d_at),
                                     (s.v_size, s.dy0_size, s.dy0_size))
        walk = jax.lax.dynamic_slice(c.v_walk, (w.v_at, v_at), (s.v_size, s.v_size))
        prior = jnp.einsum("jik,ij->kj", move, w.belief) @ walk
        prior = jnp.where(started, prior, 1.0)
    post = _posterior(prior, lik)
    restarted = jnp.logical_not(jnp.sum(prior * lik) > 0)
    return (WindowBelief(post, d_at, v_at, restarted),
            window_le(s, c, d_at, v_at, post, factors))


def window_le(s: Support, c: LECpts, d_at, v_at, post, factors=None):
    """``P(LE)`` of a window posterior."""
    if factors is None:
        le = jax.lax.dynamic_slice(c.le, (d_at, v_at), (s.dy0_size, s.v_size))
    else:
        p2 = jax.lax.dynamic_slice(factors[0], (d_at,), (s.dy0_size,))
        p1 = jax.lax.dynamic_slice(factors[1], (v_at,), (s.v_size,))
        le = jnp.minimum(p2[:, None] * p1[None, :], 1.0)
    return jnp.sum(post * le)


def window_start(s: Support, dtype) -> WindowBelief:
    """A placeholder window (before the first slice): zeros at the grid's start."""
    return WindowBelief(jnp.zeros((s.dy0_size, s.v_size), dtype), jnp.int32(0), jnp.int32(0),
                        jnp.array(False))


def sliding_filter(s: Support, c: LECpts, e_dy0_last, e_v_last, n_seen, factors=None,
                   restarts: bool = False):
    """P(LE) from only the last ``K`` slices (the paper's 15-slice DBN): the window filter
    re-run from the uniform prior over ``e_*_last`` (arrays ``(K,)``, oldest first), of
    which the last ``min(n_seen, K)`` are real readings. With ``restarts``: ``(P(LE),
    whether the newest reading restarted the filter)``."""
    k = e_dy0_last.shape[0]
    n_seen = jnp.minimum(n_seen, k)
    w, p = window_start(s, c.dy0_mess.dtype), jnp.zeros((), c.dy0_mess.dtype)
    for j in range(k):  # K is small and static: unrolled
        real = j >= k - n_seen
        w_new, p_new = window_update(s, c, w, j > k - n_seen, e_dy0_last[j], e_v_last[j],
                                     factors)
        w = jax.tree.map(partial(jnp.where, real), w_new, w)
        p = jnp.where(real, p_new, p)
    return (p, w.restarted) if restarts else p


def window_beliefs(s: Support, c: LECpts, e_dy0, e_v) -> WindowBelief:
    """The window filter's belief after every slice, stacked along the first axis."""
    e_dy0, e_v = jnp.asarray(e_dy0), jnp.asarray(e_v)

    def body(w, xs):
        w, _ = window_update(s, c, w, *xs)
        return w, w

    started = jnp.arange(e_dy0.shape[0]) > 0
    _, ws = jax.lax.scan(body, window_start(s, c.le.dtype), (started, e_dy0, e_v))
    return ws


def window_sequence(s: Support, c: LECpts, e_dy0, e_v, factors=None):
    """:func:`filter_sequence` on the moving window: P(LE) per slice."""
    ws = window_beliefs(s, c, e_dy0, e_v)
    return jax.vmap(lambda w: window_le(s, c, w.dy0_at, w.v_at, w.belief, factors))(ws)
