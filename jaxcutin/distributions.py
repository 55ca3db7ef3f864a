"""Distributions of cut-in cases in real traffic, described in a JSON file.

A distribution file says how the cut-ins of real traffic are spread over the four case
variables; the project samples cases from it (plain Monte Carlo) and the rare-event
estimators (:mod:`jaxcutin.rare`) use its exact normalised log-density, its marginal CDFs and
inverse CDFs (the normal scores ``z_j = Phi^-1(F_j(x_j))``) and the conditional distribution
of the gap ``long_dist`` given the other variables.

**The format.** ::

    {"scenario": "cut_in",
     "columns": {
       "ego_kmh":     {"dist": "normal", "mean": 100, "sd": 15, "low": 60, "high": 130},
       "delta_v_kmh": {"dist": "exponential", "scale": 8, "low": 1, "high": 60},
       "long_dist":   {"dist": "lognormal", "mu": 3.4, "sigma": 0.5, "low": 1, "high": 130},
       "lat_vel":     {"dist": "uniform", "low": 0.1, "high": 1.7}},
     "joint": [{"dist": "empirical", "file": "cutins.csv", "columns": ["...", "..."],
                "bandwidth": "scott", "low": {"...": 1}, "high": {"...": 60}}]}

Families of ``columns``: ``uniform`` (``low``, ``high``), ``normal`` (``mean``, ``sd``),
``lognormal`` (``mu``, ``sigma``: those of ``ln x``), ``exponential`` (``scale``: density
proportional to ``exp(-x / scale)`` for ``x >= 0``), each truncated to its optional ``low`` /
``high`` and renormalised, and ``value`` (``{"dist": "value", "value": 1.2}``: a fixed
number, no random variable). The columns are independent of each other. The cut-in speed is
given either as ``cut_in_kmh`` or as ``delta_v_kmh`` (``cut_in_kmh = ego_kmh - delta_v_kmh``;
the map has Jacobian 1, so a case's density is the density of its variables).

A ``joint`` entry (family ``empirical``) describes several columns together by a kernel
density estimate of observed cut-ins: ``file`` (a CSV, relative to the JSON file's folder)
holds one row per observed cut-in ``X_i`` (``m`` rows), ``columns`` names the columns it
covers. The density is the Gaussian product kernel ``(1/m) sum_i prod_j phi((x_j - X_ij) /
h_j) / h_j`` with a diagonal bandwidth ``h`` (``"scott"``, the default: ``h_j = sd_j *
m^(-1/(d+4))`` with the sample standard deviation; or a list of numbers, one a column),
truncated to the box ``[low_j, high_j]`` (``low`` and ``high``: objects by column; every
column needs both, as the kernel is unbounded). Optional ``sha256`` and ``rows`` (as
:meth:`Distribution.to_dict` writes them) are checked against the file.

The four case variables (``ego_kmh``; ``cut_in_kmh`` or ``delta_v_kmh``; ``long_dist``;
``lat_vel``) must each be given exactly once, in ``columns`` or in one joint. Their support
must lie in the valid case ranges (``ego_kmh`` in [2, 250], ``cut_in_kmh`` in [0, 250),
``long_dist`` in [0, 1000], ``lat_vel`` in [0, 10]), and no cut-in may be faster than the
ego: ``delta_v_kmh``'s lower bound must be > 0 and its upper bound at most the ego's lower
bound; ``cut_in_kmh``'s upper bound at most the ego's lower bound (strictly below where both
are fixed values). Every error is a ``ValueError`` of one line naming the field, e.g.
``columns.ego_kmh.sd must be > 0; got -1``.

**Exactness.** Estimates that reweight by this density are off by a constant if a
normaliser is off, and line sampling integrates CDF differences far in the tails, so:

* Every probability is computed as a log-mass ``log P(a < X <= b)`` of the family's
  standard form (standard normal for ``normal`` and for ``lognormal`` in ``ln x``, standard
  exponential for ``exponential``). For the normal an interval above the median is first
  mirrored below it (``P(a < T <= b) = P(-b < T <= -a)``), so that the mass is ``F(b) -
  F(a)`` with ``F(b)`` at most 1/2 or the interval straddling the median: both CDFs are
  then accurate relative to ``F(b)``, and the difference loses at most one digit where it
  is at least a tenth of ``F(b)`` (it is taken so, from ``ndtr``, unless it is below
  1e-280, where it comes from ``log_ndtr``: ``log F(b) + log(1 - F(a)/F(b))``). Where it is
  less than a tenth, the interval is short against the scale on which the density changes,
  and the mass is a 16-point Gauss-Legendre quadrature of the density in log space (exact
  to rounding). The exponential's mass is closed-form without cancellation (``exp(-a) *
  -expm1(a - b)``). Truncation normalisers, CDFs and survival functions are all such
  masses, so the truncated ``cdf`` is accurate near ``low`` and ``sf`` near ``high``,
  however deep the truncation: a normal on ``[mean + 30 sd, mean + 32 sd]`` is as
  accurate as one on ``[mean - sd, mean + sd]`` (relative errors of 1e-13 to 1e-12 there,
  those of scipy's ``ndtr`` and ``log_ndtr`` themselves).
* Inverse CDFs invert from the nearer end: ``ppf(u)`` for ``u <= 1/2`` solves
  ``P(low < X <= x) = u Z`` in log space (with ``ndtri_exp``), above that ``isf(1 - u)``
  solves ``P(x < X <= high) = (1 - u) Z``. ``to_z`` is ``ndtri`` of the log-CDF below the
  median and ``-ndtri`` of the log-survival function above it; ``from_z`` goes through
  ``log_ndtr(z)`` or ``log_ndtr(-z)``, so scores far in the tails (``|z|`` of 30 and more)
  lose nothing to underflow.
* A truncation whose mass is below float64's smallest normal number (log mass below
  -708.4, e.g. a standard normal on [50, 60]) is refused as leaving no probability mass:
  such a description is a mistake (units?), and its normaliser is not a float.
* The truncated kernel density's normaliser is exact: ``(1/m) sum_i prod_j w_ij``, with
  ``w_ij`` the mass of point ``i``'s kernel in ``[low_j, high_j]`` (computed as above).
  Sampling is exact: a data point with probability proportional to ``prod_j w_ij``, then
  each column from its truncated normal. The marginal of a joint column is the mixture of
  truncated normals ``sum_i pi_i TN(X_ij, h_j; low_j, high_j)`` with ``pi_i`` proportional to
  ``prod_k w_ik``; the conditional of column ``j`` given the others ``x_-j`` is the mixture
  with weights proportional to ``prod_{k != j} phi((x_k - X_ik)/h_k) * w_ij`` (computed for
  any ``x_-j``: the kernel is positive everywhere). Mixture CDFs are sums of the components'
  masses (positive terms, no cancellation); a mixture's inverse CDF is a safeguarded Newton
  iteration on the log-CDF (or log-survival function) in ``s = ln(x - low)`` (or
  ``ln(high - x)``), which converges to rounding also within 1e-300 of an end.
* Kernel sums over the data are evaluated in blocks (about 2^22 kernel terms at a time,
  ~32 MB per temporary), so memory stays bounded whatever the number of cases and data
  points; the cost is ``O(n m)`` per evaluation (a mixture's inverse CDF a few times that).

A fixed (``value``) column is checked with a relative tolerance of 1e-9 (a ``delta_v_kmh``
value is compared to ``ego_kmh - cut_in_kmh``, which rounding may move by an ulp); a case
that misses it has log-density ``-inf``. A NaN in a case gives a NaN log-density.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import special

__all__ = ["CASE_COLUMNS", "KNOWN_COLUMNS", "VALID_RANGES", "Conditional", "Distribution",
           "Marginal", "from_dict", "load"]

CASE_COLUMNS = ("ego_kmh", "cut_in_kmh", "long_dist", "lat_vel")
KNOWN_COLUMNS = ("ego_kmh", "cut_in_kmh", "delta_v_kmh", "long_dist", "lat_vel")
# the valid case ranges (cut_in_kmh: [0, 250), delta_v_kmh: (0, ego's lower bound])
VALID_RANGES = {"ego_kmh": (2.0, 250.0), "cut_in_kmh": (0.0, 250.0),
                "long_dist": (0.0, 1000.0), "lat_vel": (0.0, 10.0)}

_LN2 = math.log(2.0)
_LOG_HALF = -_LN2
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_TINY = math.log(np.finfo(np.float64).tiny)  # -708.4: no smaller mass is accepted
_LOG_09 = math.log(0.9)
_LOG_01 = math.log(0.1)
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)
_GL_LOGW = np.log(_GL_W)
_FIXED_RTOL = 1e-9
# kernel terms held at once (per temporary array of float64: 32 MB)
_BLOCK = 1 << 22
# mixture terms held at once where each needs several temporaries (normal masses)
_MIX_BLOCK = 1 << 19
_MAX_NEWTON = 200


def _out(a):
    """A 0-d result as a numpy scalar, any other as it is."""
    return a[()] if isinstance(a, np.ndarray) and a.ndim == 0 else a


def _fmt(v) -> str:
    """A number as a user wrote it (``-1`` rather than ``-1.0``)."""
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(v) if isinstance(v, float) else str(v)


def _log1mexp(x):
    """``log(1 - exp(x))`` for ``x <= 0``, accurate for all ``x`` (Maechler's switch)."""
    x = np.asarray(x, np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return np.where(x > -_LN2, np.log(-np.expm1(x)), np.log1p(-np.exp(x)))


# ---- the standard normal: log-masses of intervals and their inverses --------------------


def _norm_logpdf(t):
    return -0.5 * t * t - _LOG_SQRT_2PI


def _norm_log_mass_gl(lo, hi):
    """``log P(lo < T <= hi)`` by 16-point Gauss-Legendre (finite, short intervals)."""
    half = 0.5 * (hi - lo)
    t = (0.5 * (hi + lo))[..., None] + half[..., None] * _GL_X
    return np.log(half) + special.logsumexp(_GL_LOGW + _norm_logpdf(t), axis=-1)


def _norm_log_mass(lo, hi):
    """``log P(lo < T <= hi)`` for a standard normal ``T``, elementwise (broadcast),
    accurate in both tails and for short intervals (see the module's docstring); ``-inf``
    where ``hi <= lo``, NaN where either is NaN.

    An interval above the median is first mirrored below it (``P(lo < T <= hi) =
    P(-hi < T <= -lo)``), so that ``b <= 0`` or ``a < 0 < b``: the mass ``F(b) - F(a)``
    then loses at most one digit where it is at least a tenth of ``F(b)``, and is taken
    so (``ndtr``, relative accuracy in the lower tail) unless it is below 1e-280 (where
    ``ndtr`` nears underflow); there it is ``log F(b) + log(1 - F(a) / F(b))`` from
    ``log_ndtr``. An interval holding less than a tenth of ``F(b)`` is short against the
    density's scale: Gauss-Legendre."""
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        mirror = lo >= 0
        if not mirror.any():  # (the common cases, without the copies)
            a, b = np.broadcast_arrays(lo, hi)
        elif mirror.all():
            a, b = np.broadcast_arrays(-hi, -lo)
        else:
            a = np.where(mirror, -hi, lo)
            b = np.where(mirror, -lo, hi)
        fa = special.ndtr(a)
        fb = special.ndtr(b)
        mass = fb - fa
        ok = hi > lo
        plain = ok & (mass >= 0.1 * fb) & (mass >= 1e-280)
        out = np.empty(np.shape(mass))
        np.log(mass, out=out)
        rest = ok & ~plain
        if not plain.all():
            out[~plain] = -np.inf
        if rest.any():
            ar, br = a[rest], b[rest]
            lb = special.log_ndtr(br)
            d = special.log_ndtr(ar) - lb
            v = lb + _log1mexp(d)
            short = d > _LOG_09
            if short.any():
                v[short] = _norm_log_mass_gl(ar[short], br[short])
            out[rest] = v
    nan = np.isnan(lo) | np.isnan(hi)
    if nan.any():
        out[nan] = np.nan
    return out


def _lse(x):
    """``log(sum(exp(x)))`` over the last axis (``-inf`` where all are ``-inf``)."""
    mx = np.max(x, axis=-1, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(np.sum(np.exp(x - mx), axis=-1)) + mx[..., 0]


def _by_side(cond, lo, logm, if_true, if_false):
    """``if_true(lo, logm)`` where ``cond(lo)``, else ``if_false``: a scalar ``lo`` (a
    marginal's bound) picks one branch for all, an array (a mixture's) is split."""
    lo = np.asarray(lo, np.float64)
    logm = np.asarray(logm, np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if lo.ndim == 0:
            fn = if_true if cond(lo) else if_false
            return fn(lo, logm) + np.zeros(logm.shape)
        lo, logm = np.broadcast_arrays(lo, logm)
        t = np.empty(lo.shape)
        c = cond(lo)
        if c.any():
            t[c] = if_true(lo[c], logm[c])
        if not c.all():
            t[~c] = if_false(lo[~c], logm[~c])
        return t


def _sf_minus(lo, logm):  # S(t) = S(lo) - m
    a = special.log_ndtr(-lo)
    return -special.ndtri_exp(a + _log1mexp(logm - a))


def _cdf_plus(lo, logm):  # F(t) = F(lo) + m
    return special.ndtri_exp(np.logaddexp(special.log_ndtr(lo), logm))


def _cdf_minus(hi, logm):  # F(t) = F(hi) - m
    b = special.log_ndtr(hi)
    return special.ndtri_exp(b + _log1mexp(logm - b))


def _sf_plus(hi, logm):  # S(t) = S(hi) + m
    return -special.ndtri_exp(np.logaddexp(special.log_ndtr(-hi), logm))


def _norm_from_lo(lo, logm):
    """``t`` with ``log P(lo < T <= t) = logm`` (accurate for a mass at most half of the
    truncated interval's, i.e. ``t`` on ``lo``'s side of the truncated median): through
    survival functions where ``lo`` is above the median, else through CDFs."""
    return _by_side(lambda v: v >= 0, lo, logm, _sf_minus, _cdf_plus)


def _norm_from_hi(hi, logm):
    """``t`` with ``log P(t < T <= hi) = logm`` (the mirror image of :func:`_norm_from_lo`)."""
    return _by_side(lambda v: v <= 0, hi, logm, _cdf_minus, _sf_plus)


def _tnorm_at(alpha, beta, logw, u):
    """The ``u`` quantile of standard normals truncated to ``[alpha, beta]`` (elementwise,
    ``logw`` their log-masses), each from its nearer end."""
    t = np.empty(u.shape)
    lo = u <= 0.5
    hi = ~lo
    with np.errstate(divide="ignore"):
        t[lo] = _norm_from_lo(alpha[lo], np.log(u[lo]) + logw[lo])
        t[hi] = _norm_from_hi(beta[hi], np.log1p(-u[hi]) + logw[hi])
    return np.clip(t, alpha, beta)


class _StdNormal:
    logpdf = staticmethod(_norm_logpdf)
    log_mass = staticmethod(_norm_log_mass)
    from_lo = staticmethod(_norm_from_lo)
    from_hi = staticmethod(_norm_from_hi)


# ---- the standard exponential ------------------------------------------------------------


class _StdExp:
    @staticmethod
    def logpdf(t):
        t = np.asarray(t, np.float64)
        return np.where(t >= 0, -t, -np.inf)

    @staticmethod
    def log_mass(lo, hi):
        """``log P(lo < T <= hi) = -lo + log(1 - exp(lo - hi))`` (``0 <= lo``): exact."""
        lo, hi = np.broadcast_arrays(np.asarray(lo, np.float64), np.asarray(hi, np.float64))
        lo = np.maximum(lo, 0.0)
        with np.errstate(invalid="ignore"):
            out = np.where(hi > lo, -lo + _log1mexp(lo - hi), -np.inf)
        out[np.isnan(lo) | np.isnan(hi)] = np.nan
        return out

    @staticmethod
    def from_lo(lo, logm):
        """``t`` with ``P(lo < T <= t) = m``: ``lo - log1p(-m e^lo)``."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return lo - np.log1p(-np.exp(logm + lo))

    @staticmethod
    def from_hi(hi, logm):
        """``t`` with ``P(t < T <= hi) = m``: ``hi - log1p(m e^hi)``, rearranged so that
        ``hi = inf`` and large ``hi`` lose nothing."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            y = logm + hi
            if np.ndim(hi) == 0 and not np.isfinite(hi):
                return -logm
            return np.where(y > 0, -logm - np.log1p(np.exp(-y)), hi - np.log1p(np.exp(y)))


# ---- marginals ---------------------------------------------------------------------------


class Marginal:
    """A truncated and renormalised distribution of one variable, vectorised over numpy
    arrays. ``low`` and ``high``: the support after truncation; ``family`` and ``params``:
    what it is. Every probability goes through :meth:`log_mass` (see the module's
    docstring for its accuracy)."""

    family: str
    low: float
    high: float
    params: dict

    # -- what a family provides
    def logpdf(self, x):
        """The log-density (``-inf`` outside ``[low, high]``)."""
        raise NotImplementedError

    def _log_mass(self, a, b):
        """``log P(a < X <= b)`` for ``low <= a, b <= high`` (``-inf`` where ``b <= a``)."""
        raise NotImplementedError

    def _from_lo(self, logp):
        """``x`` with ``log P(low < X <= x) = logp``, for ``logp <= log(1/2)``."""
        raise NotImplementedError

    def _from_hi(self, logp):
        """``x`` with ``log P(x < X <= high) = logp``, for ``logp <= log(1/2)``."""
        raise NotImplementedError

    def max_pdf(self) -> float:
        """An upper bound of the density (its maximum for the parametric families)."""
        raise NotImplementedError

    # -- derived
    def pdf(self, x):
        return np.exp(self.logpdf(x))

    def log_mass(self, a, b):
        """``log P(a < X <= b)``, elementwise (broadcast); ``-inf`` where ``b <= a``."""
        a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
        return _out(self._log_mass(np.maximum(a, self.low), np.minimum(b, self.high)))

    def mass(self, a, b):
        """``P(a < X <= b)``: accurate as a probability, not as a difference of CDFs."""
        return np.exp(self.log_mass(a, b))

    def logcdf(self, x):
        return self.log_mass(self.low, x)

    def logsf(self, x):
        return self.log_mass(x, self.high)

    def cdf(self, x):
        return np.exp(self.logcdf(x))

    def sf(self, x):
        return np.exp(self.logsf(x))

    def _invert(self, u, near_lo, near_hi):
        """``near_lo(log u)`` for ``u <= 1/2``, ``near_hi(log(1 - u))`` above; NaN outside
        [0, 1]."""
        u = np.asarray(u, np.float64)
        x = np.empty(u.shape)
        upper = u > 0.5
        lower = ~upper
        with np.errstate(divide="ignore", invalid="ignore"):
            x[lower] = near_lo(np.log(u[lower]))
            x[upper] = near_hi(np.log1p(-u[upper]))
        bad = ~((u >= 0) & (u <= 1))
        if bad.any():
            x[bad] = np.nan
        return _out(x)

    def ppf(self, u):
        """The inverse CDF (``u`` in [0, 1], NaN elsewhere), from the nearer end."""
        return self._invert(u, self._from_lo, self._from_hi)

    def isf(self, v):
        """The inverse survival function: ``x`` with ``sf(x) = v``."""
        return self._invert(v, self._from_hi, self._from_lo)

    def to_z(self, x):
        """The normal score ``Phi^-1(cdf(x))``: from the log-CDF below the median, from
        the log-survival function above it (``-inf`` at ``low``, ``inf`` at ``high``)."""
        x = np.asarray(x, np.float64)
        lc = np.asarray(self.logcdf(x))
        z = np.empty(lc.shape)
        lower = lc <= _LOG_HALF
        upper = ~lower
        with np.errstate(divide="ignore", invalid="ignore"):
            z[lower] = special.ndtri_exp(lc[lower])
            z[upper] = -special.ndtri_exp(np.asarray(self.logsf(x[upper])))
        return _out(z)

    def from_z(self, z):
        """The inverse of :meth:`to_z`."""
        z = np.asarray(z, np.float64)
        x = np.empty(z.shape)
        lo = z <= 0
        hi = ~lo
        x[lo] = self._from_lo(special.log_ndtr(z[lo]))
        x[hi] = self._from_hi(special.log_ndtr(-z[hi]))
        return _out(x)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` independent draws (by inversion of ``rng.random(n)``)."""
        return np.asarray(self.ppf(rng.random(int(n))), np.float64)

    def describe(self) -> str:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<Marginal {self.describe()}>"


class _Uniform(Marginal):
    family = "uniform"

    def __init__(self, low: float, high: float):
        self.low, self.high = float(low), float(high)
        self.params = {}
        self._width = self.high - self.low
        self.truncation_log_mass = 0.0

    def logpdf(self, x):
        x = np.asarray(x, np.float64)
        inside = (x >= self.low) & (x <= self.high)
        out = np.where(inside, -math.log(self._width), -np.inf)
        return _out(np.where(np.isnan(x), np.nan, out))

    def _log_mass(self, a, b):
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(b > a, np.log((b - a) / self._width), -np.inf)
        return np.where(np.isnan(a) | np.isnan(b), np.nan, out)

    def _from_lo(self, logp):
        return np.minimum(self.low + np.exp(logp) * self._width, self.high)

    def _from_hi(self, logp):
        return np.maximum(self.high - np.exp(logp) * self._width, self.low)

    def max_pdf(self) -> float:
        return 1.0 / self._width

    def sample(self, rng, n):
        return self.low + self._width * rng.random(int(n))

    def describe(self) -> str:
        return f"uniform on [{_fmt(self.low)}, {_fmt(self.high)}]"


class _Truncated(Marginal):
    """A standard base distribution (normal or exponential) in a coordinate ``t = T(x)``,
    truncated to ``[low, high]``; subclasses give ``T``, its inverse and ``log |T'|``."""

    _base = _StdNormal
    _natural = (-math.inf, math.inf)  # the untruncated support in x

    def __init__(self, low, high):
        self.low = max(float(low), self._natural[0])
        self.high = min(float(high), self._natural[1])
        with np.errstate(divide="ignore"):
            self._tlo, self._thi = float(self._t(self.low)), float(self._t(self.high))
        self._logz = float(self._base.log_mass(self._tlo, self._thi))
        self.truncation_log_mass = self._logz

    def _t(self, x):
        raise NotImplementedError

    def _x(self, t):
        raise NotImplementedError

    def _log_jac(self, x):
        raise NotImplementedError

    def _mode(self) -> float:
        raise NotImplementedError

    def _inside(self, x):
        return (x >= self.low) & (x <= self.high)

    def logpdf(self, x):
        x = np.asarray(x, np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.asarray(self._base.logpdf(self._t(x)) + (self._log_jac(x) - self._logz))
        outside = ~self._inside(x)
        if outside.any():
            out[outside] = -np.inf
            out[np.isnan(x)] = np.nan
        return _out(out)

    def _log_mass(self, a, b):
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = self._t(a), self._t(b)
        out = self._base.log_mass(ta, tb) - self._logz
        return np.where(b > a, out, np.where(np.isnan(a) | np.isnan(b), np.nan, -np.inf))

    def _from_lo(self, logp):
        logp = np.asarray(logp, np.float64)
        t = self._base.from_lo(self._tlo, logp + self._logz)
        with np.errstate(over="ignore", invalid="ignore"):
            x = np.clip(self._x(t), self.low, self.high)
        return np.where(logp == -np.inf, self.low, x)  # the end itself, not a rounding

    def _from_hi(self, logp):
        logp = np.asarray(logp, np.float64)
        t = self._base.from_hi(self._thi, logp + self._logz)
        with np.errstate(over="ignore", invalid="ignore"):
            x = np.clip(self._x(t), self.low, self.high)
        return np.where(logp == -np.inf, self.high, x)

    def max_pdf(self) -> float:
        return float(np.exp(self.logpdf(min(max(self._mode(), self.low), self.high))))

    def describe(self) -> str:
        args = ", ".join(f"{k}={_fmt(v)}" for k, v in self.params.items())
        return (f"{self.family}({args}) truncated to [{_fmt(self.low)}, {_fmt(self.high)}]: "
                f"keeps {math.exp(self._logz):.6g} of the untruncated {self.family}")


class _Normal(_Truncated):
    family = "normal"

    def __init__(self, mean, sd, low=-math.inf, high=math.inf):
        self.mean, self.sd = float(mean), float(sd)
        self.params = {"mean": self.mean, "sd": self.sd}
        super().__init__(low, high)

    def _t(self, x):
        return (np.asarray(x, np.float64) - self.mean) / self.sd

    def _x(self, t):
        return self.mean + self.sd * t

    def _log_jac(self, x):
        return -math.log(self.sd)

    def _mode(self):
        return self.mean


class _LogNormal(_Truncated):
    family = "lognormal"
    _natural = (0.0, math.inf)

    def __init__(self, mu, sigma, low=0.0, high=math.inf):
        self.mu, self.sigma = float(mu), float(sigma)
        self.params = {"mu": self.mu, "sigma": self.sigma}
        super().__init__(low, high)

    def _inside(self, x):
        return (x > 0) & (x >= self.low) & (x <= self.high)

    def _t(self, x):
        with np.errstate(divide="ignore", invalid="ignore"):
            return (np.log(np.asarray(x, np.float64)) - self.mu) / self.sigma

    def _x(self, t):
        return np.exp(self.mu + self.sigma * t)

    def _log_jac(self, x):
        with np.errstate(divide="ignore", invalid="ignore"):
            return -math.log(self.sigma) - np.log(x)

    def _mode(self):
        return math.exp(self.mu - self.sigma ** 2)


class _Exponential(_Truncated):
    family = "exponential"
    _base = _StdExp
    _natural = (0.0, math.inf)

    def __init__(self, scale, low=0.0, high=math.inf):
        self.scale = float(scale)
        self.params = {"scale": self.scale}
        super().__init__(low, high)

    def _t(self, x):
        return np.asarray(x, np.float64) / self.scale

    def _x(self, t):
        return self.scale * t

    def _log_jac(self, x):
        return -math.log(self.scale)

    def _mode(self):
        return 0.0


# ---- mixtures of truncated normals (a kernel density's marginals and conditionals) -------


class _NormalMixture:
    """Components ``N(c_i, h)`` truncated to ``[low, high]`` (``m`` of them); the weights
    are passed to each call: ``(m,)`` log-weights shared by all rows, or a function of a
    slice of rows giving their ``(rows, m)`` log-weights (normalised over ``m``)."""

    def __init__(self, centers: np.ndarray, h: float, low: float, high: float):
        self.c = np.asarray(centers, np.float64)
        self.h, self.low, self.high = float(h), float(low), float(high)
        self.alpha = (self.low - self.c) / self.h
        self.beta = (self.high - self.c) / self.h
        self.logw = _norm_log_mass(self.alpha, self.beta)  # each component's box mass
        # the largest density of each truncated component
        dist = np.maximum(np.maximum(self.alpha, -self.beta), 0.0)
        self.log_comp_max = _norm_logpdf(dist) - math.log(self.h) - self.logw

    def _reduce(self, lw, term, valid, *arrays):
        """``logsumexp_i(lw[r, i] + term(x[r, q], i))`` for every ``(r, q)`` of the
        ``(n, k)`` arrays where ``valid`` (``-inf`` elsewhere), in blocks of rows."""
        n, k = valid.shape
        m = self.c.size
        out = np.full((n, k), -np.inf)
        chunk = max(1, _MIX_BLOCK // m)  # elements at a time
        step = max(1, chunk // max(1, k))  # rows at a time
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for s in range(0, n, step):
                rows = slice(s, min(n, s + step))
                r, q = np.nonzero(valid[rows])
                if r.size == 0:
                    continue
                block = [a[rows] for a in arrays]
                w_rows = lw(rows) if callable(lw) else None
                for c in range(0, r.size, chunk):
                    rr, qq = r[c:c + chunk], q[c:c + chunk]
                    w = lw if w_rows is None else w_rows[rr]
                    terms = term(*(a[rr, qq][:, None] for a in block)) + w
                    out[s + rr, qq] = _lse(terms)
        return out

    def logpdf(self, lw, x):
        logh = math.log(self.h)

        def term(x):
            return _norm_logpdf((x - self.c) / self.h) - logh - self.logw

        out = self._reduce(lw, term, (x >= self.low) & (x <= self.high), x)
        return np.where(np.isnan(x), np.nan, out)

    def log_mass(self, lw, a, b):
        a = np.maximum(a, self.low)
        b = np.minimum(b, self.high)

        def term(a, b):
            return _norm_log_mass((a - self.c) / self.h, (b - self.c) / self.h) - self.logw

        out = self._reduce(lw, term, b > a, a, b)
        return np.where(np.isnan(a) | np.isnan(b), np.nan, out)

    def log_max_pdf(self, lw, n):
        """Per row: ``log sum_i w_ri max(component i)``, a bound of the mixture's density."""
        if callable(lw):
            return self._reduce(lambda rows: lw(rows) + self.log_comp_max,
                                lambda x: np.zeros(x.shape[:-1] + (self.c.size,)),
                                np.ones((n, 1), bool), np.zeros((n, 1)))[:, 0]
        return np.full(n, special.logsumexp(lw + self.log_comp_max))


class _MixtureMarginal(Marginal):
    """The marginal of a joint column: ``sum_i pi_i TN(X_ij, h_j; low_j, high_j)``."""

    family = "empirical"

    def __init__(self, mix: _NormalMixture, logpi: np.ndarray, name: str):
        self._mix, self._lw = mix, np.asarray(logpi, np.float64)
        self.low, self.high = mix.low, mix.high
        self.params = {"bandwidth": mix.h}
        self.name = name
        self._log_bound = float(mix.log_max_pdf(self._lw, 1)[0])
        self._tables = {}

    def _col(self, fn, *arrays):
        arrays = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in arrays))
        shape = arrays[0].shape
        flat = [a.reshape(-1, 1) for a in arrays]
        return fn(self._lw, *flat).reshape(shape)

    def logpdf(self, x):
        return _out(self._col(self._mix.logpdf, x))

    def _log_mass(self, a, b):
        return self._col(self._mix.log_mass, a, b)

    def max_pdf(self) -> float:
        return float(math.exp(self._log_bound))

    def sample(self, rng, n):
        n = int(n)
        p = np.exp(self._lw)
        idx = rng.choice(p.size, size=n, p=p / p.sum())
        m = self._mix
        t = _tnorm_at(m.alpha[idx], m.beta[idx], m.logw[idx], rng.random(n))
        return np.clip(m.c[idx] + m.h * t, self.low, self.high)

    def _table(self, upper: bool):
        """Distances from the end (ascending, from 0) and the log-CDF (log-SF) there: the
        brackets and first guesses of :meth:`_solve`."""
        if upper not in self._tables:
            grid = np.linspace(self.low, self.high, 65)
            if upper:
                grid = grid[::-1]
                d, f = self.high - grid, self.logsf(grid)
            else:
                d, f = grid - self.low, self.logcdf(grid)
            f = np.maximum.accumulate(np.asarray(f))
            self._tables[upper] = (d, f)
        return self._tables[upper]

    def _solve(self, logp, upper: bool):
        """``x`` with ``logcdf(x) = logp`` (``logsf`` where ``upper``): safeguarded Newton in
        ``s = ln|x - end|`` (where the log-CDF is about linear near the end)."""
        logp = np.asarray(logp, np.float64)
        shape = logp.shape
        logp = logp.ravel()
        end, other, sign = ((self.high, self.low, -1.0) if upper
                            else (self.low, self.high, 1.0))
        log_f = self.logsf if upper else self.logcdf
        x = np.full(logp.shape, np.nan)
        x[logp == -np.inf] = end
        x[logp >= 0] = other
        act = np.flatnonzero(np.isfinite(logp) & (logp < 0))
        if act.size:
            lp = logp[act]
            d, f = self._table(upper)
            k = np.clip(np.searchsorted(f, lp, side="left"), 1, d.size - 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                a, b = np.log(d[k - 1]), np.log(d[k])
                # cdf(end + e^s) <= max_pdf e^s: below this s the target is not reached
                a = np.where(k == 1, np.minimum(lp - self._log_bound, b), a)
                lin = lp - float(self.logpdf(end))  # cdf ~ pdf(end) e^s near the end
                frac = (lp - f[k - 1]) / (f[k] - f[k - 1])
                s = np.where(k == 1, lin, a + (b - a) * frac)
            s = np.where(np.isfinite(s), s, 0.5 * (a + b))
            s = np.clip(s, a, b)
            done = np.zeros(act.size, bool)
            for _ in range(_MAX_NEWTON):
                i = np.flatnonzero(~done)
                if i.size == 0:
                    break
                si = s[i]
                xi = end + sign * np.exp(si)
                fi = np.asarray(log_f(xi))
                g = fi - lp[i]
                neg = g < 0
                a[i] = np.where(neg, si, a[i])
                b[i] = np.where(neg, b[i], si)
                with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                    slope = np.exp(np.asarray(self.logpdf(xi)) + si - fi)  # d log F / d s
                    new = si - g / slope
                bad = ~np.isfinite(new) | (new < a[i]) | (new > b[i])
                new = np.where(bad, 0.5 * (a[i] + b[i]), new)
                tol = 1e-13 * np.maximum(1.0, np.maximum(np.abs(si), np.abs(lp[i])))
                conv = ((np.abs(new - si) <= tol) | (g == 0)
                        | (b[i] - a[i] <= 4e-16 * np.maximum(1.0, np.abs(b[i]))))
                s[i] = np.where(g == 0, si, new)
                done[i] = conv
            x[act] = np.clip(end + sign * np.exp(s), self.low, self.high)
        return x.reshape(shape)

    def _from_lo(self, logp):
        return self._solve(logp, upper=False)

    def _from_hi(self, logp):
        return self._solve(logp, upper=True)

    def describe(self) -> str:
        return (f"empirical marginal of {self.name} ({self._lw.size} truncated normals, "
                f"bandwidth {self._mix.h:.6g}) on [{_fmt(self.low)}, {_fmt(self.high)}]")


# ---- conditionals ------------------------------------------------------------------------


def _rows(x, n: int, what: str = "x"):
    """``x`` as an ``(n, k)`` array and whether it was ``(n,)``."""
    x = np.asarray(x, np.float64)
    flat = x.ndim == 1
    if flat:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] != n:
        raise ValueError(f"{what} must have shape ({n},) or ({n}, k); got {x.shape}")
    return x, flat


class Conditional:
    """The distribution of one variable given each row's other variables (row ``i`` of
    the cases it was made for). ``low``, ``high``: ``(n,)`` supports. ``x``, ``a``, ``b``:
    ``(n, k)`` (or ``(n,)``) arrays, row ``i`` evaluated under row ``i``'s conditional."""

    low: np.ndarray
    high: np.ndarray
    n: int

    def logpdf(self, x):
        raise NotImplementedError

    def log_mass(self, a, b):
        """``log P(a < X <= b | row)``; ``-inf`` where ``b <= a``."""
        raise NotImplementedError

    def max_pdf(self) -> np.ndarray:
        """``(n,)``: an upper bound of each row's conditional density."""
        raise NotImplementedError

    def pdf(self, x):
        return np.exp(self.logpdf(x))

    def mass(self, a, b):
        """``P(a < X <= b | row)``, computed as a probability (no CDF differences)."""
        return np.exp(self.log_mass(a, b))

    def cdf(self, x):
        return self.mass(self.low[:, None] if np.ndim(x) == 2 else self.low, x)

    def sf(self, x):
        return self.mass(x, self.high[:, None] if np.ndim(x) == 2 else self.high)


class _BroadcastConditional(Conditional):
    """An independent variable's conditional: its marginal, for every row."""

    def __init__(self, marginal: Marginal, n: int):
        self.marginal, self.n = marginal, int(n)
        self.low = np.full(self.n, marginal.low)
        self.high = np.full(self.n, marginal.high)

    def logpdf(self, x):
        x, flat = _rows(x, self.n)
        out = np.asarray(self.marginal.logpdf(x))
        return out[:, 0] if flat else out

    def log_mass(self, a, b):
        a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
        a, flat = _rows(a, self.n, "a")
        b, _ = _rows(b, self.n, "b")
        out = np.asarray(self.marginal.log_mass(a, b))
        return out[:, 0] if flat else out

    def max_pdf(self):
        return np.full(self.n, self.marginal.max_pdf())


class _MixtureConditional(Conditional):
    """A joint column's conditional: per row a mixture of truncated normals."""

    def __init__(self, mix: _NormalMixture, lw: Callable, n: int):
        self._mix, self.n = mix, int(n)
        self.low = np.full(self.n, mix.low)
        self.high = np.full(self.n, mix.high)
        m = mix.c.size
        if self.n * m <= _BLOCK:  # small: keep the weights
            full = lw(slice(0, self.n))
            self._lw = lambda rows: full[rows]
        else:
            self._lw = lw

    def logpdf(self, x):
        x, flat = _rows(x, self.n)
        out = self._mix.logpdf(self._lw, x)
        return out[:, 0] if flat else out

    def log_mass(self, a, b):
        a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
        a, flat = _rows(a, self.n, "a")
        b, _ = _rows(b, self.n, "b")
        out = self._mix.log_mass(self._lw, a, b)
        return out[:, 0] if flat else out

    def max_pdf(self):
        return np.exp(self._mix.log_max_pdf(self._lw, self.n))


# ---- kernel sums -------------------------------------------------------------------------


def _kernel_logsum(y: np.ndarray, c: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """``log sum_i exp(extra_i) prod_k phi(y_rk - c_ik)`` for every row ``r`` of ``y``
    (``(n, q)``; ``c``: ``(m, q)``, both already divided by the bandwidths), in blocks."""
    n, q = y.shape
    m = c.shape[0]
    out = np.empty(n)
    if q == 0:
        out[:] = special.logsumexp(extra)
        return out
    step = max(1, _BLOCK // m)
    for s in range(0, n, step):
        yb = y[s:s + step]
        acc = np.subtract.outer(yb[:, 0], c[:, 0])
        np.square(acc, out=acc)
        for k in range(1, q):
            d = np.subtract.outer(yb[:, k], c[:, k])
            np.square(d, out=d)
            acc += d
        acc *= -0.5
        acc += extra
        out[s:s + step] = _lse(acc)
    return out - q * _LOG_SQRT_2PI


# ---- factors: an independent column, a kernel density over several -----------------------


class _IndependentFactor:
    def __init__(self, name: str, marginal: Marginal):
        self.names = (name,)
        self.marg = marginal

    def logpdf(self, v):
        return np.asarray(self.marg.logpdf(v[:, 0]))

    def logpdf_except(self, v, j):
        return np.zeros(v.shape[0])

    def sample(self, rng, n):
        return self.marg.sample(rng, n)[:, None]

    def marginal(self, j):
        return self.marg

    def conditional(self, v, j):
        return _BroadcastConditional(self.marg, v.shape[0])

    def support(self, j):
        return self.marg.low, self.marg.high


class _KDEFactor:
    """The box-truncated Gaussian product-kernel density of a joint entry."""

    def __init__(self, names, data, h, low, high, info):
        self.names = tuple(names)
        self.x = np.asarray(data, np.float64)  # (m, d)
        self.h = np.asarray(h, np.float64)
        self.lo = np.asarray(low, np.float64)
        self.hi = np.asarray(high, np.float64)
        self.info = info
        self.xs = self.x / self.h
        self.alpha = (self.lo - self.x) / self.h
        self.beta = (self.hi - self.x) / self.h
        self.logw = _norm_log_mass(self.alpha, self.beta)  # (m, d) kernel masses in the box
        lw_box = self.logw.sum(axis=1)
        self.log_total = float(special.logsumexp(lw_box))  # log sum_i prod_j w_ij
        self.log_mass = self.log_total - math.log(self.x.shape[0])  # the normaliser
        self.logpi = lw_box - self.log_total
        self.log_h = np.log(self.h)
        self._marginals = {}

    def _inside(self, v, cols):
        return np.all((v[:, cols] >= self.lo[cols]) & (v[:, cols] <= self.hi[cols]), axis=1)

    def _density(self, v, cols, extra):
        """``log sum_i exp(extra_i) prod_{k in cols} phi_k / h_k - log sum_i prod_j w_ij``,
        ``-inf`` outside the box (in ``cols``)."""
        out = np.full(v.shape[0], -np.inf)
        inside = self._inside(v, cols)
        if inside.any():
            y = v[inside][:, cols] / self.h[cols]
            out[inside] = (_kernel_logsum(y, self.xs[:, cols], extra)
                           - self.log_h[cols].sum() - self.log_total)
        out[np.isnan(v[:, cols]).any(axis=1)] = np.nan
        return out

    def logpdf(self, v):
        return self._density(v, list(range(len(self.names))), np.zeros(self.x.shape[0]))

    def logpdf_except(self, v, j):
        others = [k for k in range(len(self.names)) if k != j]
        return self._density(v, others, self.logw[:, j])

    def sample(self, rng, n):
        n = int(n)
        p = np.exp(self.logpi)
        idx = rng.choice(p.size, size=n, p=p / p.sum())
        out = np.empty((n, len(self.names)))
        for j in range(len(self.names)):
            t = _tnorm_at(self.alpha[idx, j], self.beta[idx, j], self.logw[idx, j],
                          rng.random(n))
            out[:, j] = np.clip(self.x[idx, j] + self.h[j] * t, self.lo[j], self.hi[j])
        return out

    def _mixture(self, j):
        return _NormalMixture(self.x[:, j], self.h[j], self.lo[j], self.hi[j])

    def marginal(self, j):
        if j not in self._marginals:  # kept: a marginal keeps its inverse-CDF tables
            self._marginals[j] = _MixtureMarginal(self._mixture(j), self.logpi, self.names[j])
        return self._marginals[j]

    def conditional(self, v, j):
        others = [k for k in range(len(self.names)) if k != j]
        y = v[:, others] / self.h[others]
        c = self.xs[:, others]
        base = self.logw[:, j]

        def lw(rows):
            acc = np.broadcast_to(base, (y[rows].shape[0], base.size)).copy()
            for q in range(len(others)):
                d = np.subtract.outer(y[rows, q], c[:, q])
                np.square(d, out=d)
                acc -= 0.5 * d
            return acc - _lse(acc)[:, None]

        return _MixtureConditional(self._mixture(j), lw, v.shape[0])

    def support(self, j):
        return float(self.lo[j]), float(self.hi[j])


# ---- the distribution ----------------------------------------------------------------------


class Distribution:
    """A distribution of cut-in cases (see the module's docstring). ``variables``: the
    random variables in the order ego_kmh, cut_in_kmh or delta_v_kmh, long_dist, lat_vel
    (``value`` columns excluded); ``fixed``: the ``value`` columns."""

    def __init__(self, variables, fixed, speed, factors, canonical, lines):
        self.variables: tuple[str, ...] = tuple(variables)
        self.fixed: dict[str, float] = dict(fixed)
        self.speed = speed  # "cut_in_kmh" or "delta_v_kmh": how the cut-in speed is given
        self._factors = factors  # [(factor, indices of its names in variables)]
        self._where = {}
        for f, idx in factors:
            for pos, name in enumerate(f.names):
                self._where[name] = (f, idx, pos)
        self._canonical = canonical
        self._lines = lines

    # -- cases <-> variables
    def _values(self, cases: pd.DataFrame) -> dict:
        missing = [c for c in CASE_COLUMNS if c not in cases]
        if missing:
            raise ValueError(f"cases lack the column(s) {', '.join(missing)}")
        vals = {c: np.asarray(cases[c], np.float64) for c in CASE_COLUMNS}
        vals["delta_v_kmh"] = vals["ego_kmh"] - vals["cut_in_kmh"]
        return vals

    def to_variables(self, cases: pd.DataFrame) -> np.ndarray:
        """``(n, len(variables))``: the variables' values of ``cases`` (given as
        CASE_COLUMNS; ``delta_v_kmh = ego_kmh - cut_in_kmh`` where it is used)."""
        vals = self._values(cases)
        out = np.empty((len(cases), len(self.variables)))
        for j, v in enumerate(self.variables):
            out[:, j] = vals[v]
        return out

    def to_cases(self, values: np.ndarray) -> pd.DataFrame:
        """The inverse of :meth:`to_variables`: CASE_COLUMNS with the fixed columns filled."""
        values = np.asarray(values, np.float64)
        if values.ndim != 2 or values.shape[1] != len(self.variables):
            raise ValueError(f"values must have shape (n, {len(self.variables)}) "
                             f"(columns {', '.join(self.variables)}); got {values.shape}")
        n = values.shape[0]
        col = {v: values[:, j] for j, v in enumerate(self.variables)}
        col.update({k: np.full(n, v) for k, v in self.fixed.items()})
        ego = col["ego_kmh"]
        cut = col["cut_in_kmh"] if self.speed == "cut_in_kmh" else ego - col["delta_v_kmh"]
        return pd.DataFrame({"ego_kmh": ego, "cut_in_kmh": cut, "long_dist": col["long_dist"],
                             "lat_vel": col["lat_vel"]}, columns=list(CASE_COLUMNS))

    def _fixed_ok(self, vals: dict, n: int) -> np.ndarray:
        ok = np.ones(n, bool)
        for k, v in self.fixed.items():
            ok &= np.abs(vals[k] - v) <= _FIXED_RTOL * max(1.0, abs(v))
        return ok

    def _finish(self, total, vals, n):
        """``-inf`` where a fixed column misses its value, NaN where a case has a NaN."""
        nan = np.isnan(total)
        for k in self.fixed:
            nan |= np.isnan(vals[k])
        if self.fixed:
            total[~self._fixed_ok(vals, n)] = -np.inf
        total[nan] = np.nan
        return total

    # -- densities
    def log_pdf(self, cases: pd.DataFrame) -> np.ndarray:
        """The exact joint log-density of the random variables at ``cases``; ``-inf``
        outside the support or where a fixed column differs from its value."""
        vals = self._values(cases)
        v = np.column_stack([vals[c] for c in self.variables]) if self.variables else None
        n = len(cases)
        total = np.zeros(n)
        for f, idx in self._factors:
            total += f.logpdf(v[:, idx])
        return self._finish(total, vals, n)

    def log_pdf_except(self, name: str, cases: pd.DataFrame) -> np.ndarray:
        """The exact log-density of all random variables but ``name`` (``name``
        integrated out) at ``cases``."""
        f0, _, pos = self._lookup(name)
        vals = self._values(cases)
        v = np.column_stack([vals[c] for c in self.variables])
        n = len(cases)
        total = np.zeros(n)
        for f, idx in self._factors:
            total += f.logpdf_except(v[:, idx], pos) if f is f0 else f.logpdf(v[:, idx])
        return self._finish(total, vals, n)

    def _lookup(self, name):
        if name in self.fixed:
            raise ValueError(f"{name} is a fixed value ({_fmt(self.fixed[name])}), "
                             "not a random variable")
        if name not in self._where:
            raise ValueError(f"{name} is not a variable of this distribution; its variables "
                             f"are {', '.join(self.variables)}")
        return self._where[name]

    def marginal(self, name: str) -> Marginal:
        """The marginal of variable ``name`` (of a joint column: the kernel density's
        exact marginal, a mixture of truncated normals)."""
        f, _, pos = self._lookup(name)
        return f.marginal(pos)

    def conditional(self, name: str, cases: pd.DataFrame) -> Conditional:
        """The distribution of ``name`` given each case's other variables: the marginal
        for every row where ``name`` is independent, a per-row mixture of truncated
        normals where it is a joint's column."""
        f, idx, pos = self._lookup(name)
        v = self.to_variables(cases)
        return f.conditional(v[:, idx], pos)

    def support(self, name: str) -> tuple[float, float]:
        """``(low, high)`` of variable ``name``."""
        f, _, pos = self._lookup(name)
        return f.support(pos)

    # -- sampling
    def sample(self, rng: np.random.Generator, n: int) -> pd.DataFrame:
        """``n`` cases (CASE_COLUMNS, float64) drawn from the distribution."""
        n = int(n)
        v = np.empty((n, len(self.variables)))
        for f, idx in self._factors:
            v[:, idx] = f.sample(rng, n)
        return self.to_cases(v)

    # -- descriptions
    def to_dict(self) -> dict:
        """A canonical JSON-able description (floats; every bound explicit; a joint's
        data as its file's SHA-256 and row count, its bandwidths as numbers)."""
        return json.loads(json.dumps(self._canonical))

    def describe(self) -> str:
        """A few lines for a user: each column's family, parameters, bounds and kept
        mass; each joint's data and bandwidth."""
        return "\n".join(self._lines)

    def __repr__(self) -> str:
        return f"<Distribution {', '.join(self.variables) or '(all fixed)'}>"


# ---- reading a description -------------------------------------------------------------------

_FAMILY_KEYS = {
    "uniform": ((), ()),
    "normal": (("mean", "sd"), ("low", "high")),
    "lognormal": (("mu", "sigma"), ("low", "high")),
    "exponential": (("scale",), ("low", "high")),
    "value": (("value",), ()),
}
_POSITIVE = ("sd", "sigma", "scale")
_JOINT_KEYS = ("dist", "file", "columns", "bandwidth", "low", "high", "sha256", "rows")
_NATURAL = {"uniform": (None, None), "normal": (-math.inf, math.inf),
            "lognormal": (0.0, math.inf), "exponential": (0.0, math.inf)}
_UNBOUNDED = {("normal", "low"): "a normal is unbounded below",
              ("normal", "high"): "a normal is unbounded above",
              ("lognormal", "low"): "a lognormal's support starts at 0",
              ("lognormal", "high"): "a lognormal is unbounded above",
              ("exponential", "low"): "an exponential's support starts at 0",
              ("exponential", "high"): "an exponential is unbounded above",
              ("empirical", "low"): "the kernel is unbounded below",
              ("empirical", "high"): "the kernel is unbounded above"}


def _finite(v, field: str) -> float:
    """``v`` as a finite float (not a bool, not NaN nor infinite), else a ValueError."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ValueError(f"{field} must be a number; got {v!r}")
    try:
        f = float(v)
    except OverflowError:
        f = math.inf
    if not math.isfinite(f):
        raise ValueError(f"{field} must be finite; got {v!r}")
    return f


def _number(spec: Mapping, key: str, where: str, required: bool = True):
    """``spec[key]`` as a finite float (``None`` if absent and not required)."""
    if key not in spec:
        if required:
            raise ValueError(f"{where}.{key} is missing")
        return None
    return _finite(spec[key], f"{where}.{key}")


class _Var:
    """One case variable as described: where, its support and how it is bounded."""

    def __init__(self, name, family, lo, hi, lo_field, hi_field, lo_given, hi_given,
                 value_field=None):
        self.name, self.family = name, family
        self.lo, self.hi = lo, hi
        self.lo_field, self.hi_field = lo_field, hi_field
        self.lo_given, self.hi_given = lo_given, hi_given
        self.value_field = value_field  # set for a `value` column
        self.lo_raw, self.hi_raw = lo, hi  # as given (messages)

    @property
    def fixed(self):
        return self.value_field is not None


def _check_range(var: _Var):
    """The support inside the valid case range (the speed constraints come later)."""
    name = var.name
    if var.fixed:
        v = var.lo
        if name == "delta_v_kmh":
            if not v > 0:
                raise ValueError(f"{var.value_field} must be > 0 (a cut-in slower than the "
                                 f"ego); got {_fmt(v)}")
            return
        lo, hi = VALID_RANGES[name]
        if not lo <= v <= hi or (name == "cut_in_kmh" and v >= hi):
            close = ")" if name == "cut_in_kmh" else "]"
            raise ValueError(f"{var.value_field} must be in [{_fmt(lo)}, {_fmt(hi)}{close}; "
                             f"got {_fmt(v)}")
        return
    if name == "delta_v_kmh":
        lo_ok, lo_text = var.lo > 0, "> 0 (a cut-in slower than the ego)"
        hi_ok, hi_text = math.isfinite(var.hi), None
    else:
        rlo, rhi = VALID_RANGES[name]
        lo_ok, lo_text = var.lo >= rlo, f">= {_fmt(rlo)}"
        hi_ok, hi_text = var.hi <= rhi, f"<= {_fmt(rhi)}"
    if not lo_ok:
        if not var.lo_given:
            raise ValueError(f"{var.lo_field} is required: {_UNBOUNDED[var.family, 'low']} "
                             f"and {name} must be {lo_text}")
        raise ValueError(f"{var.lo_field} must be {lo_text}; got {_fmt(var.lo_raw)}")
    if not hi_ok:
        if not var.hi_given:
            need = hi_text or "at most the ego's lower bound"
            raise ValueError(f"{var.hi_field} is required: {_UNBOUNDED[var.family, 'high']} "
                             f"and {name} must be {need}")
        raise ValueError(f"{var.hi_field} must be {hi_text}; got {_fmt(var.hi_raw)}")


def _check_speeds(ego: _Var, speed: _Var):
    """No cut-in faster than the ego (nor as fast, where both are fixed)."""
    ego_lo = ego.lo
    ego_field = ego.value_field or ego.lo_field
    field = speed.value_field or speed.hi_field
    if speed.name == "delta_v_kmh":
        if speed.hi > ego_lo:
            raise ValueError(f"{field} must be <= the lower bound of ego_kmh ({ego_field} = "
                             f"{_fmt(ego_lo)}) so that the cut-in speed ego_kmh - delta_v_kmh "
                             f"is >= 0; got {_fmt(speed.hi)}")
        return
    if ego.fixed and speed.fixed:
        if not speed.hi < ego_lo:
            raise ValueError(f"{field} must be < {ego_field} ({_fmt(ego_lo)}): a cut-in must "
                             f"be slower than the ego; got {_fmt(speed.hi)}")
    elif speed.hi > ego_lo:
        raise ValueError(f"{field} must be <= the lower bound of ego_kmh ({ego_field} = "
                         f"{_fmt(ego_lo)}): a cut-in must be slower than the ego; got "
                         f"{_fmt(speed.hi)}")


def _parse_column(name: str, spec, where: str):
    """A ``columns`` entry -> (``_Var``, marginal or None for a value, canonical dict)."""
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where} must be an object with a \"dist\"; got {spec!r}")
    if "dist" not in spec:
        raise ValueError(f"{where}.dist is missing")
    fam = spec["dist"]
    if not isinstance(fam, str) or fam not in _FAMILY_KEYS:
        raise ValueError(f"{where}.dist: unknown family {fam!r}; expected one of "
                         f"{', '.join(_FAMILY_KEYS)} (or a joint \"empirical\")")
    required, optional = _FAMILY_KEYS[fam]
    allowed = ("dist",) + required + optional + (("low", "high") if fam == "uniform" else ())
    for key in spec:
        if key not in allowed:
            article = "an" if fam == "exponential" else "a"
            raise ValueError(f"{where}.{key}: unknown key for {article} {fam}; expected "
                             f"{', '.join(allowed)}")
    if fam == "value":
        v = _number(spec, "value", where)
        var = _Var(name, fam, v, v, None, None, True, True, value_field=f"{where}.value")
        _check_range(var)
        return var, None, {"dist": "value", "value": v}
    params = {k: _number(spec, k, where) for k in required}
    for k in _POSITIVE:
        if k in params and not params[k] > 0:
            raise ValueError(f"{where}.{k} must be > 0; got {_fmt(params[k])}")
    need = fam == "uniform"
    low = _number(spec, "low", where, required=need)
    high = _number(spec, "high", where, required=need)
    if low is not None and high is not None and not low < high:
        raise ValueError(f"{where}.low must be < {where}.high; got {_fmt(low)} >= "
                         f"{_fmt(high)}")
    nat_lo, nat_hi = _NATURAL[fam]
    lo = low if nat_lo is None else (nat_lo if low is None else max(low, nat_lo))
    hi = high if nat_hi is None else (nat_hi if high is None else min(high, nat_hi))
    if not lo < hi:
        raise ValueError(f"{where}.high must be > {_fmt(lo)} (the {fam}'s support starts "
                         f"there); got {_fmt(hi)}")
    var = _Var(name, fam, lo, hi, f"{where}.low", f"{where}.high", low is not None,
               high is not None)
    var.lo_raw, var.hi_raw = (lo if low is None else low), (hi if high is None else high)
    _check_range(var)
    if fam == "uniform":
        marg = _Uniform(lo, hi)
    elif fam == "normal":
        marg = _Normal(params["mean"], params["sd"], lo, hi)
    elif fam == "lognormal":
        marg = _LogNormal(params["mu"], params["sigma"], lo, hi)
    else:
        marg = _Exponential(params["scale"], lo, hi)
    logz = marg.truncation_log_mass
    if not logz >= _LOG_TINY:
        raise ValueError(f"{where}: the truncation to [{_fmt(lo)}, {_fmt(hi)}] leaves no "
                         f"probability mass (log mass {logz:.6g}; below float64's smallest "
                         "number)")
    return var, marg, {"dist": fam, **params, "low": lo, "high": hi}


def _parse_joint(i: int, spec, base_dir: Path):
    """A ``joint`` entry -> (``_Var`` per column, factor, canonical dict, description)."""
    where = f"joint[{i}]"
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where} must be an object; got {spec!r}")
    for key in spec:
        if key not in _JOINT_KEYS:
            raise ValueError(f"{where}.{key}: unknown key for a joint; expected "
                             f"{', '.join(_JOINT_KEYS)}")
    if "dist" not in spec:
        raise ValueError(f"{where}.dist is missing")
    if spec["dist"] != "empirical":
        raise ValueError(f"{where}.dist: unknown family {spec['dist']!r} for a joint; "
                         "expected \"empirical\"")
    cols = spec.get("columns")
    if not isinstance(cols, list) or not cols or not all(isinstance(c, str) for c in cols):
        raise ValueError(f"{where}.columns must be a non-empty list of column names; got "
                         f"{cols!r}")
    for c in cols:
        if c not in KNOWN_COLUMNS:
            raise ValueError(f"{where}.columns: unknown column {c!r}; allowed: "
                             f"{', '.join(KNOWN_COLUMNS)}")
    if len(set(cols)) != len(cols):
        raise ValueError(f"{where}.columns: a column is named twice: {cols}")
    # the box
    box = {}
    for side in ("low", "high"):
        b = spec.get(side, {})
        if not isinstance(b, Mapping):
            raise ValueError(f"{where}.{side} must be an object by column; got {b!r}")
        for k in b:
            if k not in cols:
                raise ValueError(f"{where}.{side}.{k}: not a column of this joint "
                                 f"({', '.join(cols)})")
        box[side] = b
    variables, low, high = [], [], []
    for c in cols:
        lo = _number(box["low"], c, f"{where}.low", required=False)
        hi = _number(box["high"], c, f"{where}.high", required=False)
        if lo is not None and hi is not None and not lo < hi:
            raise ValueError(f"{where}.low.{c} must be < {where}.high.{c}; got {_fmt(lo)} >= "
                             f"{_fmt(hi)}")
        var = _Var(c, "empirical", -math.inf if lo is None else lo,
                   math.inf if hi is None else hi, f"{where}.low.{c}", f"{where}.high.{c}",
                   lo is not None, hi is not None)
        _check_range(var)
        variables.append(var)
        low.append(var.lo)
        high.append(var.hi)
    # the data
    file = spec.get("file")
    if not isinstance(file, str) or not file:
        raise ValueError(f"{where}.file must be a CSV file's path; got {file!r}")
    path = Path(base_dir) / file
    if not path.is_file():
        raise ValueError(f"{where}.file: {file} not found (looked for {path})")
    raw = path.read_bytes()
    sha = hashlib.sha256(raw).hexdigest()
    try:
        frame = pd.read_csv(path)
    except Exception as e:  # pandas' parser errors are of many kinds
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{where}.file: cannot read {file} as CSV: {first}") from e
    for c in cols:
        if c not in frame.columns:
            raise ValueError(f"{where}.file: {file} has no column {c!r} (it has "
                             f"{', '.join(map(str, frame.columns))})")
        s = frame[c]
        if pd.api.types.is_bool_dtype(s) or not pd.api.types.is_numeric_dtype(s):
            raise ValueError(f"{where}.file: column {c!r} of {file} is not numeric")
        bad = ~np.isfinite(s.to_numpy(np.float64))
        if bad.any():
            raise ValueError(f"{where}.file: column {c!r} of {file} has a missing or "
                             f"non-finite value (data row {int(np.flatnonzero(bad)[0]) + 1})")
    m, d = len(frame), len(cols)
    if m < 2:
        raise ValueError(f"{where}.file: {file} has {m} data row(s); at least 2 are needed")
    if "sha256" in spec and (not isinstance(spec["sha256"], str)
                             or spec["sha256"].lower() != sha):
        raise ValueError(f"{where}.sha256 does not match {file} (its SHA-256 is {sha})")
    if "rows" in spec and spec["rows"] != m:
        raise ValueError(f"{where}.rows does not match {file} (it has {m} data rows); got "
                         f"{spec['rows']!r}")
    data = frame[cols].to_numpy(np.float64)
    # the bandwidth
    bw = spec.get("bandwidth", "scott")
    if isinstance(bw, str):
        if bw != "scott":
            raise ValueError(f"{where}.bandwidth must be \"scott\" or a list of {d} numbers; "
                             f"got {bw!r}")
        h = data.std(axis=0, ddof=1) * m ** (-1.0 / (d + 4))
        for c, hj in zip(cols, h, strict=True):
            if not hj > 0:
                raise ValueError(f"{where}.bandwidth: Scott's rule gives 0 for {c} (its values "
                                 "are all equal); give the bandwidth as a list")
        rule = "Scott's rule"
    elif isinstance(bw, list):
        if len(bw) != d:
            raise ValueError(f"{where}.bandwidth must have {d} numbers (one per column); got "
                             f"{len(bw)}")
        h = np.array([_finite(x, f"{where}.bandwidth[{k}]") for k, x in enumerate(bw)])
        for k, hj in enumerate(h):
            if not hj > 0:
                raise ValueError(f"{where}.bandwidth[{k}] must be > 0; got {_fmt(float(hj))}")
        rule = "given"
    else:
        raise ValueError(f"{where}.bandwidth must be \"scott\" or a list of {d} numbers; got "
                         f"{bw!r}")
    factor = _KDEFactor(cols, data, h, low, high, {"file": file, "sha256": sha, "rows": m})
    if not factor.log_mass >= _LOG_TINY:
        raise ValueError(f"{where}: the box holds no probability mass of the kernel density "
                         f"(log mass {factor.log_mass:.6g})")
    canonical = {"dist": "empirical", "file": file, "sha256": sha, "rows": m,
                 "columns": list(cols), "bandwidth": [float(x) for x in h],
                 "low": {c: float(x) for c, x in zip(cols, low, strict=True)},
                 "high": {c: float(x) for c, x in zip(cols, high, strict=True)}}
    bws = ", ".join(f"{c}={x:.6g}" for c, x in zip(cols, h, strict=True))
    boxs = ", ".join(f"{c} in [{_fmt(lo)}, {_fmt(hi)}]"
                     for c, lo, hi in zip(cols, low, high, strict=True))
    text = (f"  {where}: empirical over ({', '.join(cols)}) from {file} ({m} rows, sha256 "
            f"{sha[:12]}...): Gaussian product kernel, bandwidth ({rule}) {bws}; truncated "
            f"to {boxs}, which keeps {math.exp(factor.log_mass):.6g} of the kernel density")
    return variables, factor, canonical, text


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def load(path) -> Distribution:
    """Read a distribution file (JSON; see the module's docstring). Errors are
    ``ValueError`` naming the file and the field."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    try:
        doc = json.loads(text, object_pairs_hook=_no_duplicates)
    except ValueError as e:  # JSONDecodeError is one
        raise ValueError(f"{path}: not a valid distribution file: {e}") from e
    try:
        return from_dict(doc, base_dir=path.parent)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e


def from_dict(doc: dict, base_dir=".") -> Distribution:
    """A distribution from its description (the JSON file's object; ``base_dir``: where a
    joint's ``file`` is relative to)."""
    if not isinstance(doc, Mapping):
        raise ValueError(f"a distribution must be a JSON object; got {type(doc).__name__}")
    for key in doc:
        if key not in ("scenario", "columns", "joint"):
            raise ValueError(f"{key}: unknown top-level key; expected scenario, columns, "
                             "joint")
    if "scenario" not in doc:
        raise ValueError("scenario is missing; expected \"cut_in\"")
    if doc["scenario"] != "cut_in":
        raise ValueError(f"scenario must be \"cut_in\"; got {doc['scenario']!r}")
    columns = doc.get("columns", {})
    if not isinstance(columns, Mapping):
        raise ValueError(f"columns must be an object by column name; got {columns!r}")
    joints = doc.get("joint", [])
    if not isinstance(joints, list):
        raise ValueError(f"joint must be a list of joint entries; got {joints!r}")

    given: dict[str, str] = {}  # column -> where it is given
    vars_: dict[str, _Var] = {}
    factor_of: dict[str, object] = {}
    canon_cols: dict[str, dict] = {}
    lines_of: dict[str, str] = {}
    for name, spec in columns.items():
        where = f"columns.{name}"
        if name not in KNOWN_COLUMNS:
            raise ValueError(f"{where}: unknown column; allowed: {', '.join(KNOWN_COLUMNS)}")
        var, marg, canon = _parse_column(name, spec, where)
        given[name], vars_[name], canon_cols[name] = "columns", var, canon
        if marg is not None:
            factor_of[name] = _IndependentFactor(name, marg)
            lines_of[name] = f"  {name}: {marg.describe()}"
        else:
            lines_of[name] = f"  {name}: fixed at {_fmt(var.lo)}"
    canon_joints, joint_lines = [], []
    for i, spec in enumerate(joints):
        variables, factor, canon, text = _parse_joint(i, spec, Path(base_dir))
        for var in variables:
            if var.name in given:
                raise ValueError(f"joint[{i}].columns: {var.name} is already given in "
                                 f"{given[var.name]}")
            given[var.name], vars_[var.name] = f"joint[{i}]", var
            factor_of[var.name] = factor
        canon_joints.append(canon)
        joint_lines.append(text)
    # every case variable exactly once
    if "cut_in_kmh" in given and "delta_v_kmh" in given:
        raise ValueError(f"cut_in_kmh (in {given['cut_in_kmh']}) and delta_v_kmh (in "
                         f"{given['delta_v_kmh']}) are both given; give one of them")
    speed = "cut_in_kmh" if "cut_in_kmh" in given else "delta_v_kmh"
    for name in ("ego_kmh", speed, "long_dist", "lat_vel"):
        if name not in given:
            what = "cut_in_kmh or delta_v_kmh" if name == "delta_v_kmh" else name
            raise ValueError(f"columns: {what} is missing (each of ego_kmh, cut_in_kmh or "
                             "delta_v_kmh, long_dist and lat_vel must be given once, in "
                             "columns or in a joint)")
    _check_speeds(vars_["ego_kmh"], vars_[speed])

    order = ("ego_kmh", speed, "long_dist", "lat_vel")
    variables = tuple(n for n in order if not vars_[n].fixed)
    fixed = {n: vars_[n].lo for n in order if vars_[n].fixed}
    factors, seen = [], set()
    for name in variables:
        f = factor_of[name]
        if id(f) in seen:
            continue
        seen.add(id(f))
        factors.append((f, [variables.index(c) for c in f.names]))
    canonical = {"scenario": "cut_in",
                 "columns": {n: canon_cols[n] for n in order if n in canon_cols}}
    if canon_joints:
        canonical["joint"] = canon_joints
    lines = [f"cut_in distribution: {len(variables)} random variable(s) "
             f"({', '.join(variables) or 'none'})"
             + (f", fixed {', '.join(f'{k}={_fmt(v)}' for k, v in fixed.items())}"
                if fixed else "")]
    lines += [lines_of[n] for n in order if n in lines_of]
    lines += joint_lines
    if speed == "delta_v_kmh":
        lines.append("  cut_in_kmh = ego_kmh - delta_v_kmh")
    lines.append("  the columns are independent" + (" (but for each joint's)"
                                                      if joint_lines else ""))
    return Distribution(variables, fixed, speed, factors, canonical, lines)
