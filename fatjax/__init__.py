"""fatjax: differentiable simulation of FAT-based adaptive impedance control of
electrically driven robot arms (Izadbakhsh, Kheirkhahan, Khorashadizadeh, Robotica 2019).

    cfg = fatjax.load_config("configs/circle.toml")
    result = fatjax.simulate(cfg)              # metrics + recorded trajectory
    params, static = fatjax.build(cfg)         # arrays + static structure
    params = fatjax.replace(params, {"proposed.Kp": [900.0, 900.0]})   # by config key names
    out = fatjax.rollout(params, static)       # the pure, jit/vmap/grad-able core

The package is laid out in layers, each a folder that imports only the ones before it:
util, physics, controllers, sim, config, runs, studies, then the command lines (cli, identify,
and the top-level `tuning` package); docs/model.md states the equations.

The public names are listed below, each with the module that defines it. They are imported on
first use (PEP 562), so `import fatjax.config` validates configs without importing JAX; type
checkers and IDEs read the same names from the TYPE_CHECKING block.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fatjax.config.load import Config as Config
    from fatjax.config.load import build as build
    from fatjax.config.load import load_config as load_config
    from fatjax.runs.batch import replace as replace
    from fatjax.runs.batch import share_equal as share_equal
    from fatjax.runs.batch import simulate_batch as simulate_batch
    from fatjax.runs.simulate import SimResult as SimResult
    from fatjax.runs.simulate import simulate as simulate
    from fatjax.sim.metrics import Metrics as Metrics
    from fatjax.sim.rollout import Params as Params
    from fatjax.sim.rollout import RolloutResult as RolloutResult
    from fatjax.sim.rollout import Sample as Sample
    from fatjax.sim.rollout import Static as Static
    from fatjax.sim.rollout import rollout as rollout
    from fatjax.sim.rollout import rollout_direct as rollout_direct
    from fatjax.util.schema import ConfigError as ConfigError

_EXPORTS = {
    "Config": "fatjax.config.load",
    "ConfigError": "fatjax.util.schema",
    "Metrics": "fatjax.sim.metrics",
    "Params": "fatjax.sim.rollout",
    "RolloutResult": "fatjax.sim.rollout",
    "Sample": "fatjax.sim.rollout",
    "SimResult": "fatjax.runs.simulate",
    "Static": "fatjax.sim.rollout",
    "build": "fatjax.config.load",
    "load_config": "fatjax.config.load",
    "replace": "fatjax.runs.batch",
    "rollout": "fatjax.sim.rollout",
    "rollout_direct": "fatjax.sim.rollout",
    "share_equal": "fatjax.runs.batch",
    "simulate": "fatjax.runs.simulate",
    "simulate_batch": "fatjax.runs.batch",
}

__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module 'fatjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
