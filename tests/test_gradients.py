"""Autodiff against central finite differences, on a short horizon away from the wall kink."""

import jax
import jax.numpy as jnp
import numpy as np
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


def test_peak_tangent_is_the_op_by_op_one_when_compiled():
    """Forward mode through the straightforward rollout (the one every derivative comes from), along
    log Kp: compiled whole, XLA once made jnp.max's tangent 0 / 0 here (its rule compares each lane
    with the max, and the two copies of |V| differed in the last bit), NaN against 480 op by op;
    the max is now folded by fatjax.util.lanes.larger, a select on one comparison (docs/testing.md)."""
    from cases import short_tune

    from fatjax.sim.reference import rollout_straightforward

    params, static = build(short_tune(), save_every=0)
    two_steps, gains = static.truncated(2), params.controller.gains

    def peak(b):
        p = params._replace(controller=params.controller._replace(gains=gains._replace(Kp=jnp.exp(b))))
        return rollout_straightforward(p, two_steps).metrics.peak_voltage

    b, ones = jnp.log(gains.Kp), jnp.ones_like(gains.Kp)
    compiled = float(jax.jit(lambda x: jax.jvp(peak, (x,), (ones,))[1])(b))
    with jax.disable_jit():
        eager = float(jax.jvp(peak, (b,), (ones,))[1])
    assert np.isfinite(eager) and eager > 0
    np.testing.assert_allclose(compiled, eager, rtol=1e-12)
