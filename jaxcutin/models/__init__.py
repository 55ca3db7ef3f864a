"""Safety models by the names the paper and JRC-FSM use, one module each.

A new model is one module that makes a :class:`SafetyModel` and one ``register(...)``
line below; a model in another package registers through the entry-point group
``jaxcutin.models`` (the entry point names its ``SafetyModel``; see
``examples/plugin-model``). Installed plugins are loaded the first time a model is
looked up.
"""

from __future__ import annotations

import warnings
from importlib.metadata import entry_points

from . import cc_human_driver, dbn, fsm, reg157, rss
from .base import BrakeState, Check, Obs, SafetyModel

ENTRY_POINT_GROUP = "jaxcutin.models"
REGISTRY: dict[str, SafetyModel] = {}
_plugins_loaded = False


def register(model: SafetyModel) -> SafetyModel:
    """Add a model to the registry under ``model.name``."""
    if not isinstance(model, SafetyModel):
        raise TypeError(f"register() takes a SafetyModel, got {type(model).__name__}")
    if model.name in REGISTRY:
        raise ValueError(f"a model named {model.name!r} is already registered")
    REGISTRY[model.name] = model
    return model


for _m in (fsm.MODEL, cc_human_driver.MODEL, rss.MODEL, reg157.MODEL, dbn.MODEL):
    register(_m)


def load_plugins() -> None:
    """Register the models of installed packages (entry-point group ``jaxcutin.models``),
    once. A plugin that fails to load is skipped with a warning naming it."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            model = ep.load()
            if ep.name in REGISTRY and REGISTRY[ep.name] is model:
                continue
            register(model)
        except Exception as e:  # a broken plugin must not break the tool
            warnings.warn(f"jaxcutin: model plugin {ep.name!r} ({ep.value}) not loaded: {e}",
                          stacklevel=2)


def names() -> list[str]:
    """Every registered model's name (plugins included), in registration order."""
    load_plugins()
    return list(REGISTRY)


def get(name: str) -> SafetyModel:
    load_plugins()
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown model {name!r}; models are {', '.join(REGISTRY)} (or 'all')"
        ) from None


def resolve(models) -> list[str]:
    """Model names from a list, a comma-separated string, or 'all'."""
    load_plugins()
    if models is None or models == "all" or models == ["all"]:
        return list(REGISTRY)
    if isinstance(models, str):
        models = [m.strip() for m in models.split(",") if m.strip()]
    chosen = list(models)
    if not chosen:
        raise ValueError(f"models is empty; choose from {', '.join(REGISTRY)} or 'all'")
    for n in chosen:
        get(n)
    return list(dict.fromkeys(chosen))


__all__ = ["REGISTRY", "BrakeState", "Check", "Obs", "SafetyModel", "get", "load_plugins",
           "names", "register", "resolve"]
