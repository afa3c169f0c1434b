"""Autodiff against central finite differences, on a short horizon away from the wall kink."""

import jax
import jax.numpy as jnp
import numpy as np

from fatjax import build, rollout

PROPOSED = ("Kp", "Kd", "Kc", "gamma_xi", "gamma_f")


def fd_check(loss, x: dict, rel=1e-3, rtol=1e-4):
    """Compare jax.grad(loss) at the dict x of arrays with central differences, entry by entry."""
    loss = jax.jit(loss)
    grad = jax.jit(jax.grad(loss))(x)
    for name, v in x.items():
        flat = np.asarray(v, float).ravel()
        fd = np.zeros_like(flat)
        for i in range(flat.size):
            h = rel * max(abs(flat[i]), 1e-8)
            vals = []
            for sign in (1, -1):
                w = flat.copy()
                w[i] += sign * h
                vals.append(float(loss({**x, name: jnp.asarray(w).reshape(np.shape(v))})))
            fd[i] = (vals[0] - vals[1]) / (2 * h)
        assert np.abs(fd).max() > 0, name  # the check is not vacuous
        np.testing.assert_allclose(np.asarray(grad[name]).ravel(), fd, rtol=rtol, atol=1e-10 * np.abs(fd).max(), err_msg=name)


def test_proposed_gain_gradients(short_cfg):
    params, static = build(short_cfg(), save_every=0)
    gains = params.controller.gains

    def loss(x):
        p = params._replace(controller=params.controller._replace(gains=gains._replace(**x)))
        return rollout(p, static).metrics.mse_task

    fd_check(loss, {k: getattr(gains, k) for k in PROPOSED})
