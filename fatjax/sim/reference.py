"""The straightforward rollout: one flat state (plant, controller, integrals) through the
generic integrator and the controller's step. The reference of the fast formulation
(fatjax.sim.fast, tests/test_performance_guards.py), the source of every derivative of
`fatjax.sim.rollout.rollout`, and the rollout of integrators without a tableau."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

from fatjax.controllers import Reference
from fatjax.physics import plant as plant_mod
from fatjax.sim.integrator import INTEGRATORS, TABLEAUS
from fatjax.sim.loop import batched_as, closed_loop, current_decay, reference_signals, sample_of, scan_steps, start_peaks
from fatjax.sim.metrics import finalize, peak_inputs, update_peaks
from fatjax.sim.types import Params, RolloutResult, Sample, Static


def _pack(ref: Reference) -> tuple[Array, Callable[[Array], Reference]]:
    """Stack a time series of References into one (T, F) array; returns it and a per-row unpacker."""
    leaves, treedef = jax.tree_util.tree_flatten(ref)
    cols = [leaf.reshape(leaf.shape[0], -1) for leaf in leaves]
    sizes = [c.shape[1] for c in cols]
    shapes = [leaf.shape[1:] for leaf in leaves]
    offsets = [sum(sizes[:i]) for i in range(len(sizes))]

    def unpack(row: Array) -> Reference:
        parts = [row[o : o + s].reshape(sh) for o, s, sh in zip(offsets, sizes, shapes, strict=True)]
        return jax.tree_util.tree_unflatten(treedef, parts)

    return jnp.concatenate(cols, axis=1), unpack


def rollout_straightforward(params: Params, static: Static) -> RolloutResult:
    """One scenario by the straightforward formulation (this module's docstring), unjitted:
    `fatjax.sim.rollout.rollout_reference` jits it."""
    return _straightforward(params, static, None)[0]


def stage_residuals(params: Params, static: Static, weight_current: Array | float = 0.0) -> tuple[Array, RolloutResult]:
    """The rollout's tracking errors at every RK stage, weighted so that their squares sum to
    mse_task + weight_current * mse_current (to rounding): the residuals of a Gauss-Newton fit.

    Returns (r, result): r (n_steps, S * n * c) with S the tableau's stages and c = 2 when
    weight_current is given as nonzero (statically: a Python float 0.0 leaves the currents out), else 1;
    entry (k, s, j) = sqrt(h_k b_s / (2 b_div)) (h - h_t)_j at step k's stage s (m sqrt(s)), then
    sqrt(weight_current h_k b_s / (2 b_div)) (I - I_d)_j, since each integral is half the squared error
    integrated by the step's own quadrature (docs/model.md, metrics). A diverged step and every later
    one contribute zeros, as the frozen integrals do. result: the RolloutResult with no trajectory."""
    with_current = not (isinstance(weight_current, float) and weight_current == 0.0)
    result, rows = _straightforward(params, static, (with_current, weight_current))
    return rows, result


def _straightforward(params: Params, static: Static, residuals: tuple[bool, Array | float] | None) -> tuple[RolloutResult, Array | None]:
    """The straightforward scan; residuals = (with_current, weight_current): record stage_residuals'
    rows instead of the trajectory and return (RolloutResult without trajectory, rows)."""
    if static.integrator not in INTEGRATORS:
        raise ValueError(f"simulation.integrator: unknown {static.integrator!r}; expected one of {tuple(INTEGRATORS)}")
    integrate, tab = INTEGRATORS[static.integrator], TABLEAUS[static.integrator]  # one table: every integrator has a tableau
    grid, n_steps, n = static.grid, static.n_steps, static.n_links
    pp = params.plant
    dtype = pp.arm.link_lengths.dtype
    # The armature currents (entries 2n..3n of the flat state) for an exponential scheme.
    stiff = (slice(2 * n, 3 * n), current_decay(params)) if tab.exponential else None

    # Time-only signals at every stage time (t_k, t_k + h_k/2, t_k + h_k), computed once
    # and fed to the scan as inputs.
    steps = jnp.arange(n_steps)
    t_k = grid.times(steps).astype(dtype)
    h_k = grid.steps(steps).astype(dtype)
    t_stage = jnp.stack([t_k, t_k + 0.5 * h_k, t_k + h_k], axis=1)  # (n_steps, 3)
    ref_all = reference_signals(params, static, t_stage.reshape(-1))
    # One (n_steps, 3, F) array: few scan-input leaves keep XLA's CPU loop cheap (docs/model.md §14.5).
    packed, unpack = _pack(ref_all)
    stages = packed.reshape(n_steps, 3, -1)

    y0, closed, unravel = closed_loop(params, static)
    n_plant = 3 * n

    def field(y: Array, stage: tuple[Array, Array]) -> tuple[Array, tuple]:
        return closed(y, unpack(stage[0]), stage[1])

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def step(carry: tuple[Array, Array], xs: tuple) -> tuple[tuple[Array, Array], tuple]:
        y, peaks = carry
        sig, t, h = xs
        r0, rh, r1 = sig[0], sig[1], sig[2]
        on = plant_mod.payload_on(pp.payload, t, h)
        diverged = peaks[3] > 0
        # Double where: once diverged, step from the (finite) initial state so that
        # neither values nor gradients of the discarded branch can be NaN.
        y_in = jnp.where(diverged, y0, y)
        y_new, auxes = integrate(field, y_in, ((r0, on), (rh, on), (r1, on)), h, stiff, all_aux=residuals is not None,
                                 rolled=static.stages == "rolled")
        aux = auxes[0] if residuals is not None else auxes
        plant_part = y_new[:n_plant]
        bad = ~jnp.all(jnp.isfinite(y_new)) | (jnp.max(jnp.abs(plant_part)) > static.divergence_threshold)
        y_next = jnp.where(diverged | bad, y, y_new)
        _, meas, out, _ = aux
        peaks = update_peaks(peaks, t, *peak_inputs(meas, out), bad)
        if residuals is None:
            return (y_next, peaks), (aux, on)
        return (y_next, peaks), (aux, on, _stage_rows(auxes, h, diverged | bad))

    def _stage_rows(auxes: tuple, h: Array, frozen: Array) -> Array:
        with_current, w_c = residuals
        rows = []
        for b, (_, meas, out, _) in zip(tab.b, auxes, strict=True):
            # Double where: sqrt's derivative at a zero weight is never taken (h > 0, b > 0 for every tableau here).
            w = jnp.where(frozen, 0.0, jnp.sqrt(h * (b / (2.0 * tab.b_div))))
            rows.append(w * (meas.h - out.target))
            if with_current:
                rows.append(w * jnp.sqrt(w_c) * (meas.current - out.current_ref))
        return jnp.concatenate(rows)

    def sample(xs: tuple, aux: tuple, on: Array, *rows: Array) -> Sample | Array:
        if residuals is not None:
            return rows[0]
        return sample_of(pp, unpack(xs[0][0]), aux, on)

    xs_all = (stages, t_k, h_k)
    carry0 = batched_as((y0, start_peaks(params, static)), params)
    save_every = static.save_every if residuals is None else 1
    (y_end, peaks), traj = scan_steps(step, sample, carry0, xs_all, n_steps, save_every)
    integrals = unravel(y_end)[2]
    metrics = finalize(integrals, peaks, static.duration, n)
    if residuals is None:
        return RolloutResult(metrics, traj, y_end), None
    return RolloutResult(metrics, None, y_end), traj
