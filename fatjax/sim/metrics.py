"""Metrics (docs/model.md §13). Integrals are extra integrator states so they do not depend on sampling.

Integrals (over [0, T]):
  mse_task = 1/2 int |h - h_t|^2 dt      (the paper's task-space "MSE", m^2 s)
  mse_desired = 1/2 int |h - h_d|^2 dt;  mse_reference = 1/2 int |h - h_r|^2 dt
  mse_current = 1/2 int |I - I_d|^2 dt   (A^2 s)
  voltage_sq = int |u|^2 dt (-> rms_voltage = sqrt(voltage_sq / (n T)), V)
  energy = int u^T I dt (J, electrical energy delivered)
Sampled at step starts: peak_voltage = max |u_i| (V), peak_force = max |F_ext| (N),
first_contact_time (s, inf if never); diverged and divergence_time (s, inf if never).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax.physics.signals import ControlOutput, Measurement
from fatjax.util.lanes import lane_max_abs, lane_sum, larger

INTEGRALS = ("mse_task", "mse_desired", "mse_reference", "mse_current", "voltage_sq", "energy")


class Metrics(NamedTuple):
    """Scalars per rollout (see module docstring for definitions and units)."""

    mse_task: Array
    mse_desired: Array
    mse_reference: Array
    mse_current: Array
    peak_voltage: Array
    rms_voltage: Array
    peak_force: Array
    first_contact_time: Array
    energy: Array
    diverged: Array
    divergence_time: Array


METRIC_NAMES = Metrics._fields


def integrand_values(meas: Measurement, out: ControlOutput, hd: Array) -> list[Array]:
    """Time derivatives of the INTEGRALS as six 0-d arrays; the (n,) vectors may be arrays
    or fatjax.util.lanes.Lanes (the fast rollout's scalar form), summed lane by lane."""

    def half_sq(v: Array) -> Array:
        return 0.5 * lane_sum(v * v)

    return [
        half_sq(meas.h - out.target),
        half_sq(meas.h - hd),
        half_sq(meas.h - out.reference),
        half_sq(meas.current - out.current_ref),
        lane_sum(out.voltage * out.voltage),
        lane_sum(out.voltage * meas.current),
    ]


def integrands(meas: Measurement, out: ControlOutput, hd: Array) -> Array:
    """Time derivatives of the INTEGRALS, shape (6,)."""
    return jnp.stack(integrand_values(meas, out, hd))


class Peaks(NamedTuple):
    """Running sampled statistics carried through the scan, stored as one (5,) vector."""

    peak_voltage: Array
    peak_force: Array
    first_contact_time: Array
    diverged: Array
    divergence_time: Array


def initial_peaks(dtype: jnp.dtype) -> Array:
    return jnp.array([0.0, 0.0, jnp.inf, 0.0, jnp.inf], dtype)


def peak_inputs(meas: Measurement, out: ControlOutput) -> tuple[Array, Array, Array]:
    """The step-start scalars the peaks fold in: max |u_i| (V), max |F_ext| (N), F_ext[0] (N)."""
    return lane_max_abs(out.voltage), lane_max_abs(meas.force), meas.force[0]


def update_peaks(peaks: Array, t: Array, vmax: Array, fmax: Array, force0: Array, bad: Array) -> Array:
    """Fold one step-start sample (peak_inputs) into the (5,) peaks vector; `bad`: this step diverged."""
    p = Peaks(*(peaks[i] for i in range(5)))
    was_diverged = p.diverged > 0
    live = ~was_diverged
    touching = jnp.abs(force0) > 0.0
    new = Peaks(  # `larger`, not jnp.maximum: its tangent never rests on an equality (fatjax.util.lanes)
        jnp.where(live, larger(p.peak_voltage, vmax), p.peak_voltage),
        jnp.where(live, larger(p.peak_force, fmax), p.peak_force),
        jnp.where(live & touching & jnp.isinf(p.first_contact_time), t, p.first_contact_time),
        jnp.where(bad | was_diverged, 1.0, 0.0),
        jnp.where(bad & live, t, p.divergence_time),
    )
    return jnp.stack(new)


def finalize(integrals: Array, peaks: Array, duration: float, n: int) -> Metrics:
    i = dict(zip(INTEGRALS, integrals, strict=True))
    p = Peaks(*peaks)
    return Metrics(
        mse_task=i["mse_task"],
        mse_desired=i["mse_desired"],
        mse_reference=i["mse_reference"],
        mse_current=i["mse_current"],
        peak_voltage=p.peak_voltage,
        rms_voltage=jnp.sqrt(i["voltage_sq"] / (n * duration)),
        peak_force=p.peak_force,
        first_contact_time=p.first_contact_time,
        energy=i["energy"],
        diverged=p.diverged > 0,
        divergence_time=p.divergence_time,
    )
