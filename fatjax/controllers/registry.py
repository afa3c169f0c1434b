"""The controller registry: one line per controller, its name and the module that defines it.

Each module holds a `CONTROLLER` (fatjax.controllers.base.ControllerDef) that declares everything
the rest of the code asks about a controller: its config table, gains, tunable gains, its
(init, step) pair, the fast modes for the step-size check and, optionally, the structure the
fast rollout uses. Config, batch, tuning, reproduce, scaling, bench and plots look a
controller up here; none of them names one. Adding a controller is one file and one line below.

Pure Python: the modules are imported on first use, so importing this (and fatjax.config.load)
loads no JAX.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING

from fatjax.util.schema import ConfigError, suggest

if TYPE_CHECKING:
    from fatjax.controllers.base import ControllerDef

REGISTRY: dict[str, str] = {
    "proposed": "fatjax.controllers.proposed",  # the paper's FAT robust adaptive impedance controller
    "standard": "fatjax.controllers.standard",  # Huang and Chien's FAT adaptive impedance controller
    "nominal": "fatjax.controllers.nominal",  # non-adaptive baseline: nominal computed torque + P current loop
}


# What other layers derive from the registry and cache (config.schema, batch.batchable): they
# subscribe here, so registering a controller at run time rebuilds them.
_LISTENERS: list[Callable[[], None]] = []


def on_change(listener: Callable[[], None]) -> Callable[[], None]:
    """Call `listener` whenever a controller is registered or removed at run time."""
    _LISTENERS.append(listener)
    return listener


def register(name: str, module: str) -> None:
    """Register controller `name`, defined by the importable `module` (its CONTROLLER), at run time
    (the registry line above does the same for the shipped ones)."""
    REGISTRY[name] = module
    for listener in _LISTENERS:
        listener()


def unregister(name: str) -> None:
    """Remove a controller registered at run time."""
    REGISTRY.pop(name, None)
    for listener in _LISTENERS:
        listener()


def names() -> tuple[str, ...]:
    """The registered controller names, in registry order."""
    return tuple(REGISTRY)


def get(name: str, key: str = "controller.kind") -> ControllerDef:
    """The ControllerDef of a registered controller; ConfigError naming `key` otherwise."""
    if name not in REGISTRY:
        raise ConfigError(f"{key}: {name!r} is not a registered controller (registered: {', '.join(REGISTRY)}){suggest(name, REGISTRY)}")
    spec = importlib.import_module(REGISTRY[name]).CONTROLLER
    if spec.name != name:  # pragma: no cover - a registry typo
        raise AssertionError(f"{REGISTRY[name]}.CONTROLLER is named {spec.name!r}, registered as {name!r}")
    return spec
