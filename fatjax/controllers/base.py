"""The controller interface: an (init, step) pair of pure functions over the controller's own state.

The integrator owns time, so `step` returns the time derivative of the controller
state alongside the motor voltages; the rollout integrates it together with the
plant. A new controller plugs in by providing these two functions; neither the
plant nor the integrator changes.

    state = init(params, inputs)                      # at t = 0
    state_dot, out = step(params, state, inputs)      # at any stage time
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from jax import Array

from fatjax.physics.impedance import ImpedanceParams
from fatjax.physics.signals import ControlOutput, Measurement
from fatjax.physics.trajectory import Desired
from fatjax.util.schema import Field, number


class ModelParams(NamedTuple):
    """What the controllers are assumed to know of the plant (the paper assumes J and H).

    link_lengths: (n,) m, for J(q); torque_constant: (n,) N m/A, the diagonal of H.
    """

    link_lengths: Array
    torque_constant: Array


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


class Controller(NamedTuple):
    """A controller: pure functions closed over static structure only."""

    name: str
    init: Callable[[ControllerParams, ControllerInputs], Any]
    step: Callable[[ControllerParams, Any, ControllerInputs], tuple[Any, ControlOutput]]
    num_weights: int


class LinearForm(NamedTuple):
    """A controller whose adaptive weights enter linearly, split for the fast rollout.

    The controller state splits into `low` (a tuple of small arrays) and the weights
    Wt, shape (R, K): R estimated scalars, each a K-term series in the regressor
    Z = regressor(z) (K,). Every row obeys  Wt_r' = drive_r(t) Z(t) - decay_r Wt_r
    (both FAT laws have this form) and the law reads the weights only through the
    estimates est = Wt @ Z, shape (R,). The rollout integrates Wt in closed form per
    RK step, from three dot products per step (fatjax.sim.rollout).

    split(state) -> (low, Wt); join(low, Wt) -> state;
    law(params, low, est, inputs) -> (low_dot, drive (R,), ControlOutput);
    decay(params) -> (R,) 1/s; regressor(z (..., beta)) -> (..., K).
    """

    split: Callable[[Any], tuple[Any, Array]]
    join: Callable[[Any, Array], Any]
    law: Callable[[ControllerParams, Any, Array, ControllerInputs], tuple[Any, Array, ControlOutput]]
    decay: Callable[[ControllerParams], Array]
    regressor: Callable[[Array], Array]


BASIS_TABLE: dict[str, Field] = {
    "basis_terms": Field("int", 11, "odd", doc="beta, odd"),
    "basis_period": number(2.0, "positive", "s, T_b"),
}
"""The Fourier basis keys of the FAT controllers' tables (docs/model.md §9): a static
`basis_terms` option sizes Reference.z, and a `basis_period` gain sets its frequency."""


def linear_step(form: LinearForm) -> Callable[[ControllerParams, Any, ControllerInputs], tuple[Any, ControlOutput]]:
    """The `step` of a LinearForm controller, evaluated straightforwardly: the estimates
    est = Wt Z and the weight rates Wt' = drive Z^T - decay Wt from the full weights at this
    stage. (The fast rollout integrates the weights in closed form instead, docs/model.md §14.5.)"""

    def step(params: ControllerParams, state: Any, inputs: ControllerInputs) -> tuple[Any, ControlOutput]:
        low, wt = form.split(state)
        zz = form.regressor(inputs.ref.z)
        low_dot, drive, out = form.law(params, low, wt @ zz, inputs)
        wt_dot = drive[:, None] * zz[None, :] - form.decay(params)[:, None] * wt
        return form.join(low_dot, wt_dot), out

    return step


@dataclasses.dataclass(frozen=True)
class ControllerDef:
    """Everything the rest of fatjax asks about a controller: one per controller module (its
    `CONTROLLER`), registered by one line in fatjax.controllers.registry.

    name: the registry name, also the name of its config table and of `controller.kind`.
    summary: one line, what it is and what it knows of the plant (docs, reports).
    table: the [name] config table's keys (fatjax.util.schema.Field: kind, default, check, doc).
    gains: the NamedTuple of arrays that ControllerParams.gains holds; `build` fills each field
        from the table entry of that name, unless `gain_values` says otherwise.
    make(n, options) -> Controller: the (init, step) pair for n joints; options maps each key
        of `options` to its configured value.
    options: keys of `table` that are static structure (changing one recompiles, a batch cannot
        vary it); "basis_terms", if present, sizes the Fourier basis z of Reference (otherwise
        z is empty, shape (0,)).
    tunable: the gains `fatjax-tune` may tune (positive entries, tuned in log space);
        default_tuned: those tuned when [tune] gains is not set; tune_bounds: {gain: (low,
        high)} defaults for [tune.bounds] (a gain without one: initial / 10 to initial x 10).
    modes(cfg) -> [(1/s, what)]: estimates of the controller's fastest closed-loop modes; the
        step-size check takes the largest of these and the plant's.
    dt_max_share: the graded grid's default largest step as a share of the integrator's
        stability limit of that fastest mode (measured per controller, see fatjax.config.load).
    linear_form(n, options) -> LinearForm, or None: the structure of the fast rollout (None:
        the straightforward formulation, equal values, slower).
    estimates: which of ControlOutput's estimates ("xi", "f") the controller fills (plots).
    gain_values(cfg) -> {field: value}: the gains from a validated Config, for gains that are
        not table entries (for example the nominal model of a model-based controller).
    """

    name: str
    summary: str
    table: Mapping[str, Field]
    gains: type
    make: Callable[[int, Mapping[str, Any]], Controller]
    options: tuple[str, ...] = ()
    tunable: tuple[str, ...] = ()
    default_tuned: tuple[str, ...] = ()
    tune_bounds: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    modes: Callable[[Any], list[tuple[float, str]]] | None = None
    dt_max_share: float = 0.5
    linear_form: Callable[[int, Mapping[str, Any]], LinearForm] | None = None
    estimates: tuple[str, ...] = ()
    gain_values: Callable[[Any], Mapping[str, Any]] | None = None


def current_loop_modes(cfg: Any, kc: list[float], rate: float = 0.0, z_sq: float = 0.0) -> list[tuple[float, str]]:
    """The fastest mode (1/s) of each joint's current loop, for the step-size check (docs/model.md §14.6).

    L e' + (Kc + R) e = -f~, made second order by an f adaptation at `rate` (1/s per unit
    regressor norm) with |Z|^2 = z_sq: s^2 + a s + b, a = (Kc + R)/L, b = rate z_sq / L
    (rate 0: no adaptation, the mode is a). kc: (n,) V/A; cfg: a validated Config.

    An exponential integrator (simulation.integrator etd4 or lawson4) integrates the decay a
    exactly; what stays explicit is the adaptation's coupling, of magnitude sqrt(b) (the
    oscillation when a^2 < 4 b, the geometric mean of the two real modes otherwise): that is
    the mode reported (0 without adaptation). The estimate is conservative for etd4 on this
    two-state model at every Kc; Lawson's limit sits near 2.785 / sqrt(b) whatever Kc.
    """
    m = cfg["motor"]
    exponential = cfg["simulation"]["integrator"] in ("etd4", "lawson4")
    out = []
    for i in range(cfg.n_links):
        a = (kc[i] + m["resistance"][i]) / m["inductance"][i]
        b = rate * z_sq / m["inductance"][i]
        disc = a * a - 4 * b
        if exponential:
            lam = math.sqrt(b)
        else:
            lam = (a + math.sqrt(disc)) / 2 if disc > 0 else math.sqrt(b)
        out.append((lam, f"current loop of joint {i + 1}"))
    return out


def velocity_loop_mode(cfg: Any, kd: list[float], kc: list[float]) -> tuple[float, str]:
    """The distal link's velocity loop closed through its current loop (1/s, docs/model.md §14.6).

    A law whose current reference carries J^T (-Kd h') / H (a task-space damping force Kd, N s/m
    per axis, not scaled by the arm's inertia) damps the last joint at d = D / I_n, with
    D = max(Kd_x, Kd_y) l_n^2 (+ Kd_phi on a 3-link arm, whose orientation axis the last joint
    turns one to one) and I_n = I_zz,n + m_n c_n^2 the last link's inertia about its joint
    (the inner joints held). The current follows its reference at a = (Kc_n + R_n) / L_n, so
    the pair is s^2 + a s + a d: a complex pair of magnitude sqrt(a d) when a < 4 d (the light
    tool link of configs/circle_3link.toml: linearised along the run, 8,225 1/s against this
    7,170; docs/probes/modes.py), else two real roots: the fast one, near a, is the current
    loop's own decay (current_loop_modes covers it, with the f adaptation that makes it a
    pair), so the slow one, near d, is reported.
    """
    r, m = cfg["robot"], cfg["motor"]
    n = cfg.n_links
    inertia = r["link_inertias"][-1] + r["link_masses"][-1] * r["link_com"][-1] ** 2
    damping = max(kd[0], kd[1]) * r["link_lengths"][-1] ** 2 + (kd[2] if n == 3 else 0.0)
    d = damping / inertia
    a = (kc[-1] + m["resistance"][-1]) / m["inductance"][-1]
    disc = a * a - 4.0 * a * d
    lam = math.sqrt(a * d) if disc < 0 else (a - math.sqrt(disc)) / 2
    return lam, f"velocity loop of joint {n} through its current loop"
