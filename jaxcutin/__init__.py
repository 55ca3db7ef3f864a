"""jaxcutin: JRC-FSM's cut-in evaluation of safety models as one batched JAX scan.

Importing jaxcutin enables float64 in JAX and keeps XLA from fusing
multiply-adds (see :mod:`jaxcutin._config`); import it before running JAX code.
"""

from ._config import configure_jax, configure_xla_flags

configure_xla_flags()
configure_jax()

from . import engine, models, paper, scenarios  # noqa: E402
from .api import crash_table, lane_trace, summary, sweep, sweeps, trace, traces  # noqa: E402
from .boundaries import boundary  # noqa: E402
from .perception import Perception  # noqa: E402
from .tuning import tune  # noqa: E402

__version__ = "0.1.0"
__all__ = ["Perception", "boundary", "crash_table", "engine", "lane_trace", "models", "paper",
           "scenarios", "summary", "sweep", "sweeps", "trace", "traces", "tune"]
