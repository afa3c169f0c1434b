"""Layer 4, configuration: typed TOML tables validated once at the edge (load) and turned into
the rollout's Params and Static (build); the generated reference (reference). `import
fatjax.config` imports no JAX.

The names most callers need are re-exported here by name."""

from fatjax.config.load import Config as Config
from fatjax.config.load import ConfigError as ConfigError
from fatjax.config.load import build as build
from fatjax.config.load import load_config as load_config
