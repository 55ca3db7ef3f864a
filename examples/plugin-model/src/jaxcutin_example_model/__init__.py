"""TTC3: CC_human_driver with a 3 s critical TTC instead of 2 s (cut-in only).

An example of a safety model that lives in its own package and reaches jaxcutin
through the entry-point group ``jaxcutin.models`` (see this package's
``pyproject.toml``). It reuses CC_human_driver's check and reaction; its parameters
are CC_human_driver's with another default, so ``--params TTC3=FILE.json`` takes the
same fields and ranges.
"""

from __future__ import annotations

import dataclasses

import jax

from jaxcutin.models import cc_human_driver as cc
from jaxcutin.models.base import SafetyModel


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TTC3Params(cc.CCParams):
    critical_ttc_s: float = 3.0


MODEL = SafetyModel(
    "TTC3", TTC3Params, cc.init, {"cut_in": cc.check}, cc.react, stops_early=True,
    source="examples/plugin-model: CC_human_driver with a 3 s critical TTC",
)
