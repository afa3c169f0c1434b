"""Fixed-step explicit integrators over a flat state vector.

f(y, stage_input) -> (y', aux). `stage_inputs` = (input at t, at t + dt/2, at t + dt),
precomputed time-only signals; aux is returned from the first stage (at t).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from jax import Array

VectorField = Callable[[Array, Any], tuple[Array, Any]]


def rk4(f: VectorField, y: Array, stage_inputs: tuple[Any, Any, Any], dt: float) -> tuple[Array, Any]:
    """Classic fourth-order Runge-Kutta step; stable for |lambda dt| < 2.78 on the real axis."""
    u0, uh, u1 = stage_inputs
    k1, aux = f(y, u0)
    k2, _ = f(y + (0.5 * dt) * k1, uh)
    k3, _ = f(y + (0.5 * dt) * k2, uh)
    k4, _ = f(y + dt * k3, u1)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), aux


def euler(f: VectorField, y: Array, stage_inputs: tuple[Any, Any, Any], dt: float) -> tuple[Array, Any]:
    """Forward Euler (first order), for convergence comparisons only."""
    k1, aux = f(y, stage_inputs[0])
    return y + dt * k1, aux


INTEGRATORS: dict[str, Callable[..., tuple[Array, Any]]] = {"rk4": rk4, "euler": euler}
# Real-axis stability bound |lambda dt| of each method.
STABILITY_LIMIT = {"rk4": 2.785, "euler": 2.0}
