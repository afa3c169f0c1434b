"""Tests run in float64 (the physics checks need it)."""

import jax

jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402

from fatjax.config.load import load_config  # noqa: E402


@pytest.fixture
def short_cfg():
    """The paper's circle, truncated to 0.2 s (before the wall contact at 0.27-0.33 s)."""

    def make(**over):
        base = {"simulation.duration": 0.2, "simulation.save_every": 10}
        base.update(over)
        return load_config("configs/circle.toml", base)

    return make
