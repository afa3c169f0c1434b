"""A graded grid fitted to an error tolerance (`simulation.tolerance`): global error control by two
pilot rollouts, so that no step needs to be set by hand.

The graded grid's steps are fixed before the run (fatjax.sim.grid: they are shared by a batch, and
vmap and gradients see a plain scan), so its accuracy is controlled as a whole rather than step by
step. `TimeGrid.scaled(s)` makes every step about s times as long at the same time (dt_min, dt_max
and the growth rate of the geometric parts all scale), and a scheme of order p then has errors that
scale as s^p. The pilot runs the scenario on the default grid (s = 1: dt_max the controller's share
of the stability limit) and on its half (s = 1/2); Richardson's estimate of the s = 1 grid's error is

    E = max over mse_task, mse_current of |m(1) / m(1/2) - 1| * 2^p / (2^p - 1),

and the grid the run takes is s* = 1 when E <= tolerance, else s* = SAFETY (tolerance / E)^(1/p),
never below MIN_SCALE (at most 1 / MIN_SCALE times the default's steps) and never above 1 (a longer
step than the default would leave the stability share). The predicted error of that grid, E s*^p,
is reported with it (`GridFit`).

What the estimate assumes, and where it fails:
- the two pilots are in the scheme's asymptotic range. When the s = 1 grid is pre-asymptotic (a
  lightly damped mode near RK4's stability edge, as the 3-link arm's tool link), the half grid's
  error falls by more than 2^p and the estimate of the s = 1 grid is still right (it is the
  difference to a much better run), but extrapolating to any s* < 1 with s^p over-refines: the
  choice errs on the side of accuracy. A run whose error falls by less than 2^p between the
  pilots is not detected; `fatjax convergence CONFIG` measures against a converged run.
- an error that shrinks smoothly with the step. A kink whose time depends on the state breaks
  that: under the standard controller the wall contact falls anywhere in a step, its error is not
  monotone in the step, and a fit of the payload circle to 1e-5 measured 1.2e-5
  (docs/performance.md, "A grid fitted to a tolerance"). `GridFit.met` is the prediction's verdict,
  not a measurement.
- one scenario: the config's own (nominal payload mass, wall, gains). A batch or a tuning job
  shares the grid fitted to it, as it shares the default grid.
- mse_task and mse_current only (the metrics tests/test_grid.py holds within 1e-4): the peak
  voltage is a sampled maximum, not a quadrature, and converges at a lower order.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar

import numpy as np

from fatjax.sim.grid import TimeGrid
from fatjax.sim.types import Params, Static

METRICS = ("mse_task", "mse_current")
ORDER = {"rk4": 4, "etd4": 4, "lawson4": 4, "euler": 1}
PILOT = 0.5  # the second pilot's scale
SAFETY = 0.8  # s* = SAFETY (tolerance / E)^(1/p): a margin for the estimate itself
MIN_SCALE = 1.0 / 16  # at most 16x the default grid's steps (fatjax.runs.memory bounds the run by it)
T = TypeVar("T")


class GridFit(NamedTuple):
    """grid: the fitted TimeGrid; scale: s* (dimensionless); pilot_error: E, the estimated error of the
    s = 1 grid (relative, the worse of METRICS; nan when a pilot diverged or a metric was not finite);
    error: the predicted relative error of the fitted grid, E s*^p; met: error <= tolerance (a
    prediction); pilot_steps: the two pilots' step counts; tolerance: the target (relative)."""

    grid: TimeGrid
    scale: float
    pilot_error: float
    error: float
    met: bool
    pilot_steps: tuple[int, int]
    tolerance: float

    def describe(self) -> str:
        """One line for a terminal: the fitted grid and its estimated error."""
        if not np.isfinite(self.pilot_error):
            return (f"simulation.tolerance {self.tolerance:g}: a pilot run diverged, so no error estimate; took the finest "
                    f"grid allowed ({self.grid.n_steps} steps, scale {self.scale:g})")
        note = "" if self.met else f" (NOT within the tolerance: the finest grid allowed is {1 / MIN_SCALE:g}x the default's steps)"
        return (f"simulation.tolerance {self.tolerance:g}: {self.grid.n_steps} steps (dt_max {self.grid.dt_max:.3g} s, "
                f"scale {self.scale:.3g} of the default grid, whose estimated error is {self.pilot_error:.2g}); "
                f"estimated error {self.error:.2g}{note}")


def order_of(integrator: str) -> int:
    """The integrator's order of convergence (ValueError for an unknown one)."""
    if integrator not in ORDER:
        raise ValueError(f"simulation.integrator: no order of convergence known for {integrator!r} (known: {sorted(ORDER)})")
    return ORDER[integrator]


def richardson(m1: dict[str, float], m2: dict[str, float], order: int, ratio: float = PILOT) -> float:
    """The estimated relative error of m1 (the coarser run) from m2 (steps `ratio` times as long):
    the worse over METRICS of |m1 / m2 - 1| / (1 - ratio^order) (absolute where m2 is 0)."""
    worst = 0.0
    for k in METRICS:
        if not (np.isfinite(m1[k]) and np.isfinite(m2[k])):  # max() would drop a NaN: no estimate
            return float("nan")
        diff = abs(m1[k] / m2[k] - 1.0) if m2[k] != 0 else abs(m1[k])
        worst = max(worst, diff / (1.0 - ratio**order))
    return worst


def choose_scale(pilot_error: float, tolerance: float, order: int) -> float:
    """s* in [MIN_SCALE, 1] for an estimated error of the s = 1 grid (this module's docstring)."""
    if not np.isfinite(pilot_error):
        return MIN_SCALE
    if pilot_error <= tolerance:
        return 1.0
    return float(min(1.0, max(MIN_SCALE, SAFETY * (tolerance / pilot_error) ** (1.0 / order))))


def _key(kind: str, params: Params, static: Static, extra: tuple) -> tuple:
    """The memo key: what is fitted, the structure (save_every zeroed: it does not change the pilots'
    metrics, so build() and build(save_every=0) share a fit), `extra`, and every parameter leaf's
    dtype, shape and bytes."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(params)
    data = tuple((np.asarray(x).dtype.str, np.shape(x), np.asarray(x).tobytes()) for x in leaves)
    return (kind, dataclasses.replace(static, save_every=0), extra, treedef, data)


_MEMO: dict[tuple, Any] = {}  # pilot results, pure in their inputs: build() asks again for every batch and command


def memo(kind: str, params: Params, static: Static, extra: tuple, compute: Callable[[], T]) -> T:
    """compute(), once per (kind, params, static, extra): the pilot runs' memo (concrete params only)."""
    key = _key(kind, params, static, extra)
    if key not in _MEMO:
        _MEMO[key] = compute()
    return _MEMO[key]


def fit_grid(params: Params, static: Static, tolerance: float) -> GridFit:
    """The graded grid for one scenario within `tolerance` (relative; this module's docstring), from two
    pilot rollouts on static.grid (the default grid, s = 1) and its half. Memoised on the inputs."""
    if static.grid.is_uniform:
        raise ValueError("simulation.tolerance: fits a graded grid; this one is uniform")
    return memo("tolerance", params, static, (float(tolerance),), lambda: _fit(params, static, tolerance))


def _fit(params: Params, static: Static, tolerance: float) -> GridFit:
    from fatjax.sim.rollout import rollout

    p = order_of(static.integrator)
    pilots = []
    for s in (1.0, PILOT):
        st = dataclasses.replace(static, grid=static.grid.scaled(s), save_every=0)
        m = rollout(params, st).metrics
        pilots.append((st.n_steps, {k: float(getattr(m, k)) for k in (*METRICS, "diverged")}))
    (n1, m1), (n2, m2) = pilots
    pilot_error = float("nan") if (m1["diverged"] or m2["diverged"]) else richardson(m1, m2, p)
    scale = choose_scale(pilot_error, tolerance, p)
    error = pilot_error * scale**p
    return GridFit(static.grid.scaled(scale) if scale != 1.0 else static.grid, scale, pilot_error, error,
                   bool(error <= tolerance), (n1, n2), float(tolerance))
