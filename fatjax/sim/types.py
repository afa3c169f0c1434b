"""The rollout's types: Static (the hashable structure), Params (every numeric input, a pytree of
arrays), Sample (one recorded instant) and RolloutResult (what `fatjax.sim.rollout.rollout` returns)."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

from jax import Array

from fatjax.controllers import ControllerParams, Measurement
from fatjax.physics.plant import PlantParams
from fatjax.physics.trajectory import TrajectoryParams
from fatjax.sim.grid import TimeGrid
from fatjax.sim.metrics import Metrics


@dataclasses.dataclass(frozen=True)
class Static:
    """Static structure: changing any field recompiles.

    n_links; controller: a registered name (fatjax.controllers.registry); options: the
    controller's static table keys as sorted (key, value) pairs (ControllerDef.options,
    for example (("basis_terms", 11), ("reference", "filtered")), the proposed controller's, which
    are the defaults; a basis_terms option needs a basis_period gain); trajectory kind;
    integrator ("rk4" | "euler");
    grid: the static step schedule (fatjax.sim.grid.TimeGrid; uniform or graded);
    save_every: record a trajectory sample every this many steps (0: none, the cheapest
    for optimisation; a grid whose step count it does not divide runs the remainder
    unrecorded at the end); divergence_threshold: a plant state entry beyond it (or any
    non-finite state) counts as divergence; stages: the straightforward formulation's RK stage layout
    (every derivative of `rollout`, and rollout_reference's values), "inline" (a copy of the vector field
    per stage) or "rolled" (a lax.scan over one copy: fatjax.sim.integrator.rk_step); the values of
    `rollout` stay the fast formulation's either way; "auto" is read as "inline" here (fatjax-tune's
    training resolves it: tuning.train.training_stages); precision: the float width the Params were built
    in ("float64" | "float32", simulation.precision; None, as a hand-made Static has it, is not checked):
    `rollout` refuses to run while JAX's x64 mode says otherwise (a later build of another precision
    switches it, and the Params would silently run in the other width).
    """

    n_links: int = 2
    controller: str = "proposed"
    options: tuple[tuple[str, Any], ...] = (("basis_terms", 11), ("reference", "filtered"))
    trajectory: str = "circle"
    integrator: str = "rk4"
    grid: TimeGrid = TimeGrid()
    save_every: int = 0
    divergence_threshold: float = 1e6
    stages: str = "auto"
    precision: str | None = None

    @property
    def basis_terms(self) -> int:
        """beta, the size of the Fourier basis z of Reference (0: the controller uses none)."""
        return int(dict(self.options).get("basis_terms", 0))

    @property
    def duration(self) -> float:
        """s, the simulated time (the grid's end)."""
        return self.grid.end_time

    @property
    def n_steps(self) -> int:
        return self.grid.n_steps

    @property
    def dt(self) -> float:
        """s, the largest step (the step of a uniform grid)."""
        return self.grid.dt_max

    def truncated(self, n_steps: int) -> Static:
        """The same structure run for the grid's first n_steps steps only."""
        return dataclasses.replace(self, grid=self.grid.truncated(n_steps))


class Params(NamedTuple):
    """All numeric inputs of a rollout: the true plant, the controller's side, the task."""

    plant: PlantParams
    controller: ControllerParams
    trajectory: TrajectoryParams


# A recorded instant is the step start's Measurement between its time and what the controller
# and the plant add to it; its fields are named once, in Measurement.
_SAMPLE_FIELDS = (
    "t", *Measurement._fields, "h_desired", "h_target", "h_reference", "current_ref", "voltage", "xi_hat", "xi_true", "f_hat", "payload_on",
)


class Sample(NamedTuple("SampleFields", [(name, Array) for name in _SAMPLE_FIELDS])):
    """One recorded instant (arrays gain a leading time axis in a trajectory), each (n,) but t and
    payload_on (scalars): t (s); the Measurement (fatjax.physics.signals: q, qd, current, h, hd,
    force); h_desired h_d (m); h_target h_t and h_reference h_r (m) and current_ref I_d (A), voltage
    u (V), xi_hat and f_hat (the estimates), of the ControlOutput; xi_true, the true Xi (m/s^2,
    fatjax.physics.plant.lumped_uncertainty); payload_on (bool, carried and of positive mass)."""

    __slots__ = ()


class RolloutResult(NamedTuple):
    """metrics: Metrics of scalars; trajectory: Sample with leading axis n_steps // save_every
    (None when save_every = 0); final_state: the flat state vector at T."""

    metrics: Metrics
    trajectory: Sample | None
    final_state: Array
