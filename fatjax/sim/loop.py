"""The closed loop as both formulations of the rollout see it: the time-only signals, the
registered controller, the vector field on one flat state, the armature currents' decay rate,
the recorded sample of a step and the scan that steps and records (fatjax.sim.reference and
fatjax.sim.fast are built on these)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array
from jax.custom_derivatives import SymbolicZero
from jax.flatten_util import ravel_pytree

from fatjax.controllers import Controller, ControllerInputs, Reference, make_controller
from fatjax.controllers import spec as controller_spec
from fatjax.physics import arm
from fatjax.physics import plant as plant_mod
from fatjax.physics.basis import fourier_basis
from fatjax.physics.plant import PlantParams
from fatjax.physics.trajectory import desired, task_start
from fatjax.sim.metrics import INTEGRALS, initial_peaks, integrands
from fatjax.sim.types import Params, Sample, Static


def reference_signals(params: Params, static: Static, t: Array) -> Reference:
    """Time-only signals at times t: the same for every scenario that shares the task and basis."""
    d = desired(params.trajectory, static.trajectory, t, static.n_links)
    if static.basis_terms:
        z = fourier_basis(t, params.controller.gains.basis_period, static.basis_terms)
    else:  # a controller without a Fourier basis: z is empty
        z = jnp.zeros(jnp.shape(t) + (0,), jnp.result_type(t, float))
    return Reference(t, d, z)


def controller_of(static: Static) -> Controller:
    """The (init, step) pair of the static's registered controller. Static.options must name
    exactly the controller's static keys (ControllerDef.options): `build` sets them; a Static
    made by hand for another controller than the default must set them too."""
    want = set(controller_spec(static.controller).options)
    if set(dict(static.options)) != want:
        raise ValueError(
            f"Static.options: {static.controller} takes {sorted(want)}, got {sorted(dict(static.options))} "
            "(build(config) sets them; the defaults are the proposed controller's)"
        )
    return make_controller(static.controller, static.n_links, dict(static.options))


def reference_at(params: Params, static: Static, t: Array) -> Reference:
    """reference_signals at one time t (s, a scalar)."""
    t = jnp.asarray(t, params.plant.arm.link_lengths.dtype)
    return select(reference_signals(params, static, jnp.reshape(t, (1,))), 0)


def select(ref: Reference, sl: slice | int) -> Reference:
    """The References at index or slice `sl` of a time series of them (leading time axis)."""
    return jax.tree_util.tree_map(lambda a: a[sl], ref)


N_INTEGRANDS = len(INTEGRALS)  # entries of metrics.integrands


@jax.custom_batching.custom_vmap
def _batched_as_dispatch(tree: Any, witness: Any) -> Any:
    return tree


@_batched_as_dispatch.def_vmap
def _batched_as_rule(axis_size: int, in_batched: list[Any], tree: Any, witness: Any) -> tuple[Any, Any]:
    tree_b, witness_b = in_batched
    if not any(jax.tree_util.tree_leaves(witness_b)):
        return tree, tree_b
    out = jax.tree_util.tree_map(lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)), tree, tree_b)
    return out, jax.tree_util.tree_map(lambda _: True, tree_b)


@jax.custom_jvp
def batched_as(tree: Any, witness: Any) -> Any:
    """`tree` unchanged, but under jax.vmap batched wherever any leaf of `witness` is, and under
    differentiation with a tangent (zero where it has none) wherever `witness` (or `tree`) has one.

    Why: lax.scan's batching rule finds the carry leaves a vmap batches by a fixpoint, batching the
    loop body once more each time it finds another; its linearisation (jax.grad, jax.linearize) finds
    the carry leaves with a nonzero tangent the same way. A closed loop's state starts equal across
    the scenarios of a batch (unbatched), and independent of the gains being tuned (a symbolic zero
    tangent), and is both after one step, so a vmapped rollout's body was batched twice (half of the
    tuning loss's forward tracing) and its gradient's body linearised twice (12% of the rolled gradient's
    tracing, 0.9-1.3 s of the tuning job's setup: docs/performance.md). A carry that
    starts batched and with a tangent (`batched_as(carry0, params)`) is batched once and linearised
    once, into the same programs. Values and derivatives are those of the identity in `tree` (the
    instantiated tangents are zeros)."""
    return _batched_as_dispatch(tree, witness)


def _is_zero(t: Any) -> bool:
    return isinstance(t, SymbolicZero)


def _anchored(t: Any, like: Any, anchor: Array) -> Any:
    """A zero tangent for `like` where t is a symbolic zero of a float leaf, t itself otherwise. The zero is
    a select, with a constant false mask, of the witness's tangent (`anchor`, 0-d): a linear function of
    it, which linearisation keeps as a tangent (a constant zeros array it drops as a symbolic zero), whose
    transpose sends the witness a zero cotangent whatever the carry's (not 0 x ct: NaN for a NaN ct)."""
    if not (_is_zero(t) and jnp.issubdtype(jnp.result_type(like), jnp.inexact)):
        return t
    shape, dtype = jnp.shape(like), jnp.result_type(like)
    return jax.lax.select(jnp.zeros(shape, bool), jnp.broadcast_to(anchor.astype(dtype), shape), jnp.zeros(shape, dtype))


@functools.partial(batched_as.defjvp, symbolic_zeros=True)
def _batched_as_jvp(primals: tuple[Any, Any], tangents: tuple[Any, Any]) -> tuple[Any, Any]:
    (tree, witness), (d_tree, d_witness) = primals, tangents
    out = batched_as(tree, witness)
    # any live float tangent anchors the zeros (the witness's, or the tree's own where only it has one)
    live = [t for t in jax.tree_util.tree_leaves((d_witness, d_tree), is_leaf=_is_zero)
            if not _is_zero(t) and jnp.issubdtype(jnp.result_type(t), jnp.inexact)]
    if not live:
        return out, d_tree
    anchor = jnp.sum(jnp.real(live[0]))  # real: a complex tangent anchors a real leaf without a cast warning
    return out, jax.tree_util.tree_map(lambda t, like: _anchored(t, like, anchor), d_tree, tree, is_leaf=_is_zero)


def scan_steps(step: Callable, sample: Callable, carry0: Any, xs: Any, n_steps: int, save_every: int) -> tuple[Any, Sample | None]:
    """Run `step` n_steps times (xs: per-step inputs with a leading n_steps axis, or None),
    recording `sample` at every save_every-th step (0: none); a remainder of fewer than
    save_every steps at the end runs unrecorded."""

    def quiet(c: Any, x: Any) -> tuple[Any, None]:
        return step(c, x)[0], None

    def take(a0: int, a1: int) -> Any:
        return None if xs is None else jax.tree_util.tree_map(lambda a: a[a0:a1], xs)

    if save_every <= 0:
        carry, _ = jax.lax.scan(quiet, carry0, xs, length=n_steps)
        return carry, None
    se = save_every
    n_blocks = n_steps // se
    carry, traj = carry0, None
    if n_blocks:
        main = take(0, n_blocks * se)
        blocks = None if main is None else jax.tree_util.tree_map(lambda a: a.reshape((n_blocks, se) + a.shape[1:]), main)

        def block(c: Any, bxs: Any) -> tuple[Any, Sample]:
            first = None if bxs is None else jax.tree_util.tree_map(lambda a: a[0], bxs)
            rest = None if bxs is None else jax.tree_util.tree_map(lambda a: a[1:], bxs)
            c, (aux, *extra) = step(c, first)
            if se > 1:
                c, _ = jax.lax.scan(quiet, c, rest, length=se - 1)
            return c, sample(first, aux, *extra)

        carry, traj = jax.lax.scan(block, carry, blocks, length=n_blocks)
    if n_steps - n_blocks * se:
        carry, _ = jax.lax.scan(quiet, carry, take(n_blocks * se, n_steps), length=n_steps - n_blocks * se)
    return carry, traj


def sample_of(pp: PlantParams, r0: Reference, aux: tuple, on: Array) -> Sample:
    """The recorded instant of a step start from the first stage's aux = (plant state, measurement,
    control output, h'') and the step's payload flag (both formulations record through this)."""
    x, meas, out, hdd = aux
    return Sample(
        r0.t, x.q, x.qd, x.current, meas.h, meas.hd, meas.force, r0.desired.pos, out.target, out.reference,
        out.current_ref, out.voltage, out.xi_hat, plant_mod.lumped_uncertainty(pp, x, hdd), out.f_hat, on & (pp.payload.mass > 0),
    )


def start_peaks(params: Params, static: Static) -> Array:
    """The (5,) peaks a rollout starts from: fatjax.sim.metrics.initial_peaks, with the run flagged as
    diverged at t = 0 when its start is out of the arm's reach (initial_state clamped it: a clipped
    run's numbers are never reported as a run's)."""
    dtype = params.plant.arm.link_lengths.dtype
    ok = plant_mod.start_reachable(params.plant, task_start(params.trajectory, static.n_links))
    return initial_peaks(dtype).at[3].set(jnp.where(ok, 0.0, 1.0)).at[4].set(jnp.where(ok, jnp.inf, 0.0))  # Peaks' diverged, divergence_time


def closed_loop(params: Params, static: Static) -> tuple[Array, Callable[[Array, Reference, Array], tuple[Array, tuple]], Callable]:
    """The closed-loop vector field on one flat state y = (plant, controller, integrals).

    Returns (y0, field, unravel): y0 the initial state; field(y, ref, payload_on) ->
    (y', aux) with ref the Reference at the evaluation time (reference_signals) and aux
    = (plant state, measurement, control output, h''); unravel(y) -> (PlantState,
    controller state, (6,) integrals). The reference rollout integrates exactly this
    field, and so do the peers of `fatjax bench` (fatjax.studies.peers: diffrax, scipy).
    """
    ctrl = controller_of(static)
    pp, cp = params.plant, params.controller
    dtype = pp.arm.link_lengths.dtype
    x0 = plant_mod.initial_state(pp, task_start(params.trajectory, static.n_links))
    c0 = ctrl.init(cp, ControllerInputs(plant_mod.measure(pp, x0), reference_at(params, static, 0.0)))
    y0, unravel = ravel_pytree((x0, c0, jnp.zeros(N_INTEGRANDS, dtype)))

    def field(y: Array, ref: Reference, on: Array) -> tuple[Array, tuple]:
        x, cs, _ = unravel(y)
        tr = arm.link_trig(x.q)  # once for measure and derivative
        meas = plant_mod.measure(pp, x, tr)
        cs_dot, out = ctrl.step(cp, cs, ControllerInputs(meas, ref))
        x_dot, hdd = plant_mod.derivative(pp, x, out.voltage, on, meas, tr)
        dy = ravel_pytree((x_dot, cs_dot, integrands(meas, out, ref.desired.pos)))[0]
        return dy, (x, meas, out, hdd)

    return y0, field, unravel


def current_decay(params: Params) -> Array:
    """(R + Kc) / L, (n,) 1/s: the decay rate of the armature currents under the controller's
    current loop (every registered controller's voltage carries -Kc I; a controller without a
    Kc gain leaves the motor's own R / L). The exponential schemes integrate it exactly."""
    m = params.plant.motor
    kc = getattr(params.controller.gains, "Kc", 0.0)
    return (m.resistance + kc) / m.inductance
