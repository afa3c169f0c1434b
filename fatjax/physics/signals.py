"""The signals that pass between the plant, the controllers and the metrics (types only).

The bottom layer: plant.py produces a Measurement, a controller turns it into a
ControlOutput, metrics.py reads both, and none of them imports another's module for it.
"""

from __future__ import annotations

from typing import NamedTuple

from jax import Array


class Measurement(NamedTuple):
    """Sensor readings, each (n,): q (rad), qd (rad/s), current I (A), h (m), hd = h' (m/s), force F_ext (N)."""

    q: Array
    qd: Array
    current: Array
    h: Array
    hd: Array
    force: Array


class ControlOutput(NamedTuple):
    """Per-stage controller outputs, each (n,).

    voltage u (V); current_ref I_d (A); target h_t (m); reference h_r (m; h_t for
    controllers without a reference model); xi_hat and f_hat: the controller's
    estimates of the lumped uncertainties (zeros where a controller has none).
    """

    voltage: Array
    current_ref: Array
    target: Array
    reference: Array
    xi_hat: Array
    f_hat: Array
