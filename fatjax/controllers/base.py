"""The controller interface: an (init, step) pair of pure functions over the controller's own state.

The integrator owns time, so `step` returns the time derivative of the controller
state alongside the motor voltages; the rollout integrates it together with the
plant. A new controller plugs in by providing these two functions; neither the
plant nor the integrator changes.

    state = init(params, inputs)                      # at t = 0
    state_dot, out = step(params, state, inputs)      # at any stage time
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from jax import Array

from fatjax.impedance import ImpedanceParams
from fatjax.trajectory import Desired


class ModelParams(NamedTuple):
    """What the controllers are assumed to know of the plant (the paper assumes J and H).

    link_lengths: (n,) m, for J(q); torque_constant: (n,) N m/A, the diagonal of H.
    """

    link_lengths: Array
    torque_constant: Array


class Measurement(NamedTuple):
    """Sensor readings, each (n,): q (rad), qd (rad/s), current I (A), h (m), hd = h' (m/s), force F_ext (N)."""

    q: Array
    qd: Array
    current: Array
    h: Array
    hd: Array
    force: Array


class Reference(NamedTuple):
    """Time-only signals shared by a whole batch: t () s, desired h_d and derivatives, basis z (beta,)."""

    t: Array
    desired: Desired
    z: Array


class ControllerInputs(NamedTuple):
    meas: Measurement
    ref: Reference


class ControllerParams(NamedTuple):
    """gains: the controller's own NamedTuple of arrays; impedance: eq 8; model: assumed plant knowledge."""

    gains: Any
    impedance: ImpedanceParams
    model: ModelParams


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


class Controller(NamedTuple):
    """A controller: pure functions closed over static structure only."""

    name: str
    init: Callable[[ControllerParams, ControllerInputs], Any]
    step: Callable[[ControllerParams, Any, ControllerInputs], tuple[Any, ControlOutput]]
    num_weights: int
