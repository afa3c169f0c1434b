"""Desired task-space trajectories h_d(t) with their first three time derivatives (SPEC 2).

Kinds (static): "circle" (the paper's), "square" (ours: quintic time scaling per side),
"hold" (a constant set point at `center`, used to check steady contact forces).
Positions in m, time in s.

The task space has dimension n (static, the number of links): n = 2, h_d = (x, y);
n = 3, h_d = (x, y, phi) with the end-effector orientation phi held at the constant
`orientation` (rad; its derivatives are 0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax import trig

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


def _circle(p: TrajectoryParams, t: Array) -> Desired:
    w = 2.0 * jnp.pi / p.period
    s, c = trig.sincos(w * t)
    s, c = s[..., None], c[..., None]
    r = p.radius
    return Desired(
        pos=p.center + r * jnp.concatenate([s, -c], -1),
        vel=r * w * jnp.concatenate([c, s], -1),
        acc=r * w**2 * jnp.concatenate([-s, c], -1),
        jerk=r * w**3 * jnp.concatenate([-c, -s], -1),
    )


def _square(p: TrajectoryParams, t: Array) -> Desired:
    corners = p.corners
    n_sides = corners.shape[0]
    ts = p.side_time
    seg = jnp.clip(jnp.floor(t / ts), 0, n_sides - 1).astype(jnp.int32)
    tau = jnp.clip(t / ts - seg, 0.0, 1.0)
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
        vel=jnp.where(moving, delta * (s1 / ts)[..., None], 0.0),
        acc=jnp.where(moving, delta * (s2 / ts**2)[..., None], 0.0),
        jerk=jnp.where(moving, delta * (s3 / ts**3)[..., None], 0.0),
    )


def _hold(p: TrajectoryParams, t: Array) -> Desired:
    pos = jnp.broadcast_to(p.center, t.shape + (2,))
    zero = jnp.zeros_like(pos)
    return Desired(pos, zero, zero, zero)


def desired(p: TrajectoryParams, kind: str, t: Array, task_dim: int = 2) -> Desired:
    """Evaluate the desired trajectory of static `kind` at times t (any shape).

    task_dim (static): 2 gives (..., 2) positions; 3 appends the constant orientation
    entry (p.orientation, derivatives 0), giving (..., 3).
    """
    if kind == "circle":
        d = _circle(p, t)
    elif kind == "square":
        d = _square(p, t)
    elif kind == "hold":
        d = _hold(p, t)
    else:
        raise ValueError(f"trajectory.kind: unknown kind {kind!r}; expected one of {KINDS}")
    if task_dim == 2:
        return d
    if task_dim == 3:
        phi = jnp.broadcast_to(jnp.asarray(p.orientation, d.pos.dtype), d.pos.shape[:-1])[..., None]
        zero = jnp.zeros_like(phi)
        return Desired(*(jnp.concatenate([a, b], -1) for a, b in zip(d, (phi, zero, zero, zero), strict=True)))
    raise ValueError(f"task_dim: {task_dim} is not a supported task dimension (2 or 3)")


def task_start(p: TrajectoryParams, task_dim: int = 2) -> Array:
    """The robot's initial task point h(0), (task_dim,): start (x, y), plus orientation for 3."""
    if task_dim == 2:
        return p.start
    return jnp.concatenate([p.start, jnp.asarray(p.orientation, p.start.dtype)[None]])
