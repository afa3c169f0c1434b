"""fatjax: differentiable simulation of FAT-based adaptive impedance control of
electrically driven robot arms (Izadbakhsh, Kheirkhahan, Khorashadizadeh, Robotica 2019).

    cfg = fatjax.load_config("configs/circle.toml")
    result = fatjax.simulate(cfg)              # metrics + recorded trajectory
    params, static = fatjax.build(cfg)         # arrays + static structure
    params = fatjax.replace(params, {"proposed.Kp": [900.0, 900.0]})   # by config key names
    out = fatjax.rollout(params, static)       # the pure, jit/vmap/grad-able core

The names below load on first use, so `import fatjax.config` (pure Python) imports no JAX.
`fatjax.rollout` and `fatjax.simulate` are the functions, not their modules (as in earlier
versions): reach the modules with `from fatjax.rollout import ...` or sys.modules.
"""

import importlib
import sys
import types
from typing import Any

_EXPORTS = {
    "Config": "fatjax.config",
    "ConfigError": "fatjax.schema",
    "Metrics": "fatjax.metrics",
    "Params": "fatjax.rollout",
    "RolloutResult": "fatjax.rollout",
    "Sample": "fatjax.rollout",
    "SimResult": "fatjax.simulate",
    "Static": "fatjax.rollout",
    "build": "fatjax.config",
    "load_config": "fatjax.config",
    "replace": "fatjax.batch",
    "rollout": "fatjax.rollout",
    "simulate": "fatjax.simulate",
    "simulate_batch": "fatjax.batch",
}

__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'fatjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


class _Package(types.ModuleType):
    """`rollout` and `simulate` name both a submodule and its main function. Importing the
    submodule would bind the package attribute to the module; keep the function instead (as
    the eager `from fatjax.rollout import rollout` of earlier versions did)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in ("rollout", "simulate") and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
