"""Safety models by the names the paper and JRC-FSM use, one module each."""

from __future__ import annotations

from . import cc_human_driver, dbn, fsm, reg157, rss
from .base import BrakeState, Check, Obs, SafetyModel

REGISTRY: dict[str, SafetyModel] = {}


def register(model: SafetyModel) -> SafetyModel:
    """Add a model to the registry under ``model.name``."""
    if model.name in REGISTRY:
        raise ValueError(f"a model named {model.name!r} is already registered")
    REGISTRY[model.name] = model
    return model


for _m in (fsm.MODEL, cc_human_driver.MODEL, rss.MODEL, reg157.MODEL, dbn.MODEL):
    register(_m)


def get(name: str) -> SafetyModel:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown model {name!r}; models are {', '.join(REGISTRY)} (or 'all')"
        ) from None


def resolve(models) -> list[str]:
    """Model names from a list, a comma-separated string, or 'all'."""
    if models is None or models == "all" or models == ["all"]:
        return list(REGISTRY)
    if isinstance(models, str):
        models = [m.strip() for m in models.split(",") if m.strip()]
    names = list(models)
    if not names:
        raise ValueError(f"models is empty; choose from {', '.join(REGISTRY)} or 'all'")
    for n in names:
        get(n)
    return list(dict.fromkeys(names))


__all__ = ["REGISTRY", "BrakeState", "Check", "Obs", "SafetyModel", "get", "register", "resolve"]
