"""The fast formulation of the rollout: fatjax.sim.reference's rollout organised for speed, equal
to it up to rounding (tests/test_performance_guards.py), for a controller with a LinearForm and
an integrator with a tableau.

Both controllers' weights Wt (R, K) obey Wt' = drive Z^T - decay * Wt, linear in Wt, so within
one RK step every stage's weights are alpha_s * Wt + sum_x C_s[x] Z_x^T over the three stage
times x (alpha_s, C_s[x]: (R,) vectors), and the estimates the law needs are est_s = alpha_s *
(Wt Z_x) + sum_y C_s[y] (Z_y . Z_x). So a step touches the weights once: it writes Wt_new and
its products with the next step's three Z (carried as `proj`, (R, 3)); the stages run on the
small state only (plant, impedance / reference model, integrals), as scalar code
(fatjax.util.lanes, fatjax.sim.scalar).

XLA:CPU specifics that shape the code (measured, see fatjax.studies.bench):
- it runs a loop body's kernels one after another in the calling thread (cheap) only when every
  buffer they touch is small (512 bytes by default); otherwise it schedules them as a task graph
  over its thread pool, about a microsecond per kernel. So the body touches no large buffer: the
  time-only signals (basis, h_d) are evaluated in the body from the step index (under vmap they
  stay unbatched, shared by the batch), the weights are carried in row blocks of at most 64
  numbers, and the small state in vectors of at most 8, and no per-step input array is scanned
  over;
- a concatenate of more than 8 operands is not fused, so vectors are built in 8s.

An exponential tableau (etd4, lawson4) replaces the currents' (scalars 2n..3n of the small state)
stage and step combinations by its exact-decay ones (fatjax.sim.integrator.exp_coefficients), as
the reference formulation does on the flat state; the weights keep the classic coefficients.

Divergence: as in the reference, except that non-finite weights are detected through proj (a
non-finite Wt_new makes Wt_new Z non-finite; the converse needs |Wt Z| > 1e308).

The stages, in the order one step runs them: `_signals` (the time-only signals of the step),
`_stage_input` (a stage's small state and estimates from the earlier stages), `_field` (the
closed loop at that stage), `_push_stage` (the stage's rates kept for the later ones),
`_step_state` and `_step_weights` (the step's combinations), `_guard` (the divergence guard);
`_step` runs them, `_setup` builds the constants they share (`_Fast`) and the initial carry.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.flatten_util import ravel_pytree

from fatjax.controllers import ControllerInputs, LinearForm, Measurement, Reference
from fatjax.controllers import spec as controller_spec
from fatjax.physics import plant as plant_mod
from fatjax.physics.trajectory import Desired
from fatjax.sim.integrator import TABLEAUS, ExpCoefficients, Tableau, exp_coefficients
from fatjax.sim.loop import batched_as, closed_loop, current_decay, reference_signals, sample_of, scan_steps, select, start_peaks
from fatjax.sim.metrics import finalize, integrand_values, peak_inputs, update_peaks
from fatjax.sim.scalar import all_finite, barrier, chunks, combine, once, project, scalars
from fatjax.sim.types import Params, RolloutResult, Sample, Static
from fatjax.util.lanes import Lanes, as_array, as_arrays, lane_max_abs


class _Fast(NamedTuple):
    """What every stage of one rollout reads (built once per trace by `_setup`).

    tab, form: the tableau and the controller's LinearForm; leaves0 / treedef: the small
    state's leaves at t = 0 and its structure (plant state, the controller's low part,
    integrals); lanes: whether (n,) vectors travel as Lanes (two links); blocks: the weights'
    row blocks (start, stop), at most 64 numbers each; n_r: R; decay: (R,) 1/s as Lanes;
    rate_i: (n,) 1/s, the currents' decay (current_decay), rate_l its entries; low0, wt0: the
    initial small state (chunks of at most 8) and weight blocks, where a diverged run restarts.
    """

    params: Params
    static: Static
    tab: Tableau
    form: LinearForm
    leaves0: list[Array]
    treedef: Any
    lanes: bool
    blocks: list[tuple[int, int]]
    n_r: int
    decay: Lanes
    rate_i: Array
    rate_l: list[Array]
    low0: tuple[Array, ...]
    wt0: tuple[Array, ...]


class _Stages(NamedTuple):
    """The rates of a step's stages so far, one entry appended per stage: k_low, the small state's
    (chunks); k_alpha, (R,) d alpha / dt; k_c, {stage time x: (R,) d C[x] / dt}; cur_n, for an
    exponential scheme, the currents' non-stiff remainder N = I' + rate I (0-d entries)."""

    k_low: list[tuple[Array, ...]]
    k_alpha: list[Array]
    k_c: list[dict[int, Array]]
    cur_n: list[list[Array]]


class _Exp(NamedTuple):
    """An exponential scheme's step: its coefficients at -rate dt, the currents at the step's
    start (0-d entries) and their indices in the small state's scalars (2n..3n)."""

    coef: ExpCoefficients
    y: list[Array]
    idx: range


def _signals(params: Params, static: Static, form: LinearForm, k: Array) -> tuple[Reference, Array, Array]:
    """Reference at the stage times of steps k and k + 1 (t_k, t_k + h_k/2, t_(k+1),
    t_(k+1) + h_(k+1)/2, t_(k+2)), the regressor Z there, (5, K), and h_k (s)."""
    grid, dtype = static.grid, params.plant.arm.link_lengths.dtype
    kk = k + jnp.arange(3)
    tk, hk = grid.times(kk).astype(dtype), grid.steps(kk).astype(dtype)
    t5 = jnp.stack([tk[0], tk[0] + 0.5 * hk[0], tk[1], tk[1] + 0.5 * hk[1], tk[2]])
    ref = reference_signals(params, static, t5)
    return ref, form.regressor(ref.z), hk[0]


def _setup(params: Params, static: Static) -> tuple[_Fast, tuple]:
    """The constants of the stages and the initial carry (k = 0, small state, weight blocks,
    proj (R, 3), peaks), from the closed loop's initial state as the reference starts it."""
    form = controller_spec(static.controller).linear_form(static.n_links, dict(static.options))
    y0_flat, _, unravel0 = closed_loop(params, static)
    x0, c0, integrals0 = unravel0(y0_flat)
    _, zz5_0, _ = _signals(params, static, form, jnp.asarray(0))
    low_c0, wt0_full = form.split(c0)
    tree0 = (x0, low_c0, integrals0)
    leaves0, treedef = jax.tree_util.tree_flatten(tree0)
    n_r, n_k = wt0_full.shape
    # Row blocks of the weights, each at most 64 numbers (see the module docstring).
    rows_per = max(1, min(8, 64 // n_k))
    blocks = [(r, min(r + rows_per, n_r)) for r in range(0, n_r, rows_per)]
    wt0 = tuple(wt0_full[a:b] for a, b in blocks)
    proj0 = jnp.sum(wt0_full[:, None, :] * zz5_0[None, 0:3, :], axis=-1)  # (R, 3)
    low0 = chunks(scalars(tree0))
    # Two links: every (n,) vector of a stage as Lanes (0-d arrays), which XLA:CPU fuses into
    # a few kernels per stage (fatjax.util.lanes). Other n: plain arrays (same code).
    lanes = static.n_links == 2
    decay = Lanes(scalars(form.decay(params.controller)))  # (R,) 1/s
    rate_i = current_decay(params)  # (n,) 1/s
    fx = _Fast(params, static, TABLEAUS[static.integrator], form, leaves0, treedef, lanes, blocks, n_r, decay, rate_i, scalars(rate_i), low0, wt0)
    # k stays shared by a batch (the time-only signals depend on it alone); the rest is per scenario.
    return fx, (jnp.asarray(0), *batched_as((low0, wt0, proj0, start_peaks(params, static)), params))


def _tree_of(fx: _Fast, entries: list[Array]) -> Any:
    """The small state's tree (plant state, low controller state, integrals) from its 0-d entries;
    (n,) leaves as Lanes when fx.lanes."""
    out, i = [], 0
    for leaf in fx.leaves0:
        part = entries[i : i + leaf.size]
        i += leaf.size
        out.append(Lanes(part) if fx.lanes and leaf.ndim == 1 else jnp.stack(part).reshape(leaf.shape) if leaf.ndim else part[0])
    return jax.tree_util.tree_unflatten(fx.treedef, out)


def _field(fx: _Fast, low: list[Array], est: Lanes, ref: Reference, on: Array, first: bool) -> tuple[list[Array], list[Array], list[Array], tuple]:
    """One stage from the small state's scalars: (low' scalars, drive (R,), extras, aux); extras
    (the first stage only): the peak inputs of the step start; aux = (plant state, measurement,
    control output, h'')."""
    pp, cp = fx.params.plant, fx.params.controller

    def wrap(a: Array) -> Array:
        return Lanes.of(a) if fx.lanes and not isinstance(a, Lanes) else a

    x, cl, _ = _tree_of(fx, low)
    meas = Measurement(*(wrap(v) for v in plant_mod.measure(pp, x)))
    # derivative takes its own arm.link_trig after the barrier, as it took its sines before: passing
    # measure's through the barrier gave no measurable speed (docs/performance.md) and changed the
    # values' last bits, so this formulation keeps its values to the bit.
    meas = barrier(meas)
    ref = Reference(ref.t, Desired(*(wrap(v) for v in ref.desired)), None)
    cl_dot, drive, out = fx.form.law(cp, cl, est if fx.lanes else as_array(est), ControllerInputs(meas, ref))
    out, drive = barrier((out, drive))
    x_dot, hdd = plant_mod.derivative(pp, x, out.voltage, on, meas)
    k_low = scalars((x_dot, cl_dot, Lanes(integrand_values(meas, out, ref.desired.pos))))
    extras = list(peak_inputs(meas, out)) if first else []
    return k_low, scalars(drive), extras, (x, meas, out, hdd)


def _stack8(entries: list[Array]) -> Array:
    """(m,) from 0-d arrays, in stacks of at most 8 (one fused kernel each)."""
    parts = chunks(entries)
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts)


def _exp_currents(ex: _Exp, e: Array, coefs: tuple[Array | None, ...], dt: Array, cur_n: list[list[Array]]) -> list[Array]:
    """The currents e y + dt sum_j coefs[j] N_j (0-d entries; a None coefficient is a structural zero)."""
    out = []
    for i in range(len(ex.idx)):
        v = e[i] * ex.y[i]
        for j, cf in enumerate(coefs):
            if cf is not None:
                v = v + dt * cf[i] * cur_n[j][i]
        out.append(v)
    return out


def _stage_input(fx: _Fast, s: int, dt: Array, low_in: tuple, proj_in: Array, gram: Array, st: _Stages, ex: _Exp | None) -> tuple:
    """Stage s's small state (0-d entries), alpha_s and C_s (None / {x: (R,)}: structurally
    zero terms left out) and its estimates est (R,), from the earlier stages' rates."""
    coefs = fx.tab.a[s]  # multiples of dt (Python floats: zero terms are skipped statically)
    node = fx.tab.node[s]
    low_s = low_in
    for cf, kl in zip(coefs, st.k_low, strict=True):
        if cf != 0.0:
            low_s = tuple(a + (cf * dt) * b for a, b in zip(low_s, kl, strict=True))
    da = combine(list(zip(coefs, st.k_alpha, strict=True)))
    alpha = None if da is None else 1.0 + dt * da
    c_s = {x: combine([(cf, kc.get(x)) for cf, kc in zip(coefs, st.k_c, strict=True)]) for x in range(3)}
    c_s = {x: dt * v for x, v in c_s.items() if v is not None}
    est = proj_in[:, node] if alpha is None else alpha * proj_in[:, node]
    for x, cx in c_s.items():
        est = est + cx * gram[x, node]
    low_sc = scalars(low_s)
    if ex is not None:
        for idx, v in zip(ex.idx, _exp_currents(ex, ex.coef.e_stage[s], ex.coef.a[s], dt, st.cur_n), strict=True):
            low_sc[idx] = v
    return low_sc, alpha, c_s, est


def _push_stage(st: _Stages, node: int, kl: list[Array], drive: list[Array], alpha: Array | None, c_s: dict[int, Array], decay_v: Array) -> None:
    """Append a stage's rates: the small state's, alpha' = -decay alpha, C[x]' = -decay C[x]
    and, at the stage's own time, + drive."""
    st.k_low.append(chunks(kl))
    drive_v = _stack8(drive)
    st.k_alpha.append(-decay_v if alpha is None else -decay_v * alpha)
    kc = {x: -decay_v * cx for x, cx in c_s.items()}
    kc[node] = drive_v if node not in kc else kc[node] + drive_v
    st.k_c.append(kc)


def _step_state(fx: _Fast, dt: Array, low_in: tuple, st: _Stages, ex: _Exp | None) -> tuple[tuple[Array, ...], Array, dict[int, Array]]:
    """The step's combinations: the new small state (chunks), alpha (R,) and C {x: (R,)}."""
    tab = fx.tab
    h = dt * (1.0 / tab.b_div)
    acc = None
    for b, kl in zip(tab.b, st.k_low, strict=True):
        term = kl if b == 1.0 else tuple(b * v for v in kl)
        acc = term if acc is None else tuple(u + v for u, v in zip(acc, term, strict=True))
    low_new = tuple(a + h * v for a, v in zip(low_in, acc, strict=True))
    if ex is not None:
        low_sc = scalars(low_new)
        for idx, v in zip(ex.idx, _exp_currents(ex, ex.coef.e_step, ex.coef.b, dt, st.cur_n), strict=True):
            low_sc[idx] = v
        low_new = chunks(low_sc)
    alpha_new = 1.0 + h * combine(list(zip(tab.b, st.k_alpha, strict=True)))
    c_new = {}
    for x in range(3):
        cx = combine([(b, kc.get(x)) for b, kc in zip(tab.b, st.k_c, strict=True)])
        if cx is not None:
            c_new[x] = h * cx
    return low_new, alpha_new, c_new


def _step_weights(fx: _Fast, wt_in: tuple, alpha_new: Array, c_new: dict[int, Array], zs: Array, zs_next: Array) -> tuple[list[Array], Array]:
    """The new weight blocks Wt_new = alpha Wt + sum_x C[x] Z_x^T and proj_new = Wt_new Z at
    the next step's three stage times, (R, 3)."""
    wt_new, proj_new = [], []
    for (a, b), w in zip(fx.blocks, wt_in, strict=True):
        wn = alpha_new[a:b, None] * w
        for x, cx in c_new.items():
            wn = wn + cx[a:b, None] * zs[x][None, :]
        wt_new.append(wn)
        proj_new.append(project(wn, zs_next))  # (rows, 3), next step (under vmap one dot for the batch)
    return wt_new, jnp.concatenate(proj_new, axis=0)


def _guard(fx: _Fast, diverged: Array, old: tuple, new: tuple) -> tuple[tuple, Array]:
    """The divergence guard: (low, wt, proj) as carried on, and this step's `bad` flag. A step
    is bad when the new state or proj is non-finite or a plant entry passes the threshold; a
    bad step, and every step after one, keeps the old state."""
    (low, wt), (low_new, wt_new, proj_new) = old, new
    dtype = fx.params.plant.arm.link_lengths.dtype
    low_sc = scalars(low_new)
    finite = all_finite([*low_new, proj_new])
    plant_max = lane_max_abs(Lanes(low_sc[: 3 * fx.static.n_links]))
    bad = ~finite | (plant_max > fx.static.divergence_threshold)
    bad = once(bad, dtype)
    keep = once(diverged | bad, dtype)
    low_next = tuple(jnp.where(keep, a, b) for a, b in zip(low, low_new, strict=True))
    wt_next = tuple(jnp.where(keep, w, wn) for w, wn in zip(wt, wt_new, strict=True))
    proj_next = jnp.where(keep, 0.0, proj_new)  # unused once diverged (the step restarts from y0)
    return (low_next, wt_next, proj_next), bad


def _step(fx: _Fast, carry: tuple, _: None) -> tuple[tuple, tuple]:
    """One RK step of the small state and the weights: the carry (k, low, wt, proj, peaks) -> the
    next, and (aux, payload flag, Reference) of the step start for the recording."""
    k, low, wt, proj, peaks = carry
    tab, pp = fx.tab, fx.params.plant
    ref5, zz5, dt = _signals(fx.params, fx.static, fx.form, k)
    zs, zs_next = zz5[0:3], zz5[2:5]
    gram = jnp.sum(zs[:, None, :] * zs[None, :, :], axis=-1)  # (3, 3): Z_x . Z_y
    refs = [select(ref5, i) for i in range(3)]
    on = plant_mod.payload_on(pp.payload, refs[0].t, dt)
    diverged = peaks[3] > 0
    # Double where: once diverged, step from the (finite) initial state so that
    # neither values nor gradients of the discarded branch can be NaN.
    low_in = tuple(jnp.where(diverged, a, b) for a, b in zip(fx.low0, low, strict=True))
    wt_in = tuple(jnp.where(diverged, w0, w) for w0, w in zip(fx.wt0, wt, strict=True))
    proj_in = jnp.where(diverged, 0.0, proj)
    decay_v = as_array(fx.decay)
    # The currents' exactly integrated decay (exponential schemes): scalars 2n..3n of the small state.
    cur = range(2 * fx.static.n_links, 3 * fx.static.n_links)
    ex = None
    if tab.exponential:
        ex = _Exp(exp_coefficients(tab, -fx.rate_i * dt), [scalars(low_in)[i] for i in cur], cur)

    # Between stages everything travels as vectors of at most 8 (the small state in
    # chunks, alpha / C / est / drive as (R,) arrays): XLA:CPU then keeps each stage's
    # scalar code in a few fused kernels.
    st = _Stages([], [], [], [])
    aux = extras = None
    for s, node in enumerate(tab.node):
        low_sc, alpha, c_s, est = _stage_input(fx, s, dt, low_in, proj_in, gram, st, ex)
        kl, drive, extra, stage_aux = _field(fx, low_sc, Lanes(scalars(est)), refs[node], on, s == 0)
        if ex is not None:
            st.cur_n.append([kl[idx] + fx.rate_l[i] * low_sc[idx] for i, idx in enumerate(cur)])
        if s == 0:
            aux, extras = stage_aux, _stack8(extra)
        _push_stage(st, node, kl, drive, alpha, c_s, decay_v)

    low_new, alpha_new, c_new = _step_state(fx, dt, low_in, st, ex)
    wt_new, proj_new = _step_weights(fx, wt_in, alpha_new, c_new, zs, zs_next)
    (low_next, wt_next, proj_next), bad = _guard(fx, diverged, (low, wt), (low_new, wt_new, proj_new))
    peaks = update_peaks(peaks, refs[0].t, extras[0], extras[1], extras[2], bad)
    return (k + 1, low_next, wt_next, proj_next, peaks), (as_arrays(aux), on, refs[0])


def rollout_fast(params: Params, static: Static) -> RolloutResult:
    """One scenario by the fast formulation (this module's docstring), unjitted; equal to
    fatjax.sim.reference.rollout_straightforward up to rounding. `fatjax.sim.rollout.rollout`
    takes its values from here and its derivatives from the straightforward formulation."""
    fx, carry0 = _setup(params, static)
    pp = params.plant

    def sample(_: None, aux: tuple, on: Array, r0: Reference) -> Sample:
        return sample_of(pp, r0, aux, on)

    step = functools.partial(jax.checkpoint, prevent_cse=False)(functools.partial(_step, fx))
    (_, low_end, wt_end, _, peaks), traj = scan_steps(step, sample, carry0, None, static.n_steps, static.save_every)
    x_end, cl_end, integrals = as_arrays(_tree_of(fx, scalars(low_end)))
    y_end = ravel_pytree((x_end, fx.form.join(cl_end, jnp.concatenate(wt_end, axis=0)), integrals))[0]
    return RolloutResult(finalize(integrals, peaks, static.duration, static.n_links), traj, y_end)
