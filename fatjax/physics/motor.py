"""Armature-controlled DC motors, one per joint (eq 2): L I' + R I + Kb q' = u.

All matrices are diagonal and stored as (n,) vectors: torque_constant H in N m/A,
resistance R in ohm, inductance L in H, back_emf Kb in V s/rad.
"""

from __future__ import annotations

from typing import NamedTuple

from jax import Array


class MotorParams(NamedTuple):
    torque_constant: Array
    resistance: Array
    inductance: Array
    back_emf: Array


def current_rate(p: MotorParams, current: Array, qd: Array, voltage: Array) -> Array:
    """I' in A/s, shape (n,), from eq 2."""
    return (voltage - p.resistance * current - p.back_emf * qd) / p.inductance


def torque(p: MotorParams, current: Array) -> Array:
    """Joint torque H I in N m, shape (n,)."""
    return p.torque_constant * current
