"""Tuning runs that would do nothing useful say so: no held-out set, every step skipped.

`check_validation_set` runs before any work (one line, exit 2); `all_steps_skipped` after the
run, so `fatjax-tune` can end with a non-zero status and the reason instead of exit 0 with the
gains unchanged.
"""

from __future__ import annotations

from typing import Any

from fatjax.config.load import ConfigError

__all__ = ["all_steps_skipped", "check_validation_set"]


def check_validation_set(spec: Any) -> None:
    """Without a scenario distribution every training and validation scenario is the nominal one:
    the "held-out" loss would be the training loss. Refused (ConfigError naming tune.dist)."""
    if not spec.dists:
        raise ConfigError('tune.dist: no scenario distribution, so the validation set would be the training set (every scenario '
                          'the nominal one); add at least one [tune.dist."TABLE.KEY"] table, as in configs/tune_proposed.toml')


def all_steps_skipped(result: Any) -> str | None:
    """The reason, when every step of the run was skipped (non-finite gradients: the gains never moved); else None."""
    steps = len(result.history) - 1
    if steps > 0 and result.skipped >= steps:
        return (f"every one of the {steps} steps was skipped (non-finite loss or gradient), so the gains are the initial ones; "
                "the loss is not finite at the initial gains for these scenarios (diverging runs?): check the bounds, the "
                "scenario distribution and simulation.duration")
    return None
