"""fatjax.sim.scalar: the fast formulation's helpers that carry meaning beyond layout."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fatjax.sim.scalar import all_finite

SHAPES = [(8,), (8,), (3,), (4, 3)]  # small-state chunks and a proj-like (R, 3) block


def _arrays(rng: np.random.Generator, scale: float = 1e3) -> list[np.ndarray]:
    return [scale * rng.standard_normal(s) for s in SHAPES]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_all_finite_finds_one_non_finite_entry_anywhere(bad):
    rng = np.random.default_rng(0)
    base = _arrays(rng)
    f = jax.jit(all_finite)
    assert bool(f([jnp.asarray(a) for a in base]))
    # large finite values stay finite (x * 0 is 0 for every finite x, however large), also where
    # their sum would overflow: the test multiplies before it sums
    assert bool(f([jnp.asarray(a) * 1e300 for a in base]))
    assert bool(f([jnp.full((8,), 1.7e308), jnp.full((4, 3), -1.7e308)]))
    for i, shape in enumerate(SHAPES):
        for idx in itertools.product(*(range(n) for n in shape)):
            arrays = [a.copy() for a in base]
            arrays[i][idx] = bad
            assert not bool(f([jnp.asarray(a) for a in arrays])), (i, idx)
            assert not bool(all_finite([jnp.asarray(a) for a in arrays])), (i, idx)  # eager too


def test_all_finite_under_vmap_is_per_scenario():
    rng = np.random.default_rng(1)
    batch = 16
    arrays = [1e3 * rng.standard_normal((batch, *s)) for s in SHAPES]
    expect = np.ones(batch, bool)
    for b, (i, bad) in zip([2, 5, 11], [(0, np.nan), (3, np.inf), (2, -np.inf)], strict=True):
        arrays[i][(b,) + (0,) * len(SHAPES[i])] = bad
        expect[b] = False
    got = jax.jit(jax.vmap(lambda *xs: all_finite(list(xs))))(*arrays)
    np.testing.assert_array_equal(np.asarray(got), expect)
    loop = [bool(all_finite([jnp.asarray(a[b]) for a in arrays])) for b in range(batch)]
    assert loop == expect.tolist()


def test_project_is_w_z_transpose_for_one_scenario_and_under_every_batching():
    from fatjax.sim.scalar import project

    rng = np.random.default_rng(3)
    w, z = jnp.asarray(rng.normal(size=(4, 2, 22))), jnp.asarray(rng.normal(size=(4, 3, 22)))
    want = np.einsum("brk,bmk->brm", np.asarray(w), np.asarray(z))
    np.testing.assert_allclose(np.asarray(project(w[1], z[1])), want[1], rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(np.asarray(jax.vmap(project)(w, z)), want, rtol=1e-13, atol=1e-14)  # both batched
    np.testing.assert_allclose(np.asarray(jax.vmap(project, in_axes=(0, None))(w, z[0])),
                               np.einsum("brk,mk->brm", np.asarray(w), np.asarray(z[0])), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(np.asarray(jax.vmap(project, in_axes=(None, 0))(w[0], z)),
                               np.einsum("rk,bmk->brm", np.asarray(w[0]), np.asarray(z)), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(project))(w, z)), want, rtol=1e-13, atol=1e-14)


def test_project_derivative_is_the_bilinear_rule_under_vmap():
    from fatjax.sim.scalar import project

    rng = np.random.default_rng(4)
    w, z = jnp.asarray(rng.normal(size=(3, 2, 5))), jnp.asarray(rng.normal(size=(3, 3, 5)))
    dw, dz = jnp.asarray(rng.normal(size=w.shape)), jnp.asarray(rng.normal(size=z.shape))
    _, got = jax.jvp(jax.vmap(project), (w, z), (dw, dz))
    want = np.einsum("brk,bmk->brm", np.asarray(dw), np.asarray(z)) + np.einsum("brk,bmk->brm", np.asarray(w), np.asarray(dz))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-13, atol=1e-14)
