"""Target impedance model (eq 8), integrated online from the measured contact force.

    Mt (h_t'' - h_d'') + Bt (h_t' - h_d') + Kt (h_t - h_d) = -F_ext

Mt (kg), Bt (N s/m), Kt (N/m) are diagonal, stored as (n,) vectors.
"""

from __future__ import annotations

from typing import NamedTuple

from jax import Array


class ImpedanceParams(NamedTuple):
    inertia: Array
    damping: Array
    stiffness: Array


def target_acceleration(
    p: ImpedanceParams, ht: Array, ht_dot: Array, hd: Array, hd_dot: Array, hd_ddot: Array, force: Array
) -> Array:
    """h_t'' in m/s^2, shape (n,), from eq 8 (hd, hd_dot, hd_ddot: h_d and its derivatives)."""
    return hd_ddot + (-force - p.damping * (ht_dot - hd_dot) - p.stiffness * (ht - hd)) / p.inertia


def steady_state(p: ImpedanceParams, hd: Array, wall_position: Array, wall_stiffness: Array) -> tuple[Array, Array]:
    """Equilibrium (x, f) of eq 8 against the wall of eq 44 for a constant h_d with hd_x > xe.

    Kt (x - hd_x) = -ke (x - xe)  =>  x = (Kt hd_x + ke xe) / (Kt + ke),  f = ke (x - xe).
    """
    kt = p.stiffness[0]
    x = (kt * hd[0] + wall_stiffness * wall_position) / (kt + wall_stiffness)
    return x, wall_stiffness * (x - wall_position)
