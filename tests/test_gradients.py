"""Autodiff against central finite differences, on a short horizon away from the wall kink."""

import pytest
from fdcheck import fd_check

from fatjax import build, replace, rollout

PROPOSED = ("Kp", "Kd", "Kc", "gamma_xi", "gamma_f")


@pytest.mark.slow
def test_proposed_gain_gradients(short_cfg):
    params, static = build(short_cfg(), save_every=0)
    gains = params.controller.gains

    def loss(x):
        return rollout(replace(params, {f"proposed.{k}": v for k, v in x.items()}), static).metrics.mse_task

    fd_check(loss, {k: getattr(gains, k) for k in PROPOSED})
