"""The differentiable closed-loop rollout: plant + controller + metrics, RK4 in one lax.scan.

    result = rollout(params, static)

`params` (a Params pytree, every leaf an array) carries everything gradients or vmap
may reach; `static` (a frozen, hashable Static) carries the structure. `rollout` is
the single jit boundary; vmap it at the outermost level for batches:

    batched = jax.vmap(lambda p: rollout(p, static))
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.flatten_util import ravel_pytree

from fatjax import plant as plant_mod
from fatjax.basis import fourier_basis
from fatjax.controllers import ControllerInputs, ControllerParams, Reference, make_controller
from fatjax.integrator import INTEGRATORS
from fatjax.metrics import Metrics, finalize, initial_peaks, integrands, update_peaks
from fatjax.plant import PlantParams, PlantState
from fatjax.trajectory import TrajectoryParams, desired


@dataclasses.dataclass(frozen=True)
class Static:
    """Static structure: changing any field recompiles.

    n_links; controller ("proposed" | "standard"); reference (proposed reading,
    "filtered" | "exact"); basis_terms (beta); trajectory kind; integrator ("rk4" | "euler");
    dt (s); n_steps; save_every: record a trajectory sample every this many steps
    (0: none, the cheapest for optimisation); divergence_threshold: a plant state entry
    beyond it (or any non-finite state) counts as divergence.
    """

    n_links: int = 2
    controller: str = "proposed"
    reference: str = "filtered"
    basis_terms: int = 11
    trajectory: str = "circle"
    integrator: str = "rk4"
    dt: float = 1e-4
    n_steps: int = 20000
    save_every: int = 0
    divergence_threshold: float = 1e6

    @property
    def duration(self) -> float:
        return self.dt * self.n_steps


class Params(NamedTuple):
    """All numeric inputs of a rollout: the true plant, the controller's side, the task."""

    plant: PlantParams
    controller: ControllerParams
    trajectory: TrajectoryParams


class Sample(NamedTuple):
    """One recorded instant (arrays gain a leading time axis in a trajectory)."""

    t: Array
    q: Array
    qd: Array
    current: Array
    h: Array
    hd: Array
    force: Array
    h_desired: Array
    h_target: Array
    h_reference: Array
    current_ref: Array
    voltage: Array
    xi_hat: Array
    xi_true: Array
    f_hat: Array
    payload_on: Array


class RolloutResult(NamedTuple):
    """metrics: Metrics of scalars; trajectory: Sample with leading axis n_steps // save_every
    (None when save_every = 0); final_state: the flat state vector at T."""

    metrics: Metrics
    trajectory: Sample | None
    final_state: Array


def reference_signals(params: Params, static: Static, t: Array) -> Reference:
    """Time-only signals at times t: the same for every scenario that shares the task and basis."""
    d = desired(params.trajectory, static.trajectory, t)
    z = fourier_basis(t, params.controller.gains.basis_period, static.basis_terms)
    return Reference(t, d, z)


def _select(ref: Reference, sl: slice | int) -> Reference:
    return jax.tree_util.tree_map(lambda a: a[sl], ref)


def _pack(ref: Reference) -> tuple[Array, Callable[[Array], Reference]]:
    """Stack a time series of References into one (T, F) array; returns it and a per-row unpacker."""
    leaves, treedef = jax.tree_util.tree_flatten(ref)
    cols = [leaf.reshape(leaf.shape[0], -1) for leaf in leaves]
    sizes = [c.shape[1] for c in cols]
    shapes = [leaf.shape[1:] for leaf in leaves]
    offsets = [sum(sizes[:i]) for i in range(len(sizes))]

    def unpack(row: Array) -> Reference:
        parts = [row[o : o + s].reshape(sh) for o, s, sh in zip(offsets, sizes, shapes)]
        return jax.tree_util.tree_unflatten(treedef, parts)

    return jnp.concatenate(cols, axis=1), unpack


def _rollout(params: Params, static: Static) -> RolloutResult:
    if static.integrator not in INTEGRATORS:
        raise ValueError(f"simulation.integrator: unknown {static.integrator!r}; expected one of {tuple(INTEGRATORS)}")
    ctrl = make_controller(static.controller, static.n_links, static.basis_terms, static.reference)
    integrate = INTEGRATORS[static.integrator]
    dt, n_steps, n = static.dt, static.n_steps, static.n_links
    pp, cp = params.plant, params.controller
    dtype = pp.arm.link_lengths.dtype

    # Time-only signals on the half-step grid, computed once, fed to the scan as inputs.
    t_half = jnp.arange(2 * n_steps + 1, dtype=dtype) * (0.5 * dt)
    ref_all = reference_signals(params, static, t_half)
    # One (n_steps, 3, F) array: few scan-input leaves keep XLA's CPU loop cheap (SPEC 7).
    packed, unpack = _pack(ref_all)
    stages = jnp.stack([packed[0:-1:2], packed[1::2], packed[2::2]], axis=1)
    steps = jnp.arange(n_steps)
    k_on, k_off = plant_mod.payload_steps(pp.payload, dt)

    x0 = plant_mod.initial_state(pp, params.trajectory.start)
    ref0 = _select(ref_all, 0)
    c0 = ctrl.init(cp, ControllerInputs(plant_mod.measure(pp, x0), ref0))
    y0, unravel = ravel_pytree((x0, c0, jnp.zeros(6, dtype)))
    n_plant = 3 * n

    def field(y: Array, stage: tuple[Array, Array]) -> tuple[Array, tuple]:
        ref, on = unpack(stage[0]), stage[1]
        x, cs, _ = unravel(y)
        meas = plant_mod.measure(pp, x)
        cs_dot, out = ctrl.step(cp, cs, ControllerInputs(meas, ref))
        x_dot, hdd = plant_mod.derivative(pp, x, out.voltage, on, meas)
        dy = ravel_pytree((x_dot, cs_dot, integrands(meas, out, ref.desired.pos)))[0]
        return dy, (x, meas, out, hdd)

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def step(carry: tuple[Array, Array], xs: tuple) -> tuple[tuple[Array, Array], tuple]:
        y, peaks = carry
        sig, k = xs
        r0, rh, r1 = sig[0], sig[1], sig[2]
        on = (k >= k_on) & (k < k_off)
        diverged = peaks[3] > 0
        # Double where: once diverged, step from the (finite) initial state so that
        # neither values nor gradients of the discarded branch can be NaN.
        y_in = jnp.where(diverged, y0, y)
        y_new, aux = integrate(field, y_in, ((r0, on), (rh, on), (r1, on)), dt)
        plant_part = y_new[:n_plant]
        bad = ~jnp.all(jnp.isfinite(y_new)) | (jnp.max(jnp.abs(plant_part)) > static.divergence_threshold)
        y_next = jnp.where(diverged | bad, y, y_new)
        _, meas, out, _ = aux
        peaks = update_peaks(peaks, unpack(r0).t, meas, out, bad)
        return (y_next, peaks), (aux, on)

    def sample(xs: tuple, aux: tuple, on: Array) -> Sample:
        x, meas, out, hdd = aux
        r0 = unpack(xs[0][0])
        return Sample(
            r0.t, x.q, x.qd, x.current, meas.h, meas.hd, meas.force, r0.desired.pos, out.target, out.reference,
            out.current_ref, out.voltage, out.xi_hat, plant_mod.lumped_uncertainty(pp, x, hdd), out.f_hat, on & (pp.payload.mass > 0),
        )

    xs_all = (stages, steps)
    carry0 = (y0, initial_peaks(dtype))
    if static.save_every <= 0:
        def quiet(carry: tuple, xs: tuple) -> tuple[tuple, None]:
            return step(carry, xs)[0], None

        (y_end, peaks), _ = jax.lax.scan(quiet, carry0, xs_all)
        traj = None
    else:
        se = static.save_every
        if n_steps % se:
            raise ValueError(f"simulation.save_every: {se} must divide the number of steps {n_steps}")
        blocks = jax.tree_util.tree_map(lambda a: a.reshape((n_steps // se, se) + a.shape[1:]), xs_all)

        def block(carry: tuple, bxs: tuple) -> tuple[tuple, Sample]:
            first = jax.tree_util.tree_map(lambda a: a[0], bxs)
            rest = jax.tree_util.tree_map(lambda a: a[1:], bxs)
            carry, (aux, on) = step(carry, first)
            carry, _ = jax.lax.scan(lambda c, xs: (step(c, xs)[0], None), carry, rest)
            return carry, sample(first, aux, on)

        (y_end, peaks), traj = jax.lax.scan(block, carry0, blocks)
    integrals = unravel(y_end)[2]
    return RolloutResult(finalize(integrals, peaks, static.duration, n), traj, y_end)


rollout = jax.jit(_rollout, static_argnames="static")
rollout.__doc__ = """Simulate one scenario: `rollout(params: Params, static: Static) -> RolloutResult`.

Pure and differentiable in every leaf of `params` (reverse mode checkpoints each
step, so memory is one flat state per step). Divergence never raises: the state
freezes at the last finite value, `metrics.diverged` is True and
`metrics.divergence_time` gives the time (s); other metrics stay finite.
"""
