"""Scenarios by name: each module implements :class:`~jaxcutin.scenarios.base.Scenario`.

A new scenario is one module (its cases, the other vehicles' motion, what the ego
observes, its outputs) and one ``register(...)`` line below.
"""

from __future__ import annotations

from . import alks_cut_in, car_following, cut_in, cut_out
from .base import Scenario

REGISTRY: dict[str, Scenario] = {}


def register(scenario: Scenario) -> Scenario:
    """Add a scenario to the registry under ``scenario.name``."""
    if scenario.name in REGISTRY:
        raise ValueError(f"a scenario named {scenario.name!r} is already registered")
    REGISTRY[scenario.name] = scenario
    return scenario


register(cut_in.SCENARIO)
register(cut_out.SCENARIO)
register(car_following.SCENARIO)
register(alks_cut_in.SCENARIO)


def get(name: str) -> Scenario:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"scenario must be one of {', '.join(REGISTRY)}; got {name!r}") from None


__all__ = ["REGISTRY", "Scenario", "get", "register"]
