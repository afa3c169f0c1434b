"""Truncated Fourier basis of the FAT controllers (Section 4, docs/model.md §9).

z(t) = [1, cos(w t), sin(w t), ..., cos(K w t), sin(K w t)], beta = 2 K + 1 terms,
w = 2 pi / T_b. The paper uses beta = 11 and our default T_b = 2 s.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from fatjax.physics import trig


def fourier_basis(t: Array, period: Array, terms: int) -> Array:
    """z(t), shape t.shape + (terms,); terms (static) must be odd."""
    if terms < 1 or terms % 2 == 0:
        raise ValueError(f"basis_terms must be a positive odd integer, got {terms}")
    k = jnp.arange(1, (terms - 1) // 2 + 1, dtype=jnp.result_type(t, float))
    wt = (2.0 * jnp.pi / period) * jnp.asarray(t)[..., None] * k
    sin_wt, cos_wt = trig.sincos(wt)
    pairs = jnp.stack([cos_wt, sin_wt], axis=-1).reshape(wt.shape[:-1] + (-1,))
    return jnp.concatenate([jnp.ones(wt.shape[:-1] + (1,), pairs.dtype), pairs], axis=-1)


def stacked_basis(z: Array, n: int) -> Array:
    """Z = 1_n (x) z, shape (n * beta,): the paper's regressor for (n beta) x n weights."""
    return jnp.tile(z, n)
