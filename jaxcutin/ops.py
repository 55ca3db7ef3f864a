"""The comparisons and branches of the models' and the engine's code: exact, or smooth.

The engine, the cut-in scenario and the models that declare ``smooth`` (every model
but FSM) write every decision that depends on a model's parameters (or on the
ego's motion, which they change) through :func:`current`: ``ops.gt(a, b)``,
``ops.where(c, x, y)``, ``ops.py_min(a, b)`` and the like. Normally that is
:data:`EXACT`, which returns exactly what ``a > b``, ``jnp.where`` and the reference's
``min``/``max`` return, so the hard simulator is the reference, bit for bit.
:func:`smooth` swaps in :class:`Smooth` at a temperature ``tau`` while a function is
traced (``jaxcutin.relaxed``): every
comparison becomes a sigmoid of its margin (divided by ``tau`` times the margin's
``scale``), a condition a probability, a branch a mixture weighted by it, and
``min``, ``max`` and ``abs`` a softplus; the same code then gives outcomes that are
smooth in the parameters. Comparisons that no parameter can change (loop indices,
the cut-in car's lateral position) stay plain ``jnp`` code.

Smooth branches are mixtures, so both sides must be finite (a NaN or inf on the side
not taken still reaches the result): in smooth runs the engine's ``first_unsafe_s``
(NaN until a first unsafe step) and ``steps`` (a probability cut to an integer) are
not meaningful outputs; the relaxed objectives do not read them.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp


class Exact:
    """The reference's operations: booleans, ``jnp.where``, Python's min and max."""

    smooth = False

    @staticmethod
    def gt(a, b, scale=1.0):
        return a > b

    @staticmethod
    def lt(a, b, scale=1.0):
        return a < b

    @staticmethod
    def ge_odds(p, q):
        """``p >= q`` for probabilities (smooth: on their log-odds)."""
        return p >= q

    @staticmethod
    def ratio_gt(num, den, limit):
        """``|(|num| / den)| > limit``, as the reference writes a TTC test (smooth: on
        the margin ``|num| - limit |den|``, in the numerator's unit)."""
        return jnp.abs(jnp.abs(num) / den) > limit

    @staticmethod
    def where(c, x, y):
        return jnp.where(c, x, y)

    @staticmethod
    def and_(a, b):
        return a & b

    @staticmethod
    def or_(a, b):
        return a | b

    @staticmethod
    def or_disjoint(a, b):
        """``a | b`` for events that cannot both hold (a latch and its first firing)."""
        return a | b

    @staticmethod
    def not_(a):
        return ~a

    @staticmethod
    def py_min(a, b, scale=1.0):
        """Python's ``min(a, b)``: ``b`` only when ``b < a``."""
        return jnp.where(b < a, b, a)

    @staticmethod
    def py_max(a, b, scale=1.0):
        """Python's ``max(a, b)``: ``b`` only when ``b > a``."""
        return jnp.where(b > a, b, a)

    @staticmethod
    def abs(a, scale=1.0):
        return jnp.abs(a)

    @staticmethod
    def false(dtype):
        """A condition's initial value (a latch that has not fired)."""
        return jnp.array(False)

    @staticmethod
    def flag(c, dtype):
        """A condition as it is stored in a state (booleans; smooth: probabilities)."""
        return c


def _p(a):
    """A condition as a probability (exact booleans become 0 or 1)."""
    a = jnp.asarray(a)
    return a.astype(jnp.result_type(float)) if a.dtype == jnp.bool_ else a


class Smooth:
    """Smooth operations at temperature ``tau > 0`` (conditions are probabilities)."""

    smooth = True

    def __init__(self, tau):
        if not isinstance(tau, jax.core.Tracer):
            if not float(tau) > 0:
                raise ValueError(f"tau must be > 0 for smooth operations, got {tau!r}")
            tau = float(tau)
        self.tau = tau  # a number, or a traced value (one program for every temperature)

    def gt(self, a, b, scale=1.0):
        return jax.nn.sigmoid((a - b) / (self.tau * scale))

    def lt(self, a, b, scale=1.0):
        return self.gt(b, a, scale)

    def ge_odds(self, p, q):
        return jax.nn.sigmoid((_logit(p) - _logit(q)) / self.tau)

    def ratio_gt(self, num, den, limit):
        return jax.nn.sigmoid((self.abs(num) - limit * self.abs(den)) / self.tau)

    @staticmethod
    def where(c, x, y):
        if x is y:  # the same value either way (a state leaf no branch changes): keep it
            return x  # exact, so no derivative flows where none exists
        if not jnp.issubdtype(jnp.result_type(x, y), jnp.floating):  # discrete values stay so
            return jnp.where(_p(c) > 0.5, x, y)
        c = _p(c)
        return c * x + (1 - c) * y

    @staticmethod
    def and_(a, b):
        return _p(a) * _p(b)

    @staticmethod
    def or_(a, b):  # independent events
        a, b = _p(a), _p(b)
        return a + b - a * b

    @staticmethod
    def or_disjoint(a, b):
        return _p(a) + _p(b)

    @staticmethod
    def not_(a):
        return 1 - _p(a)

    def py_max(self, a, b, scale=1.0):
        k = self.tau * scale
        return b + k * jax.nn.softplus((a - b) / k)

    def py_min(self, a, b, scale=1.0):
        return -self.py_max(-a, -b, scale)

    def abs(self, a, scale=1.0):
        return self.py_max(a, -a, scale)

    @staticmethod
    def false(dtype):
        return jnp.zeros((), dtype)

    @staticmethod
    def flag(c, dtype):
        return _p(c).astype(dtype)


def _logit(p):
    p = jnp.clip(p, 1e-300, 1.0)
    return jnp.log(p) - jnp.log1p(-jnp.minimum(p, 1 - 1e-16))


EXACT = Exact()
_current = [EXACT]


def current():
    """The operations in force while the calling code is traced."""
    return _current[-1]


@contextlib.contextmanager
def smooth(tau: float):
    """Trace the code in this block with :class:`Smooth` operations at ``tau``."""
    _current.append(Smooth(tau))
    try:
        yield _current[-1]
    finally:
        _current.pop()
