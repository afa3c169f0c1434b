import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import passive_arm

from fatjax.sim.integrator import euler, rk4


def _integrate(method, dt, t_end=1.0):
    f = passive_arm()
    n = round(t_end / dt)
    y0 = jnp.array([0.3, 0.5, 0.0, 0.0])
    return jax.lax.fori_loop(0, n, lambda _, y: method(f, y, (None, None, None), dt)[0], y0)


@pytest.mark.slow
def test_rk4_is_fourth_order():
    # 0.5 s of the passive double pendulum: long enough to swing, short enough that the
    # global error has not yet mixed signs across components (which blurs the order).
    ref = _integrate(rk4, 1e-4, 0.5)
    errs = [float(jnp.linalg.norm(_integrate(rk4, dt, 0.5) - ref)) for dt in (0.02, 0.01, 0.005, 0.0025)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.4)), (errs, orders)


def test_euler_is_first_order():
    ref = _integrate(rk4, 1e-4)
    errs = [float(jnp.max(jnp.abs(_integrate(euler, dt) - ref))) for dt in (0.002, 0.001)]
    assert 0.8 < np.log2(errs[0] / errs[1]) < 1.3
