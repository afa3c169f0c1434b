"""Desired task-space trajectories h_d(t) with their first three time derivatives (docs/model.md §7).

Kinds (static): "circle" (the paper's), "square" (ours: quintic time scaling per side),
"hold" (a constant set point at `center`, used to check steady contact forces).
Positions in m, time in s.

The task space has dimension n (static, the number of links): n = 2, h_d = (x, y);
n = 3, h_d = (x, y, phi) with the end-effector orientation phi held at the constant
`orientation` (rad; its derivatives are 0).
"""

from __future__ import annotations

from types import ModuleType
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax.physics import trig

KINDS = ("circle", "square", "hold")


class TrajectoryParams(NamedTuple):
    """start: (2,) initial end-effector point of the robot (m); center: (2,) m;
    radius: () m; period: () s; corners: (c, 2) m; side_time: () s per square side;
    orientation: () rad, the constant end-effector orientation phi of 3-link tasks
    (also the robot's initial orientation; unused for n = 2)."""

    start: Array
    center: Array
    radius: Array
    period: Array
    corners: Array
    side_time: Array
    orientation: Array


class Desired(NamedTuple):
    """h_d and its derivatives, each (..., n): m, m/s, m/s^2, m/s^3 (orientation: rad, rad/s, ...)."""

    pos: Array
    vel: Array
    acc: Array
    jerk: Array


def _sincos(x: Array, xp: ModuleType) -> tuple[Array, Array]:
    return trig.sincos(x) if xp is jnp else (xp.sin(x), xp.cos(x))


def _circle(p: TrajectoryParams, t: Array, xp: ModuleType) -> Desired:
    w = 2.0 * xp.pi / p.period
    s, c = _sincos(w * t, xp)
    s, c = s[..., None], c[..., None]
    r = p.radius
    return Desired(
        pos=p.center + r * xp.concatenate([s, -c], -1),
        vel=r * w * xp.concatenate([c, s], -1),
        acc=r * w**2 * xp.concatenate([-s, c], -1),
        jerk=r * w**3 * xp.concatenate([-c, -s], -1),
    )


def _square(p: TrajectoryParams, t: Array, xp: ModuleType) -> Desired:
    corners = p.corners
    n_sides = corners.shape[0]
    ts = p.side_time
    seg = xp.clip(xp.floor(t / ts), 0, n_sides - 1).astype(xp.int32)
    tau = xp.clip(t / ts - seg, 0.0, 1.0)
    moving = (t < n_sides * ts)[..., None]
    start = corners[seg]
    delta = corners[(seg + 1) % n_sides] - start
    # s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5: rest-to-rest with zero end accelerations.
    s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    s1 = 30.0 * tau**2 * (1.0 - tau) ** 2
    s2 = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    s3 = 60.0 - 360.0 * tau + 360.0 * tau**2
    return Desired(
        pos=start + delta * s[..., None],
        vel=xp.where(moving, delta * (s1 / ts)[..., None], 0.0),
        acc=xp.where(moving, delta * (s2 / ts**2)[..., None], 0.0),
        jerk=xp.where(moving, delta * (s3 / ts**3)[..., None], 0.0),
    )


def _hold(p: TrajectoryParams, t: Array, xp: ModuleType) -> Desired:
    pos = xp.broadcast_to(p.center, xp.shape(t) + (2,))
    zero = xp.zeros_like(pos)
    return Desired(pos, zero, zero, zero)


_KINDS = {"circle": _circle, "square": _square, "hold": _hold}


def desired(p: TrajectoryParams, kind: str, t: Array, task_dim: int = 2, xp: ModuleType = jnp) -> Desired:
    """Evaluate the desired trajectory of static `kind` at times t (any shape).

    task_dim (static): 2 gives (..., 2) positions; 3 appends the constant orientation
    entry (p.orientation, derivatives 0), giving (..., 3). xp: jax.numpy (the rollout) or
    numpy (config validation and plots, which must not run JAX), with p's leaves of that kind.
    """
    if kind not in _KINDS:
        raise ValueError(f"trajectory.kind: unknown kind {kind!r}; expected one of {KINDS}")
    d = _KINDS[kind](p, t, xp)
    if task_dim == 2:
        return d
    if task_dim == 3:
        phi = xp.broadcast_to(xp.asarray(p.orientation, d.pos.dtype), d.pos.shape[:-1])[..., None]
        zero = xp.zeros_like(phi)
        return Desired(*(xp.concatenate([a, b], -1) for a, b in zip(d, (phi, zero, zero, zero), strict=True)))
    raise ValueError(f"task_dim: {task_dim} is not a supported task dimension (2 or 3)")


def task_start(p: TrajectoryParams, task_dim: int = 2) -> Array:
    """The robot's initial task point h(0), (task_dim,): start (x, y), plus orientation for 3."""
    if task_dim == 2:
        return p.start
    return jnp.concatenate([p.start, jnp.asarray(p.orientation, p.start.dtype)[None]])
