"""The DBN model's parts (work in progress: the LE network and its exact filter).

Not registered as a safety model yet; see :mod:`jaxcutin.dbn.le_network`.
"""

from .le_network import LEGrid, LEParams, cpts, filter_sequence, filter_step

__all__ = ["LEGrid", "LEParams", "cpts", "filter_sequence", "filter_step"]
