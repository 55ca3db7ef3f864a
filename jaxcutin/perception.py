"""Imperfect perception: what a model observes of the other vehicle, noised and delayed.

After the public perception fork of JRC-FSM (thanawat-tej/jrc-fsm-perception-latency-
errors, ``utility/movement.py``; README): at loop index ``k`` a model reads the other
vehicle's longitudinal and lateral position and speed as the true values at
``max(k - d_k, 0)`` plus independent Gaussian noise, from the first index on (the
cut-in lead-in included). The crash test, the minimum TTC, the other vehicles' motion
and the ego's own state stay true. The delay ``d_k`` in steps is
:func:`latency_steps` (``constant``: ``latency_s * freq`` rounded half up to whole
steps), one Poisson draw of mean ``latency_s * freq`` per case (``fixed_poisson``) or a
fresh one every step (``poisson``).

Draws are paired and reproducible. A case's noise is a function of the seed, the
draw index, the case's own values (its scenario columns, bit for bit: not its row or
its batch) and the loop index: every model sees the same perceived trajectory in a
case and draw, and a rerun is bit-identical. The ``jax.random`` key of a case is the
seed's key folded with the draw and the two 32-bit halves of each case value. Each
stream (positions, speeds, the per-step delay) folds in its own number; its value at
loop index ``k`` is the threefry2x32 hash of that key and the counter ``k``
(:func:`draws_at`), so a channel's noise depends neither on the scan's length nor on
which other channels are on (noise levels of one kind share their normal draws: common
random numbers across a robustness curve). Normals are float32 (the inverse normal CDF
of 23-bit uniforms) in every run: float32 and float64 runs see the same noise.

Poisson delays come from one uniform per draw through the Poisson CDF, cut at
:func:`max_delay` (the 1 - 1e-12 quantile; larger draws are clipped to it).

How the engine applies it (:func:`jaxcutin.engine.perceive`), once per draw for every
model: without latency, the noise ``sigma z`` of every case, channel and index, which
each model's loop adds to the true value it observes; with latency, the perceived values
themselves: the watched vehicle's motion never depends on the ego in any scenario, so
one pass of the scenario alone records its true track (bit for bit what the models'
loops observe, tested), which is delayed and noised here. A model's pre-pass (the DBN's
filter) reads the perceived lateral track the same way. Noiseless channels are left
exact, and with every setting zero the layer is left out: a run is today's, bit for
bit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import checks

LATENCY_MODES = ("constant", "fixed_poisson", "poisson")
CHANNELS = ("cut_x_m", "cut_y_m", "cut_vx_mps", "cut_vy_mps")  # the Obs fields perturbed
PERCEIVED = tuple(f"perceived_{c}" for c in CHANNELS)
TAIL = 1e-12  # Poisson delays beyond the 1 - TAIL quantile are clipped to it
MAX_SIGMA = 100.0  # sigmas and latency beyond these are not perception any more
MAX_LATENCY_S = 10.0
FREQ_HZ = 10.0  # every scenario's sample rate: the steps a latency is counted in
STEP_TOL = 1e-6  # steps: a product this close below a half (float noise) rounds up


def latency_steps(latency_s: float, freq_hz: float = FREQ_HZ) -> int:
    """The constant latency's delay in whole steps: ``latency_s * freq_hz`` rounded half
    up (``floor(x + 0.5)``, a product within :data:`STEP_TOL` below a half counted as the
    half, so 0.05 s at 10 Hz is 1 step, 0.15 s 2, 0.25 s 3: every level of a curve keeps
    its order, and a latency is never shorter than it says by more than half a step).
    Python's ``round`` (half to even, used before) made 0.05 s no delay at all and 0.15 and
    0.25 s the same 2 steps."""
    return int(math.floor(float(latency_s) * freq_hz + 0.5 + STEP_TOL))


def latency_note(p: Perception, freq_hz: float = FREQ_HZ) -> str | None:
    """A line saying what a constant latency became where it is not a whole number of
    steps (None where it is, or for the Poisson modes, whose mean is exact)."""
    if p.latency_mode != "constant" or p.latency_s <= 0:
        return None
    x = float(p.latency_s) * freq_hz
    d = latency_steps(p.latency_s, freq_hz)
    if abs(x - round(x)) < STEP_TOL:
        return None
    return (f"latency {p.latency_s:g} s is {x:.6g} steps at {freq_hz:g} Hz: it runs as {d} "
            f"step{'s' if d != 1 else ''} ({d / freq_hz:g} s; constant latency is rounded "
            "half up to whole steps)")


@dataclasses.dataclass(frozen=True)
class Perception:
    """Perception settings of a run (host values; the same for every case).

    ``pos_sigma_m`` and ``speed_sigma_mps`` apply to both axes unless
    ``lat_pos_sigma_m`` / ``lat_speed_sigma_mps`` give the lateral ones.
    """

    pos_sigma_m: float = 0.0
    speed_sigma_mps: float = 0.0
    latency_s: float = 0.0
    latency_mode: str = "constant"
    lat_pos_sigma_m: float | None = None
    lat_speed_sigma_mps: float | None = None

    @property
    def sigmas(self) -> tuple[float, float, float, float]:
        """Per channel (:data:`CHANNELS`): lon pos, lat pos, lon speed, lat speed."""
        lat_pos = self.pos_sigma_m if self.lat_pos_sigma_m is None else self.lat_pos_sigma_m
        lat_speed = (self.speed_sigma_mps if self.lat_speed_sigma_mps is None
                     else self.lat_speed_sigma_mps)
        return (float(self.pos_sigma_m), float(lat_pos), float(self.speed_sigma_mps),
                float(lat_speed))

    @property
    def active(self) -> bool:
        """False when every setting is zero: the layer is left out (today's results)."""
        return any(s > 0 for s in self.sigmas) or self.latency_s > 0

    def random(self, freq_hz: float = 10.0) -> bool:
        """Whether draws differ: some noise, or a Poisson latency of a nonzero mean."""
        return any(s > 0 for s in self.sigmas) or (
            self.latency_mode != "constant" and max_delay(self, freq_hz) > 0)

    def columns(self) -> dict:
        """The settings as result columns."""
        s = self.sigmas
        return {"noise_pos_m": s[0], "noise_pos_lat_m": s[1], "noise_speed_mps": s[2],
                "noise_speed_lat_mps": s[3], "latency_s": float(self.latency_s),
                "latency_mode": self.latency_mode, "latency_delay_steps": self.steps()}

    def steps(self, freq_hz: float = FREQ_HZ) -> float:
        """The delay in steps the run applies: the constant mode's whole steps
        (:func:`latency_steps`), the Poisson modes' mean ``latency_s * freq_hz``."""
        if self.latency_mode == "constant":
            return float(latency_steps(self.latency_s, freq_hz))
        return float(self.latency_s) * freq_hz

    def label(self) -> str:
        """A short name for folders, as the fork names them (``noise_p0.3_s0_lat0.15poisson``)."""
        s = self.sigmas
        parts = [f"p{s[0]:g}" + (f"-{s[1]:g}" if s[1] != s[0] else ""),
                 f"s{s[2]:g}" + (f"-{s[3]:g}" if s[3] != s[2] else "")]
        if self.latency_s > 0:
            parts.append(f"lat{self.latency_s:g}{self.latency_mode}")
        return "noise_" + "_".join(parts)


def check(p: Perception, flags: dict | None = None) -> Perception:
    """``p`` or ``ValueError`` naming the field (or, with ``flags``, the user's flag)."""
    flags = flags or {}

    def name(field):
        return flags.get(field, field)

    if not isinstance(p, Perception):
        raise TypeError(f"perception must be a jaxcutin.perception.Perception, got "
                        f"{type(p).__name__}")
    for field, hi in (("pos_sigma_m", MAX_SIGMA), ("speed_sigma_mps", MAX_SIGMA),
                      ("lat_pos_sigma_m", MAX_SIGMA), ("lat_speed_sigma_mps", MAX_SIGMA),
                      ("latency_s", MAX_LATENCY_S)):
        v = getattr(p, field)
        if v is None and field.startswith("lat_"):
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"{name(field)} must be a number; got {v!r}")
        if not (math.isfinite(v) and 0 <= v <= hi):
            raise ValueError(f"{name(field)} must be in [0, {hi:g}]; got {v!r}")
    if p.latency_mode not in LATENCY_MODES:
        raise ValueError(f"{name('latency_mode')} must be one of {', '.join(LATENCY_MODES)}; "
                         f"got {p.latency_mode!r}")
    return p


def check_seed(seed, flag: str = "seed") -> int:
    """:func:`jaxcutin.checks.seed` (kept for callers of this name)."""
    return checks.seed(seed, flag)


def check_draws(draws, flag: str = "draws") -> int:
    """:func:`jaxcutin.checks.draws` (kept for callers of this name)."""
    return checks.draws(draws, flag)


# ---- draws ----------------------------------------------------------------------------


class Sample(NamedTuple):
    """One draw's perception of the watched vehicle, for every case and loop index, split
    at the engine's two phases (lead-in, main). Per channel (:data:`CHANNELS`) an array
    ``(steps, n)``, step-major (the engine's loop reads one contiguous row per step), or
    None for a channel perceived exactly.

    Without latency (``delay_*`` None) the values are the noise ``sigma z`` (float32) that
    the loop adds to the true value it observes; with latency they are the perceived values
    themselves (true at ``max(k - d, 0)`` plus the noise), which replace it, and
    ``delay_*`` ``(steps, n)`` int32 hold each index's delay.
    """

    lead: tuple
    main: tuple
    delay_lead: jax.Array | None
    delay_main: jax.Array | None

    @staticmethod
    def case_axes() -> Sample:
        """Each field's case axis (``vmap``'s ``in_axes``, padding, sharding)."""
        return Sample(1, 1, 1, 1)


def poisson_support(mean_steps: float) -> int:
    """The 1 - TAIL quantile of Poisson(mean_steps): the largest delay drawn."""
    if mean_steps <= 0:
        return 0
    k, term = 0, math.exp(-mean_steps)
    cdf = term
    while 1 - cdf > TAIL:
        k += 1
        term *= mean_steps / k
        cdf += term
    return k


def max_delay(p: Perception, freq_hz: float) -> int:
    """The largest delay in steps a case can draw."""
    mean = float(p.latency_s) * freq_hz
    if mean <= 0:
        return 0
    if p.latency_mode == "constant":
        return latency_steps(p.latency_s, freq_hz)
    return poisson_support(mean)


class Settings(NamedTuple):
    """A perception's values for the generation (traced)."""

    sigma: jax.Array  # (4,) per channel
    const_delay: jax.Array  # int32: the constant mode's delay in steps
    cdf: jax.Array  # the Poisson CDF F(0..K-1), float32 (unused without Poisson draws)


def settings(p: Perception, freq_hz: float) -> tuple[Settings, tuple]:
    """``(Settings, static)``: ``static`` fixes the generated program (the noisy channels
    and the latency mode, "none" without latency)."""
    sig = np.asarray(p.sigmas, np.float64)
    reach = max_delay(p, freq_hz)
    mean = float(p.latency_s) * freq_hz
    mode = p.latency_mode if reach > 0 else "none"
    cdf = np.ones(1)
    if mode in ("fixed_poisson", "poisson"):
        j = np.arange(reach)
        logpmf = j * math.log(mean) - mean - np.array([math.lgamma(i + 1) for i in j])
        cdf = np.cumsum(np.exp(logpmf))
    vals = Settings(jnp.asarray(sig), jnp.int32(latency_steps(p.latency_s, freq_hz)),
                    jnp.asarray(cdf, jnp.float32))
    return vals, (tuple(bool(s > 0) for s in sig), mode)


def case_keys(seed: int, draw: int, values: np.ndarray):
    """One ``jax.random`` key per case: the seed's, folded with the draw and the 32-bit
    halves of every case value (``values``: ``(n, columns)`` float64)."""
    words = np.ascontiguousarray(values, dtype=np.float64).view(np.uint32)  # (n, 2 * cols)
    return _keys(jnp.asarray(seed, jnp.uint64), jnp.uint32(draw), jnp.asarray(words))


@jax.jit
def _keys(seed, draw, words):
    base = jax.random.fold_in(jax.random.key(seed), draw)

    def one(w):
        return jax.lax.fori_loop(0, w.shape[0], lambda i, k: jax.random.fold_in(k, w[i]), base)

    return jax.vmap(one)(words)


def _uniform(bits):
    """23-bit uniforms in the open interval (0, 1), float32."""
    return ((bits >> 9).astype(jnp.float32) + 0.5) * (1.0 / (1 << 23))


def _normal(bits):
    """Standard normals (float32): the inverse normal CDF of :func:`_uniform`."""
    return jnp.sqrt(jnp.float32(2)) * jax.lax.erf_inv(2 * _uniform(bits) - 1)


def _poisson(u, cdf):
    """Inverse CDF: how many of F(0..K-1) lie below ``u`` (at most K: the clipped tail)."""
    return jnp.sum(u[..., None] > cdf, axis=-1).astype(jnp.int32)


class Streams(NamedTuple):
    """Per case (leaves ``(n, ...)``): the key words of each stream, and the fixed delay."""

    pos: jax.Array  # (n, 2) uint32: the position channels' key (word 0: lon, word 1: lat)
    speed: jax.Array  # (n, 2) the speed channels'
    delay: jax.Array  # (n, 2) the per-step delay's (word 0)
    fixed_delay: jax.Array  # (n,) int32: constant or fixed_poisson delay


def streams(static: tuple, s: Settings, keys) -> Streams:
    """The streams of every case from its key (``keys``: ``(n,)`` jax.random keys)."""
    _, mode = static

    def words(i):
        return jax.random.key_data(jax.vmap(lambda k: jax.random.fold_in(k, i))(keys))

    fixed = jnp.broadcast_to(s.const_delay, keys.shape).astype(jnp.int32)
    if mode == "fixed_poisson":
        u = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 4), (), jnp.float32))(keys)
        fixed = _poisson(u, s.cdf)
    return Streams(words(0), words(1), words(2), fixed)


_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))  # threefry2x32's, alternating by group
_PARITY = np.uint32(0x1BD11BDA)  # the key schedule's constant (Salmon et al. 2011)


def threefry2x32(k0, k1, x0, x1):
    """The threefry2x32 hash (20 rounds) of counter words ``x0, x1`` under key ``k0, k1``
    (uint32 arrays of one shape): bit for bit ``jax.extend.random.threefry2x32_p``,
    the primitive under ``jax.random`` (tested against it).

    Written out because JAX lowers that primitive on CPU as a loop over its five groups
    of rounds, which XLA cannot fuse: each group then goes through memory. Unrolled, the
    hash is one fused loop over the batch: about three times faster measured alone, though
    a draw's sample gained only 2 to 10 %, its normals being most of it (docs/perception.md)."""
    ks = (k0, k1, k0 ^ k1 ^ _PARITY)
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for g in range(5):
        for r in _ROTATIONS[g % 2]:
            x0 = x0 + x1
            x1 = x0 ^ ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r)))
        x0 = x0 + ks[(g + 1) % 3]
        x1 = x1 + ks[(g + 2) % 3] + np.uint32(g + 1)
    return x0, x1


def draws_at(static: tuple, s: Settings, st: Streams, k):
    """Every case's noise ``sigma z`` per channel (``(n,)`` float32, None: quiet) and delay
    (``(n,)`` int32, None without latency) at loop index ``k``.

    Counter-based: the threefry2x32 hash of the stream's key and the counter ``k`` (its
    two output words are the stream's two channels), so index ``k`` of a case never
    depends on the scan's length, its batch or the other channels."""
    noisy, mode = static
    zero = jnp.zeros(st.pos.shape[0], jnp.uint32)
    count = zero + jnp.asarray(k).astype(jnp.uint32)

    def hash_(w):
        return threefry2x32(w[:, 0], w[:, 1], zero, count)

    out = [None] * 4
    for pair, w in ((0, st.pos), (1, st.speed)):
        if noisy[2 * pair] or noisy[2 * pair + 1]:
            bits = jax.lax.optimization_barrier(hash_(w))
            for j in range(2):
                i = 2 * pair + j
                if noisy[i]:
                    out[i] = s.sigma[i].astype(jnp.float32) * _normal(bits[j])
    delay = None
    if mode == "poisson":
        delay = _poisson(_uniform(hash_(st.delay)[0]), s.cdf)
    elif mode != "none":
        delay = st.fixed_delay
    return out, delay


# ---- the kernel (one case; inside the engine's scan) -----------------------------------


def observed(o) -> jax.Array:
    """The perturbed fields of an observation, stacked ``(4,)``."""
    return jnp.stack([getattr(o, c) for c in CHANNELS])


def perceive(o, seen, absolute: bool):
    """``o`` with the watched vehicle as perceived: ``seen`` per channel (None: exact) is
    the value itself (``absolute``, with latency) or the noise added to the truth."""
    values = {}
    for c, v in zip(CHANNELS, seen, strict=True):
        if v is not None:
            true = getattr(o, c)
            values[c] = v if absolute else true + v.astype(true.dtype)
    return o._replace(**values)


LATERAL = (1, 3)  # the channels a pre-pass reads: lateral position and speed


def lateral(q: Sample):
    """``(lead, main, absolute)``: the part of ``q`` a pre-pass reads (its lateral channels,
    per phase; whether they are perceived values rather than noise)."""
    return (tuple(q.lead[i] for i in LATERAL), tuple(q.main[i] for i in LATERAL),
            q.delay_lead is not None)


def lateral_track(track, lead, main, absolute: bool):
    """A pre-pass's lateral track as perceived, from :func:`lateral`'s ``lead, main`` of
    one case (leaves ``(steps,)``), with the same operations as the loop's
    (:func:`perceive`)."""
    n = track.y_m.shape[0]

    def channel(j, true):
        if lead[j] is None:
            return true
        v = jnp.concatenate([lead[j], main[j]])[:n]
        return v if absolute else true + v.astype(true.dtype)

    return track._replace(y_m=channel(0, track.y_m), vy_mps=channel(1, track.vy_mps))


_LAST: dict = {}


def sample_cached(make, p: Perception, values: np.ndarray, seed: int, draw: int, *shape_key):
    """``make()`` (a sample), kept for the next call with the same perception, seed, draw,
    case values and ``shape_key``: the models of one draw share one sample, so the noise
    is drawn once per draw, not once per model."""
    values = np.ascontiguousarray(values, np.float64)
    key = (p, int(seed), int(draw), values.shape, hashlib.sha1(values.tobytes()).hexdigest(),
           *shape_key)
    if key not in _LAST:
        _LAST.clear()
        _LAST[key] = make()
    return _LAST[key]
