"""jaxcutin: JRC-FSM's cut-in evaluation of safety models as one batched JAX scan."""

from ._config import configure_jax, configure_xla_flags

configure_xla_flags()
configure_jax()

from . import models, scenario, simulate  # noqa: E402

__version__ = "0.1.0"
__all__ = ["models", "scenario", "simulate"]
