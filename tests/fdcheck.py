"""Central finite differences against jax.grad, shared by the gradient tests."""

import jax
import jax.numpy as jnp
import numpy as np


def fd_check(loss, x: dict, rel=1e-3, rtol=1e-4, value=False):
    """Compare jax.grad(loss) at the dict x of arrays with central differences, entry by entry; returns
    the grad (and loss(x) with value=True: a caller that needs it compiles nothing more)."""
    loss = jax.jit(loss)
    loss_x, grad = jax.jit(jax.value_and_grad(loss))(x)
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
    return (grad, loss_x) if value else grad
