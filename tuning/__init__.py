"""Gain optimisation for fatjax controllers: optax through the differentiable rollout.

    fatjax-tune configs/tune_proposed.toml --out out/tune_proposed
"""

from tuning.spec import TuneSpec, parse_tune, validate_tune_table

__all__ = ["TuneSpec", "parse_tune", "validate_tune_table"]
