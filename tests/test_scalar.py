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
