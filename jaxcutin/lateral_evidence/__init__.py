"""The DBN's lateral-evidence maths: the LE network and its exact forward filters.

Pure functions on one case (:mod:`jaxcutin.lateral_evidence.le_network`); the safety
model that uses them is :mod:`jaxcutin.models.dbn`.
"""

from .le_network import LEGrid, LEParams, cpts, filter_sequence, filter_step

__all__ = ["LEGrid", "LEParams", "cpts", "filter_sequence", "filter_step"]
