"""fatjax.physics.trig: the arithmetic sin / cos against libm, and their derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fatjax.physics import trig


@pytest.mark.parametrize("half_width", [1.0, 40.0, 8e5])
def test_sincos_matches_libm(half_width):
    x = np.random.default_rng(7).uniform(-half_width, half_width, 100_000)
    # quadrant boundaries, where the reduction's rounding is most delicate
    x = np.concatenate([x, np.arange(-64, 65) * (np.pi / 4), [0.0, -0.0, 1e-300, 5e-324]])
    # under vmap: the polynomial kernels
    s, c = jax.jit(jax.vmap(trig.sincos))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(s), np.sin(x), rtol=0, atol=1.2e-16)
    np.testing.assert_allclose(np.asarray(c), np.cos(x), rtol=0, atol=1.2e-16)
    assert np.all(np.asarray(s)[x == 0.0] == 0.0)
    sp, cp = jax.jit(trig.polynomial_sincos)(jnp.asarray(x))
    np.testing.assert_array_equal(np.asarray(sp), np.asarray(s))
    np.testing.assert_array_equal(np.asarray(cp), np.asarray(c))


def test_unbatched_is_libm_and_batched_is_the_polynomial():
    x = jnp.linspace(-20.0, 20.0, 4001)
    s1, c1 = jax.jit(trig.sincos)(x)  # one array, no vmap: jnp.sin / jnp.cos
    np.testing.assert_array_equal(np.asarray(s1), np.asarray(jnp.sin(x)))
    np.testing.assert_array_equal(np.asarray(c1), np.asarray(jnp.cos(x)))
    sv, _ = jax.vmap(trig.sincos)(x)
    np.testing.assert_array_equal(np.asarray(sv), np.asarray(trig.polynomial_sincos(x)[0]))
    # and the two differ somewhere (else this test could not tell them apart)
    assert np.any(np.asarray(sv) != np.asarray(s1))


def test_beyond_the_exact_range_is_nan_not_wrong():
    x = jnp.array([8.2e5, -8.2e5, 8.3e5, 1e10, -1e300])
    s, c = jax.vmap(trig.sincos)(x)
    np.testing.assert_allclose(np.asarray(s[:2]), np.sin(np.asarray(x[:2])), rtol=0, atol=1.2e-16)
    assert np.all(np.isnan(np.asarray(s[2:]))) and np.all(np.isnan(np.asarray(c[2:])))


def test_derivatives_are_the_identities():
    x = jnp.linspace(-7.0, 7.0, 101)
    ds = jax.vmap(jax.grad(trig.sin))(x)
    dc = jax.vmap(jax.grad(trig.cos))(x)
    # reverse mode of a vmapped use (the tuner's pattern: grad of a batch mean)
    xp = jnp.linspace(0.1, 7.0, 101)
    g = jax.grad(lambda a: jnp.sum(jax.vmap(trig.sin)(a * xp)))(1.5)
    np.testing.assert_allclose(float(g), float(np.sum(np.asarray(xp) * np.cos(1.5 * np.asarray(xp)))), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(ds), np.cos(np.asarray(x)), rtol=0, atol=2e-16)
    np.testing.assert_allclose(np.asarray(dc), -np.sin(np.asarray(x)), rtol=0, atol=2e-16)
    # second order through the custom rule
    d2 = jax.grad(jax.grad(trig.sin))(0.3)
    np.testing.assert_allclose(float(d2), -np.sin(0.3), rtol=1e-15)


def test_nonfinite_and_float32():
    for fn in (trig.sincos, jax.vmap(trig.sincos)):
        s, c = fn(jnp.array([np.inf, -np.inf, np.nan]))
        assert np.all(np.isnan(np.asarray(s))) and np.all(np.isnan(np.asarray(c)))
    x32 = jnp.linspace(-3.0, 3.0, 7, dtype=jnp.float32)
    s32, c32 = trig.sincos(x32)
    assert s32.dtype == jnp.float32 and c32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(s32), np.sin(np.asarray(x32)), rtol=0, atol=1e-6)
