"""The stiff vertical wall of eq 44: f = ke (hx - xe) for hx >= xe, else 0; F_ext = [f, 0, ...]."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array


class WallParams(NamedTuple):
    """position: () m, x of the undeformed wall; stiffness: () N/m."""

    position: Array
    stiffness: Array


def wall_force(p: WallParams, h: Array) -> Array:
    """Contact force on the environment F_ext, shape like h (N; the orientation entry is 0).

    The kink at hx = xe has the one-sided derivative ke inside and 0 outside;
    jnp.where keeps both branches finite so gradients stay finite at the kink.
    """
    penetration = h[0] - p.position
    f = jnp.where(penetration > 0.0, p.stiffness * penetration, 0.0)
    return jnp.concatenate([f[None], jnp.zeros_like(h[1:])])
