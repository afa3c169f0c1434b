"""fatjax: differentiable simulation of FAT-based adaptive impedance control of
electrically driven robot arms (Izadbakhsh, Kheirkhahan, Khorashadizadeh, Robotica 2019).

    cfg = fatjax.load_config("configs/circle.toml")
    result = fatjax.simulate(cfg)              # metrics + recorded trajectory
    params, static = fatjax.build(cfg)         # arrays + static structure
    params = fatjax.replace(params, {"proposed.Kp": [900.0, 900.0]})   # by config key names
    out = fatjax.rollout(params, static)       # the pure, jit/vmap/grad-able core
"""

from fatjax.batch import replace, simulate_batch
from fatjax.config import Config, ConfigError, build, load_config
from fatjax.metrics import Metrics
from fatjax.rollout import Params, RolloutResult, Sample, Static, rollout
from fatjax.simulate import SimResult, simulate

__all__ = [
    "Config",
    "ConfigError",
    "Metrics",
    "Params",
    "RolloutResult",
    "Sample",
    "SimResult",
    "Static",
    "build",
    "load_config",
    "replace",
    "rollout",
    "simulate",
    "simulate_batch",
]
__version__ = "0.1.0"
