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
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.custom_derivatives import SymbolicZero
from jax.flatten_util import ravel_pytree

from fatjax.controllers import Controller, ControllerInputs, ControllerParams, LinearForm, Measurement, Reference, make_controller
from fatjax.controllers import spec as controller_spec
from fatjax.physics import plant as plant_mod
from fatjax.physics.basis import fourier_basis
from fatjax.physics.plant import PlantParams
from fatjax.physics.trajectory import Desired, TrajectoryParams, desired, task_start
from fatjax.sim.grid import TimeGrid
from fatjax.sim.integrator import INTEGRATORS, TABLEAUS, exp_coefficients
from fatjax.sim.metrics import (
    INTEGRALS,
    Metrics,
    finalize,
    initial_peaks,
    integrand_values,
    integrands,
    peak_inputs,
    update_peaks,
)
from fatjax.util.lanes import Lanes, as_array, as_arrays, lane_max_abs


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
    non-finite state) counts as divergence.
    """

    n_links: int = 2
    controller: str = "proposed"
    options: tuple[tuple[str, Any], ...] = (("basis_terms", 11), ("reference", "filtered"))
    trajectory: str = "circle"
    integrator: str = "rk4"
    grid: TimeGrid = TimeGrid()
    save_every: int = 0
    divergence_threshold: float = 1e6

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
    return _select(reference_signals(params, static, jnp.reshape(t, (1,))), 0)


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
        parts = [row[o : o + s].reshape(sh) for o, s, sh in zip(offsets, sizes, shapes, strict=True)]
        return jax.tree_util.tree_unflatten(treedef, parts)

    return jnp.concatenate(cols, axis=1), unpack


N_INTEGRANDS = len(INTEGRALS)  # entries of metrics.integrands


def _scan_steps(step: Callable, sample: Callable, carry0: Any, xs: Any, n_steps: int, save_every: int) -> tuple[Any, Sample | None]:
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


def _sample(pp: PlantParams, r0: Reference, aux: tuple, on: Array) -> Sample:
    """The recorded instant of a step start from the first stage's aux = (plant state, measurement,
    control output, h'') and the step's payload flag (both formulations record through this)."""
    x, meas, out, hdd = aux
    return Sample(
        r0.t, x.q, x.qd, x.current, meas.h, meas.hd, meas.force, r0.desired.pos, out.target, out.reference,
        out.current_ref, out.voltage, out.xi_hat, plant_mod.lumped_uncertainty(pp, x, hdd), out.f_hat, on & (pp.payload.mass > 0),
    )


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
        meas = plant_mod.measure(pp, x)
        cs_dot, out = ctrl.step(cp, cs, ControllerInputs(meas, ref))
        x_dot, hdd = plant_mod.derivative(pp, x, out.voltage, on, meas)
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


def _rollout_reference(params: Params, static: Static) -> RolloutResult:
    """The straightforward rollout: one flat state (plant, controller, integrals) through the
    generic integrator and the controller's step. Kept as the reference of the fast path
    (tests/test_performance_guards.py) and for integrators without a tableau."""
    if static.integrator not in INTEGRATORS:
        raise ValueError(f"simulation.integrator: unknown {static.integrator!r}; expected one of {tuple(INTEGRATORS)}")
    integrate = INTEGRATORS[static.integrator]
    grid, n_steps, n = static.grid, static.n_steps, static.n_links
    pp = params.plant
    dtype = pp.arm.link_lengths.dtype
    # The armature currents (entries 2n..3n of the flat state) for an exponential scheme.
    stiff = (slice(2 * n, 3 * n), current_decay(params)) if TABLEAUS[static.integrator].exponential else None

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
        y_new, aux = integrate(field, y_in, ((r0, on), (rh, on), (r1, on)), h, stiff)
        plant_part = y_new[:n_plant]
        bad = ~jnp.all(jnp.isfinite(y_new)) | (jnp.max(jnp.abs(plant_part)) > static.divergence_threshold)
        y_next = jnp.where(diverged | bad, y, y_new)
        _, meas, out, _ = aux
        peaks = update_peaks(peaks, t, *peak_inputs(meas, out), bad)
        return (y_next, peaks), (aux, on)

    def sample(xs: tuple, aux: tuple, on: Array) -> Sample:
        return _sample(pp, unpack(xs[0][0]), aux, on)

    xs_all = (stages, t_k, h_k)
    carry0 = (y0, initial_peaks(dtype))
    (y_end, peaks), traj = _scan_steps(step, sample, carry0, xs_all, n_steps, static.save_every)
    integrals = unravel(y_end)[2]
    return RolloutResult(finalize(integrals, peaks, static.duration, n), traj, y_end)



def _linear_form(static: Static) -> LinearForm:
    return controller_spec(static.controller).linear_form(static.n_links, dict(static.options))


def _combine(terms: list[tuple[float, Array]]) -> Array | None:
    """sum of coef * x over the terms with coef != 0, left to right; None if there are none."""
    acc = None
    for coef, x in terms:
        if coef == 0.0 or x is None:
            continue
        term = x if coef == 1.0 else coef * x
        acc = term if acc is None else acc + term
    return acc


def _chunks(scalars: list[Array], size: int = 8) -> tuple[Array, ...]:
    """0-d arrays stacked into vectors of at most `size` (XLA:CPU leaves a concatenate of more
    than 8 operands unfused, each operand a kernel of its own, and flattens nested ones)."""
    return tuple(jnp.stack(scalars[i : i + size]) for i in range(0, len(scalars), size))


def _scalars(tree: Any) -> list[Array]:
    """The 0-d entries of every leaf of `tree` (Lanes count as their lanes), in ravel_pytree order."""
    out: list[Array] = []
    for leaf in jax.tree_util.tree_leaves(tree):
        leaf = jnp.ravel(leaf)
        out.extend(leaf[i] for i in range(leaf.shape[0]))
    return out


def _barrier(tree: Any) -> Any:
    """The tree's values through one optimization barrier, in stacks of at most 8."""
    leaves, treedef = jax.tree_util.tree_flatten(tree, is_leaf=lambda a: isinstance(a, Lanes))
    scalars = _scalars(leaves)
    stacked = jax.lax.optimization_barrier(_chunks(scalars))
    flat = _scalars(stacked)
    out, i = [], 0
    for leaf in leaves:
        size = len(_scalars(leaf))
        part = flat[i : i + size]
        i += size
        out.append(Lanes(part) if isinstance(leaf, Lanes) else jnp.stack(part).reshape(jnp.shape(leaf)) if jnp.ndim(leaf) else part[0])
    return jax.tree_util.tree_unflatten(treedef, out)


def _once(flag: Array, dtype: Any) -> Array:
    """`flag` (one bool per scenario), routed through a reduction so that it is computed once.

    XLA's fusion duplicates cheap elementwise producers into each consumer, element by
    element; it does not duplicate a reduction. Under vmap the step's final selects
    (every state entry and weight: where(keep, old, new)) otherwise recomputed the whole
    finiteness test per entry, a quarter of a B = 1024 step (measured with perf);
    with one scenario it costs nothing.
    """
    return jnp.max(jnp.stack([flag.astype(dtype), jnp.zeros((), dtype)])) > 0.5


def _all_finite(xs: list[Array]) -> Array:
    acc = jnp.isfinite(xs[0])
    for x in xs[1:]:
        acc = acc & jnp.isfinite(x)
    return acc


def _rollout_fast(params: Params, static: Static) -> RolloutResult:
    """The rollout of _rollout_reference, organised for speed; equal to it up to rounding.

    Both controllers' weights Wt (R, K) obey Wt' = drive Z^T - decay * Wt, linear in Wt,
    so within one RK step every stage's weights are alpha_s * Wt + sum_x C_s[x] Z_x^T over
    the three stage times x (alpha_s, C_s[x]: (R,) vectors), and the estimates the law
    needs are est_s = alpha_s * (Wt Z_x) + sum_y C_s[y] (Z_y . Z_x). So a step touches the
    weights once: it writes Wt_new and its products with the next step's three Z
    (carried as `proj`, (R, 3)); the stages run on the small state only (plant,
    impedance / reference model, integrals), as scalar code (fatjax.util.lanes).

    XLA:CPU specifics that shape the code (measured, see fatjax.studies.bench):
    - it runs a loop body's kernels one after another in the calling thread (cheap) only
      when every buffer they touch is small (512 bytes by default); otherwise it schedules
      them as a task graph over its thread pool, about a microsecond per kernel. So the
      body touches no large buffer: the time-only signals (basis, h_d) are evaluated in
      the body from the step index (under vmap they stay unbatched, shared by the batch),
      the weights are carried in row blocks of at most 64 numbers, and the small state in
      vectors of at most 8, and no per-step input array is scanned over;
    - a concatenate of more than 8 operands is not fused, so vectors are built in 8s.

    An exponential tableau (etd4, lawson4) replaces the currents' (scalars 2n..3n of the small
    state) stage and step combinations by its exact-decay ones (fatjax.sim.integrator.exp_coefficients),
    as the reference formulation does on the flat state; the weights keep the classic coefficients.

    Divergence: as in the reference, except that non-finite weights are detected through
    proj (a non-finite Wt_new makes Wt_new Z non-finite; the converse needs |Wt Z| > 1e308).
    """
    tab = TABLEAUS[static.integrator]
    form = _linear_form(static)
    grid, n_steps, n = static.grid, static.n_steps, static.n_links
    pp, cp = params.plant, params.controller
    dtype = pp.arm.link_lengths.dtype

    def signals(k: Array) -> tuple[Reference, Array, Array]:
        """Reference at the stage times of steps k and k + 1 (t_k, t_k + h_k/2, t_(k+1),
        t_(k+1) + h_(k+1)/2, t_(k+2)), the regressor Z there, (5, K), and h_k (s)."""
        kk = k + jnp.arange(3)
        tk, hk = grid.times(kk).astype(dtype), grid.steps(kk).astype(dtype)
        t5 = jnp.stack([tk[0], tk[0] + 0.5 * hk[0], tk[1], tk[1] + 0.5 * hk[1], tk[2]])
        ref = reference_signals(params, static, t5)
        return ref, form.regressor(ref.z), hk[0]

    # The initial state of the closed loop, as the straightforward formulation starts it.
    y0_flat, _, unravel0 = closed_loop(params, static)
    x0, c0, integrals0 = unravel0(y0_flat)
    _, zz5_0, _ = signals(jnp.asarray(0))
    low_c0, wt0_full = form.split(c0)
    tree0 = (x0, low_c0, integrals0)
    leaves0, treedef = jax.tree_util.tree_flatten(tree0)
    leaf_sizes = [leaf.size for leaf in leaves0]
    n_r, n_plant = wt0_full.shape[0], 3 * n
    n_k = wt0_full.shape[1]
    # Row blocks of the weights, each at most 64 numbers (see the docstring).
    rows_per = max(1, min(8, 64 // n_k))
    blocks = [(r, min(r + rows_per, n_r)) for r in range(0, n_r, rows_per)]
    wt0 = tuple(wt0_full[a:b] for a, b in blocks)
    proj0 = jnp.sum(wt0_full[:, None, :] * zz5_0[None, 0:3, :], axis=-1)  # (R, 3)
    low0 = _chunks(_scalars(tree0))
    # Two links: every (n,) vector of a stage as Lanes (0-d arrays), which XLA:CPU fuses into
    # a few kernels per stage (fatjax.util.lanes). Other n: plain arrays (same code).
    lanes = n == 2
    decay = Lanes(_scalars(form.decay(cp)))  # (R,) 1/s
    rate_i = current_decay(params)  # (n,) 1/s
    rate_l = _scalars(rate_i)

    def tree_of(scalars: list[Array]) -> Any:
        out, i = [], 0
        for leaf, size in zip(leaves0, leaf_sizes, strict=True):
            part = scalars[i : i + size]
            i += size
            out.append(Lanes(part) if lanes and leaf.ndim == 1 else jnp.stack(part).reshape(leaf.shape) if leaf.ndim else part[0])
        return jax.tree_util.tree_unflatten(treedef, out)

    def wrap(a: Array) -> Array:
        return Lanes.of(a) if lanes and not isinstance(a, Lanes) else a

    def field(low: list[Array], est: Lanes, ref: Reference, on: Array, first: bool) -> tuple[list[Array], list[Array], list[Array], tuple]:
        """One stage from the small state's scalars: (low' scalars, drive (R,), extras, aux)."""
        x, cl, _ = tree_of(low)
        meas = Measurement(*(wrap(v) for v in plant_mod.measure(pp, x)))
        meas = _barrier(meas)
        ref = Reference(ref.t, Desired(*(wrap(v) for v in ref.desired)), None)
        cl_dot, drive, out = form.law(cp, cl, est if lanes else as_array(est), ControllerInputs(meas, ref))
        out, drive = _barrier((out, drive))
        x_dot, hdd = plant_mod.derivative(pp, x, out.voltage, on, meas)
        k_low = _scalars((x_dot, cl_dot, Lanes(integrand_values(meas, out, ref.desired.pos))))
        extras = list(peak_inputs(meas, out)) if first else []
        return k_low, _scalars(drive), extras, (x, meas, out, hdd)

    def stack8(scalars: list[Array]) -> Array:
        """(m,) from 0-d arrays, in stacks of at most 8 (one fused kernel each)."""
        parts = _chunks(scalars)
        return parts[0] if len(parts) == 1 else jnp.concatenate(parts)

    def rechunk(scalars: list[Array]) -> tuple[Array, ...]:
        return _chunks(scalars)

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def step(carry: tuple, _: None) -> tuple[tuple, tuple]:
        k, low, wt, proj, peaks = carry
        ref5, zz5, dt = signals(k)
        zs, zs_next = zz5[0:3], zz5[2:5]
        gram = jnp.sum(zs[:, None, :] * zs[None, :, :], axis=-1)  # (3, 3): Z_x . Z_y
        refs = [_select(ref5, i) for i in range(3)]
        on = plant_mod.payload_on(pp.payload, refs[0].t, dt)
        diverged = peaks[3] > 0
        # Double where: once diverged, step from the (finite) initial state so that
        # neither values nor gradients of the discarded branch can be NaN.
        low_in = tuple(jnp.where(diverged, a, b) for a, b in zip(low0, low, strict=True))
        wt_in = tuple(jnp.where(diverged, w0, w) for w0, w in zip(wt0, wt, strict=True))
        proj_in = jnp.where(diverged, 0.0, proj)
        decay_v = as_array(decay)
        # The currents' exactly integrated decay (exponential schemes): scalars 2n..3n of the small state.
        cur = range(2 * n, 3 * n)
        ec = None
        if tab.exponential:
            ec = exp_coefficients(tab, -rate_i * dt)
            y_cur = [_scalars(low_in)[i] for i in cur]
        cur_n: list[list[Array]] = []  # per stage: N_i = I_i' + rate_i I_i, the non-stiff remainder

        # Between stages everything travels as vectors of at most 8 (the small state in
        # chunks, alpha / C / est / drive as (R,) arrays): XLA:CPU then keeps each stage's
        # scalar code in a few fused kernels.
        k_low: list[tuple[Array, ...]] = []
        k_alpha: list[Array] = []
        k_c: list[dict[int, Array]] = []
        aux = extras = None
        for s, node in enumerate(tab.node):
            coefs = tab.a[s]  # multiples of dt (Python floats: zero terms are skipped statically)
            low_s = low_in
            for cf, kl in zip(coefs, k_low, strict=True):
                if cf != 0.0:
                    low_s = tuple(a + (cf * dt) * b for a, b in zip(low_s, kl, strict=True))
            da = _combine(list(zip(coefs, k_alpha, strict=True)))
            alpha = None if da is None else 1.0 + dt * da
            c_s = {x: _combine([(cf, kc.get(x)) for cf, kc in zip(coefs, k_c, strict=True)]) for x in range(3)}
            c_s = {x: dt * v for x, v in c_s.items() if v is not None}
            est = proj_in[:, node] if alpha is None else alpha * proj_in[:, node]
            for x, cx in c_s.items():
                est = est + cx * gram[x, node]
            low_sc = _scalars(low_s)
            if ec is not None:
                for i, idx in enumerate(cur):
                    v = ec.e_stage[s][i] * y_cur[i]
                    for j, cf in enumerate(ec.a[s]):
                        if cf is not None:
                            v = v + dt * cf[i] * cur_n[j][i]
                    low_sc[idx] = v
            kl, drive, ex, stage_aux = field(low_sc, Lanes(_scalars(est)), refs[node], on, s == 0)
            if ec is not None:
                cur_n.append([kl[idx] + rate_l[i] * low_sc[idx] for i, idx in enumerate(cur)])
            if s == 0:
                aux, extras = stage_aux, stack8(ex)
            k_low.append(rechunk(kl))
            drive = stack8(drive)
            k_alpha.append(-decay_v if alpha is None else -decay_v * alpha)
            kc = {x: -decay_v * cx for x, cx in c_s.items()}
            kc[node] = drive if node not in kc else kc[node] + drive
            k_c.append(kc)

        h = dt * (1.0 / tab.b_div)
        acc = None
        for b, kl in zip(tab.b, k_low, strict=True):
            term = kl if b == 1.0 else tuple(b * v for v in kl)
            acc = term if acc is None else tuple(u + v for u, v in zip(acc, term, strict=True))
        low_new = tuple(a + h * v for a, v in zip(low_in, acc, strict=True))
        if ec is not None:
            low_sc = _scalars(low_new)
            for i, idx in enumerate(cur):
                v = ec.e_step[i] * y_cur[i]
                for j, bj in enumerate(ec.b):
                    v = v + dt * bj[i] * cur_n[j][i]
                low_sc[idx] = v
            low_new = _chunks(low_sc)
        alpha_new = 1.0 + h * _combine(list(zip(tab.b, k_alpha, strict=True)))
        c_new = {}
        for x in range(3):
            cx = _combine([(b, kc.get(x)) for b, kc in zip(tab.b, k_c, strict=True)])
            if cx is not None:
                c_new[x] = h * cx
        wt_new, proj_new = [], []
        for (a, b), w in zip(blocks, wt_in, strict=True):
            wn = alpha_new[a:b, None] * w
            for x, cx in c_new.items():
                wn = wn + cx[a:b, None] * zs[x][None, :]
            wt_new.append(wn)
            proj_new.append(jnp.sum(wn[:, None, :] * zs_next[None, :, :], axis=-1))  # (rows, 3), next step
        proj_new = jnp.concatenate(proj_new, axis=0)

        low_sc = _scalars(low_new)
        finite = _all_finite(low_sc) & _all_finite([proj_new[r, x] for r in range(n_r) for x in range(3)])
        plant_max = lane_max_abs(Lanes(low_sc[:n_plant]))
        bad = ~finite | (plant_max > static.divergence_threshold)
        bad = _once(bad, dtype)
        keep = _once(diverged | bad, dtype)
        low_next = tuple(jnp.where(keep, a, b) for a, b in zip(low, low_new, strict=True))
        wt_next = tuple(jnp.where(keep, w, wn) for w, wn in zip(wt, wt_new, strict=True))
        proj_next = jnp.where(keep, 0.0, proj_new)  # unused once diverged (the step restarts from y0)
        peaks = update_peaks(peaks, refs[0].t, extras[0], extras[1], extras[2], bad)
        return (k + 1, low_next, wt_next, proj_next, peaks), (as_arrays(aux), on, refs[0])

    def sample(_: None, aux: tuple, on: Array, r0: Reference) -> Sample:
        return _sample(pp, r0, aux, on)

    carry0 = (jnp.asarray(0), low0, wt0, proj0, initial_peaks(dtype))
    (_, low_end, wt_end, _, peaks), traj = _scan_steps(step, sample, carry0, None, n_steps, static.save_every)
    x_end, cl_end, integrals = as_arrays(tree_of(_scalars(low_end)))
    y_end = ravel_pytree((x_end, form.join(cl_end, jnp.concatenate(wt_end, axis=0)), integrals))[0]
    return RolloutResult(finalize(integrals, peaks, static.duration, n), traj, y_end)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _rollout_fast_primal(params: Params, static: Static) -> RolloutResult:
    return _rollout_fast(params, static)


def _rollout_fast_jvp(static: Static, primals: tuple[Params], tangents: tuple[Params]) -> tuple[RolloutResult, RolloutResult]:
    # Derivatives (jvp, jacfwd, and grad / vjp through the linearised jvp) come from the
    # straightforward formulation: its checkpointed scan differentiates into far fewer,
    # larger kernels than the scalar code of the fast path (measured by fatjax.studies.bench).
    # Only the leaves with a nonzero tangent are differentiated: instantiating the symbolic
    # zeros of the other leaves (custom_jvp's default) made jax.grad w.r.t. one gain 1.4x
    # slower than differentiating the reference formulation directly.
    (params,), (tangent,) = primals, tangents
    leaves, treedef = jax.tree_util.tree_flatten(params)
    t_leaves = jax.tree_util.tree_leaves(tangent, is_leaf=lambda x: isinstance(x, SymbolicZero))
    live = [i for i, t in enumerate(t_leaves) if not isinstance(t, SymbolicZero)]

    def of_live(*xs: Array) -> RolloutResult:
        full = list(leaves)
        for i, x in zip(live, xs, strict=True):
            full[i] = x
        return _rollout_reference(jax.tree_util.tree_unflatten(treedef, full), static)

    primal_out, tangent_out = jax.jvp(of_live, tuple(leaves[i] for i in live), tuple(t_leaves[i] for i in live))
    # Integer / boolean outputs (the divergence flag) take float0 tangents.
    return primal_out, tangent_out


_rollout_fast_primal.defjvp(_rollout_fast_jvp, symbolic_zeros=True)


def _rollout(params: Params, static: Static) -> RolloutResult:
    if static.integrator not in INTEGRATORS:
        raise ValueError(f"simulation.integrator: unknown {static.integrator!r}; expected one of {tuple(INTEGRATORS)}")
    if static.integrator in TABLEAUS and controller_spec(static.controller).linear_form is not None:
        return _rollout_fast_primal(params, static)
    return _rollout_reference(params, static)


rollout = jax.jit(_rollout, static_argnames="static")
rollout.__doc__ = """Simulate one scenario: `rollout(params: Params, static: Static) -> RolloutResult`.

Pure and differentiable in every leaf of `params` (reverse mode checkpoints each
step, so memory is one flat state per step). Divergence never raises: the state
freezes at the last finite value, `metrics.diverged` is True and
`metrics.divergence_time` gives the time (s); other metrics stay finite.

Values come from the fast formulation (_rollout_fast); derivatives (jax.grad, jvp,
jacfwd) from the straightforward one (rollout_reference), which agrees with it to
rounding (a test checks 1e-12) and differentiates more cheaply. Under differentiation
the values returned alongside the derivatives (jax.value_and_grad, jax.jvp) are the
straightforward formulation's too, so they can differ from a plain call in the last
bits.
"""

rollout_reference = jax.jit(_rollout_reference, static_argnames="static")
rollout_reference.__doc__ = """`rollout` by the straightforward formulation (flat state, generic integrator, the
controller's step): slower; equal to `rollout` up to rounding (a test checks 1e-12)."""
