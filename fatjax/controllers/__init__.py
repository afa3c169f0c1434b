"""Controllers: each an (init, step) pair over its own state (see base), registered by name
in fatjax.controllers.registry (one line per controller)."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from fatjax.controllers import registry
from fatjax.controllers.registry import names

if TYPE_CHECKING:
    from fatjax.controllers.base import Controller, ControllerDef

# Loaded on first use, so that fatjax.config.load can import the registry without JAX.
_EXPORTS = {
    "Controller": "fatjax.controllers.base",
    "ControllerInputs": "fatjax.controllers.base",
    "ControllerParams": "fatjax.controllers.base",
    "ControllerDef": "fatjax.controllers.base",
    "LinearForm": "fatjax.controllers.base",
    "ModelParams": "fatjax.controllers.base",
    "Reference": "fatjax.controllers.base",
    "ControlOutput": "fatjax.physics.signals",
    "Measurement": "fatjax.physics.signals",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'fatjax.controllers' has no attribute {name!r}")


def make_controller(kind: str, n: int, options: Mapping[str, Any]) -> Controller:
    """The registered controller `kind` for n joints; options: its static table keys
    (ControllerDef.options), for example {"basis_terms": 11, "reference": "filtered"}."""
    return registry.get(kind).make(n, options)


def spec(kind: str) -> ControllerDef:
    """The registered controller's ControllerDef (ConfigError naming controller.kind if unknown)."""
    return registry.get(kind)


__all__ = [
    "registry",
    "ControlOutput",
    "Controller",
    "ControllerInputs",
    "ControllerParams",
    "ControllerDef",
    "LinearForm",
    "Measurement",
    "ModelParams",
    "Reference",
    "make_controller",
    "names",
    "spec",
]
