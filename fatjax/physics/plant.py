"""The electrically driven arm in contact with the wall: eqs 1, 2, 44 and the payload window.

State x = (q, q', I), each (n,). The payload adds `mass` kg to the last link during
the steps whose midpoint lies in [t_on, t_off), so the mass is constant within a step
and no RK4 step straddles a jump (docs/model.md §5); on a uniform grid these are the steps
[round(t_on/dt), round(t_off/dt)), and a graded grid has nodes at t_on and t_off.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax.physics import arm, contact, motor
from fatjax.physics.arm import ArmParams
from fatjax.physics.contact import WallParams
from fatjax.physics.motor import MotorParams
from fatjax.physics.signals import Measurement
from fatjax.util.lanes import as_array


class PayloadParams(NamedTuple):
    """mass: () kg added to the last link; t_on, t_off: () s."""

    mass: Array
    t_on: Array
    t_off: Array


class PlantParams(NamedTuple):
    arm: ArmParams
    motor: MotorParams
    wall: WallParams
    payload: PayloadParams


class PlantState(NamedTuple):
    """q (rad), qd (rad/s), current (A), each (n,)."""

    q: Array
    qd: Array
    current: Array


def payload_on(p: PayloadParams, t: Array, h: Array) -> Array:
    """Whether the step [t, t + h] (s) carries the payload: its midpoint lies in [t_on, t_off)."""
    mid = t + 0.5 * h
    return (mid >= p.t_on) & (mid < p.t_off)


def link_masses(p: PlantParams, payload_on: Array) -> Array:
    """(n,) kg: the last link carries the payload while payload_on."""
    extra = jnp.where(payload_on, p.payload.mass, 0.0)
    return jnp.concatenate([p.arm.link_masses[:-1], p.arm.link_masses[-1:] + extra])


def measure(p: PlantParams, x: PlantState, tr: arm.LinkTrig | None = None) -> Measurement:
    """Ideal sensors: joint and task positions and velocities, motor currents, wall force.
    tr: arm.link_trig(x.q), if the caller has it (a stage computes it once for measure and derivative)."""
    tr = arm.link_trig(x.q) if tr is None else tr
    h = arm.forward_kinematics(p.arm.link_lengths, x.q, tr)
    hd = arm.matvec(arm.jacobian(p.arm.link_lengths, x.q, tr), x.qd)
    return Measurement(x.q, x.qd, x.current, h, hd, contact.wall_force(p.wall, as_array(h)))


def derivative(
    p: PlantParams, x: PlantState, voltage: Array, payload_on: Array, meas: Measurement, tr: arm.LinkTrig | None = None
) -> tuple[PlantState, Array]:
    """x' for motor voltages `voltage` (n,) V; also returns h'' (n,) for diagnostics. tr: as in measure."""
    tr = arm.link_trig(x.q) if tr is None else tr
    jac = arm.jacobian(p.arm.link_lengths, x.q, tr)
    m = link_masses(p, payload_on)
    d = arm.mass_matrix(p.arm, x.q, m, tr)
    tau = motor.torque(p.motor, x.current) - arm.matvec_t(jac, meas.force)
    qdd = arm.small_solve(d, tau - arm.bias_forces(p.arm, x.q, x.qd, m, tr))
    i_dot = motor.current_rate(p.motor, x.current, x.qd, voltage)
    hdd = arm.matvec(jac, qdd) + arm.jacobian_dot_qdot(p.arm.link_lengths, x.q, x.qd, tr)
    return PlantState(x.qd, qdd, i_dot), hdd


def lumped_uncertainty(p: PlantParams, x: PlantState, hdd: Array) -> Array:
    """The true Xi of eq 9, Xi = h'' - J^-T H I, shape (n,) m/s^2 (for plots and diagnostics)."""
    jac = arm.jacobian(p.arm.link_lengths, x.q)
    return hdd - arm.small_solve(jac.T, motor.torque(p.motor, x.current))


def start_reachable(p: PlantParams, start: Array) -> Array:
    """Whether the task point `start` ((x, y), or (x, y, phi) for n = 3 through its wrist point) lies in
    the arm's reach, a () bool: initial_state clamps a point out of reach onto the workspace's edge, and
    the rollout flags such a run as diverged at t = 0 (config.plausible's `reach` is the same test)."""
    lengths = p.arm.link_lengths
    point = start if lengths.shape[0] == 2 else arm.wrist_point(lengths, start[:2], start[2])
    c2 = arm.elbow_cosine(lengths, point)
    # A few ulps of slack: load_config's test runs in float64 numpy, this one in the run's width, and a
    # float32 start its margin keeps inside the reach must not round out of it.
    return jnp.abs(c2) <= 1.0 + 8.0 * jnp.finfo(c2.dtype).eps


def initial_state(p: PlantParams, start: Array) -> PlantState:
    """At rest at the task point `start` (elbow up, q2 > 0), currents zero (docs/model.md §2.5).

    start: the initial h, (n,): (x, y) m for n = 2; (x, y, phi) (m, m, rad) for n = 3,
    solved in closed form through the wrist point (arm.inverse_kinematics_3link).
    """
    n = p.arm.link_lengths.shape[0]
    arm.check_task_space(n)
    if n == 2:
        q = arm.inverse_kinematics_2link(p.arm.link_lengths, start)
    else:
        q = arm.inverse_kinematics_3link(p.arm.link_lengths, start[:2], start[2])
    zero = jnp.zeros_like(q)
    return PlantState(q, zero, zero)
